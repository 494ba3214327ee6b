"""DBC against scenario: can the contract's signals carry the values a run will put on them?

A signal whose range is narrower than the values a run needs is clamped by the codec, silently (a forcer
range of +-3.28 clamps nearly every command; a pickoff range of +-1.28e-7 blinds the controller); one
whose step is too coarse quantises the loops away; cycle counters of different widths stall the
lock-step handshake at the narrower one's wrap.  The angles of the telemetry are sent wrapped (``Theta``
mod 2 pi, ``AngleReadout`` mod 360 deg): their signals must carry half a period, and a receiver can unwrap
them only while the angle turns by less than half a period between two frames.  :func:`requirements` derives, from the
values a run puts on the wire (:class:`RunValues`, which the rig and the nodes build from their resolved
scenario keys: :func:`hrg_node.sizing.run_values`), what each signal must carry; :func:`check` refuses the
first one that does not fit with one line naming the signal and the scenario key to change; ``hrg-run
dbc-report`` prints them all with their headroom (range / need).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .contract import FORCER, PICKOFF, TELEMETRY, Contract, ContractError, _signal_range

# Cycle counters: a late answer is recognised as late only while it arrives within 2**bits - 1 cycles;
# 4 bits (the alive counter of the AUTOSAR E2E profiles) is the narrowest in use.
MIN_COUNTER_BITS = 4
# A transient may take E above its command: the pickoffs must carry AMPLITUDE_MARGIN x sqrt(E), E and Q
# telemetry AMPLITUDE_MARGIN**2 x E.  Measured (in-process closed loop, Table 1): peak E / E_cmd = 1.027
# over cold starts from E0 = 0.1 and 0.01, the paper's start-up at theta0 = 0 and 40 deg and a 20 deg/s
# rotation; 1.5 (2.25 in E) leaves room for noise and the carrier model's ripple.
AMPLITUDE_MARGIN = 1.5
# Pickoff noise: the range must carry 5 sigma beyond the amplitude (exceeded by 6e-7 of the samples).
NOISE_SIGMAS = 5.0
# Resolution: the operating amplitude sqrt(E_cmd) spans at least MIN_STEPS pickoff steps, so that the
# quadrature readout error |dQ| <= 2 sqrt(E) LSB (dbc/README.md) stays below 2e-3 E: 2e-4 at Table 1,
# inside the 5e-4 lock tolerance of Q.  The same number of steps for the force that holds the amplitude.
MIN_STEPS = 1000.0
# The wrapped telemetry angles: signal -> period [signal unit] (docs/firmware.md, section 1).
WRAPPED = {"Theta": 2 * math.pi, "AngleReadout": 360.0}


@dataclass(frozen=True)
class Need:
    """What one signal must carry: magnitude ``need`` (and, if ``step`` is set, a step no coarser)."""

    signal: str          # MESSAGE.Signal
    need: float          # largest magnitude the run puts on it [signal unit]
    keys: str            # the scenario keys that set it (the ones to change)
    why: str
    step: float | None = None  # coarsest acceptable scale (LSB)
    capacity: float | None = None  # what it is compared with instead of the signal's range (a wrap's half period)
    remedy: str = "widen the signal in the DBC"


@dataclass(frozen=True)
class RunValues:
    """What a run puts on the wire, as far as the DBC's signals must carry it (units in the names).

    Each side fills what it knows (:func:`hrg_node.sizing.run_values`); an optional field left None is a
    value no side knows, and the signals it sizes are not checked.
    """

    E_cmd: float                 # energy command (the operating amplitude is sqrt(E_cmd))
    E_initial: float             # the plant's initial energy (0: not known)
    pickoff_gain: float          # the pickoff demodulator's gain
    pickoff_noise_rms: float     # white noise on each demodulated signal
    angular_gain_plant: float    # k of the plant (Bryan factor)
    angular_gain_controller: float  # k the controller's angle readout assumes
    omega_hz: float              # mean resonance frequency [Hz]
    q_factor: float              # quality factor
    split_hz: float              # frequency split [Hz] (0: not known)
    rate_deg_s: float            # the largest |input rate| of the run [deg/s]
    force_limit: float | None = None    # the forcer's saturation per amplitude (None: forcers not sized)
    nco_offset_hz: float | None = None  # the NCO's offset [Hz] (None: the NCO command not sized)
    damping_split_per_s: float = 0.0    # damping split [1/s]
    # the controller's initial estimates (omega_c, omega_s [rad/s], tau_c, tau_s [1/s]); None: the
    # telemetry's estimates not sized (neither the split nor the estimates known)
    estimates: tuple[float, float, float, float] | None = None


def requirements(v: RunValues, telemetry_s: float | None = None) -> list[Need]:
    """What a run puts on each signal it sizes.

    :param v: the run's values
    :param telemetry_s: the telemetry's cycle [s], for the wrapped angles' turn between frames (None: not
        checked)
    :returns: one :class:`Need` per signal and reason
    """
    E_cmd = v.E_cmd
    E_max = max(E_cmd, v.E_initial)
    gain = v.pickoff_gain
    noise = v.pickoff_noise_rms
    k_plant = v.angular_gain_plant
    k_ctl = v.angular_gain_controller
    omega = 2 * math.pi * v.omega_hz
    q_factor = v.q_factor
    split_hz = v.split_hz
    rate = v.rate_deg_s

    amp = gain * AMPLITUDE_MARGIN * math.sqrt(E_max) + NOISE_SIGMAS * noise
    needs = [Need(f"{PICKOFF}.{s}", amp, "plant.initial.E, controller.E_cmd, electronics.pickoff_gain",
                  f"{AMPLITUDE_MARGIN:g} sqrt(E) + {NOISE_SIGMAS:g} noise rms",
                  step=gain * math.sqrt(E_cmd) / MIN_STEPS) for s in ("Cx", "Sx", "Cy", "Sy")]
    if v.force_limit is not None:
        hold = omega * omega * math.sqrt(E_cmd) / q_factor  # 2 omega a / tau: the force that holds the amplitude
        # the quadrature drive of the split, Q' = split sqrt(E^2-Q^2) at most, against the lever a/omega:
        # omega split sqrt(E) (2.8e5 for a 3 Hz split at Table 1), with the amplitude hold, times the margin
        drive = AMPLITUDE_MARGIN * (omega * 2 * math.pi * split_hz * math.sqrt(E_max) + hold)
        limit = v.force_limit
        needs += [Need(f"{FORCER}.{s}", max(limit, drive), "electronics.force_limit, plant.split_hz",
                       "the forcer saturation" if limit >= drive else
                       f"{AMPLITUDE_MARGIN:g} (omega split sqrt(E) + hold): the split's quadrature drive",
                       step=hold / MIN_STEPS) for s in ("Fxc", "Fxs", "Fyc", "Fys")]
    if v.nco_offset_hz is not None:
        needs.append(Need(f"{FORCER}.NcoFreqOffset", abs(v.nco_offset_hz) + split_hz, "electronics.nco_offset_hz, plant.split_hz", "|NCO offset| + split [Hz]"))
    needs += [
        Need(f"{TELEMETRY}.E", AMPLITUDE_MARGIN ** 2 * E_max, "plant.initial.E, controller.E_cmd",
             f"{AMPLITUDE_MARGIN ** 2:g} E"),
        Need(f"{TELEMETRY}.Q", AMPLITUDE_MARGIN ** 2 * E_max, "plant.initial.E, controller.E_cmd",
             f"|Q| <= {AMPLITUDE_MARGIN ** 2:g} E"),
        Need(f"{TELEMETRY}.DeltaPhi", math.pi / 2, "-", "delta phi is defined mod pi [rad]"),
    ]
    turn = {"Theta": math.radians(k_plant * rate), "AngleReadout": k_plant * rate / k_ctl}  # per second
    for name, period in WRAPPED.items():
        needs.append(Need(f"{TELEMETRY}.{name}", period / 2, "-", f"the angle modulo {period:g}, in [-half, half)"))
        if telemetry_s:
            needs.append(Need(f"{TELEMETRY}.{name}", turn[name] * telemetry_s, "plant.rate_deg_s / plant.rate_profile",
                              "its turn between two frames, unwrapped while below half the period",
                              capacity=period / 2, remedy=f"send {TELEMETRY} more often (GenMsgCycleTimeUs)"))
    if v.estimates is not None:
        omega_c, omega_s, tau_c, tau_s = v.estimates
        w = max(2 * math.pi * split_hz, abs(omega_c), abs(omega_s))
        t = max(abs(v.damping_split_per_s), abs(tau_c), abs(tau_s))
        needs += [Need(f"{TELEMETRY}.{s}", w, "plant.split_hz, controller.estimates.*", "|split| [rad/s]")
                  for s in ("OmegaCHat", "OmegaSHat")]
        needs += [Need(f"{TELEMETRY}.{s}", t, "plant.damping_split_per_s, controller.estimates.*",
                       "|damping split| [1/s]") for s in ("TauCHat", "TauSHat")]
    return needs


def _signal(contract: Contract, full: str):
    msg, sig = full.split(".")
    return contract.db.get_message_by_name(msg).get_signal_by_name(sig)


def counter_problems(contract: Contract) -> list[str]:
    """The cycle counters: unsigned integers (scale 1, offset 0) of at least MIN_COUNTER_BITS, and the
    pickoff's Counter as wide as the forcer's CounterEcho (the echo must wrap where the counter does)."""
    problems = []
    sigs = {f"{PICKOFF}.Counter": contract.pickoff.message.get_signal_by_name("Counter"),
            f"{FORCER}.CounterEcho": contract.forcer.message.get_signal_by_name("CounterEcho"),
            f"{TELEMETRY}.Counter": contract.telemetry.message.get_signal_by_name("Counter")}
    for name, s in sigs.items():
        if s.is_float or s.is_signed or s.scale != 1 or s.offset != 0:
            problems.append(f"{name}: a cycle counter must be an unsigned integer with scale 1 and offset 0")
        elif s.length < MIN_COUNTER_BITS:
            problems.append(f"{name}: {s.length} bits, a cycle counter needs at least {MIN_COUNTER_BITS}")
    a, b = sigs[f"{PICKOFF}.Counter"], sigs[f"{FORCER}.CounterEcho"]
    if a.length != b.length:
        problems.append(f"{PICKOFF}.Counter is {a.length} bits but {FORCER}.CounterEcho {b.length}: the echo "
                        f"must wrap where the counter does (the lock-step handshake stalls at cycle {1 << min(a.length, b.length)})")
    return problems


def report(contract: Contract, v: RunValues) -> list[dict[str, Any]]:
    """One row per need: signal, need, range, headroom (range / need), scale, coarsest step, ok.

    :param contract: the DBC contract
    :param v: the run's values
    :returns: the rows, in the order of :func:`requirements`
    """
    rows = []
    tele_us = contract.telemetry.cycle_us
    for n in requirements(v, tele_us * 1e-6 if tele_us else None):
        sig = _signal(contract, n.signal)
        lo, hi = _signal_range(sig) if n.capacity is None else (-n.capacity, n.capacity)
        carry = hi if lo >= 0 else min(-lo, hi)
        head = carry / n.need if n.need > 0 else math.inf
        step_ok = n.step is None or sig.is_float or sig.scale <= n.step
        rows.append({"signal": n.signal, "need": n.need, "range": [lo, hi],
                     "headroom": head if math.isfinite(head) else None,  # None: the run puts nothing on it
                     "scale": None if sig.is_float else sig.scale, "max_scale": n.step, "keys": n.keys,
                     "why": n.why, "remedy": n.remedy, "ok": head >= 1.0 and step_ok})
    return rows


def check(contract: Contract, v: RunValues) -> None:
    """Refuse a contract whose counters or signals cannot carry the run.

    :param contract: the DBC contract
    :param v: the run's values
    :raises ContractError: the first counter or signal that cannot carry the run, in one line naming the
        scenario keys to change
    """
    problems = counter_problems(contract)
    if problems:
        raise ContractError(f"{contract.source}: {problems[0]}")
    for row in report(contract, v):
        if row["ok"]:
            continue
        lo, hi = row["range"]
        if row["headroom"] is not None and row["headroom"] < 1.0:
            raise ContractError(
                f"{contract.source}: {row['signal']} carries [{lo:g}, {hi:g}] but the scenario needs up to "
                f"{row['need']:.4g} ({row['why']}); {row['remedy']} or change {row['keys']}")
        raise ContractError(
            f"{contract.source}: {row['signal']} has a step of {row['scale']:g}, the scenario needs at most "
            f"{row['max_scale']:.3g} ({MIN_STEPS:g} steps per operating value); refine the signal in the DBC "
            f"or change {row['keys']}")


def format_report(rows: list[dict[str, Any]], counters: list[str]) -> str:
    lines = [f"{'signal':30s} {'need':>10s}  {'range':24s} {'headroom':>9s}  {'step / coarsest allowed':24s} need is"]
    for r in rows:
        lo, hi = r["range"]
        step = "" if r["max_scale"] is None or r["scale"] is None else f"{r['scale']:g} / {r['max_scale']:.3g}"
        flag = "" if r["ok"] else "  <-- NOT ENOUGH"
        head = "-" if r["headroom"] is None else f"{r['headroom']:.3g}x"
        lines.append(f"{r['signal']:30s} {r['need']:10.4g}  {f'[{lo:.4g}, {hi:.4g}]':24s} {head:>9s}  {step:24s} "
                     f"{r['why']}{flag}")
    lines += [f"counter: {c}  <-- NOT OK" for c in counters] or ["counters: Counter / CounterEcho of equal width"]
    return "\n".join(lines)
