"""Fault injection for firmware tests: what a bus-level fault injector (a CANoe VH6501, a breakout box)
does to the traffic between the electronics and the firmware, scripted in the scenario.

``faults.inject`` is a list of tables, each one fault with a window: ``at_cycles = [k, ...]`` (control
cycles), or ``from_s`` / ``to_s`` (simulated time [s], [from, to); defaults 0 and for ever).

=============== ============ ===========================================================================
fault           frame        what happens in the window
=============== ============ ===========================================================================
drop            pickoff,     pickoff/status: the frame is not sent (in lock-step the electronics re-send
                status,      after ``run.resend_timeout_ms``, as they do after any loss); forcer: the
                forcer       received frame is discarded
delay           pickoff,     pickoff/status: the frame goes out ``delay_cycles`` cycles later (after that
                status,      cycle's own frame), or ``delay_us`` µs of wall time later; forcer: each
                forcer       command is applied ``delay_cycles`` cycles later than it would be
reorder         pickoff,     the frame of cycle k goes out right after the frame of cycle k + 1
                status
duplicate       pickoff,     the frame is sent twice (forcer: the received frame is taken twice)
                status,
                forcer
corrupt         pickoff,     bit ``bit`` of the frame is flipped (default: the lowest bit of the first byte
                status,      after the E2E header) after E2E protection, so the receiver's CRC check fails
                forcer       (forcer: before the electronics' own check)
freeze_counter  pickoff,     the E2E counter stays at its value before the window (CRC recomputed): the
                status       receiver sees REPEATED frames with new data
babble          --           CAN FD frames of ``length`` random bytes on ``id`` (default: the pickoff id
                             and its length; ``extended = true`` for 29 bits) at ``rate_hz``
silence         --           the electronics are off the bus (bus off): no frame sent or taken; the plant
                             runs on with the last command; in lock-step each silent cycle lasts its
                             real duration, so the firmware's own silence timeout can be tested
stuck           --           the pickoff signals keep their value of the window's first cycle
gain_step       --           the pickoff signals are multiplied by ``gain``
noise_burst     --           white noise of ``rms`` (displacement units) is added to each pickoff signal
perturb         --           the resonator is moved at the start of each cycle of the window by ``dE``,
                             ``dQ``, ``dtheta_deg``, ``dphi_deg`` (a step of its slow variables: the
                             probes of ``hrg-run conformance``; averaged model only)
=============== ============ ===========================================================================

A frame fault acts on the first transmission of a cycle's frame (and, for the forcer, on the first forcer
frame received in the cycle); the re-sends of lock-step after ``run.resend_timeout_ms`` go out clean, as
after any loss, so that a lock-step run goes on.

Each injected event is recorded (cycle, simulated time, fault index, kind, frame) and counted per fault,
in the emulator's results.  Random choices (babble payloads, noise) come from a generator seeded with
``electronics.seed``, so a lock-step run with faults stays deterministic.

The core here is pure (no I/O, no clock): :class:`FaultPlan` says what to do with a frame or a sample; the
emulator node (:mod:`.node`) does it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from hrg_node.scenario import ScenarioError

FRAME_FAULTS = ("drop", "delay", "reorder", "duplicate", "corrupt", "freeze_counter")
SIGNAL_FAULTS = ("stuck", "gain_step", "noise_burst")
BUS_FAULTS = ("babble", "silence")
PLANT_FAULTS = ("perturb",)
KINDS = FRAME_FAULTS + BUS_FAULTS + SIGNAL_FAULTS + PLANT_FAULTS
SENT_FRAMES = ("pickoff", "status")       # frames the electronics send
RECEIVED_FRAMES = ("forcer",)              # frames the electronics take from the firmware
FORCER_FAULTS = ("drop", "delay", "duplicate", "corrupt")
MAX_DELAY_CYCLES = 10_000
MAX_BABBLE_HZ = 100_000.0                 # beyond any CAN FD bus (a 64-byte frame takes ~120 us at 5 Mbit/s)

_FIELDS = {"fault", "frame", "at_cycles", "from_s", "to_s", "delay_cycles", "delay_us", "bit", "rate_hz", "id",
           "length", "extended", "gain", "rms", "dE", "dQ", "dtheta_deg", "dphi_deg"}
PERTURB_FIELDS = ("dE", "dQ", "dtheta_deg", "dphi_deg")


@dataclass(frozen=True)
class Fault:
    """One checked entry of ``faults.inject`` (:func:`parse`): its kind, frame, window and the kind's keys."""

    index: int
    kind: str
    frame: str | None = None
    at_cycles: frozenset[int] | None = None
    from_s: float = 0.0
    to_s: float = math.inf
    delay_cycles: int = 0
    delay_us: float = 0.0
    bit: int | None = None
    rate_hz: float = 0.0
    id: int | None = None
    length: int | None = None
    extended: bool = False
    gain: float = 1.0
    rms: float = 0.0
    dE: float = 0.0
    dQ: float = 0.0
    dtheta_deg: float = 0.0
    dphi_deg: float = 0.0

    def active(self, k: int, h: float) -> bool:
        """Whether a cycle is in the fault's window.

        [from_s, to_s) is taken in whole cycles: cycle k starts at k h, and k h >= from_s is decided on the integer
        k >= ceil(from_s / h) (to 1e-6 of a cycle), never on a float product.

        :param k: the cycle
        :param h: the cycle's length [s]
        :returns: True in ``at_cycles`` or the window
        """
        if self.at_cycles is not None:
            return k in self.at_cycles
        return _first_cycle(self.from_s, h) <= k < _first_cycle(self.to_s, h)

    def describe(self) -> dict[str, Any]:
        """The fault as the results report it.

        :returns: index, kind, frame, and ``at_cycles`` or the window (``to_s`` "inf" where open)
        """
        out: dict[str, Any] = {"index": self.index, "fault": self.kind}
        if self.frame:
            out["frame"] = self.frame
        if self.at_cycles is not None:
            out["at_cycles"] = sorted(self.at_cycles)
        else:
            out["from_s"] = self.from_s
            out["to_s"] = self.to_s if math.isfinite(self.to_s) else "inf"
        return out


