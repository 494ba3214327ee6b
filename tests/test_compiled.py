"""The nodes' compiled cycle (hrg_wire.compiled, hrg_controller.compiled, hrg_emulator.compiled) against the
plain-Python one it is compiled from: the same frames on the bus, byte for byte, in lock-step, and the same
step results, bit for bit, on random states."""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path

import can
import numpy as np
import pytest

pytest.importorskip("numba")

from hrg_controller import compiled as controller_compiled  # noqa: E402
from hrg_controller import loops  # noqa: E402
from hrg_controller.config import controller_params, resolve_controller  # noqa: E402
from hrg_controller.node import ControllerNode  # noqa: E402
from hrg_emulator import compiled as emulator_compiled  # noqa: E402
from hrg_emulator.config import build_gyro, resolve_emulator  # noqa: E402
from hrg_emulator.node import EmulatorNode  # noqa: E402
from hrg_node.scenario import ScenarioError  # noqa: E402
from hrg_rig.bench.goals import CONTROLLER_CONFIGS  # noqa: E402
from hrg_wire.contract import DEFAULT_DBC, Contract  # noqa: E402
from hrg_wire.conventions import ForcerCommand  # noqa: E402

from pair_support import lockstep_pair  # noqa: E402

_channels = itertools.count()
RESHUFFLED_DBC = Path(__file__).resolve().parent / "data" / "reshuffled.dbc"

SCENARIOS = {  # the default scenario, and the improved estimator and compensation from the first cycle, short
    "default": {"run.duration_s": 2.0, "run.nonce": 77},
    "improved": {**CONTROLLER_CONFIGS["improved"][0], "run.duration_s": 1.5, "run.nonce": 78,
                 "electronics.pickoff_noise_rms": 1e-6},
}


def _lockstep(flat: dict, mode: str, dbc=DEFAULT_DBC) -> tuple[dict[int, list[bytes]], dict, dict]:
    """Both nodes in one process (two threads, python-can's virtual bus), lock-step, run.compiled = ``mode``:
    the frames, the emulator's and the controller's results."""
    return lockstep_pair({**flat, "run.compiled": mode}, dbc=dbc)


@pytest.mark.parametrize("name, dbc", [("default", DEFAULT_DBC), ("improved", DEFAULT_DBC),
                                       ("default", RESHUFFLED_DBC)], ids=["default", "improved", "reshuffled_dbc"])
def test_compiled_and_python_nodes_put_the_same_frames_on_the_bus(name, dbc):
    """Pickoff, forcer, status and telemetry frames, byte for byte, compiled on against off (the estimates too);
    on the DBC's layout and on another (ids, signal order, widths, scaling: the answer packed in Python)."""
    on, emu_on, ctl_on = _lockstep(SCENARIOS[name], "on", dbc)
    off, emu_off, ctl_off = _lockstep(SCENARIOS[name], "off", dbc)
    assert (emu_on["compiled"], ctl_on["compiled"], emu_off["compiled"], ctl_off["compiled"]) == (True, True, False,
                                                                                                 False)
    contract = Contract.load(dbc)
    assert len(on[contract.forcer.frame_id]) == ctl_on["cycles"] == ctl_off["cycles"] > 1000
    assert set(on) == set(off) >= {c.frame_id for c in contract.codecs.values()}
    for frame_id in on:
        assert on[frame_id] == off[frame_id], hex(frame_id)
    assert ctl_on["estimates"] == ctl_off["estimates"] and ctl_on["final"] == ctl_off["final"]


def _random_command(rng) -> ForcerCommand:
    return ForcerCommand(*(float(x) for x in rng.normal(size=5) * (1e3, 1e4, 1e3, 1e3, 1.0)))


@pytest.mark.parametrize("config", CONTROLLER_CONFIGS)
def test_the_compiled_step_is_loops_step_bit_for_bit(config):
    """Random pickoffs around the operating point, commands applied or not, samples missed: the command, the
    readout and the whole state (the normal equations too), every cycle."""
    extra = {**CONTROLLER_CONFIGS[config][0], "controller.startup_s": 0.01, "controller.startup_gain": 3.0,
             "controller.compensation_from_s": 0.05}
    p = controller_params(resolve_controller(extra))
    rng = np.random.default_rng(21)
    s = loops.initial_state(p)
    stepper = controller_compiled.Stepper(p, s)
    applied = None
    for i in range(400):
        pick = [float(x) for x in (0.3, 0.0, 0.0, 0.03) + rng.normal(size=4) * 0.01]
        gap = int(rng.integers(0, 3)) if i % 37 == 0 else 0
        s, out, readout = loops.step(p, s, *pick, applied, gap)
        assert stepper.step(*pick, applied, gap) == (out, readout), i
        applied = None if i % 97 == 0 else _random_command(rng)
    got = stepper.state
    assert got._replace(joint=None) == s._replace(joint=None)
    assert np.array_equal(got.joint.A, s.joint.A) and np.array_equal(got.joint.b, s.joint.b)
    assert got.joint.samples == s.joint.samples and (config != "improved" or s.joint.samples > 300)


