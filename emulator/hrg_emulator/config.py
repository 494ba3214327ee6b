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
    from .drift import SlowParameters
    from .electronics import ElectronicsParams
    from .gyro import GyroEmulator, GyroState, RateProfile
    from .noise import WhiteStream
    from .plant import PlantParams
    from .thermal import Tempco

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
# Angle random walk: 100x a consumer-grade MEMS gyro's ~1 deg/sqrt(h) (an HRG's is ~1e-4 .. 1e-3).
MAX_ARW_DEG_RT_H = 100.0
# Force noise: at 10 kHz cycles 1e4 /sqrt(Hz) is a per-cycle rms of 1e6, the default forcer limit.
MAX_FORCE_NOISE = 1e4
# Bias instability: a term's rms at most 1/10 of 2/tau = omega/Q (checked in resolve_emulator), so that
# an axis's damping goes negative only 10 sigma out; at most 16 terms (a decade of correlation times each
# spans 16 decades).
BI_SIGMA_FRACTION = 0.1
MAX_BI_TERMS = 16
# Temperature: 1 K .. 1000 K (cryogenic to far above any gyro's range); the coefficients' ranges are
# generous -- what is checked is the plant at the profile's extremes (resolve_emulator).
TEMPERATURE_K_RANGE = (1.0, 1000.0)
MAX_OMEGA_TEMPCO_HZ_PER_K = 100.0   # 1 % of a 10 kHz resonator per kelvin
MAX_SPLIT_TEMPCO_HZ_PER_K = 10.0
MAX_DAMPING_TEMPCO_PER_S_PER_K = 10.0
# Parameter update interval of the slowly varying plant: at most 10 s (the loops' time constants are ~2 s).
MAX_PARAMETER_UPDATE_S = 10.0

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
    "plant.rate_noise_deg_rt_h": Key("float", 0.0, "deg/sqrt(h)", "white input-rate noise, as its angle random "
                                     "walk N: per cycle of length h a rate held over it, N(0, (N/sqrt(h))^2), "
                                     "N in rad/sqrt(s) = (pi/180)/60 x this (docs/equations.md, section 7.1); "
                                     "a test aid: the readout's ARW is this", lo=0.0, hi=MAX_ARW_DEG_RT_H,
                                     why="100x a consumer MEMS gyro's"),
    "plant.force_noise_per_rt_hz": Key("float", 0.0, "displacement unit/s^2/sqrt(Hz)", "white (thermomechanical) "
                                       "force noise on each of the four forcer amplitudes, its amplitude spectral "
                                       "density A: per cycle of length h a force held over it, N(0, (A/sqrt(h))^2); "
                                       "its angle random walk is A / (2 omega sqrt(E) k) (docs/equations.md, "
                                       "section 7.2)", lo=0.0, hi=MAX_FORCE_NOISE,
                                       why="at 10 kHz cycles a per-cycle rms of the default forcer limit"),
    "plant.bias_instability": Key("point_list", [], "[s, 1/s]", "bias instability: first-order Gauss-Markov terms "
                                  "[[tau, sigma], ...], correlation time tau >= plant.parameter_update_s and "
                                  "stationary rms sigma <= 0.1 omega/Q, each independently on tau_c and on tau_s "
                                  "(the damping split); the rate drift it makes is sigma/(2k) rms per term "
                                  "(docs/equations.md, section 7.4)"),
    "plant.temperature_profile": Key("point_list", [], "[s, K]", "temperature profile: [[t, T], ...], piecewise "
                                     "linear, held beyond the ends (none: plant.temperature_ref_k throughout); "
                                     f"temperatures within {TEMPERATURE_K_RANGE[0]:g}..{TEMPERATURE_K_RANGE[1]:g} K, "
                                     f"times within +-{MAX_DURATION_S:g} s"),
    "plant.thermal_time_constant_s": Key("float", 0.0, "s", "the resonator's thermal time constant: its "
                                         "temperature follows plant.temperature_profile (the chamber's) through "
                                         "a first-order lag (0: it is the profile's; docs/equations.md, section "
                                         "7.5)", lo=0.0, hi=MAX_DURATION_S, why="the longest run"),
    "plant.temperature_ref_k": Key("float", 300.0, "K", "reference temperature: the other plant keys are the "
                                   "resonator's at it", lo=TEMPERATURE_K_RANGE[0], hi=TEMPERATURE_K_RANGE[1],
                                   why="cryogenic to far above any gyro's range"),
    "plant.tempco.omega_hz_per_k": Key("float", 0.0, "Hz/K", "mean frequency's temperature coefficient, 0: none "
                                       "(fused silica's Young's modulus rises with T, so does omega, by ~1e-5 "
                                       "to 1e-4 of it per K; Sensors 20(4) 1032, 2020, measured it linear over "
                                       "253-353 K)", lo=-MAX_OMEGA_TEMPCO_HZ_PER_K, hi=MAX_OMEGA_TEMPCO_HZ_PER_K,
                                       why="1 % of a 10 kHz resonator per K"),
    "plant.tempco.split_hz_per_k": Key("float", 0.0, "Hz/K", "frequency split's coefficient, along theta_omega, 0: "
                                       "none (the same paper found the split unchanged over 253-353 K)",
                                       lo=-MAX_SPLIT_TEMPCO_HZ_PER_K, hi=MAX_SPLIT_TEMPCO_HZ_PER_K,
                                       why="generous; the profile's extremes are checked"),
    "plant.tempco.inv_tau_per_s_per_k": Key("float", 0.0, "1/s/K", "mean damping 1/tau's coefficient, 0: none "
                                            "(thermoelastic damping moves Q with T; take it from ring-downs at two "
                                            "temperatures)", lo=-MAX_DAMPING_TEMPCO_PER_S_PER_K,
                                            hi=MAX_DAMPING_TEMPCO_PER_S_PER_K,
                                            why="generous; the profile's extremes are checked"),
    "plant.tempco.damping_split_per_s_per_k": Key("float", 0.0, "1/s/K", "damping split's coefficient, along "
                                                  "theta_tau, 0: none (from ring-downs along both axes at two "
                                                  "temperatures)", lo=-MAX_DAMPING_TEMPCO_PER_S_PER_K,
                                                  hi=MAX_DAMPING_TEMPCO_PER_S_PER_K,
                                                  why="generous; the profile's extremes are checked"),
    "plant.parameter_update_s": Key("float", 0.1, "s", "update interval of the slowly varying parameters "
                                    "(temperature, bias instability), rounded to whole cycles (>= 1): held "
                                    "over it, the modal step recomputed at each", positive=True,
                                    hi=MAX_PARAMETER_UPDATE_S, why="the loops' time constants are ~2 s"),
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
    _check_sources(cfg)
    if abs(cfg["plant.initial.Q"]) > cfg["plant.initial.E"]:
        raise ScenarioError(f"plant.initial.Q: |Q| must not exceed plant.initial.E = {cfg['plant.initial.E']:g}, "
                            f"got {cfg['plant.initial.Q']!r}")
    if cfg["plant.model"] == "carrier":
        on = [key for key in SOURCE_KEYS if cfg[key]]
        if on:
            raise ScenarioError(f"{on[0]}: the noise and drift sources act on the averaged model; they need "
                                "plant.model = \"averaged\"")
        samples_per_cycle(cfg)
        if any(f["fault"] == "perturb" for f in cfg["faults.inject"]):
            raise ScenarioError("faults.inject: perturb acts on the averaged model's slow variables; it needs "
                                "plant.model = \"averaged\"")
    return cfg


