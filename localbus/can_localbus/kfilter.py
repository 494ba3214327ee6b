"""python-can's receive filters as a classic BPF socket filter, so that the kernel drops what a member did
not ask for before it is queued (no wake-up, no queue slot).

A filter ``{"can_id": i, "can_mask": m[, "extended": e]}`` matches a frame when ``(id ^ i) & m == 0`` (and,
if given, its id length is ``e``), exactly as :meth:`can.BusABC._matches_filters`; a frame is kept when one
filter matches.  Per filter (``A`` the BPF accumulator; the id is the big-endian word at offset 4, the
flags the byte at offset 1, :mod:`.wire`)::

    ld [4]; and #m; jeq #(i & m), 0, <next filter>
    [ldb [1]; and #1; jeq #e, 0, <next filter>]
    ret #0xFFFFFFFF          ; keep the whole datagram
    ...
    ret #0                   ; no filter matched: drop

All jumps are forward and short, so any number of filters up to :data:`MAX_FILTERS` compiles.
"""

from __future__ import annotations

import ctypes
import socket
import struct
from typing import Optional, Sequence

from . import wire

SO_ATTACH_FILTER, SO_DETACH_FILTER = 26, 27  # <asm-generic/socket.h>
_LD_W_ABS, _LD_B_ABS, _AND_K, _JEQ_K, _RET_K = 0x20, 0x30, 0x54, 0x15, 0x06
_KEEP, _DROP = 0xFFFFFFFF, 0
BPF_MAXINSNS = 4096  # <linux/bpf_common.h>
MAX_FILTERS = (BPF_MAXINSNS - 1) // 7


def program(filters: Sequence[dict]) -> list[tuple[int, int, int, int]]:
    """The instructions (code, jt, jf, k) of the socket filter for ``filters``."""
    prog: list[tuple[int, int, int, int]] = []
    for f in filters:
        mask = int(f["can_mask"]) & 0xFFFFFFFF
        value = int(f["can_id"]) & mask
        block = [(_LD_W_ABS, 0, 0, wire.ID_OFFSET), (_AND_K, 0, 0, mask)]
        tail: list[tuple[int, int, int, int]] = []
        if "extended" in f:
            tail = [(_LD_B_ABS, 0, 0, wire.FLAGS_OFFSET), (_AND_K, 0, 0, wire.EXTENDED),
                    (_JEQ_K, 0, 1, wire.EXTENDED if f["extended"] else 0)]
        # on a mismatch jump over the rest of this block: the other tests and the ret
        block.append((_JEQ_K, 0, len(tail) + 1, value))
        prog += block + tail + [(_RET_K, 0, 0, _KEEP)]
    prog.append((_RET_K, 0, 0, _DROP))
    return prog


def attach(sock, filters: Optional[Sequence[dict]]) -> bool:
    """Attach the filter of ``filters`` to ``sock`` (None or empty: detach any); whether the kernel now
    filters (False: too many filters, or no socket filters here; the caller filters in software)."""
    if not filters:
        detach(sock)
        return False
    if len(filters) > MAX_FILTERS:
        detach(sock)
        return False
    prog = program(filters)
    code = ctypes.create_string_buffer(b"".join(struct.pack("=HBBI", *ins) for ins in prog))
    fprog = struct.pack("@HL", len(prog), ctypes.addressof(code))  # struct sock_fprog; the kernel copies it
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError:
        detach(sock)
        return False
    return True


def detach(sock) -> None:
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
    except OSError:  # ENOENT: none attached
        pass
