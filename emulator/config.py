"""The emulator's scenario keys (sections plant, electronics, faults) and the objects built from them.

Units are stated per key; Table-1 values of Pi & Bang (2013) are the defaults.
"""

from __future__ import annotations

import math
from typing import Any

from hrg_wire.scenario import CONTROLLER_SECTIONS, RUN_SCHEMA, Key, ScenarioError, Schema, resolve

from . import faults
from .electronics import ElectronicsParams
from .gyro import RateProfile
from .plant import PlantParams

PLANT_SCHEMA: Schema = {
    "plant.model": Key("str", "averaged", "", "resonator model: averaged = (A1) stepped exactly, ideal demodulation "
                       "(emulator/plant.py); carrier = eq. 3 at the carrier behind a sampled forcer DAC, pickoff "
                       "ADC and sine-fit demodulator (emulator/carrier.py)", choices=("averaged", "carrier")),
    "plant.omega_hz": Key("float", 7412.0, "Hz", "mean resonance frequency (Table 1)", positive=True),
    "plant.split_hz": Key("float", 1.0, "Hz", "frequency split Delta omega / 2pi (Table 1)", lo=0.0),
    "plant.q_factor": Key("float", 1e5, "", "quality factor, 1/tau = omega / (2 Q) (Table 1)", positive=True),
    "plant.damping_split_per_s": Key("float", -0.02334, "1/s", "damping split Delta(1/tau) (Table 1)"),
    "plant.theta_omega_deg": Key("float", -5.0, "deg", "frequency axis theta_omega (Table 1)"),
    "plant.theta_tau_deg": Key("float", 5.0, "deg", "damping axis theta_tau (Table 1)"),
    "plant.angular_gain": Key("float", 0.3, "", "angular gain k (Bryan factor) (Table 1)"),
    "plant.rate_deg_s": Key("float", 0.0, "deg/s", "input rate Omega (constant)"),
    "plant.rate_profile": Key("point_list", [], "[s, deg/s]", "input rate profile: [[t, rate], ...], "
                              "piecewise linear, held beyond the ends (instead of plant.rate_deg_s)"),
    "plant.initial.E": Key("float", 0.1, "", "initial energy", lo=0.0),
    "plant.initial.Q": Key("float", 0.0, "", "initial quadrature, |Q| <= E"),
    "plant.initial.theta_deg": Key("float", 0.0, "deg", "initial pattern angle"),
    "plant.initial.dphi_deg": Key("float", 0.0, "deg", "initial phase of the NCO ahead of the resonator"),
}

ELECTRONICS_SCHEMA: Schema = {
    "electronics.nco_offset_hz": Key("float", 0.0, "Hz",
                                     "nominal NCO frequency minus the true mean resonance frequency"),
    "electronics.pickoff_gain": Key("float", 1.0, "", "pickoff demodulator gain", positive=True),
    "electronics.pickoff_noise_rms": Key("float", 0.0, "", "white noise on each demodulated signal", lo=0.0),
    "electronics.pickoff_lsb": Key("float", 0.0, "", "demodulator quantisation step (0: wire only)", lo=0.0),
    "electronics.force_limit": Key("float", 2.0e5, "1/s^2", "forcer saturation per amplitude", positive=True),
    "electronics.adc_rate_hz": Key("float", 128000.0, "Hz", "ADC and DAC sample rate of the carrier model, an "
                                   "integer multiple of run.cycle_hz", positive=True),
    "electronics.adc_lsb": Key("float", 0.0, "", "ADC quantisation step of the carrier model (0: none)", lo=0.0),
    "electronics.seed": Key("int", 0, "", "noise generator seed", lo=0),
}

FAULTS_SCHEMA: Schema = {
    "faults.inject": Key("tables", [], "", "scripted faults, a list of tables {fault, frame, at_cycles | from_s, "
                         "to_s, ...}: drop, delay, reorder, duplicate, corrupt, freeze_counter, babble, silence, "
                         "stuck, gain_step, noise_burst (emulator/faults.py, README)", parse=faults.parse),
}

SCHEMA: Schema = {**PLANT_SCHEMA, **ELECTRONICS_SCHEMA, **FAULTS_SCHEMA, **RUN_SCHEMA}


def resolve_emulator(flat: dict[str, Any]) -> dict[str, Any]:
    """Checked emulator and run keys of a raw scenario (the controller section is left to the controller)."""
    cfg = resolve(flat, SCHEMA, foreign=CONTROLLER_SECTIONS)
    pts = cfg["plant.rate_profile"]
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
# (calibrated out, emulator/carrier.py) exceeds 1.11 and the hold's images crowd the carrier.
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
    return PlantParams.from_table(
        omega_hz=cfg["plant.omega_hz"], split_hz=cfg["plant.split_hz"], q_factor=cfg["plant.q_factor"],
        damping_split_per_s=cfg["plant.damping_split_per_s"], theta_omega_deg=cfg["plant.theta_omega_deg"],
        theta_tau_deg=cfg["plant.theta_tau_deg"], angular_gain=cfg["plant.angular_gain"])


def electronics_params(cfg: dict[str, Any]) -> ElectronicsParams:
    return ElectronicsParams(
        nco_nominal_hz=cfg["plant.omega_hz"] + cfg["electronics.nco_offset_hz"],
        pickoff_gain=cfg["electronics.pickoff_gain"], pickoff_noise_rms=cfg["electronics.pickoff_noise_rms"],
        pickoff_lsb=cfg["electronics.pickoff_lsb"], force_limit=cfg["electronics.force_limit"])


def rate_profile(cfg: dict[str, Any]) -> RateProfile:
    pts = cfg["plant.rate_profile"]
    return RateProfile(math.radians(cfg["plant.rate_deg_s"]), [(t, math.radians(r)) for t, r in pts])