# The keys of the noise and drift sources (docs/equations.md, section 7): each off at its default.
SOURCE_KEYS = ("plant.rate_noise_deg_rt_h", "plant.force_noise_per_rt_hz", "plant.bias_instability",
               "plant.temperature_profile")
TEMPCO_KEYS = ("plant.tempco.omega_hz_per_k", "plant.tempco.split_hz_per_k", "plant.tempco.inv_tau_per_s_per_k",
               "plant.tempco.damping_split_per_s_per_k")


def _check_sources(cfg: dict[str, Any]) -> None:
    """ScenarioError unless the noise and drift keys fit together and keep the plant in its ranges."""
    update_s = update_cycles(cfg) / cfg["run.cycle_hz"]
    sigma_max = BI_SIGMA_FRACTION * 2 * math.pi * cfg["plant.omega_hz"] / cfg["plant.q_factor"]
    terms = cfg["plant.bias_instability"]
    if len(terms) > MAX_BI_TERMS:
        raise ScenarioError(f"plant.bias_instability: at most {MAX_BI_TERMS} terms, got {len(terms)}")
    for tau, sigma in terms:
        if not (update_s <= tau <= MAX_DURATION_S and 0.0 <= sigma <= sigma_max):
            raise ScenarioError(f"plant.bias_instability: each [tau, sigma] needs plant.parameter_update_s = "
                                f"{update_s:g} s <= tau <= {MAX_DURATION_S:g} s (the held samples resolve it) and "
                                f"0 <= sigma <= {BI_SIGMA_FRACTION:g} omega/Q = {sigma_max:g} 1/s (an axis's damping "
                                f"negative only 10 sigma out), got [{tau:g}, {sigma:g}]")
    pts = cfg["plant.temperature_profile"]
    lo, hi = TEMPERATURE_K_RANGE
    for t, kelvin in pts:
        if not (lo <= kelvin <= hi and abs(t) <= MAX_DURATION_S):
            raise ScenarioError(f"plant.temperature_profile: temperatures within {lo:g}..{hi:g} K and times within "
                                f"+-{MAX_DURATION_S:g} s, got [{t:g}, {kelvin:g}]")
    if any(b[0] <= a[0] for a, b in zip(pts, pts[1:])):
        raise ScenarioError(f"plant.temperature_profile: times must increase, got {[p[0] for p in pts]}")
    for kelvin in sorted({min(p[1] for p in pts), max(p[1] for p in pts)} if pts else ()):
        _check_at_temperature(cfg, kelvin)


