"""The noise and drift sources (hrg_emulator.noise, .thermal, .drift, their keys in .config; docs/equations.md,
section 7): known answers -- the angle random walk of white rate noise and of white force noise, the angle white
noise of the pickoff noise, a Gauss-Markov term's variance and correlation time, the bias instability's drift,
a temperature ramp's frequency the PLL follows -- and the same numbers drawn by the nodes' cores (plain Python
and compiled) and the campaign kernel, whole or in chunks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hrg_controller.config import controller_params, resolve_controller
from hrg_emulator import noise, plant
from hrg_emulator.config import build_gyro, resolve_emulator
from hrg_node.scenario import ScenarioError
from hrg_wire.conventions import ForcerCommand

numba = pytest.importorskip("numba")

from hrg_emulator import compiled as emulator_compiled  # noqa: E402
from hrg_rig import inprocess, kernel  # noqa: E402

from pair_support import lockstep_pair  # noqa: E402

ISOTROPIC = {"plant.split_hz": 0.0, "plant.damping_split_per_s": 0.0, "controller.theta_hold": False}
DEG_RT_H = noise.RAD_RT_S_PER_DEG_RT_H

EVERY_SOURCE = {  # every source on, the parameters updated every 20 cycles
    "plant.rate_deg_s": 3.0, "plant.rate_noise_deg_rt_h": 2.0, "plant.force_noise_per_rt_hz": 5.0,
    "electronics.pickoff_noise_rms": 1e-6, "electronics.seed": 11, "plant.parameter_update_s": 0.01,
    "plant.bias_instability": [[0.05, 2e-3], [1.0, 1e-3]],
    "plant.temperature_profile": [[0.0, 300.0], [1.5, 306.0]],
    "plant.tempco.omega_hz_per_k": 0.6, "plant.tempco.split_hz_per_k": 0.01,
    "plant.tempco.inv_tau_per_s_per_k": 2e-3, "plant.tempco.damping_split_per_s_per_k": -1e-3,
    "plant.thermal_time_constant_s": 0.5,
}


def _adev(angle: np.ndarray, rate_hz: float, taus: list[float]) -> np.ndarray:
    """The overlapping Allan deviation of the rate whose integral is ``angle`` (allantools), at ``taus``."""
    allantools = pytest.importorskip("allantools")
    got, adev, _, _ = allantools.oadev(angle, rate=rate_hz, data_type="phase", taus=np.array(taus))
    assert np.allclose(got, taus)
    return adev


def _readout(flat: dict, every: int):
    """A kernel run of ``flat``: the readout's angle, the trace's rate [Hz] and the run."""
    r = kernel.run(flat, every=every)
    return r.controller["angle"], resolve_emulator(flat)["run.cycle_hz"] / every, r


def test_a_white_stream_gives_sample_k_alike_one_by_one_and_by_the_slice():
    a, b = noise.WhiteStream(3, noise.FORCE_STREAM, 4, 2.5), noise.WhiteStream(3, noise.FORCE_STREAM, 4, 2.5)
    k0 = noise.BLOCK - 5  # across a block's end
    rows = np.array([a.row(k) for k in range(k0, k0 + 12)])
    assert np.array_equal(rows, b.take(k0, 12)) and rows.shape == (12, 4)
    assert a.row(7) == b.take(7, 1)[0].tolist()  # back to an earlier block
    other = noise.WhiteStream(3, noise.RATE_STREAM, 4, 2.5).take(k0, 12)
    assert not np.any(other == rows)
    many = noise.WhiteStream(3, noise.RATE_STREAM, 1, 2.5).take(0, 200000)
    assert abs(np.std(many) / 2.5 - 1) < 0.01 and abs(np.mean(many)) < 0.02


def test_defaults_leave_the_gyro_without_sources():
    for flat in ({}, {"plant.temperature_profile": [[0.0, 300.0], [10.0, 320.0]]},
                 {"plant.tempco.omega_hz_per_k": 1.0}):
        gyro, _ = build_gyro(resolve_emulator(flat))
        assert (gyro.rate_noise, gyro.force_noise, gyro.slow) == (None, None, None), flat


def test_the_defaults_written_out_run_bit_for_bit_as_without_them():
    base = {"run.duration_s": 0.5, "electronics.pickoff_noise_rms": 1e-6}
    spelled = {**base, "plant.rate_noise_deg_rt_h": 0.0, "plant.force_noise_per_rt_hz": 0.0,
               "plant.bias_instability": [], "plant.temperature_profile": [[0.0, 290.0], [0.3, 310.0]],
               "plant.parameter_update_s": 0.01}
    a, b = inprocess.run(base, every=7), inprocess.run(spelled, every=7)
    for side in ("emulator", "controller"):
        for key, v in getattr(a, side).items():
            assert np.array_equal(v, getattr(b, side)[key]), (side, key)


def test_white_rate_noise_is_read_back_as_its_angle_random_walk():
    """1000 s static, whole angle, isotropic: ARW = sigma_A(tau) sqrt(tau) at 1 s and 10 s within 10 %."""
    arw = 0.5
    angle, fs, _ = _readout({**ISOTROPIC, "plant.rate_noise_deg_rt_h": arw, "run.duration_s": 1000.0}, 20)
    adev = _adev(angle, fs, [1.0, 10.0])
    got = adev * np.sqrt([1.0, 10.0]) / DEG_RT_H
    assert np.all(np.abs(got / arw - 1) < 0.1), got


def test_white_force_noise_gives_the_angle_random_walk_of_F1():
    """(F1): N_F = A / (2 omega sqrt(E) k), read back within 10 %."""
    density = 2.0
    flat = {**ISOTROPIC, "plant.force_noise_per_rt_hz": density, "run.duration_s": 1000.0}
    angle, fs, _ = _readout(flat, 20)
    cfg = resolve_emulator(flat)
    want = density / (2 * 2 * math.pi * cfg["plant.omega_hz"] * math.sqrt(cfg["plant.initial.E"]) *
                      cfg["plant.angular_gain"]) / DEG_RT_H
    got = _adev(angle, fs, [1.0, 10.0]) * np.sqrt([1.0, 10.0]) / DEG_RT_H
    assert np.all(np.abs(got / want - 1) < 0.1), (got, want)


def test_pickoff_noise_is_angle_white_noise():
    """sigma_A(tau) = sqrt(3) sigma_p / (k sqrt(E)) / tau (slope -1), within 10 %."""
    rms = 1e-6
    flat = {**ISOTROPIC, "electronics.pickoff_noise_rms": rms, "run.duration_s": 200.0}
    angle, fs, _ = _readout(flat, 20)
    taus = [0.1, 1.0]
    want = math.sqrt(3) * rms / (0.3 * math.sqrt(0.1)) / np.array(taus)
    got = _adev(angle, fs, taus)
    assert np.all(np.abs(got / want - 1) < 0.1), (got, want)


def test_a_gauss_markov_term_has_its_variance_and_correlation_time():
    """4e5 samples 0.1 s apart of tau = 2 s, sigma = 3: the variance within 5 %, the correlation time (from the
    autocorrelation at a lag of tau) within 5 %, started stationary."""
    tau, sigma, dt, n = 2.0, 3.0, 0.1, 400000
    gm = noise.GaussMarkov([(tau, sigma)], dt, seed=5, width=1)
    x = np.array([gm.at(j)[0] for j in range(n)])
    assert abs(np.var(x) / sigma**2 - 1) < 0.05
    lag = round(tau / dt)
    rho = np.mean((x[:-lag] - x.mean()) * (x[lag:] - x.mean())) / np.var(x)
    assert abs(-lag * dt / math.log(rho) / tau - 1) < 0.05
    starts = np.array([noise.GaussMarkov([(tau, sigma)], dt, seed=s, width=100).at(0) for s in range(40)])
    assert abs(np.std(starts) / sigma - 1) < 0.05
    assert gm.at(3) == noise.GaussMarkov([(tau, sigma)], dt, seed=5, width=1).at(3)  # back: recomputed alike


def test_bias_instability_drifts_the_readout_by_BI1():
    """The readout's angle is the integral of (BI1), b = -(x_c sin 2 theta - x_s cos 2 theta) E / (2 k
    sqrt(E^2 - Q^2)), of the process's own samples, within 0.1 % of its largest excursion (measured 0.014 %)."""
    flat = {**ISOTROPIC, "plant.bias_instability": [[20.0, 1e-4]], "run.duration_s": 200.0, "electronics.seed": 4}
    cfg = resolve_emulator(flat)
    n_u = round(cfg["plant.parameter_update_s"] * cfg["run.cycle_hz"])
    r = kernel.run(flat, every=n_u)  # one trace row per update interval
    gyro, _ = build_gyro(cfg)
    x = np.array([gyro.slow.bias.at(j) for j in range(len(r.emulator["t"]))])
    e, q, th = r.emulator["E"], r.emulator["Q"], r.emulator["theta"]
    b = -(x[:, 0] * np.sin(2 * th) - x[:, 1] * np.cos(2 * th)) * e / (2 * 0.3 * np.sqrt(e * e - q * q))
    predicted = np.concatenate(([0.0], np.cumsum(b[:-1]) * cfg["plant.parameter_update_s"]))
    got = r.controller["angle"] - r.controller["angle"][0]
    scale = np.max(np.abs(predicted))
    assert scale > 1e-4  # rad: the drift is there to see
    assert np.max(np.abs(got - predicted)) < 1e-3 * scale


