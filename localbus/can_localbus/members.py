"""Who is on a channel: member names in the Linux abstract socket namespace, read from the kernel.

Every member of channel ``C`` has two datagram sockets bound to abstract names (no file, per network
namespace, gone when the process closes them or dies):

- ``\\0can_localbus/C/M``: its data socket (frames, :mod:`.wire`), the one :meth:`LocalBus.fileno` gives
  (not bound by a send-only bus, ``receive=False``: nobody sends to it);
- ``\\0can_localbus.ctl/C/M``: its control socket (hints that the membership changed).

A bus opened with ``claim=True`` (and ``hrg-run`` for a run's channel) also holds ``\\0can_localbus.claim/C``:
one name per channel, so a second claim fails (:func:`claim`).

``M`` is unique per bus instance: :data:`MEMBER_RE`, the process id and random bits.  The members of a
channel are the data sockets the kernel lists under the channel's prefix, each with the user id that owns
it (``NETLINK_SOCK_DIAG``, ``UNIX_DIAG_UID``, Linux >= 5.3: the kernel's word, which no process can
forge); there is no registry to corrupt and nothing to clean up after a crash.  A name under the prefix
that is not a member name (not ASCII, not :data:`MEMBER_RE`) is no member.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import socket
import struct

PREFIX = "can_localbus"
CONTROL_PREFIX = "can_localbus.ctl"
CLAIM_PREFIX = "can_localbus.claim"
# A channel is a word of at most 64 of these characters: the abstract names must stay below the 107 bytes
# of sun_path.
CHANNEL_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:+=-]{0,63}")
CHANNEL_RULE = "1 to 64 characters of A-Z a-z 0-9 _ . : + = -, not starting with . : + = -"
MEMBER_RE = re.compile(r"[0-9]{1,10}\.[0-9a-f]{8}")  # what new_member() makes

# <linux/sock_diag.h>, <linux/unix_diag.h>, <linux/netlink.h>
_NETLINK_SOCK_DIAG, _SOCK_DIAG_BY_FAMILY = 4, 20
_NLM_F_REQUEST, _NLM_F_DUMP, _NLMSG_ERROR, _NLMSG_DONE = 0x1, 0x300, 2, 3
_UDIAG_SHOW_NAME, _UDIAG_SHOW_UID = 0x01, 0x40
_UNIX_DIAG_NAME, _UNIX_DIAG_UID = 0, 7
_NLMSGHDR = struct.Struct("=IHHII")
_REQUEST = struct.Struct("=BBHIIIII")  # struct unix_diag_req
_RTA = struct.Struct("=HH")
_DIAG_MSG_SIZE = 16  # struct unix_diag_msg
_U32 = struct.Struct("=I")


def check_channel(channel: object) -> str:
    """The channel as a string; ValueError naming the rule if it is not a valid channel name."""
    if isinstance(channel, bool) or not isinstance(channel, (str, int)):
        raise ValueError(f"localbus channel must be a name ({CHANNEL_RULE}), got {channel!r}")
    name = str(channel)
    if not CHANNEL_RE.fullmatch(name):
        raise ValueError(f"localbus channel {name!r} is not a valid name ({CHANNEL_RULE})")
    return name


def new_member() -> str:
    return f"{os.getpid()}.{secrets.token_hex(4)}"


def data_address(channel: str, member: str) -> bytes:
    return f"\0{PREFIX}/{channel}/{member}".encode("ascii")


def control_address(channel: str, member: str) -> bytes:
    return f"\0{CONTROL_PREFIX}/{channel}/{member}".encode("ascii")


def claim_address(channel: str) -> bytes:
    return f"\0{CLAIM_PREFIX}/{channel}".encode("ascii")


class ChannelClaimed(OSError):
    """The channel is claimed by another bus or run; the message is one line."""


def claim(channel: str) -> socket.socket:
    """Claim ``channel`` for the caller: a socket bound to its claim name, held as long as it is open (closed
    or the process dead: released by the kernel).  :class:`ChannelClaimed` if another holds it."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sock.bind(claim_address(check_channel(channel)))
    except OSError as exc:
        sock.close()
        if exc.errno != errno.EADDRINUSE:
            raise
        owner = [uid for name, uid in bound() if name == f"{CLAIM_PREFIX}/{channel}"]
        by = f" (user id {owner[0]})" if owner else ""
        raise ChannelClaimed(f"localbus channel {channel} is in use: another run or bus claimed it{by}") from None
    return sock