@pytest.mark.parametrize("nonce", [None, 0x89ABCDEF])
def test_the_compiled_answer_is_the_codecs_frame_byte_for_byte(nonce):
    """The answer the compiled cycle packs and protects (E2E counter, run nonce, clamps counted) against
    Codec.encode of the same command, and the command it carries against Codec.decode, on commands from
    tiny to beyond the signals' ranges; a command not finite is left to the codec (which refuses it)."""
    p = controller_params(resolve_controller({}))
    mine, ref = Contract.load(), Contract.load()
    if nonce is not None:
        mine.bind_run(nonce)
        ref.bind_run(nonce)
    stepper = controller_compiled.Stepper(p, loops.initial_state(p), mine.forcer)
    assert stepper.packer is not None
    rng = np.random.default_rng(3)
    s = loops.initial_state(p)
    for i in range(600):
        pick = [float(x) for x in rng.normal(size=4) * 10.0 ** rng.integers(-9, 3, 4)]
        s, out, readout = loops.step(p, s, *pick)
        got, _, frame, carried = stepper.answer(*pick, None, 0, i * 7919 % 2**32)
        want = ref.forcer.encode({"CounterEcho": i * 7919 % 2**32, "Fxc": out.fxc, "Fxs": out.fxs, "Fyc": out.fyc,
                                  "Fys": out.fys, "NcoFreqOffset": out.nco_hz})
        assert got == out and bytes(frame.data) == bytes(want.data), i
        assert (frame.arbitration_id, frame.is_fd, frame.bitrate_switch, frame.is_extended_id) == \
            (want.arbitration_id, want.is_fd, want.bitrate_switch, want.is_extended_id)
        f = ref.forcer.decode(want)
        assert carried == ForcerCommand(f["Fxc"], f["Fxs"], f["Fyc"], f["Fys"], f["NcoFreqOffset"]), i
    assert mine.forcer.saturated == ref.forcer.saturated > 20
    assert mine.forcer.sender.counter == ref.forcer.sender.counter
    _, _, frame, carried = stepper.answer(float("nan"), 0.0, 0.0, 0.0, None, 0, 1)
    assert frame is None and carried is None and mine.forcer.sender.counter == ref.forcer.sender.counter


def test_the_flat_layout_round_trips():
    """flatten / unflatten (the arrays the compiled step keeps) give back every field of a state with none zero."""
    rng = np.random.default_rng(5)
    p = controller_params(resolve_controller(CONTROLLER_CONFIGS["improved"][0]))
    s = loops.initial_state(p)
    s = s._replace(i_E=1.5, cycles=12345, p_hat=tuple(rng.normal(size=6)),
                   joint=s.joint._replace(A=rng.normal(size=(9, 9)), b=rng.normal(size=9), samples=7),
                   prev=s.prev._replace(z=(1 + 2j, -3 - 4j), E=0.1), last_out=_random_command(rng), fl_withheld=3,
                   before=_random_command(rng), has_prev=True, has_before=True)
    x = np.array(controller_compiled.flatten(s))
    back = controller_compiled.unflatten(s, x, [s.joint.A, s.joint.b])
    assert back._replace(joint=None) == s._replace(joint=None) and back.joint.samples == 7
    assert np.array_equal(back.joint.A, s.joint.A)
    assert controller_compiled.Stepper(p, s).state._replace(joint=None) == s._replace(joint=None)


@pytest.mark.parametrize("flat", [{}, {"electronics.pickoff_noise_rms": 1e-6, "electronics.pickoff_lsb": 1e-7,
                                       "plant.rate_deg_s": 5.0, "electronics.force_limit": 2e3}],
                         ids=["default", "noisy_rate_saturating"])
def test_the_compiled_plant_is_advance_and_sense_bit_for_bit(flat):
    """Random commands (saturating the forcers in the second case): state, saturation and pickoff every cycle,
    the noise drawn from the gyro's generator in the same order."""
    cfg = resolve_emulator(flat)
    (g0, s0), (g1, s1) = build_gyro(cfg), build_gyro(cfg)
    assert emulator_compiled.check(g1) is None
    adv = emulator_compiled.Advancer(g1)
    rng = np.random.default_rng(8)
    saturated = 0
    for i in range(1000):
        cmd = _random_command(rng)
        s0, sat = g0.advance(s0, cmd)
        s1, sat1, pick = adv.advance_sense(s1, cmd)
        assert (s1, sat1, pick) == (s0, sat, g0.sense(s0)), i
        saturated += sat
    assert (saturated > 100) == ("electronics.force_limit" in flat)