def parse(name: str, entries: Any) -> list[dict[str, Any]]:
    """Check ``faults.inject``.

    :param name: the key, for the messages
    :param entries: its value: a list of tables
    :returns: the checked tables
    :raises ScenarioError: one line, for anything else
    """
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise ScenarioError(f"{name}: expected a list of tables ([[faults.inject]] or "
                            f"[{{fault = \"drop\", frame = \"pickoff\", at_cycles = [5]}}]), got {entries!r}")
    return [_check(f"{name}[{i}]", dict(e)) for i, e in enumerate(entries)]


def _num(where, e, key, default, lo=None, hi=None, integer=False, positive=False):
    if key not in e:
        return default
    v = e[key]
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok or (not integer and not math.isfinite(v) and not (key == "to_s" and v > 0)):
        raise ScenarioError(f"{where}.{key}: expected {'an integer' if integer else 'a finite number'}, got {v!r}")
    if positive and not v > 0:
        raise ScenarioError(f"{where}.{key}: must be > 0, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ScenarioError(f"{where}.{key}: must be in [{lo:g}, {hi:g}], got {v!r}")
    return v


def _check(where: str, e: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(e) - _FIELDS)
    if unknown:
        raise ScenarioError(f"{where}: unknown field {unknown[0]!r} (fields: {', '.join(sorted(_FIELDS))})")
    kind = e.get("fault")
    if kind not in KINDS:
        raise ScenarioError(f"{where}.fault: {kind!r} is not one of {', '.join(KINDS)}")
    frame = e.get("frame")
    if kind in FRAME_FAULTS:
        allowed = SENT_FRAMES + (RECEIVED_FRAMES if kind in FORCER_FAULTS else ())
        if frame not in allowed:
            raise ScenarioError(f"{where}.frame: {kind} needs frame = one of {', '.join(allowed)}, got {frame!r}")
    elif frame is not None:
        raise ScenarioError(f"{where}.frame: {kind} takes no frame")
    if "at_cycles" in e:
        cyc = e["at_cycles"]
        if not isinstance(cyc, list) or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in cyc):
            raise ScenarioError(f"{where}.at_cycles: expected a list of cycle numbers >= 0, got {cyc!r}")
        if "from_s" in e or "to_s" in e:
            raise ScenarioError(f"{where}: give at_cycles or from_s/to_s, not both")
    from_s = _num(where, e, "from_s", 0.0, lo=0.0, hi=1e9)
    to_s = _num(where, e, "to_s", math.inf)
    if not to_s > from_s:
        raise ScenarioError(f"{where}: needs to_s > from_s, got from_s = {from_s!r}, to_s = {to_s!r}")
    out = {"fault": kind, "frame": frame, "at_cycles": e.get("at_cycles"), "from_s": float(from_s),
           "to_s": float(to_s)}
    if kind == "delay":
        dc = _num(where, e, "delay_cycles", 0, lo=0, hi=MAX_DELAY_CYCLES, integer=True)
        du = _num(where, e, "delay_us", 0.0, lo=0.0, hi=1e7)
        if (dc > 0) == (du > 0):
            raise ScenarioError(f"{where}: delay needs delay_cycles (>= 1) or delay_us (> 0), one of them")
        if du and frame == "forcer":
            raise ScenarioError(f"{where}.delay_us: a forcer delay is given in delay_cycles")
        out.update(delay_cycles=dc, delay_us=float(du))
    if kind == "corrupt":
        out["bit"] = _num(where, e, "bit", None, lo=0, hi=64 * 8 - 1, integer=True)
    if kind == "babble":
        out["rate_hz"] = float(_num(where, e, "rate_hz", None, positive=True, lo=0.0, hi=MAX_BABBLE_HZ) or 0.0)
        if not out["rate_hz"]:
            raise ScenarioError(f"{where}.rate_hz: babble needs a rate [Hz]")
        out["extended"] = bool(e.get("extended", False))
        out["id"] = _num(where, e, "id", None, lo=0, hi=(1 << 29) - 1 if out["extended"] else 0x7FF, integer=True)
        out["length"] = _num(where, e, "length", None, lo=0, hi=64, integer=True)
        if out["length"] is not None and out["length"] not in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64):
            raise ScenarioError(f"{where}.length: not a CAN FD data length, got {out['length']!r}")
    if kind == "gain_step":
        out["gain"] = float(_num(where, e, "gain", 1.0, lo=-1e3, hi=1e3))
    if kind == "noise_burst":
        out["rms"] = float(_num(where, e, "rms", 0.0, positive=True, lo=0.0, hi=1.0))
    if kind == "perturb":
        for key, bound in zip(PERTURB_FIELDS, (1.0, 1.0, 90.0, 90.0)):
            out[key] = float(_num(where, e, key, 0.0, lo=-bound, hi=bound))
        if not any(out[key] for key in PERTURB_FIELDS):
            raise ScenarioError(f"{where}: perturb needs one of {', '.join(PERTURB_FIELDS)}")
    return out