def bound() -> list[tuple[str, int]]:
    """(abstract name without the leading NUL, owner's user id) of every datagram socket of this network
    namespace whose name begins with ``can_localbus``, as the kernel lists them (sock_diag); names that
    are not ASCII come back with their bytes escaped (``\\xff``), which no valid name contains."""
    try:
        nl = socket.socket(socket.AF_NETLINK, socket.SOCK_DGRAM, _NETLINK_SOCK_DIAG)
    except OSError as exc:
        raise OSError(f"localbus needs the kernel's socket diagnostics (NETLINK_SOCK_DIAG, unix_diag) to find "
                      f"the members: {exc.strerror}") from None
    with nl:
        req = _REQUEST.pack(socket.AF_UNIX, 0, 0, 0xFFFFFFFF, 0, _UDIAG_SHOW_NAME | _UDIAG_SHOW_UID,
                            0xFFFFFFFF, 0xFFFFFFFF)
        nl.send(_NLMSGHDR.pack(_NLMSGHDR.size + len(req), _SOCK_DIAG_BY_FAMILY, _NLM_F_REQUEST | _NLM_F_DUMP, 1, 0)
                + req)
        out: list[tuple[str, int]] = []
        head = b"\0" + PREFIX.encode()
        while True:
            data = nl.recv(1 << 16)
            off = 0
            while off + _NLMSGHDR.size <= len(data):
                length, kind = _NLMSGHDR.unpack_from(data, off)[:2]
                if kind == _NLMSG_DONE:
                    return out
                if kind == _NLMSG_ERROR or length < _NLMSGHDR.size:
                    code = -struct.unpack_from("=i", data, off + _NLMSGHDR.size)[0]
                    raise OSError(code, f"localbus: the kernel's socket diagnostics failed: {os.strerror(code)}")
                if data[off + _NLMSGHDR.size + 1] == socket.SOCK_DGRAM:
                    name, uid = _attributes(data, off + _NLMSGHDR.size + _DIAG_MSG_SIZE, off + length)
                    if name is not None and uid is not None and name.startswith(head):
                        out.append((name[1:].decode("ascii", "backslashreplace"), uid))
                off += (length + 3) & ~3


def _attributes(data: bytes, at: int, end: int) -> tuple[bytes | None, int | None]:
    name = uid = None
    while at + _RTA.size <= end:
        length, kind = _RTA.unpack_from(data, at)
        if length < _RTA.size:
            break
        if kind == _UNIX_DIAG_NAME:
            name = data[at + _RTA.size:at + length]
        elif kind == _UNIX_DIAG_UID:
            uid = _U32.unpack_from(data, at + _RTA.size)[0]
        at += (length + 3) & ~3
    return name, uid


def members(channel: str) -> list[tuple[str, int]]:
    """Every data socket of ``channel`` now, (member name, owner's user id); names that are not member names
    (:data:`MEMBER_RE`) included, for the caller to refuse."""
    return _under(f"{PREFIX}/{channel}/")


def controls(channel: str) -> list[tuple[str, int]]:
    """Every control socket on ``channel`` now (every bus, send-only ones included), as :func:`members`."""
    return _under(f"{CONTROL_PREFIX}/{channel}/")


def _under(head: str) -> list[tuple[str, int]]:
    return [(name[len(head):], uid) for name, uid in bound()
            if name.startswith(head) and "/" not in name[len(head):]]


def channels(uids: frozenset[int]) -> list[str]:
    """Every channel with at least one member of a user in ``uids`` in this network namespace."""
    found = {name.split("/")[1] for name, uid in bound()
             if uid in uids and name.startswith(PREFIX + "/") and name.count("/") == 2}
    return sorted(found)