def test_the_compiled_pickoff_frame_is_the_codecs_byte_for_byte():
    """The pickoff frame the compiled cycle packs with each advance, sent as cycle k's: Codec.encode's bytes and
    bookkeeping (E2E counter, clamps: a gyro whose pickoff leaves the signals' range); one not sent (another
    cycle asked for, or a frame protected in between) is not counted and left to the codec."""
    flat = {"plant.initial.E": 6.0, "electronics.pickoff_gain": 1.0}  # |Cx| up to ~2.4 > 2.147: clamped
    cfg = resolve_emulator(flat)
    (g0, s0), (g1, s1) = build_gyro(cfg), build_gyro(cfg)
    mine, ref = Contract.load(), Contract.load()
    mine.bind_run(0x5EED)
    ref.bind_run(0x5EED)
    adv = emulator_compiled.Advancer(g1, mine.pickoff)
    rng = np.random.default_rng(4)
    for k in range(1, 400):
        cmd = _random_command(rng)
        s0, _ = g0.advance(s0, cmd)
        s1, _, pick = adv.advance_sense(s1, cmd)
        if k % 50 == 0:
            assert adv.frame(k + 1) is None  # not the cycle packed
            continue
        want = ref.pickoff.encode({"Counter": k, "Cx": pick[0], "Sx": pick[1], "Cy": pick[2], "Sy": pick[3]})
        assert bytes(adv.frame(k).data) == bytes(want.data), k
    assert mine.pickoff.saturated == ref.pickoff.saturated > 100
    assert mine.pickoff.sender.counter == ref.pickoff.sender.counter


def test_what_the_compiled_plant_does_not_run_is_named():
    assert "carrier" in emulator_compiled.check(build_gyro(resolve_emulator({"plant.model": "carrier"}))[0])
    ramp = {"plant.rate_profile": [[0.0, 0.0], [1.0, 10.0]]}
    assert "rate_profile" in emulator_compiled.check(build_gyro(resolve_emulator(ramp))[0])


def test_on_without_numba_is_refused(monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "numba", None)  # what an installation without numba finds
    with pytest.raises(ScenarioError, match="run.compiled"):
        resolve_controller({"run.compiled": "on"})
    resolve_controller({"run.compiled": "auto"})


def test_without_numba_the_nodes_run_python_and_say_so(monkeypatch):
    """run.compiled = "auto" where numba is not importable: plain Python, one line from each node saying so."""
    from hrg_wire import compiled
    monkeypatch.setattr(compiled, "AVAILABLE", False)
    flat = {"run.duration_s": 0.05}
    said: list[str] = []
    channel = f"hrg-compiled-{os.getpid()}-{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        cfg = resolve_controller(flat)
        ctl = ControllerNode(bus, Contract.load(), controller_params(cfg), cfg, None, said.append)
        ecfg = resolve_emulator(flat)
        gyro, state = build_gyro(ecfg)
        emu = EmulatorNode(bus, Contract.load(), gyro, state, ecfg, None, said.append)
    finally:
        bus.shutdown()
    assert ctl.stepper is None and emu.loop.advancer is None
    assert said == [f"controller: {compiled.NOT_AVAILABLE}", f"emulator: {compiled.NOT_AVAILABLE}"]


@pytest.mark.slow
def test_two_first_runs_at_once_compile_and_a_third_loads(tmp_path):
    """Two processes compiling both cycles into one empty cache at once both succeed; a third finds the cache."""
    import subprocess
    import sys
    code = ("import sys; from hrg_controller import compiled as c; from hrg_emulator import compiled as e; "
            "from hrg_wire import compiled as w; print(w.cached(c.cycle) and w.cached(e.cycle)); "
            "c.warm(print); e.warm(print)")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert all(o.startswith("False\ncompiling the controller cycle") for o in outs), outs
    third = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert third.returncode == 0 and third.stdout == "True\n", third.stdout


@pytest.mark.slow
def test_a_first_run_on_a_machine_compiles_before_the_nodes_join_the_bus(tmp_path):
    """hrg-run loop with an empty numba cache (a fresh machine): each node compiles its cycle before it opens
    the bus, so the run goes through (compiling after joining, the controller's receive queue filled for ~20 s
    and the emulator's bus evicted it: 'controller silent')."""
    import subprocess
    import sys
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    p = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "loop", "--set", "run.duration_s=0.5",
                        "--set", "run.require_lock=false", "--out", str(tmp_path / "out")],
                       env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "compiling the controller cycle" in p.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["cycles"] == 1000 and summary["frames"]["emulator"]["resent"] == 0
