"""A campaign's spec: the base scenario, the distributions of the gyros' parameters, N, the seed, the
figures of merit and their limits (a TOML file; ``scenarios/campaign.toml`` is the example).

    [campaign]
    gyros = 1000                    # N
    seed = 2026                     # gyro i's draws depend on (seed, i) only: not on N or the chunking
    chunk = 20                      # gyros per task
    scenario = "table1.toml"        # optional base scenario, relative to this file

    [set]                           # scenario keys (dotted, as in a scenario file) for every gyro
    controller.estimator = "improved"

    [vary]                          # one distribution per scenario key
    plant.split_hz = { uniform = [0.5, 2.0] }          # low, high
    plant.q_factor = { loguniform = [5e4, 2e5] }       # low, high > 0
    plant.theta_omega_deg = { normal = [0.0, 10.0] }   # mean, standard deviation
    electronics.pickoff_gain = { choice = [0.99, 1.0, 1.01] }

    [figures]                       # where the figures of merit are read (run time, s)
    estimates_at_s = 150.0
    drift_window_s = [150.0, 180.0]

    [fail]                          # a gyro fails when |figure| exceeds its limit (or has no value)
    drift_deg_h = 0.05
    omega_err_pct = 1.0

Every member's scenario is checked as a single run's would be (both sides' keys, their ranges) before
any gyro runs; the first bad member is named.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hrg_node import scenario
from hrg_node.scenario import ScenarioError

DISTRIBUTIONS = {
    "uniform": "[low, high]",
    "loguniform": "[low, high], 0 < low",
    "normal": "[mean, standard deviation]",
    "choice": "[value, ...] (drawn with equal probability)",
}
# The figures of merit of each gyro (hrg_rig.campaign.figures) and their units.
FIGURES = {  # name: (unit, meaning)
    "settled_s": ("s", "first run time after which E, Q, Li of the plant stay within the lock tolerances"),
    "locked": ("1", "1 if the plant held lock over the last run.lock_window_s, else 0"),
    "omega_err_pct": ("%", "|(omega_c, omega_s) estimate - truth| / |truth| at estimates_at_s"),
    "tau_err_pct": ("%", "|(tau_c, tau_s) estimate - truth| / |truth| at estimates_at_s"),
    "drift_deg_h": ("deg/h", "the plant's pattern-angle rate over drift_window_s (signed)"),
}
CAMPAIGN_KEYS = {"gyros": int, "seed": int, "chunk": int, "scenario": str}
MAX_GYROS = 10_000_000


@dataclass(frozen=True)
class Spec:
    path: Path
    gyros: int
    seed: int
    chunk: int
    base: dict[str, Any]                 # base scenario with [set] applied (flat, dotted keys)
    vary: dict[str, tuple[str, tuple]]   # key -> (distribution, arguments)
    estimates_at_s: float | None
    drift_window_s: tuple[float, float] | None
    fail: dict[str, float] = field(default_factory=dict)

    def digest(self) -> str:
        """What the results depend on: a finished chunk of another digest is never reused."""
        text = json.dumps({"gyros": self.gyros, "seed": self.seed, "chunk": self.chunk, "base": self.base,
                           "vary": self.vary, "estimates_at_s": self.estimates_at_s,
                           "drift_window_s": self.drift_window_s}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def chunks(self) -> list[range]:
        return [range(i, min(i + self.chunk, self.gyros)) for i in range(0, self.gyros, self.chunk)]


def load(path: str | Path) -> Spec:
    path = Path(path)
    raw = scenario.read_toml(path, "campaign spec")
    unknown = set(raw) - {"campaign", "set", "vary", "figures", "fail"}
    if unknown:
        raise ScenarioError(f"{path}: unknown table {sorted(unknown)[0]!r} (tables: campaign, set, vary, "
                            f"figures, fail)")
    camp = _table(raw, "campaign", path)
    for key, value in camp.items():
        if key not in CAMPAIGN_KEYS:
            raise ScenarioError(f"{path}: unknown key campaign.{key} (known: {', '.join(CAMPAIGN_KEYS)})")
        if not isinstance(value, CAMPAIGN_KEYS[key]) or isinstance(value, bool):
            raise ScenarioError(f"{path}: campaign.{key} must be {CAMPAIGN_KEYS[key].__name__}, got {value!r}")
    for key in ("gyros", "seed"):
        if key not in camp:
            raise ScenarioError(f"{path}: campaign.{key} is required")
    gyros, seed, chunk = camp["gyros"], camp["seed"], camp.get("chunk", 20)
    if not 1 <= gyros <= MAX_GYROS:
        raise ScenarioError(f"{path}: campaign.gyros must be in [1, {MAX_GYROS}], got {gyros}")
    if seed < 0:
        raise ScenarioError(f"{path}: campaign.seed must be >= 0, got {seed}")
    if chunk < 1:
        raise ScenarioError(f"{path}: campaign.chunk must be >= 1, got {chunk}")
    base: dict[str, Any] = {}
    if "scenario" in camp:
        base = scenario.load(path.parent / camp["scenario"])
    base.update(scenario.flatten(_table(raw, "set", path)))
    vary = {key: _distribution(path, key, d) for key, d in _flat_distributions(_table(raw, "vary", path)).items()}
    both = sorted(set(vary) & set(scenario.flatten(_table(raw, "set", path))))
    if both:
        raise ScenarioError(f"{path}: {both[0]} is both set and varied")
    fig = _table(raw, "figures", path)
    for key in fig:
        if key not in ("estimates_at_s", "drift_window_s"):
            raise ScenarioError(f"{path}: unknown key figures.{key} (known: estimates_at_s, drift_window_s)")
    est_at = fig.get("estimates_at_s")
    if est_at is not None and not (_number(est_at) and est_at >= 0):
        raise ScenarioError(f"{path}: figures.estimates_at_s must be a time >= 0 [s], got {est_at!r}")
    window = fig.get("drift_window_s")
    if window is not None:
        if not (isinstance(window, list) and len(window) == 2 and all(_number(x) for x in window)
                and 0 <= window[0] < window[1]):
            raise ScenarioError(f"{path}: figures.drift_window_s must be [start, end] [s], 0 <= start < end, "
                                f"got {window!r}")
        window = (float(window[0]), float(window[1]))
    fail = {}
    for key, limit in _table(raw, "fail", path).items():
        if key not in FIGURES:
            raise ScenarioError(f"{path}: unknown figure fail.{key} (figures: {', '.join(FIGURES)})")
        if not (_number(limit) and limit >= 0):
            raise ScenarioError(f"{path}: fail.{key} must be a limit >= 0, got {limit!r}")
        fail[key] = float(limit)
    if ("omega_err_pct" in fail or "tau_err_pct" in fail) and est_at is None:
        raise ScenarioError(f"{path}: fail on estimate errors needs figures.estimates_at_s")
    if "drift_deg_h" in fail and window is None:
        raise ScenarioError(f"{path}: fail.drift_deg_h needs figures.drift_window_s")
    return Spec(path, gyros, seed, chunk, base, vary, None if est_at is None else float(est_at), window, fail)


def draw(spec: Spec, index: int) -> dict[str, Any]:
    """Gyro ``index``'s drawn values: a function of (seed, index) only, one generator per gyro."""
    rng = np.random.default_rng([spec.seed, index])
    out: dict[str, Any] = {}
    for key in sorted(spec.vary):
        kind, args = spec.vary[key]
        if kind == "uniform":
            out[key] = float(rng.uniform(args[0], args[1]))
        elif kind == "loguniform":
            out[key] = float(math.exp(rng.uniform(math.log(args[0]), math.log(args[1]))))
        elif kind == "normal":
            out[key] = float(rng.normal(args[0], args[1]))
        else:
            out[key] = args[int(rng.integers(len(args)))]
    return out


