"""The carrier-resolved emulator (``emulator/hrg_emulator/carrier.py``, ``plant.model = "carrier"``).

1. Its per-cycle map is the exact solution of eq. 3 with held DAC samples (against solve_ivp, hold by hold).
2. Its demodulator recovers a sampled sinusoid's amplitudes exactly, at any NCO frequency.
3. Open loop, forced, detuned and rotating, it agrees with the averaged model (A1) within the averaging
   tolerance of ``test_plant_carrier`` (the same bound an independently integrated eq. 3 meets), for any
   ADC rate -- and would not without the DAC's gain calibration.
4. Closed loop (the reference controller, the nodes over a bus), it converges as the averaged model does and
   shows the same drift.
5. State in, state out: a chunked run equals a whole one, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from conftest import run_direct, run_inprocess
from hrg_emulator.carrier import CarrierGyroEmulator, cycle_map, resonator_matrix, sine_fit
from hrg_emulator.electronics import TWO_PI, ElectronicsParams
from hrg_emulator.gyro import RateProfile
from hrg_wire.conventions import ForcerCommand
from hrg_emulator.plant import Propagator, state_from_slow
from test_plant_carrier import NU_FORCED, RATE_FORCED, TABLE1, W_FORCED, averaging_tolerance

H = 1.0 / 2000  # control cycle [s]
ELEC = ElectronicsParams(nco_nominal_hz=TABLE1.omega / TWO_PI)


# ---------------------------------------------------------------------------------------------------------
# 1. exact discretisation

def test_cycle_map_is_exact_solution_of_eq3():
    """x, y in the middle of every hold and the state after the cycle, from a random state under random held
    forces, at a non-zero rate, against DOP853 integrating eq. 3 half-hold by half-hold (rtol 1e-12)."""
    n, rate = 16, math.radians(30.0)
    ts = H / n
    rng = np.random.default_rng(1)
    s0 = np.array([0.3, -0.2, 0.1 * TABLE1.omega, 0.25 * TABLE1.omega])
    u = rng.normal(0.0, 5e3, (2, n))
    m = cycle_map(TABLE1, rate, ts, n)
    out = m @ np.concatenate([s0, u[0], u[1]])

    a = resonator_matrix(TABLE1, rate)
    s, xs, ys = s0, [], []
    for j in range(n):
        f = np.array([0.0, 0.0, u[0, j], u[1, j]])
        for half in range(2):
            sol = solve_ivp(lambda t, q: a @ q + f, (0.0, ts / 2), s, method="DOP853", rtol=1e-12, atol=1e-12)
            s = sol.y[:, -1]
            if half == 0:
                xs.append(s[0])
                ys.append(s[1])
    scale_x = np.max(np.abs(xs))
    assert np.max(np.abs(out[:n] - xs)) < 1e-9 * scale_x
    assert np.max(np.abs(out[n:2 * n] - ys)) < 1e-9 * scale_x
    assert np.max(np.abs(out[2 * n:] - s) / np.array([1, 1, TABLE1.omega, TABLE1.omega])) < 1e-9 * scale_x
    # and the rate matters: the Coriolis coupling is in the map
    out0 = cycle_map(TABLE1, 0.0, ts, n) @ np.concatenate([s0, u[0], u[1]])
    assert np.max(np.abs(out0[:2 * n] - out[:2 * n])) > 1e3 * 1e-9 * scale_x


# ---------------------------------------------------------------------------------------------------------
# 2. demodulator

@pytest.mark.parametrize("f_hz", [7412.0, 7400.3, 9876.0])
def test_sine_fit_recovers_amplitudes(f_hz):
    n = 64
    phase = 0.37 + TWO_PI * f_hz * (H / n) * np.arange(1, n + 1)
    basis = np.stack((np.cos(phase), np.sin(phase)))
    want = (0.31 - 0.02j, -0.05 + 0.12j)
    samples = np.array([w.real * basis[0] + w.imag * basis[1] for w in want])
    got = sine_fit(samples, basis)
    assert np.max(np.abs(np.array(got) - want)) < 1e-13
    # a plain mix-and-average (2 x mean of x cos, x sin) over the non-integer number of carrier periods
    # leaves the 2 phi product: what the fit exists to remove
    naive = 2 * samples @ basis.T / n
    assert np.max(np.abs(naive[:, 0] + 1j * naive[:, 1] - want)) > 1e-3


# ---------------------------------------------------------------------------------------------------------
# 3. against the averaged model, open loop

WINDOW_S = 0.3


def _open_loop(n: int, dac_calibrated: bool = True) -> tuple[float, float, float]:
    """Max deviation over WINDOW_S, relative to |z0|, of the carrier model's truth z (cycle ends) and of its
    demodulated output (against (A1) at mid-cycle) from the averaged model; and the averaging tolerance."""
    cg = CarrierGyroEmulator(TABLE1, ELEC, H, n, RateProfile(RATE_FORCED))
    if not dac_calibrated:
        cg.dac_calibrated = False
    z0 = state_from_slow(0.1, 0.01, 0.3, 0.0)
    st = cg.initial_state(0.1, 0.01, 0.3, 0.0)
    cmd = ForcerCommand(W_FORCED[0].real, W_FORCED[0].imag, W_FORCED[1].real, W_FORCED[1].imag, NU_FORCED / TWO_PI)
    full, half = Propagator(TABLE1, H), Propagator(TABLE1, H / 2)
    z, dev, dev_demod = z0.copy(), 0.0, 0.0
    for _ in range(int(round(WINDOW_S / H))):
        z_mid = half.step(z, W_FORCED, NU_FORCED, RATE_FORCED)
        z = full.step(z, W_FORCED, NU_FORCED, RATE_FORCED)
        st, _ = cg.advance(st, cmd)
        dev = max(dev, float(np.linalg.norm(np.array(st.z) - z)))
        dev_demod = max(dev_demod, float(np.linalg.norm(np.array(st.demod) - z_mid)))
    zn = float(np.linalg.norm(z0))
    return dev / zn, dev_demod / zn, averaging_tolerance(TABLE1, z0, W_FORCED, NU_FORCED, RATE_FORCED, WINDOW_S)


@pytest.mark.parametrize("n", [16, 64])
def test_open_loop_matches_averaged_model(n):
    # measured 1.5e-4 (truth) and 0.8e-4 .. 1.7e-4 (demodulated) against tol 8.3e-4, the same 1.5e-4 as the
    # continuous-drive carrier reference of test_plant_carrier
    dev, dev_demod, tol = _open_loop(n)
    assert dev < tol, f"truth vs (A1): {dev:.2e} > {tol:.2e}"
    assert dev_demod < tol, f"demodulated vs (A1) at mid-cycle: {dev_demod:.2e} > {tol:.2e}"


def test_dac_calibration_matters():
    # without the hold's gain calibration the forcer is 2.2 % weak at 16 samples per cycle (4.3 per period):
    # measured 6e-3 off, 7x the tolerance
    dev, _, tol = _open_loop(16, dac_calibrated=False)
    assert dev > 3 * tol


# ---------------------------------------------------------------------------------------------------------
# 4. closed loop

def test_closed_loop_over_the_bus_follows_averaged_model():
    """The nodes over a virtual bus, cold start with a 2 deg pattern angle, 10 s: the carrier model's run
    follows the averaged model's (measured: E within 3e-5 relative, Q 5e-7, theta 5e-5 deg)."""
    flat = {"run.duration_s": 10.0, "plant.initial.theta_deg": 2.0}
    runs = {m: run_inprocess({**flat, "plant.model": m}) for m in ("averaged", "carrier")}
    for emu, ctl, _ in runs.values():
        assert emu["error"] is None and ctl["error"] is None
        # nothing rejected, stale, late or missing (re-sends of a loaded host and their REPEATED answers aside)
        assert {k: v for k, v in emu["status_counters"].items() if k not in ("resent", "e2e_repeated") and v} == {}
        assert ctl["frames"]["missing"] == 0
        assert ctl["frames"]["e2e"]["HRG_PICKOFF"]["error"] == 0
    fa, fc = runs["averaged"][0]["final"], runs["carrier"][0]["final"]
    assert fc["E"] == pytest.approx(fa["E"], rel=1e-4)
    assert fc["Q"] == pytest.approx(fa["Q"], abs=1e-6)
    assert fc["Li"] == pytest.approx(fa["Li"], abs=1e-5)
    assert fc["theta_deg"] == pytest.approx(fa["theta_deg"], abs=1e-3)
    assert abs(fa["theta_deg"] - 2.0) > 0.5  # the loops moved the pattern: there is something to follow
    ta, tc = runs["averaged"][2], runs["carrier"][2]
    assert np.max(np.abs(tc["E"] - ta["E"])) < 1e-4 * 0.1


