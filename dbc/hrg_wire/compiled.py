"""numba where it is importable: how both nodes (and the campaign kernel) compile their cores, and the wire's
part of the compiled cycle (a frame packed and E2E-protected inside it: :class:`Packer`; a frame received
checked end to end and decoded by one compiled call: :class:`Unpacker`).

The cores are plain Python (one source of truth for the physics, the controller and the wire); a side that
compiles them registers them with numba (:func:`register`: ``register_jitable``, so compiled code calls them
inlined) and compiles its entry points with :func:`jit`, numba's on-disk cache in a folder named by a digest
of every source compiled (:func:`cache_dir`): numba itself checks only the entry point's own file, and an
edited core would load stale code.  So only the first run on a machine compiles (tens of seconds); every
other process, and two first runs at once, load or write the cache (numba writes it atomically).

Without numba (it is the ``fast`` extra, pyproject.toml) :data:`AVAILABLE` is False and the nodes run the
cores as plain Python, which stays the reference (tests/test_compiled.py: the two give the same frames).
"""

from __future__ import annotations

import glob
import hashlib
import importlib
import inspect
import math
import os
import sys
from binascii import crc_hqx
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterable, Sequence

import numpy as np
from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion

from . import e2e, quantisation
from .contract import E2E_SIGNALS, Codec
from .port import Frame

try:
    import numba
    import numba.extending
except ImportError:  # the nodes run plain Python
    numba = None
else:
    # numba imports it at the first compile or cache load (its BLAS check), and loading it starts scipy's BLAS
    # threads: here, with the node's imports, whose threads leave the signals to the main thread
    # (hrg_node.signals, "Why blocked")
    importlib.import_module("scipy.linalg.cython_blas")

AVAILABLE = numba is not None
NOT_AVAILABLE = "numba is not installed (pip install 'hrg-hil[fast]'): running the cycle as plain Python"

# The wire's cores the compiled cycles call (besides the sides' own).
WIRE_CORES = (quantisation.on_wire,)


def wanted(mode: str) -> bool:
    """Whether a node runs its compiled cycle for ``run.compiled`` = ``mode`` (``"on"`` without numba the scenario
    refuses, :func:`hrg_node.scenario.check_run`).

    :param mode: ``"auto"`` (compiled where numba is importable), ``"on"`` or ``"off"``
    :returns: True to run it compiled
    """
    return mode != "off" and AVAILABLE


def register(functions: Iterable[Callable]) -> None:
    """Let compiled code call each of ``functions`` (plain Python, compiled where called: ``register_jitable``).

    :param functions: the cores
    """
    for f in functions:
        if not getattr(f, "_hrg_registered", False):
            numba.extending.register_jitable(f)
            f._hrg_registered = True


def sources(modules: Iterable[ModuleType]) -> list[Path]:
    """The source files of ``modules``, sorted (what a compiled entry point is compiled from)."""
    return sorted({Path(inspect.getsourcefile(m)) for m in modules})


def cache_dir(modules: Iterable[ModuleType]) -> str:
    """The folder numba caches code compiled from ``modules`` in: numba's cache folder (NUMBA_CACHE_DIR, else
    ~/.cache/hrg-hil/numba), in a subfolder named by a digest of the numba and numpy versions and of the
    modules' sources.

    :param modules: every module whose functions the entry points compile (and the entry points' own)
    :returns: the folder's path
    """
    digest = hashlib.sha256(f"{numba.__version__} {np.__version__} {sys.version}".encode())
    for path in sources(modules):
        digest.update(path.read_bytes())
    base = _USER_CACHE_DIR or os.path.join(os.path.expanduser("~"), ".cache", "hrg-hil", "numba")
    return os.path.join(base, digest.hexdigest()[:16])


def jit(modules: Iterable[ModuleType]) -> Callable[[Callable], Callable]:
    """A decorator: the function compiled by numba (nopython), cached on disk in :func:`cache_dir` of ``modules``.

    :param modules: every module the function is compiled from (its own included)
    :returns: the decorator
    """
    folder = cache_dir(modules)

    def decorate(fn: Callable) -> Callable:
        user, numba.config.CACHE_DIR = numba.config.CACHE_DIR, folder  # read as the function is decorated
        try:
            return numba.njit(cache=True)(fn)
        finally:
            numba.config.CACHE_DIR = user
    return decorate


