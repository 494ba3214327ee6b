"""The values a run puts on the wire, read from its resolved scenario keys, for the DBC's headroom check.

:func:`run_values` builds :class:`hrg_wire.headroom.RunValues` from the emulator's resolved keys, the
controller's, or both (``hrg-run`` and the campaign: both sides; a node: its own).  A value one side does not
have falls back to the other side's equivalent key, else to Table 1 (:mod:`hrg_node.table1`); a value only
one side can know (the forcer's saturation, the NCO offset, the split, the estimates) is left out where
neither has it, and the signals it sizes are then not checked.
"""

from __future__ import annotations

from typing import Any

from hrg_wire.headroom import RunValues

from . import table1

ESTIMATES = ("omega_c", "omega_s", "tau_c", "tau_s")  # the controller.estimates.* keys the telemetry carries


def run_values(*cfgs: dict[str, Any]) -> RunValues:
    """What a run of these resolved scenario keys puts on the wire.

    :param cfgs: resolved scenario keys, flat (the emulator's, the controller's, or both; merged in order)
    :returns: the values the DBC's signals must carry (:func:`hrg_wire.headroom.check`)
    """
    cfg: dict[str, Any] = {}
    for c in cfgs:
        cfg.update(c)
    sized_by_split = "plant.split_hz" in cfg
    return RunValues(
        E_cmd=_get(cfg, "controller.E_cmd", "plant.initial.E", default=table1.E_CMD),
        E_initial=_get(cfg, "plant.initial.E", default=0.0),
        pickoff_gain=_get(cfg, "electronics.pickoff_gain", default=1.0),
        pickoff_noise_rms=_get(cfg, "electronics.pickoff_noise_rms", default=0.0),
        angular_gain_plant=_get(cfg, "plant.angular_gain", "controller.angular_gain", default=table1.ANGULAR_GAIN),
        angular_gain_controller=_get(cfg, "controller.angular_gain", "plant.angular_gain",
                                     default=table1.ANGULAR_GAIN),
        omega_hz=_get(cfg, "plant.omega_hz", "controller.model.omega_hz", default=table1.OMEGA_HZ),
        q_factor=_get(cfg, "plant.q_factor", "controller.model.q_factor", default=table1.Q_FACTOR),
        split_hz=_get(cfg, "plant.split_hz", default=0.0),
        rate_deg_s=largest_rate_deg_s(cfg),
        force_limit=float(cfg["electronics.force_limit"]) if "electronics.force_limit" in cfg else None,
        nco_offset_hz=_get(cfg, "electronics.nco_offset_hz", default=0.0)
        if "electronics.nco_offset_hz" in cfg or sized_by_split else None,
        damping_split_per_s=_get(cfg, "plant.damping_split_per_s", default=0.0),
        estimates=tuple(_get(cfg, f"controller.estimates.{n}", default=0.0) for n in ESTIMATES)
        if sized_by_split or any(k.startswith("controller.estimates.") for k in cfg) else None,
    )


def largest_rate_deg_s(cfg: dict[str, Any]) -> float:
    """The largest |input rate| [deg/s] of the run: plant.rate_deg_s, or the largest of the rate profile's
    breakpoints (piecewise linear, held beyond its ends).

    :param cfg: resolved scenario keys, flat
    :returns: the rate [deg/s], 0 where neither key is there
    """
    pts = cfg.get("plant.rate_profile") or []
    return max([abs(_get(cfg, "plant.rate_deg_s", default=0.0))] + [abs(r) for _, r in pts])


def _get(cfg: dict[str, Any], *names: str, default: float) -> float:
    """The first of the keys ``names`` that ``cfg`` has (and is not None), as a float; else ``default``."""
    for n in names:
        if n in cfg and cfg[n] is not None:
            return float(cfg[n])
    return default
