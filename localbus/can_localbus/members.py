"""Who is on a channel: member names in the Linux abstract socket namespace, read from the kernel.

Every member of channel ``C`` has two datagram sockets bound to abstract names (no file, per network
namespace, gone when the process closes them or dies):

- ``\\0can_localbus/C/M``: its data socket (frames, :mod:`.wire`), the one :meth:`LocalBus.fileno` gives
  (not bound by a send-only bus, ``receive=False``: nobody sends to it);
- ``\\0can_localbus.ctl/C/M``: its control socket (hints that the membership changed).

``M`` is unique per bus instance (process id and random bits).  The members of a channel are the data
sockets the kernel lists in ``/proc/net/unix`` under the channel's prefix; there is no registry to
corrupt and nothing to clean up after a crash.
"""

from __future__ import annotations

import os
import re
import secrets

PREFIX = "can_localbus"
CONTROL_PREFIX = "can_localbus.ctl"
PROC_NET_UNIX = "/proc/net/unix"
# A channel is a word of at most 64 of these characters: the abstract names must stay below the 107 bytes
# of sun_path, and /proc/net/unix prints them between spaces (no white space, no '@', no '/').
CHANNEL_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:+=-]{0,63}")
CHANNEL_RULE = "1 to 64 characters of A-Z a-z 0-9 _ . : + = -, not starting with . : + = -"
_SOCK_DGRAM_HEX = "0002"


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


def _bound_names() -> list[str]:
    """The abstract names of the datagram sockets of this network namespace, without the leading '@'."""
    try:
        with open(PROC_NET_UNIX, encoding="ascii", errors="replace") as f:
            lines = f.read().splitlines()[1:]
    except OSError as exc:
        raise OSError(f"localbus needs {PROC_NET_UNIX} (Linux procfs) to find the members: {exc.strerror}") from None
    names = []
    for line in lines:
        fields = line.split()
        # Num RefCount Protocol Flags Type St Inode Path
        if len(fields) >= 8 and fields[4] == _SOCK_DGRAM_HEX and fields[7].startswith("@" + PREFIX):
            names.append(fields[7][1:])
    return names


def members(channel: str) -> list[str]:
    """The members of ``channel`` now (their ``M``), as the kernel lists their data sockets."""
    return _under(f"{PREFIX}/{channel}/")


def controls(channel: str) -> list[str]:
    """Every bus on ``channel`` now (their ``M``), send-only ones included: the control sockets."""
    return _under(f"{CONTROL_PREFIX}/{channel}/")


def _under(head: str) -> list[str]:
    return [name[len(head):] for name in _bound_names() if name.startswith(head) and "/" not in name[len(head):]]


def channels() -> list[str]:
    """Every channel with at least one member in this network namespace."""
    found = {name.split("/")[1] for name in _bound_names() if name.startswith(PREFIX + "/") and name.count("/") == 2}
    return sorted(found)