def cached(fn) -> bool:
    """Whether a :func:`jit` function's compiled code is in its cache folder already (an index file of its name).

    :param fn: the compiled function
    :returns: True where a process compiled it before on this machine
    """
    folder = fn._cache._cache_path
    return bool(glob.glob(os.path.join(folder, f"*{fn.__name__}*.nbi")))


_USER_CACHE_DIR = numba.config.CACHE_DIR if AVAILABLE else None


# -- the wire's part ----------------------------------------------------------------------------------
class Packer:
    """How compiled code packs and protects one codec's frames (:func:`put` each signal, then :func:`protect`):
    what :meth:`hrg_wire.contract.Codec.encode` gives, byte for byte, and the values the receiver decodes from
    them, where the codec's layout allows (:meth:`of`).

    The layout is one the codec's struct path packs too: every signal a little-endian integer of 8, 16, 32 or
    64 bits on a byte boundary, scaled linearly (cantools' ``(v - offset) / scale`` rounded half to even,
    clamped to the signal's range as the codec clamps; ``raw * scale + offset`` back), the message's signals
    exactly the E2E header and ``names``.

    :param codec: the message's codec
    :param ints: per name: its first byte, its bytes
    :param conv: per name: scale, offset, lo, hi
    """

    def __init__(self, codec: Codec, ints: np.ndarray, conv: np.ndarray):
        self.codec, self.ints, self.conv = codec, ints, conv
        self.frame = np.zeros(codec.message.length, np.uint8)  # pad bytes stay 0, as struct's
        self.header = np.zeros(5, np.int64)  # E2E header byte, Data ID, counter, nonce, whether there is a nonce

    @classmethod
    def of(cls, codec: Codec, names: Sequence[str]) -> "Packer | None":
        """The packer of ``codec``'s frames of the signals ``names`` (in this order), or None where its layout is
        not one :class:`Packer` packs.

        :param codec: an E2E-protected codec of the contract
        :param names: its signals but the E2E header
        :returns: the packer, or None
        """
        msg = codec.message
        if codec._layout is None or codec.sender is None or \
                sorted(s.name for s in msg.signals) != sorted((*E2E_SIGNALS, *names)):
            return None
        ints, conv = [], []
        for name in names:
            sig = msg.get_signal_by_name(name)
            c = getattr(sig.conversion, "_conversion", sig.conversion)
            if (sig.byte_order != "little_endian" or sig.is_float or sig.start % 8 or sig.length not in (8, 16, 32, 64)
                    or type(c) not in (LinearConversion, LinearIntegerConversion, IdentityConversion) or c.is_float):
                return None
            lo, hi = codec._ranges[name]
            ints.append((sig.start // 8, sig.length // 8))
            conv.append((float(c.scale), float(c.offset), float(lo), float(hi)))
        return cls(codec, np.array(ints, np.int64), np.array(conv))

    def before(self) -> None:
        """Set :attr:`header` for the next frame (the sender's counter and run nonce)."""
        codec, sender, h = self.codec, self.codec.sender, self.header
        h[0], h[1], h[2] = codec.e2e_offset_byte, codec.data_id, sender.counter
        h[3], h[4] = (0, 0) if sender.nonce is None else (sender.nonce, 1)

    def sent(self, clamps: int) -> Frame:
        """The frame compiled code packed into :attr:`frame` (``clamps`` values clamped), the sender's counter
        counted on: :meth:`hrg_wire.contract.Codec.encode`'s frame and bookkeeping, as a :class:`hrg_wire.port.Frame`
        (no ``can.Message``: :meth:`hrg_wire.port.Port.send` sends it as its fields where the bus allows)."""
        codec = self.codec
        codec.saturated += clamps
        codec.sender.counter = (codec.sender.counter + 1) % e2e.COUNTER_MODULO
        msg = codec.message
        return Frame(msg.frame_id, msg.is_extended_frame, msg.is_fd, msg.is_fd, self.frame.tobytes(), 0.0, False)


class Unpacker:
    """How a node takes one codec's received frames in one compiled call: :func:`hrg_wire.accept.accept`'s
    sequence (the E2E check: CRC, counter, run nonce; whether it is new data; the decoding of the signals the node
    reads) on the frame's bytes, with the same verdicts, counts and values as the plain-Python sequence, which
    stays the reference (tests/test_receive_compiled.py).  The E2E verdicts are :mod:`hrg_wire.e2e`'s own cores
    (:func:`~hrg_wire.e2e.status_code`, :func:`~hrg_wire.e2e.fresh_code`), compiled where called.

    The layout is one the codec's struct path decodes too (:meth:`of`): every signal read a little-endian integer
    of 8, 16, 32 or 64 bits on a byte boundary, ``raw * scale + offset`` (an integer-valued signal, at most 32 bits,
    as an ``int``).

    :param codec: the message's codec
    :param names: the signals decoded, in this order
    :param ints: per name: its first byte, its bytes, whether it is signed
    :param conv: per name: scale, offset
    :param whole: the names whose values are integers (cantools gives them as ``int``)
    """

    def __init__(self, codec: Codec, names: Sequence[str], ints: np.ndarray, conv: np.ndarray, whole: Sequence[str]):
        self.codec, self.names, self.ints, self.conv, self.whole = codec, tuple(names), ints, conv, tuple(whole)
        self.values = np.zeros(len(names))
        self.head = np.array([codec.e2e_offset_byte, codec.data_id, codec.receiver.max_delta], np.int64)
        self._counter_at = codec.e2e_offset_byte + 2
        # the values list as the dict the nodes read (a dict display: a third of dict(zip(...))'s time)
        items = ", ".join(f"{n!r}: {'int(r[%d])' % i if n in self.whole else 'r[%d]' % i}" for i, n in enumerate(names))
        self._as_dict = eval(f"lambda r: {{{items}}}", {"int": int})  # noqa: S307 -- names from the DBC, repr'd

    @classmethod
    def of(cls, codec: Codec, names: Sequence[str]) -> "Unpacker | None":
        """The unpacker of ``codec``'s frames decoding the signals ``names``, or None where its layout is not one
        :class:`Unpacker` decodes.

        :param codec: an E2E-protected codec of the contract
        :param names: the signals to decode (the node's; not the E2E header)
        :returns: the unpacker, or None
        """
        if codec._layout is None or codec.receiver is None:
            return None
        ints, conv, whole = [], [], []
        for name in names:
            sig = codec.message.get_signal_by_name(name)
            c = getattr(sig.conversion, "_conversion", sig.conversion)
            if (sig.byte_order != "little_endian" or sig.is_float or sig.start % 8 or sig.length not in (8, 16, 32, 64)
                    or type(c) not in (LinearConversion, LinearIntegerConversion, IdentityConversion) or c.is_float
                    or sig.length == 64 and not sig.is_signed):
                return None  # (an unsigned 64-bit raw value does not fit the compiled int64)
            if type(c) is not LinearConversion:
                if sig.length > 32 or abs(c.scale) * 2.0 ** 32 + abs(c.offset) >= 2.0 ** 53:
                    return None  # an integer beyond 2**53 would not come back exact
                whole.append(name)
            ints.append((sig.start // 8, sig.length // 8, sig.is_signed))
            conv.append((float(c.scale), float(c.offset)))
        return cls(codec, names, np.array(ints, np.int64).reshape(-1, 3), np.array(conv).reshape(-1, 2), whole)

    def accept(self, port, msg) -> tuple[str, dict[str, float] | None]:
        """:func:`hrg_wire.accept.accept` of one frame ``msg`` of this codec, the check counted in the codec's
        receiver as :meth:`hrg_wire.e2e.Receiver.check` counts it.

        :param port: the port that returned the frame (unused: these frames always decode)
        :param msg: the frame (``data`` of the codec's length)
        :returns: its E2E status and the values of :attr:`names`, or None in their place where it is no new data
        """
        rx, data = self.codec.receiver, msg.data
        nonce = -1 if rx.nonce is None else rx.nonce
        verdict = _accept(data, self.head, self.ints, self.conv, self.values, rx.counter,
                          -1 if rx.taken is None else rx.taken, nonce)
        status = rx.book(verdict & 7, data[self._counter_at])
        if not verdict & 8:
            return status, None
        return status, self._as_dict(self.values.tolist())


if AVAILABLE:
    register(WIRE_CORES)
    CRC_TABLE = np.array([crc_hqx(bytes((i,)), 0) for i in range(256)], np.int64)  # binascii.crc_hqx's

    @numba.extending.register_jitable
    def crc16(data, start, stop, value, table):
        """CRC-16/CCITT-FALSE of ``data[start:stop]`` continued from ``value`` (``binascii.crc_hqx``)."""
        for i in range(start, stop):
            value = ((value << 8) & 0xFFFF) ^ table[((value >> 8) ^ data[i]) & 0xFF]
        return value

    @numba.extending.register_jitable
    def crc16_byte(value, byte, table):
        """:func:`crc16` continued over one byte."""
        return ((value << 8) & 0xFFFF) ^ table[((value >> 8) ^ byte) & 0xFF]

    @numba.extending.register_jitable
    def e2e_crc(data, o, data_id, nonce, table):
        """:func:`hrg_wire.e2e.crc` of ``data`` with the E2E header at byte ``o``, bound to ``nonce`` (-1: none)."""
        value = crc16(data, 0, o, e2e.CRC_START, table)
        value = crc16(data, o + 2, len(data), value, table)
        value = crc16_byte(value, data_id & 0xFF, table)
        value = crc16_byte(value, (data_id >> 8) & 0xFF, table)
        if nonce >= 0:
            for k in range(4):
                value = crc16_byte(value, (nonce >> (8 * k)) & 0xFF, table)
        return value

    @numba.extending.register_jitable
    def protect(data, h, table):
        """:func:`hrg_wire.e2e.protect` of ``data`` with :attr:`Packer.header` ``h``."""
        o = h[0]
        data[o + 2] = h[2] & 0xFF
        value = e2e_crc(data, o, h[1], h[3] if h[4] else -1, table)
        data[o] = value & 0xFF
        data[o + 1] = value >> 8

    @numba.extending.register_jitable
    def put(data, ints, conv, i, v):
        """Signal ``i`` of a :class:`Packer` of value ``v`` into ``data``: (1 if clamped else 0, or -1 where ``v``
        is not finite and nothing was written; the value as decoded)."""
        sc, off, lo, hi = conv[i, 0], conv[i, 1], conv[i, 2], conv[i, 3]
        clamped = 0
        if lo <= v <= hi:
            pass
        elif not math.isfinite(v):
            return -1, v
        elif v < lo:
            v, clamped = lo, 1
        else:
            v, clamped = hi, 1
        raw = round((v - off) / sc)
        start = ints[i, 0]
        for k in range(ints[i, 1]):
            data[start + k] = (raw >> (8 * k)) & 0xFF
        return clamped, raw * sc + off

    register((e2e.status_code, e2e.fresh_code))

    @jit((e2e, sys.modules[__name__]))
    def _accept(data, head, ints, conv, values, counter, taken, nonce):
        """:meth:`Unpacker.accept`'s compiled part: the E2E verdict on ``data`` (``head``: header byte, Data ID,
        max delta counter; the receiver's stored and taken counters, -1 for none taken; the nonce, -1 for none),
        and where it is new data the signals decoded into ``values``.

        :returns: the status code (:data:`hrg_wire.e2e.STATUSES` index), plus 8 where it is new data
        """
        o, max_delta = head[0], head[2]
        received = data[o + 2]
        crc = e2e_crc(data, o, head[1], nonce, CRC_TABLE)
        code = e2e.status_code((data[o] | (data[o + 1] << 8)) == crc, received, counter, max_delta)
        if not e2e.fresh_code(code, received, taken, max_delta):
            return code
        for i in range(len(values)):
            start, n = ints[i, 0], ints[i, 1]
            raw = 0
            for k in range(n):
                raw |= np.int64(data[start + k]) << (8 * k)
            if ints[i, 2] and n < 8 and raw >= np.int64(1) << (8 * n - 1):
                raw -= np.int64(1) << (8 * n)
            values[i] = raw * conv[i, 0] + conv[i, 1]
        return code + 8


def warm_accept() -> None:
    """Compile (or load from numba's cache) :class:`Unpacker`'s compiled part in this process, for the payloads a
    node receives (``bytes`` from a bus's raw API, ``bytearray`` in a ``can.Message``): before the node joins the
    bus (the first run on a machine compiles it)."""
    head, ints, conv, values = np.array([0, 0, 1], np.int64), np.ones((1, 3), np.int64), np.ones((1, 2)), np.zeros(1)
    for data in (bytes(4), bytearray(4)):
        _accept(data, head, ints, conv, values, 0, -1, -1)