def _check_at_temperature(cfg: dict[str, Any], kelvin: float) -> None:
    """ScenarioError unless the plant at ``kelvin`` (the profile's coldest or warmest) is in its ranges (the
    arithmetic of :func:`.thermal.at_temperature`, in the keys' units)."""
    dT = kelvin - cfg["plant.temperature_ref_k"]
    omega_hz = cfg["plant.omega_hz"] + cfg["plant.tempco.omega_hz_per_k"] * dT
    split_hz = abs(cfg["plant.split_hz"] + cfg["plant.tempco.split_hz_per_k"] * dT)
    inv_tau = math.pi * cfg["plant.omega_hz"] / cfg["plant.q_factor"] + cfg["plant.tempco.inv_tau_per_s_per_k"] * dT
    damping_split = cfg["plant.damping_split_per_s"] + cfg["plant.tempco.damping_split_per_s_per_k"] * dT
    nco_hz = cfg["plant.omega_hz"] + cfg["electronics.nco_offset_hz"]
    at = f"at the profile's {kelvin:g} K (plant.tempco.*)"
    if not OMEGA_HZ_RANGE[0] <= omega_hz <= OMEGA_HZ_RANGE[1]:
        raise ScenarioError(f"plant.temperature_profile: the mean frequency {at} is {omega_hz:g} Hz, outside "
                            f"{OMEGA_HZ_RANGE[0]:g}..{OMEGA_HZ_RANGE[1]:g} Hz")
    if split_hz > MAX_SPLIT_FRACTION * omega_hz or abs(nco_hz - omega_hz) > MAX_SPLIT_FRACTION * omega_hz:
        raise ScenarioError(f"plant.temperature_profile: the split ({split_hz:g} Hz) and the NCO's detuning "
                            f"({nco_hz - omega_hz:g} Hz) {at} must stay within {MAX_SPLIT_FRACTION:g} x the mean "
                            f"frequency {omega_hz:g} Hz (the averaged model drops terms of their order/omega)")
    if not (inv_tau > 0 and Q_FACTOR_RANGE[0] <= math.pi * omega_hz / inv_tau <= Q_FACTOR_RANGE[1]):
        raise ScenarioError(f"plant.temperature_profile: the mean damping {at} is {inv_tau:g} 1/s, a quality "
                            f"factor outside {Q_FACTOR_RANGE[0]:g}..{Q_FACTOR_RANGE[1]:g}")
    if abs(damping_split) > 2 * inv_tau:
        raise ScenarioError(f"plant.temperature_profile: the damping split {at} is {damping_split:g} 1/s, beyond "
                            f"2/tau = {2 * inv_tau:g} 1/s (an axis with negative damping)")