def test_a_temperature_ramp_moves_the_frequency_and_the_pll_follows():
    """10 K over 20 s at 0.5 Hz/K: the plant's mean frequency moves by 5 Hz, the phase stays locked and the
    controller's NCO offset ends 5 Hz above where it ends without the ramp."""
    c, ramp = 0.5, [[5.0, 300.0], [25.0, 310.0]]
    flat = {"plant.temperature_profile": ramp, "plant.tempco.omega_hz_per_k": c, "run.duration_s": 50.0}
    cfg = resolve_emulator(flat)
    gyro, _ = build_gyro(cfg)
    omega = 2 * math.pi * cfg["plant.omega_hz"]
    n_u = gyro.slow.update_cycles
    for t in (0.0, 10.0, 15.05, 30.0):
        k = round(t * cfg["run.cycle_hz"])
        mid = (k // n_u + 0.5) * n_u / cfg["run.cycle_hz"]
        dT = float(np.interp(mid, [5.0, 25.0], [0.0, 10.0]))
        assert math.isclose(gyro.stage(k).params.omega, omega + 2 * math.pi * c * dT, rel_tol=1e-15, abs_tol=1e-9)
        # the detuning's frequency: the profile's at the middle of each cycle (a line through the interval), not
        # the interval's middle held (a staircase the NCO offset's fit saw as a 10 Hz sawtooth)
        for j in (k, k + 1, (k // n_u + 1) * n_u - 1, (k // n_u + 1) * n_u):
            dT = float(np.interp((j + 0.5) / cfg["run.cycle_hz"], [5.0, 25.0], [0.0, 10.0]))
            assert abs(gyro.stage(j).omega(j) - (omega + 2 * math.pi * c * dT)) < 1e-9, (t, j)
    assert gyro.stage(0).omega_per_cycle == 0.0 and gyro.stage(round(15.0 * cfg["run.cycle_hz"])).omega_per_cycle > 0
    pll = controller_params(resolve_controller(flat)).pll
    nco_hz = {}
    for name, run in (("warm", flat), ("cold", {"run.duration_s": 50.0})):
        r = kernel.run(run)
        assert np.max(np.abs(r.emulator["dphi"])) < 0.05, name  # rad: locked (5 Hz is 31 rad/s)
        nco_hz[name] = -pll.K * (r.controller["Li"][-1] + r.state.i_Li / (2 * pll.tau)) / (2 * math.pi)
    # the NCO offset holds the pattern's frequency (with Table 1's split, 0.49 Hz above the mean at theta = 0)
    assert abs(nco_hz["warm"] - nco_hz["cold"] - c * 10.0) < 2e-3, nco_hz


def test_the_node_and_the_kernel_draw_the_same_numbers_with_every_source_on(monkeypatch):
    """inprocess (the node's plain-Python cores) against the kernel, to 1e-9 as tests/test_kernel.py; the kernel
    in chunks of 333 cycles (not a multiple of the 20-cycle update interval) bit for bit as whole."""
    flat = {**EVERY_SOURCE, "run.duration_s": 2.0}
    want, got = inprocess.run(flat, every=10), kernel.run(flat, every=10)
    monkeypatch.setattr(kernel, "CHUNK", 333)
    chunked = kernel.run(flat, every=10)
    energy = float(np.max(want.emulator["E"]))
    for side in ("emulator", "controller"):
        for key, a in getattr(want, side).items():
            b = getattr(got, side)[key]
            scale = energy if key in ("E", "Q", "Li") else 1.0 if key in ("theta", "dphi", "angle", "input_angle") \
                else float(np.max(np.abs(a)))
            assert np.max(np.abs(a - b)) <= 1e-9 * scale, (side, key, float(np.max(np.abs(a - b))), scale)
            assert np.array_equal(b, getattr(chunked, side)[key]), (side, key)
    assert np.max(np.abs(np.diff(want.emulator["input_angle"]) - math.radians(3.0) * 10 / 2000)) > 1e-9  # noisy


def test_the_compiled_plant_is_advance_and_sense_bit_for_bit_with_every_source_on():
    cfg = resolve_emulator(EVERY_SOURCE)
    (g0, s0), (g1, s1) = build_gyro(cfg), build_gyro(cfg)
    assert emulator_compiled.check(g1) is None
    adv = emulator_compiled.Advancer(g1)
    rng = np.random.default_rng(8)
    for i in range(1000):
        cmd = ForcerCommand(*rng.normal(0.0, 1e3, 4), float(rng.normal(0.0, 0.1)))
        s0, sat = g0.advance(s0, cmd)
        s1, sat1, pick = adv.advance_sense(s1, cmd)
        assert (s1, sat1, pick) == (s0, sat, g0.sense(s0)), i
    assert g0.stage(999).params != g0.plant  # the parameters moved


def test_a_defective_interval_runs_its_cycles_as_plain_python(monkeypatch):
    """Where an update interval's M0 + N has no modal step (here: every one, the bound set to 0), the compiled
    plant runs those cycles as GyroEmulator.advance does (the expm step), and packs no frame."""
    monkeypatch.setattr(plant, "MAX_EIGENVECTOR_COND", 0.0)
    cfg = resolve_emulator(EVERY_SOURCE)
    (g0, s0), (g1, s1) = build_gyro(cfg), build_gyro(cfg)
    adv = emulator_compiled.Advancer(g1)
    for i in range(50):
        cmd = ForcerCommand(100.0, 2e3, -50.0, 10.0, 0.01)
        s0, sat = g0.advance(s0, cmd)
        s1, sat1, pick = adv.advance_sense(s1, cmd)
        assert (s1, sat1, pick) == (s0, sat, g0.sense(s0)), i
    assert g1.stage(0).propagator.modal(g1.rate.constant) is None and adv.frame(50) is None


def _lockstep_frames(flat: dict, mode: str) -> tuple[dict[int, list[bytes]], dict]:
    """Both nodes in one process (python-can's virtual bus, two threads), lock-step, run.compiled = ``mode``:
    every frame the emulator's port logged, per id, and the emulator's results."""
    return lockstep_pair({**flat, "run.compiled": mode, "run.nonce": 91})[:2]


def test_the_nodes_put_the_same_frames_on_the_bus_compiled_or_not_with_every_source_on():
    """Lock-step over a bus, every source on: the emulator's compiled cycle and its plain-Python one, byte for byte."""
    on, emu_on = _lockstep_frames({**EVERY_SOURCE, "run.duration_s": 1.0}, "on")
    off, emu_off = _lockstep_frames({**EVERY_SOURCE, "run.duration_s": 1.0}, "off")
    assert (emu_on["compiled"], emu_off["compiled"]) == (True, False) and emu_on["cycles"] == 2000
    assert set(on) == set(off)
    for frame_id in on:
        assert on[frame_id] == off[frame_id], hex(frame_id)


def test_the_same_seed_gives_the_same_run_and_another_seed_another():
    flat = {**EVERY_SOURCE, "run.duration_s": 0.3}
    a, b = kernel.run(flat), kernel.run(flat)
    c = kernel.run({**flat, "electronics.seed": 12})
    assert np.array_equal(a.controller["angle"], b.controller["angle"])
    assert not np.array_equal(a.controller["angle"], c.controller["angle"])


@pytest.mark.parametrize("flat, match", [
    ({"plant.model": "carrier", "plant.rate_noise_deg_rt_h": 1.0}, "averaged"),
    ({"plant.rate_noise_deg_rt_h": -1.0}, "must be >= 0"),
    ({"plant.force_noise_per_rt_hz": 1e5}, "must be <= "),
    ({"plant.bias_instability": [[0.05, 1e-6]]}, "tau"),
    ({"plant.bias_instability": [[10.0, 1.0]]}, "sigma"),
    ({"plant.bias_instability": [[10.0, 1e-6]] * 17}, "at most 16"),
    ({"plant.temperature_profile": [[0.0, 300.0], [0.0, 301.0]]}, "times must increase"),
    ({"plant.temperature_profile": [[0.0, 0.5]]}, "temperatures within"),
    ({"plant.temperature_profile": [[0.0, 300.0], [10.0, 400.0]], "plant.tempco.inv_tau_per_s_per_k": -0.01},
     "mean damping"),
    ({"plant.temperature_profile": [[0.0, 300.0], [10.0, 400.0]], "plant.tempco.omega_hz_per_k": 10.0},
     "NCO's detuning"),
    ({"plant.temperature_profile": [[0.0, 200.0]], "plant.tempco.damping_split_per_s_per_k": 0.01},
     "damping split"),
])
def test_bad_source_keys_are_one_line_errors(flat, match):
    with pytest.raises(ScenarioError, match=match) as err:
        resolve_emulator(flat)
    assert "\n" not in str(err.value)


def test_the_resonators_temperature_lags_the_chambers_ramp():
    """plant.thermal_time_constant_s: the first-order lag's exact solution against the ODE T' = (u - T) / tau
    stepped finely (Heun, 0.01 s), within the profile's extremes; 0 leaves the profile as it is."""
    from hrg_emulator.thermal import TemperatureProfile
    points, tau = [[10.0, 300.0], [110.0, 310.0], [150.0, 305.0]], 30.0
    lagged, chamber = TemperatureProfile(points, tau), TemperatureProfile(points)
    t = np.arange(0.0, 400.0, 0.01)
    u = np.interp(t, [p[0] for p in points], [p[1] for p in points])
    ode = np.empty_like(t)
    ode[0] = 300.0
    for i in range(1, len(t)):
        h = t[i] - t[i - 1]
        k1 = (u[i - 1] - ode[i - 1]) / tau
        k2 = (u[i] - (ode[i - 1] + h * k1)) / tau
        ode[i] = ode[i - 1] + 0.5 * h * (k1 + k2)
    got = np.array([lagged(x) for x in t])
    assert np.max(np.abs(got - ode)) < 1e-6                     # K
    assert 300.0 <= got.min() and got.max() <= 310.0 and got[np.searchsorted(t, 110.0)] < 310.0 - 2.0
    assert [chamber(x) for x in t[::500]] == [float(x) for x in u[::500]]