@pytest.fixture(scope="module")
def closed_loops():
    return {m: run_direct({"plant.model": m, "run.duration_s": 120.0}) for m in ("averaged", "carrier")}


def test_closed_loop_matches_averaged_model(closed_loops):
    """120 s of the Table-1 loops: final E, Q, Li, theta and the drift of the pattern angle over the last
    20 s (2.06 deg/h, from the uncompensated imperfections) agree with the averaged model.
    Measured: E, Q within 1e-6 relative, drift within 0.1 %."""
    (ca, ea, _), (cc, ec, _) = closed_loops["averaged"], closed_loops["carrier"]
    assert ec["E"][-1] == pytest.approx(ea["E"][-1], rel=1e-5)
    assert ec["Q"][-1] == pytest.approx(ea["Q"][-1], rel=1e-4)
    assert abs(cc["Li"][-1]) < 1e-6 and abs(np.degrees(ec["theta"][-1])) < 0.01

    def drift_deg_h(e):
        m = e["t"] >= 100.0
        return math.degrees(np.polyfit(e["t"][m], e["theta"][m], 1)[0]) * 3600

    da, dc = drift_deg_h(ea), drift_deg_h(ec)
    assert abs(da) > 1.0  # a drift to compare
    assert dc == pytest.approx(da, rel=0.01)