def update_cycles(cfg: dict[str, Any]) -> int:
    """Cycles per update interval of the slowly varying parameters: ``plant.parameter_update_s`` rounded, >= 1."""
    return max(1, int(round(cfg["plant.parameter_update_s"] * cfg["run.cycle_hz"])))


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


def tempco(cfg: dict[str, Any]) -> Tempco:
    from .thermal import Tempco
    return Tempco(*(cfg[key] for key in TEMPCO_KEYS))


def slow_parameters(cfg: dict[str, Any], h: float) -> SlowParameters | None:
    """The slowly varying parameters of a scenario: None where neither the temperature (a profile and a
    coefficient not 0) nor the bias instability (a term) moves them."""
    from .drift import SlowParameters
    from .noise import GaussMarkov
    from .thermal import TemperatureProfile
    warm = bool(cfg["plant.temperature_profile"]) and any(cfg[key] != 0.0 for key in TEMPCO_KEYS)
    terms = [(tau, sigma) for tau, sigma in cfg["plant.bias_instability"]]
    if not (warm or terms):
        return None
    n = update_cycles(cfg)
    return SlowParameters(plant_params(cfg), n, h,
                          TemperatureProfile(cfg["plant.temperature_profile"],
                                             cfg["plant.thermal_time_constant_s"]) if warm else None,
                          cfg["plant.temperature_ref_k"], tempco(cfg),
                          GaussMarkov(terms, n * h, cfg["electronics.seed"]) if terms else None)


def white_noise(cfg: dict[str, Any], h: float) -> tuple[WhiteStream | None, WhiteStream | None]:
    """The white input-rate noise (rms per cycle [rad/s]) and force noise (rms per cycle on each amplitude) of a
    scenario, None where off: sigma = (its spectral density) / sqrt(h) (docs/equations.md, sections 7.1 and 7.2)."""
    from .noise import FORCE_STREAM, RAD_RT_S_PER_DEG_RT_H, RATE_STREAM, WhiteStream
    seed, arw, force = cfg["electronics.seed"], cfg["plant.rate_noise_deg_rt_h"], cfg["plant.force_noise_per_rt_hz"]
    return (WhiteStream(seed, RATE_STREAM, 1, arw * RAD_RT_S_PER_DEG_RT_H / math.sqrt(h)) if arw > 0 else None,
            WhiteStream(seed, FORCE_STREAM, 4, force / math.sqrt(h)) if force > 0 else None)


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
        rate_noise, force_noise = white_noise(cfg, h)
        gyro = GyroEmulator(plant_params(cfg), electronics_params(cfg), h, rate_profile(cfg),
                            seed=cfg["electronics.seed"], rate_noise=rate_noise, force_noise=force_noise,
                            slow=slow_parameters(cfg, h))
    state = gyro.initial_state(cfg["plant.initial.E"], cfg["plant.initial.Q"],
                               math.radians(cfg["plant.initial.theta_deg"]),
                               math.radians(cfg["plant.initial.dphi_deg"]))
    return gyro, state