def member(spec: Spec, index: int) -> dict[str, Any]:
    """Gyro ``index``'s scenario (flat): the base, then its draws."""
    return {**spec.base, **draw(spec, index)}


def _table(raw: dict, name: str, path: Path) -> dict:
    t = raw.get(name, {})
    if not isinstance(t, dict):
        raise ScenarioError(f"{path}: {name} must be a table")
    return t


def _flat_distributions(table: dict, prefix: str = "") -> dict[str, Any]:
    """Flatten nested tables down to the distribution tables ({kind = [...]})."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and not (set(v) & set(DISTRIBUTIONS)):
            out.update(_flat_distributions(v, name + "."))
        else:
            out[name] = v
    return out


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _distribution(path: Path, key: str, d: Any) -> tuple[str, tuple]:
    choices = "; ".join(f"{k} = {v}" for k, v in DISTRIBUTIONS.items())
    if not isinstance(d, dict) or len(d) != 1 or next(iter(d)) not in DISTRIBUTIONS:
        raise ScenarioError(f"{path}: vary.{key} must be one distribution {{kind = [...]}}: {choices}")
    kind, args = next(iter(d.items()))
    if not isinstance(args, list) or not args:
        raise ScenarioError(f"{path}: vary.{key}: {kind} takes {DISTRIBUTIONS[kind]}, got {args!r}")
    if kind != "choice":
        if len(args) != 2 or not all(_number(a) for a in args):
            raise ScenarioError(f"{path}: vary.{key}: {kind} takes {DISTRIBUTIONS[kind]}, got {args!r}")
        a, b = float(args[0]), float(args[1])
        if kind in ("uniform", "loguniform") and not a < b:
            raise ScenarioError(f"{path}: vary.{key}: {kind} needs low < high, got {args!r}")
        if kind == "loguniform" and a <= 0:
            raise ScenarioError(f"{path}: vary.{key}: loguniform needs 0 < low, got {args!r}")
        if kind == "normal" and b < 0:
            raise ScenarioError(f"{path}: vary.{key}: normal needs a standard deviation >= 0, got {args!r}")
        return kind, (a, b)
    return kind, tuple(args)
