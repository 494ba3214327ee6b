"""The emulator's scenario keys (sections plant, electronics, faults) and the objects built from them.

Units are stated per key; Table-1 values of Pi & Bang (2013) are the defaults.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from hrg_node import table1
from hrg_node.scenario import (CONTROLLER_SECTIONS, MAX_DURATION_S, RUN_SCHEMA, Key, ScenarioError, Schema, check_run,
                               resolve)

from . import faults

if TYPE_CHECKING:  # imported where used: checking a scenario (hrg-run's validation pass) needs no scipy
    from .carrier import CarrierGyroEmulator, CarrierState
    from .electronics import ElectronicsParams
    from .gyro import GyroEmulator, GyroState, RateProfile
    from .plant import PlantParams

# Plausibility ranges of the physical keys (each with its reason; --help-keys prints them).  Inside them,
# every finite value keeps the plant, the wire and the summaries finite; hrg_wire.headroom narrows the
# amplitudes, forces and angles further to what the DBC's signals carry.
# Mean resonance frequency: HRGs resonate at 3-10 kHz, MEMS Coriolis vibratory gyros up to ~50 kHz; below
# 100 Hz the carrier is no longer much faster than the loops, above 100 kHz no such resonator is built.
OMEGA_HZ_RANGE = (100.0, 100_000.0)
# The averaged model drops terms of order split/omega (and nco offset/omega): keep them below 10 %.
MAX_SPLIT_FRACTION = 0.1
# Quality factor: the averaged model needs 1/tau << omega (Q >> 1); fused-silica HRGs reach ~2.6e7.
Q_FACTOR_RANGE = (10.0, 1e9)
# Input rate: 10x the +-1000 deg/s of tactical-grade gyros; the averaged model needs k Omega << omega.
MAX_RATE_DEG_S = 1e4
# Energy: 1000x the Table-1 operating point E = 0.1 (model units); the DBC's pickoff range narrows it.
MAX_ENERGY = 100.0
# An angle key (axis, pattern, phase): one half-turn either way; all of them are defined mod 180 deg.
MAX_ANGLE_DEG = 180.0
# Forcer saturation: by default 3.5x the split's quadrature drive omega split sqrt(E) = 2.8e5 of a 3 Hz
# split at Table 1 (the largest of issue 13's goal; at 2e5 such a split loses its loops at theta ~ 40 deg),
# at most 1000x that; the DBC's forcer range (+-1e12) narrows it.
FORCE_LIMIT = 1e6
MAX_FORCE_LIMIT = 1e9
# Quantisation steps and noise: at most 1/3 of the Table-1 amplitude sqrt(0.1) = 0.32 (a coarser step
# leaves the signal mostly zero; more noise is a pickoff made of noise).
MAX_PICKOFF_STEP = 0.1
# Pickoff gain: three decades either way of the ideal 1.
PICKOFF_GAIN_RANGE = (1e-3, 1e3)
# ADC rate of the carrier model: 100 MHz, the fastest ADCs; at 10 Hz cycles that is 1e7 samples a cycle.
MAX_ADC_RATE_HZ = 1e8

_ANGLE = dict(lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG, why="defined mod 180 deg")

PLANT_SCHEMA: Schema = {
    "plant.model": Key("str", "averaged", "", "resonator model: averaged = (A1) stepped exactly, ideal demodulation "
                       "(emulator/hrg_emulator/plant.py); carrier = eq. 3 at the carrier behind a sampled forcer DAC, pickoff "
                       "ADC and sine-fit demodulator (emulator/hrg_emulator/carrier.py)", choices=("averaged", "carrier")),
    "plant.omega_hz": Key("float", table1.OMEGA_HZ, "Hz", "mean resonance frequency (Table 1)", lo=OMEGA_HZ_RANGE[0],
                          hi=OMEGA_HZ_RANGE[1], why="HRGs 3-10 kHz, MEMS gyros up to ~50 kHz"),
    "plant.split_hz": Key("float", table1.SPLIT_HZ, "Hz", "frequency split Delta omega / 2pi (Table 1), at most 10 % of "
                          "plant.omega_hz", lo=0.0, hi=MAX_SPLIT_FRACTION * OMEGA_HZ_RANGE[1],
                          why="the averaged model drops terms of order split/omega"),
    "plant.q_factor": Key("float", table1.Q_FACTOR, "", "quality factor, 1/tau = omega / (2 Q) (Table 1)", lo=Q_FACTOR_RANGE[0],
                          hi=Q_FACTOR_RANGE[1], why="averaging needs Q >> 1; fused silica reaches ~2.6e7"),
    "plant.damping_split_per_s": Key("float", table1.DAMPING_SPLIT_PER_S, "1/s", "damping split Delta(1/tau) (Table 1), "
                                     "|Delta(1/tau)| <= 2/tau = omega/Q", lo=-2 * math.pi * OMEGA_HZ_RANGE[1] / Q_FACTOR_RANGE[0],
                                     hi=2 * math.pi * OMEGA_HZ_RANGE[1] / Q_FACTOR_RANGE[0],
                                     why="neither axis may have negative damping"),
    "plant.theta_omega_deg": Key("float", table1.THETA_OMEGA_DEG, "deg", "frequency axis theta_omega (Table 1)", **_ANGLE),
    "plant.theta_tau_deg": Key("float", table1.THETA_TAU_DEG, "deg", "damping axis theta_tau (Table 1)", **_ANGLE),
    "plant.angular_gain": Key("float", table1.ANGULAR_GAIN, "", "angular gain k (Bryan factor) (Table 1)", lo=0.0, hi=1.0,
                              why="a Bryan factor lies in [0, 1] (0.277-0.3 for a hemisphere)"),
    "plant.rate_deg_s": Key("float", 0.0, "deg/s", "input rate Omega (constant)", lo=-MAX_RATE_DEG_S,
                            hi=MAX_RATE_DEG_S, why="10x a tactical gyro's range; k Omega << omega"),
    "plant.rate_profile": Key("point_list", [], "[s, deg/s]", "input rate profile: [[t, rate], ...], "
                              "piecewise linear, held beyond the ends (instead of plant.rate_deg_s); rates "
                              f"within +-{MAX_RATE_DEG_S:g} deg/s, times within +-{MAX_DURATION_S:g} s"),
    "plant.initial.E": Key("float", table1.E_CMD, "", "initial energy", lo=0.0, hi=MAX_ENERGY,
                           why="1000x Table 1; the DBC's pickoff range narrows it"),
    "plant.initial.Q": Key("float", 0.0, "", "initial quadrature, |Q| <= E"),
    "plant.initial.theta_deg": Key("float", 0.0, "deg", "initial pattern angle", **_ANGLE),
    "plant.initial.dphi_deg": Key("float", 0.0, "deg", "initial phase of the NCO ahead of the resonator", **_ANGLE),
}

ELECTRONICS_SCHEMA: Schema = {
    "electronics.nco_offset_hz": Key("float", 0.0, "Hz",
                                     "nominal NCO frequency minus the true mean resonance frequency, at most 10 % "
                                     "of plant.omega_hz", lo=-MAX_SPLIT_FRACTION * OMEGA_HZ_RANGE[1],
                                     hi=MAX_SPLIT_FRACTION * OMEGA_HZ_RANGE[1],
                                     why="the averaged model drops terms of order offset/omega"),
    "electronics.pickoff_gain": Key("float", 1.0, "", "pickoff demodulator gain", lo=PICKOFF_GAIN_RANGE[0],
                                    hi=PICKOFF_GAIN_RANGE[1], why="three decades either way of 1"),
    "electronics.pickoff_noise_rms": Key("float", 0.0, "", "white noise on each demodulated signal", lo=0.0,
                                         hi=MAX_PICKOFF_STEP, why="1/3 of the Table-1 amplitude"),
    "electronics.pickoff_lsb": Key("float", 0.0, "", "demodulator quantisation step (0: wire only)", lo=0.0,
                                   hi=MAX_PICKOFF_STEP, why="1/3 of the Table-1 amplitude"),
    "electronics.force_limit": Key("float", FORCE_LIMIT, "displacement unit/s^2", "forcer saturation per amplitude", positive=True,
                                   hi=MAX_FORCE_LIMIT, why="1000x the default; the DBC's forcer range narrows it"),
    "electronics.adc_rate_hz": Key("float", 128000.0, "Hz", "ADC and DAC sample rate of the carrier model, an "
                                   "integer multiple of run.cycle_hz", positive=True, hi=MAX_ADC_RATE_HZ,
                                   why="the fastest ADCs"),
    "electronics.adc_lsb": Key("float", 0.0, "", "ADC quantisation step of the carrier model (0: none)", lo=0.0,
                               hi=MAX_PICKOFF_STEP, why="1/3 of the Table-1 amplitude"),
    "electronics.seed": Key("int", 0, "", "noise generator seed", lo=0, hi=2**63 - 1, why="a 64-bit seed"),
}

FAULTS_SCHEMA: Schema = {
    "faults.inject": Key("tables", [], "", "scripted faults, a list of tables {fault, frame, at_cycles | from_s, "
                         "to_s, ...}: drop, delay, reorder, duplicate, corrupt, freeze_counter, babble, silence, "
                         "stuck, gain_step, noise_burst (emulator/hrg_emulator/faults.py, README)", parse=faults.parse),
}

SCHEMA: Schema = {**PLANT_SCHEMA, **ELECTRONICS_SCHEMA, **FAULTS_SCHEMA, **RUN_SCHEMA}


def resolve_emulator(flat: dict[str, Any]) -> dict[str, Any]:
    """Checked emulator and run keys of a raw scenario (the controller section is left to the controller)."""
    cfg = resolve(flat, SCHEMA, foreign=CONTROLLER_SECTIONS)
    check_run(cfg)
    omega_hz = cfg["plant.omega_hz"]
    for key in ("plant.split_hz", "electronics.nco_offset_hz"):
        if abs(cfg[key]) > MAX_SPLIT_FRACTION * omega_hz:
            raise ScenarioError(f"{key}: at most {MAX_SPLIT_FRACTION:g} x plant.omega_hz = "
                                f"{MAX_SPLIT_FRACTION * omega_hz:g} Hz (the averaged model drops terms of order "
                                f"{key.split('.')[1].removesuffix('_hz')}/omega), got {cfg[key]:g} Hz")
    two_over_tau = 2 * math.pi * omega_hz / cfg["plant.q_factor"]
    if abs(cfg["plant.damping_split_per_s"]) > two_over_tau:
        raise ScenarioError(f"plant.damping_split_per_s: |Delta(1/tau)| must not exceed 2/tau = omega/Q = "
                            f"{two_over_tau:g} 1/s (an axis with negative damping), got "
                            f"{cfg['plant.damping_split_per_s']:g}")
    pts = cfg["plant.rate_profile"]
    for t, r in pts:
        if abs(r) > MAX_RATE_DEG_S or abs(t) > MAX_DURATION_S:
            raise ScenarioError(f"plant.rate_profile: rates within +-{MAX_RATE_DEG_S:g} deg/s and times within "
                                f"+-{MAX_DURATION_S:g} s, got [{t:g}, {r:g}]")
    if pts and cfg["plant.rate_deg_s"] != 0.0:
        raise ScenarioError("plant.rate_profile: give either plant.rate_deg_s or plant.rate_profile, not both")
    if any(b[0] <= a[0] for a, b in zip(pts, pts[1:])):
        raise ScenarioError(f"plant.rate_profile: times must increase, got {[p[0] for p in pts]}")
    if abs(cfg["plant.initial.Q"]) > cfg["plant.initial.E"]:
        raise ScenarioError(f"plant.initial.Q: |Q| must not exceed plant.initial.E = {cfg['plant.initial.E']:g}, "
                            f"got {cfg['plant.initial.Q']!r}")
    if cfg["plant.model"] == "carrier":
        samples_per_cycle(cfg)
        if any(f["fault"] == "perturb" for f in cfg["faults.inject"]):
            raise ScenarioError("faults.inject: perturb acts on the averaged model's slow variables; it needs "
                                "plant.model = \"averaged\"")
    return cfg


# The carrier model's DAC holds each forcer sample; below 4 samples per carrier period its gain x / sin(x)
# (calibrated out, emulator/hrg_emulator/carrier.py) exceeds 1.11 and the hold's images crowd the carrier.
MIN_SAMPLES_PER_PERIOD = 4


def samples_per_cycle(cfg: dict[str, Any]) -> int:
    """ADC samples per control cycle of the carrier model, checked: an integer, enough per carrier period."""
    rate, cycle = cfg["electronics.adc_rate_hz"], cfg["run.cycle_hz"]
    n = round(rate / cycle)
    if abs(rate / cycle - n) > 1e-9 * n or n < 2:
        raise ScenarioError(f"electronics.adc_rate_hz: must be an integer multiple (>= 2) of run.cycle_hz = "
                            f"{cycle:g} Hz, got {rate:g} Hz")
    nco_hz = cfg["plant.omega_hz"] + cfg["electronics.nco_offset_hz"]
    if rate < MIN_SAMPLES_PER_PERIOD * nco_hz:
        raise ScenarioError(f"electronics.adc_rate_hz: need at least {MIN_SAMPLES_PER_PERIOD} samples per carrier "
                            f"period ({MIN_SAMPLES_PER_PERIOD * nco_hz:g} Hz at {nco_hz:g} Hz), got {rate:g} Hz")
    return int(n)


def plant_params(cfg: dict[str, Any]) -> PlantParams:
    from .plant import PlantParams
    return PlantParams.from_table(
        omega_hz=cfg["plant.omega_hz"], split_hz=cfg["plant.split_hz"], q_factor=cfg["plant.q_factor"],
        damping_split_per_s=cfg["plant.damping_split_per_s"], theta_omega_deg=cfg["plant.theta_omega_deg"],
        theta_tau_deg=cfg["plant.theta_tau_deg"], angular_gain=cfg["plant.angular_gain"])


def electronics_params(cfg: dict[str, Any]) -> ElectronicsParams:
    from .electronics import ElectronicsParams
    return ElectronicsParams(
        nco_nominal_hz=cfg["plant.omega_hz"] + cfg["electronics.nco_offset_hz"],
        pickoff_gain=cfg["electronics.pickoff_gain"], pickoff_noise_rms=cfg["electronics.pickoff_noise_rms"],
        pickoff_lsb=cfg["electronics.pickoff_lsb"], force_limit=cfg["electronics.force_limit"])


def rate_profile(cfg: dict[str, Any]) -> RateProfile:
    from .gyro import RateProfile
    pts = cfg["plant.rate_profile"]
    return RateProfile(math.radians(cfg["plant.rate_deg_s"]), [(t, math.radians(r)) for t, r in pts])


def build_gyro(cfg: dict[str, Any]) -> tuple[GyroEmulator | CarrierGyroEmulator, GyroState | CarrierState]:
    """The gyro core of ``plant.model`` and its initial state.

    :param cfg: a scenario resolved by :func:`resolve_emulator`
    :returns: the core (:class:`.gyro.GyroEmulator` or :class:`.carrier.CarrierGyroEmulator`) and its state
    """
    from .carrier import CarrierGyroEmulator
    from .gyro import GyroEmulator
    h = 1.0 / cfg["run.cycle_hz"]
    if cfg["plant.model"] == "carrier":
        gyro = CarrierGyroEmulator(plant_params(cfg), electronics_params(cfg), h, samples_per_cycle(cfg),
                                   rate_profile(cfg), seed=cfg["electronics.seed"], adc_lsb=cfg["electronics.adc_lsb"])
    else:
        gyro = GyroEmulator(plant_params(cfg), electronics_params(cfg), h, rate_profile(cfg),
                            seed=cfg["electronics.seed"])
    state = gyro.initial_state(cfg["plant.initial.E"], cfg["plant.initial.Q"],
                               math.radians(cfg["plant.initial.theta_deg"]),
                               math.radians(cfg["plant.initial.dphi_deg"]))
    return gyro, state