class FaultPlan:
    """The faults of a run, and what they did (:attr:`events`, :attr:`counts`).

    :param entries: the checked tables of ``faults.inject`` (:func:`parse`)
    :param cycle_s: the cycle's length [s]
    :param codecs: frame name -> :class:`hrg_wire.contract.Codec` (pickoff, status, forcer)
    :param seed: the seed of the noise and babble draws
    """

    def __init__(self, entries: list[dict[str, Any]], cycle_s: float, codecs: dict[str, Any], seed: int = 0):
        self.h = cycle_s
        self.codecs = codecs
        self.faults = [Fault(index=i, kind=e["fault"],
                             **{k: (frozenset(v) if k == "at_cycles" and v is not None else v)
                                for k, v in e.items() if k != "fault"}) for i, e in enumerate(entries)]
        self.rng = np.random.default_rng([seed, 0x0FA17])
        self.events: list[dict[str, Any]] = []
        self.counts = [0] * len(self.faults)
        self._stuck: dict[int, tuple[float, ...]] = {}
        self._frozen: dict[int, int] = {}
        self._babble_due = [0.0] * len(self.faults)
        self._acted: dict[int, int] = {}   # fault index -> the last cycle a forcer fault acted in

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _active(self, k: int, kinds: tuple[str, ...], frame: str | None = None):
        return [f for f in self.faults if f.kind in kinds and f.frame == frame and f.active(k, self.h)]

    def _event(self, k: int, f: Fault, **extra) -> None:
        self.counts[f.index] += 1
        ev = {"cycle": k, "t_s": k * self.h, "fault": f.index, "kind": f.kind}
        if f.frame:
            ev["frame"] = f.frame
        ev.update(extra)
        self.events.append(ev)

    def active_any(self, k: int) -> bool:
        """Whether any fault's window holds a cycle.

        :param k: the cycle
        :returns: True if one does
        """
        return any(f.active(k, self.h) for f in self.faults)

    # -- the electronics' side ----------------------------------------------------------------------------
    def silent(self, k: int) -> bool:
        """Whether the electronics send nothing in a cycle (``silence``), counted.

        :param k: the cycle
        :returns: True in a silence
        """
        hit = self._active(k, ("silence",))
        for f in hit:
            self._event(k, f)
        return bool(hit)

    def signal(self, k: int, values: tuple[float, float, float, float]) -> tuple[float, ...]:
        """The pickoff signals of a cycle after the signal faults (stuck, gain step, noise burst).

        :param k: the cycle
        :param values: (Cx, Sx, Cy, Sy) as the electronics measured them
        :returns: the signals sent
        """
        for f in self._active(k, SIGNAL_FAULTS):
            if f.kind == "stuck":
                values = self._stuck.setdefault(f.index, values)
            elif f.kind == "gain_step":
                values = tuple(v * f.gain for v in values)
            else:
                values = tuple(v + n for v, n in zip(values, self.rng.normal(0.0, f.rms, 4).tolist()))
            self._event(k, f)
        for i in [i for i in self._stuck if not self.faults[i].active(k, self.h)]:
            del self._stuck[i]
        return values

    def outgoing(self, k: int, frame: str, msg: can.Message) -> tuple[list[can.Message], list[tuple[int, float, can.Message]]]:
        """What to send of a frame of the electronics.

        :param k: the cycle the frame belongs to
        :param frame: its name: "pickoff" or "status"
        :param msg: the frame
        :returns: (frames to send now, [(due cycle, wall delay [s], frame)] to send later)
        """
        now: list[can.Message] = [msg]
        later: list[tuple[int, float, can.Message]] = []
        codec = self.codecs[frame]
        for f in self.faults:
            if f.frame != frame:
                continue
            if f.kind == "freeze_counter":
                if f.active(k, self.h):
                    # the counter of the last frame before the window (this one was protected with the next)
                    held = self._frozen.setdefault(f.index, (codec.sender.counter - 2) % 256)
                    now = [codec.reprotect(m, held) for m in now]
                    self._event(k, f)
                else:
                    self._frozen.pop(f.index, None)
                continue
            if not f.active(k, self.h) or not now:
                continue
            if f.kind == "drop":
                now = []
            elif f.kind == "duplicate":
                now = now + [_copy(m) for m in now]
            elif f.kind == "corrupt":
                now = [_flip(m, self._bit(f, codec)) for m in now]
            elif f.kind in ("delay", "reorder"):
                cycles = 1 if f.kind == "reorder" else f.delay_cycles
                later += [(k + cycles, f.delay_us * 1e-6, m) for m in now]
                now = []
            self._event(k, f)
        return now, later

    def incoming(self, k: int, msg: can.Message) -> list[can.Message]:
        """The forcer frames to take for a received one.

        A fault acts on the first forcer frame of a cycle (as on the first transmission of a sent frame; lock-step
        re-sends go clean).

        :param k: the cycle it was received during
        :param msg: the frame
        :returns: none, it, copies, or it corrupted
        """
        out = [msg]
        for f in self._active(k, ("drop", "duplicate", "corrupt"), "forcer"):
            if self._acted.get(f.index) == k:
                continue
            self._acted[f.index] = k
            if f.kind == "drop":
                out = []
            elif f.kind == "duplicate":
                out = out + [_copy(m) for m in out]
            else:
                out = [_flip(m, self._bit(f, self.codecs["forcer"])) for m in out]
            self._event(k, f)
            if not out:
                break
        return out

    def command_delay(self, k: int) -> int:
        """Cycles by which the command of a cycle is applied late (the forcer ``delay``).

        :param k: the cycle
        :returns: the delay [cycles], 0 for none
        """
        hit = self._active(k, ("delay",), "forcer")
        for f in hit:
            self._event(k, f)
        return max((f.delay_cycles for f in hit), default=0)

    def perturbation(self, k: int) -> tuple[float, float, float, float] | None:
        """The step of the resonator's slow variables at the start of a cycle (``perturb``).

        :param k: the cycle
        :returns: (dE, dQ, dtheta [rad], dphi [rad]), or None if there is none
        """
        hit = self._active(k, PLANT_FAULTS)
        if not hit:
            return None
        for f in hit:
            self._event(k, f)
        return (sum(f.dE for f in hit), sum(f.dQ for f in hit), math.radians(sum(f.dtheta_deg for f in hit)),
                math.radians(sum(f.dphi_deg for f in hit)))

    def babble(self, k: int) -> list[can.Message]:
        """The babbled frames of a cycle (rate_hz x cycle, the fraction carried over).

        :param k: the cycle
        :returns: the frames, random data of the given id and length
        """
        out = []
        for f in self._active(k, ("babble",)):
            self._babble_due[f.index] += f.rate_hz * self.h
            n = int(self._babble_due[f.index])
            self._babble_due[f.index] -= n
            arb = f.id if f.id is not None else self.codecs["pickoff"].frame_id
            length = f.length if f.length is not None else self.codecs["pickoff"].message.length
            for _ in range(n):
                out.append(can.Message(arbitration_id=arb, is_extended_id=f.extended, is_fd=True,
                                       bitrate_switch=True, data=self.rng.bytes(length)))
                self._event(k, f, id=arb)
        return out

    @staticmethod
    def _bit(f: Fault, codec) -> int:
        return f.bit if f.bit is not None else 8 * (codec.e2e_offset_byte + 3)

    def results(self) -> dict[str, Any]:
        """What the faults did, for the results.

        :returns: ``inject`` (each fault described, with its count) and ``events``
        """
        return {"inject": [{**f.describe(), "count": n} for f, n in zip(self.faults, self.counts)],
                "events": self.events}


def _first_cycle(t_s: float, h: float) -> float:
    """The first cycle starting at or after t_s (inf for inf)."""
    return math.ceil(t_s / h - 1e-6) if math.isfinite(t_s) else math.inf


def _copy(m: can.Message) -> can.Message:
    return can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id, is_fd=m.is_fd,
                       bitrate_switch=m.bitrate_switch, data=bytes(m.data), timestamp=m.timestamp)


def _flip(m: can.Message, bit: int) -> can.Message:
    data = bytearray(m.data)
    if bit // 8 < len(data):
        data[bit // 8] ^= 1 << (bit % 8)
    out = _copy(m)
    out.data = data
    return out