# ---------------------------------------------------------------------------------------------------------
# 5. state in, state out

def test_chunked_run_equals_whole_run():
    cmd = ForcerCommand(300.0, -200.0, 150.0, 50.0, 0.4)
    profile = RateProfile(points=[(0.0, 0.0), (0.05, 0.3)])

    def emulator():
        return CarrierGyroEmulator(TABLE1, ELEC, H, 32, profile)

    whole = emulator()
    st = whole.initial_state(0.1, 0.01, 0.2, 0.1)
    for _ in range(60):
        st, _ = whole.advance(st, cmd)
    first, second = emulator(), emulator()
    part = first.initial_state(0.1, 0.01, 0.2, 0.1)
    for _ in range(25):
        part, _ = first.advance(part, cmd)
    for _ in range(35):
        part, _ = second.advance(part, cmd)
    assert part == st


def test_rate_grid_interpolation_is_at_rounding_level():
    """Between the grid rates the map is interpolated; against the map built at the rate itself the ADC
    samples and the end state differ by < 1e-13 relative (bound ~3e-15; rounding of the products ~1e-15)."""
    from hrg_emulator import carrier
    n = 64
    cg = CarrierGyroEmulator(TABLE1, ELEC, H, n)
    rng = np.random.default_rng(2)
    v = np.concatenate([[0.3, -0.2, 0.1 * TABLE1.omega, 0.25 * TABLE1.omega], rng.normal(0.0, 3e3, 2 * n)])
    scale = np.concatenate([np.ones(2 * n), [1.0, 1.0, TABLE1.omega, TABLE1.omega]])
    for rate in (0.0123456, math.radians(30.0) + 0.3 * carrier.RATE_GRID_RAD_S, -1.7):
        exact = cycle_map(TABLE1, rate, H / n, n) @ v
        err = np.max(np.abs(cg.apply_map(rate, v) - exact) / scale) / np.max(np.abs(exact[:2 * n]))
        assert err < 1e-13, f"rate {rate}: {err:.1e}"
    # and the grid is fine enough to matter: a map at the neighbouring grid rate is far off
    i = math.floor(0.0123456 / carrier.RATE_GRID_RAD_S)
    off = cycle_map(TABLE1, i * carrier.RATE_GRID_RAD_S, H / n, n) @ v - cycle_map(TABLE1, 0.0123456, H / n, n) @ v
    assert np.max(np.abs(off[:2 * n])) > 1e3 * 1e-13 * np.max(np.abs(v[:2]))
