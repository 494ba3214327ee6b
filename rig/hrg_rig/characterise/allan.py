"""The Allan deviation of a rate record and the noise figures read off its slopes (IEEE Std 1431, annex C).

The deviation itself is allantools' overlapping Allan deviation (``allantools.oadev``, the rate record as
frequency data: ``data_type = "freq"``, at its sample rate).  On a log-log plot each noise term of the
gyro's rate has a slope of its own; the figures are read off the lines of those slopes where they hold:

- angle random walk (ARW), the -1/2 slope: sigma(tau) = N / sqrt(tau); N is sigma of that line at
  tau = 1 h, in deg/h at 1 h = deg/sqrt(h);
- bias instability (BI), the floor: sigma_min = sqrt(2 ln 2 / pi) B = 0.664 B (:data:`FLICKER_FACTOR`);
  a floor at the longest tau is not a floor (the curve still falls): then it is an upper bound, said so;
- rate random walk (RRW), a +1/2 slope after the floor: sigma(tau) = K sqrt(tau / 3); K is sigma of that
  line at tau = 3 h, in deg/h/sqrt(h).

A slope "holds" over the longest run of consecutive taus (half a decade at least, :data:`MIN_SLOPE_POINTS`)
whose local slope (between neighbours) is within :data:`SLOPE_TOLERANCE` of it; the line through them has that slope fixed and the mean log-offset of their
points (a least-squares fit of the offset alone).  Where no tau shows a slope, its figure is None with the
reason.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

FLICKER_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)  # 0.664: sigma's floor over the bias instability
SLOPE_TOLERANCE = 0.125    # a local slope within this of -1/2 (+1/2) belongs to the ARW (RRW) line
MIN_SLOPE_POINTS = 6       # taus a slope's line needs to be read off: half a decade (TAUS_PER_DECADE)
TAUS_PER_DECADE = 10
HOUR_S = 3600.0
ARW_TAU_S = HOUR_S         # the -1/2 line read at 1 h
RRW_TAU_S = 3.0 * HOUR_S   # the +1/2 line read at 3 h


class Line(NamedTuple):
    """A line of slope ``slope`` on the log-log plot, sigma = value * (tau / at_s) ** slope, fitted over
    the taus [lo_s, hi_s]."""

    slope: float
    value: float   # sigma of the line at tau = at_s [deg/h]
    at_s: float
    lo_s: float
    hi_s: float

    def sigma(self, tau: np.ndarray) -> np.ndarray:
        return self.value * (np.asarray(tau, float) / self.at_s) ** self.slope


def adev(rate_deg_h: np.ndarray, sample_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The overlapping Allan deviation of a rate record (allantools, frequency data).

    :param rate_deg_h: the rate samples [deg/h], evenly spaced
    :param sample_hz: their sample rate [Hz]
    :returns: the taus [s] (:data:`TAUS_PER_DECADE` a decade from one sample to a quarter of the record, in
        whole samples, each once) and the deviation at each [deg/h]
    :raises ValueError: a record of fewer than 8 samples
    """
    import allantools

    n = len(rate_deg_h)
    if n < 8:
        raise ValueError(f"an Allan deviation needs 8 samples or more, got {n}")
    m = np.unique(np.round(np.logspace(0.0, math.log10(n / 4.0), int(TAUS_PER_DECADE * math.log10(n / 4.0)) + 1)))
    taus_used, dev, _, _ = allantools.oadev(np.asarray(rate_deg_h, float), rate=sample_hz, data_type="freq",
                                            taus=m / sample_hz)
    return np.asarray(taus_used, float), np.asarray(dev, float)


def slope_line(tau: np.ndarray, sigma: np.ndarray, slope: float, at_s: float,
               where: np.ndarray | None = None) -> Line | None:
    """The line of ``slope`` over the longest run of taus (among ``where``) whose local slopes are that
    slope's, read at ``at_s``; None where fewer than :data:`MIN_SLOPE_POINTS` taus in a row show it."""
    ok = (sigma > 0) & np.isfinite(sigma)
    if where is not None:
        ok &= where
    lt, ls = np.log10(tau), np.log10(np.where(ok, sigma, 1.0))
    local = np.diff(ls) / np.diff(lt)
    good = (np.abs(local - slope) <= SLOPE_TOLERANCE) & ok[:-1] & ok[1:]
    best, start = (0, 0), None
    for i, g in enumerate([*good, False]):
        if g and start is None:
            start = i
        elif not g and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    a, b = best[0], best[1] + 1   # segments a..b-1 join points a..b
    if b - a < MIN_SLOPE_POINTS:
        return None
    offset = float(np.mean(ls[a:b] - slope * lt[a:b]))
    return Line(slope, float(10 ** (offset + slope * math.log10(at_s))), at_s, float(tau[a]), float(tau[b - 1]))


def noise_figures(tau: np.ndarray, sigma: np.ndarray) -> dict[str, Any]:
    """ARW, BI and RRW read off an Allan deviation (module docstring), with where each was read.

    :param tau: the taus [s]
    :param sigma: the Allan deviation at each [deg/h]
    :returns: ``arw_deg_rt_h``, ``bias_instability_deg_h``, ``rrw_deg_h_rt_h`` (None where no slope holds)
        and ``lines``: each figure's line (slope, its value at the tau it is read at, the taus it holds over)
        or the reason it has none
    """
    out: dict[str, Any] = {"lines": {}}
    arw = slope_line(tau, sigma, -0.5, ARW_TAU_S)
    out["arw_deg_rt_h"] = None if arw is None else arw.value
    out["lines"]["arw"] = _line(arw, f"no -1/2 slope: the curve never falls as 1/sqrt(tau) over "
                                     f"{MIN_SLOPE_POINTS} taus in a row")
    i = int(np.nanargmin(sigma))
    floor = float(sigma[i])
    out["bias_instability_deg_h"] = floor / FLICKER_FACTOR
    out["lines"]["bias_instability"] = {
        "floor_deg_h": floor, "tau_s": float(tau[i]), "factor": FLICKER_FACTOR,
        "floor_reached": i < len(sigma) - 1,
        "note": "sigma_min / 0.664 (flicker floor)" if i < len(sigma) - 1 else
        "the curve still falls at the longest tau: an upper bound (the record is too short for the floor)"}
    rrw = slope_line(tau, sigma, 0.5, RRW_TAU_S, where=tau >= tau[i])
    out["rrw_deg_h_rt_h"] = None if rrw is None else rrw.value   # K = sigma(3 h): sqrt(tau / 3) = 1 there
    out["lines"]["rrw"] = _line(rrw, f"no +1/2 slope after the floor (longest tau {float(tau[-1]):.4g} s)")
    return out


def _line(line: Line | None, reason: str) -> dict[str, Any]:
    if line is None:
        return {"reason": reason}
    return {"slope": line.slope, "sigma_deg_h": line.value, "at_tau_s": line.at_s, "tau_from_s": line.lo_s,
            "tau_to_s": line.hi_s}
