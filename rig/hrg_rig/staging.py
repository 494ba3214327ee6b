"""The start-up stage every paper run begins with, and estimates handed from one run to the next, as
scenario keys (``hrg-run paper``, ``scripts/robustness``).

The paper's figures start from a settled gyro; a cold start with Table-1 gains takes ~72 s at theta0 = 0
and does not acquire at all near theta0 = 40 deg, so each run starts with ``STARTUP_S`` at ``STARTUP_GAIN``
times the Table-1 amplitude, quadrature and theta-hold gains, then hands over bumplessly to Table 1
(README, "Reproducing the paper")."""

from __future__ import annotations

from hrg_node.scenario import ESTIMATE_KEYS

STARTUP_S = 30.0        # cold start to settled (E, Q within 1e-5 of their commands) at STARTUP_GAIN
STARTUP_GAIN = 10.0


def estimates_keys(est: dict[str, float]) -> dict[str, float]:
    """An estimate as the scenario keys that hand it to a run.

    :param est: estimates by name (any of :data:`hrg_node.scenario.ESTIMATE_KEYS`, SI units: rad/s, 1/s)
    :returns: ``{"controller.estimates.NAME": value}`` for the names given
    """
    return {f"controller.estimates.{k}": float(est[k]) for k in ESTIMATE_KEYS if k in est}
