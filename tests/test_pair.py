"""``hrg-run``'s two-process runner (rig/hrg_rig/pair.py) and the process hygiene of its nodes (issue 19, item 3):
signals at any moment, kill -9 of hrg-run or of one node, the --out lock and a reused --out, a full disk;
SIGTERM, SIGHUP and SIGINT stop the nodes and leave an interrupted summary; a second run on the same --out is
refused; a bus named by the environment gets a channel of the run's own.  Every test runs the real programs."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import can
import numpy as np
import pytest

HARNESS = [sys.executable, "-m", "hrg_rig.harness"]
LONG = ["--set", "run.duration_s=600"]
SHORT = ["--set", "run.duration_s=1", "--set", "run.require_lock=false"]
CAUGHT = {signal.SIGHUP, signal.SIGINT, signal.SIGTERM}


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _mask(pid: int, tid: int, field: str) -> set[int]:
    """The signals of ``field`` (SigBlk, SigCgt) of thread ``tid`` of ``pid``."""
    for line in Path(f"/proc/{pid}/task/{tid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            bits = int(line.split()[1], 16)
            return {s for s in range(1, 65) if bits >> (s - 1) & 1}
    raise AssertionError(field)


# Under nohup (SIGHUP inherited as ignored) the rig leaves SIGHUP ignored, as it should (hrg_node.signals.install):
# the tests that send it are then skipped, and the handlers are known installed by SIGTERM caught (Python catches
# SIGINT itself from its start).
SIGHUP_IGNORED = signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
NOHUP = pytest.mark.skipif(SIGHUP_IGNORED, reason="SIGHUP ignored by the environment (nohup): the rig keeps it so")


def _sent(sig: signal.Signals) -> list:
    """A signal parameter, skipped where it is SIGHUP and the environment ignores it."""
    return pytest.param(sig, marks=NOHUP) if sig == signal.SIGHUP else sig


def _wait_for_handlers(proc: subprocess.Popen) -> None:
    """Until hrg-run's own handlers are installed (SIGTERM caught; they are installed together): before that
    Python itself is starting."""
    deadline = time.monotonic() + 30
    while signal.SIGTERM not in _mask(proc.pid, proc.pid, "SigCgt"):
        assert time.monotonic() < deadline
        time.sleep(0.002)


def _start(out: Path, *extra: str, group: bool = False) -> subprocess.Popen:
    # OpenBLAS's thread pool of 2 in every node, whatever the host's count (a full CI run's nodes came up with
    # one thread: then no thread but the main one could be checked)
    return subprocess.Popen([*HARNESS, "loop", "--out", str(out), *extra], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=group,
                            env={**os.environ, "OPENBLAS_NUM_THREADS": "2"})


def _start_running(out: Path, *extra: str) -> subprocess.Popen:
    """A long run, returned once both nodes run (the emulator printed its bus, the loop has cycled)."""
    proc = _start(out, *LONG, *extra)
    for line in proc.stderr:
        if line.startswith("hrg-emulator: bus"):
            break
    time.sleep(1.0)
    return proc


def _nodes(proc: subprocess.Popen) -> dict[str, int]:
    names = {}
    for pid in _children(proc.pid):
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        for name in ("emulator", "controller"):
            if f"\0-m\0hrg_{name}\0".encode() in cmd:   # python -m hrg_emulator (rig/hrg_rig/pair.py)
                names[name] = pid
    assert set(names) == {"emulator", "controller"}, names
    return names


# -- kill -9 of hrg-run left both nodes running to the end of the run, and a second run was let in -------
def test_the_nodes_take_signals_in_their_main_thread_only_and_die_with_hrg_run(tmp_path):
    proc = _start_running(tmp_path / "run")
    nodes = _nodes(proc)
    for pid in nodes.values():
        # numpy's BLAS threads (2, _start); a node on a loaded host may still be importing numpy: waited for,
        # bounded (the masks of whatever threads there are are checked all the same)
        deadline = time.monotonic() + 10
        while len(threads := [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]) < 2 \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        for tid in threads:
            blocked = _mask(pid, tid, "SigBlk") & CAUGHT
            assert blocked == (set() if tid == pid else CAUGHT), (pid, tid)
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 10.0   # a hang bound: how they died is the SIGTERM in their results below
    while any(_alive(p) for p in nodes.values()) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not any(_alive(p) for p in nodes.values())
    for name in nodes:  # they were told (SIGTERM), and wrote their results as interrupted
        assert json.loads((tmp_path / "run" / f"{name}.json").read_text())["interrupted"] == "SIGTERM"


def test_the_out_lock_is_held_until_the_nodes_are_gone(tmp_path):
    out = tmp_path / "run"
    proc = _start_running(out)
    nodes = _nodes(proc)
    for pid in nodes.values():
        os.kill(pid, signal.SIGSTOP)  # they cannot act on hrg-run's death yet
    try:
        proc.kill()
        proc.wait()
        second = subprocess.run([*HARNESS, "loop", "--out", str(out), *SHORT], capture_output=True, text=True,
                                timeout=120)
        assert second.returncode == 2
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "another hrg-run" in lines[0], lines
    finally:
        for pid in nodes.values():
            os.kill(pid, signal.SIGCONT)
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in nodes.values()):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    third = subprocess.run([*HARNESS, "loop", "--out", str(out), *SHORT], capture_output=True, text=True,
                           timeout=120)
    assert third.returncode == 0, third.stderr


def test_a_reused_out_keeps_no_file_of_the_earlier_run(tmp_path):
    out = tmp_path / "run"
    first = subprocess.run([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=2", "--set",
                            "run.require_lock=false", "--log", "bus.blf"], capture_output=True, text=True,
                           timeout=120)
    assert first.returncode == 0, first.stderr
    assert (out / "bus.blf").exists()
    (out / "notes.txt").write_text("mine")
    (out / ".tmp-1-emulator.json").write_text("{")  # what a run killed while writing would leave
    second = subprocess.run([*HARNESS, "loop", "--out", str(out), *SHORT], capture_output=True, text=True,
                            timeout=120)
    assert second.returncode == 0, second.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        ".hrg-run.lock", "controller.json", "controller_trace.npz", "emulator.json", "emulator_trace.npz",
        "loops.png", "notes.txt", "scenario.toml", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["config"]["scenario"]["run.duration_s"] == 1


# -- Ctrl-C (SIGINT to the process group) at any moment ---------------------------------------------------
@pytest.mark.slow
def test_ctrl_c_at_random_moments_never_hangs_and_always_gives_130(tmp_path):
    rng = random.Random(19)
    for i in range(20):
        out = tmp_path / f"run{i}"
        proc = _start(out, *LONG, group=True)
        _wait_for_handlers(proc)
        time.sleep(0.12 * i + rng.uniform(0.0, 0.12))  # from the start-up to the run, 0 to 2.4 s
        os.killpg(proc.pid, signal.SIGINT)
        try:
            err = proc.communicate(timeout=30)[1]
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError(f"try {i}: hrg-run hung after Ctrl-C")
        assert proc.returncode == 130, (i, err)
        assert "Traceback" not in err, (i, err)
        if "partial results in" in err:  # the run had started: a summary, the nodes stopped cleanly
            s = json.loads((out / "summary.json").read_text())
            assert s["interrupted"] == "SIGINT"
            assert set(s["exit_codes"].values()) <= {130, None}, (i, s["exit_codes"], err)
        else:
            assert err.strip().splitlines()[-1] == "hrg-run: interrupted (SIGINT)", (i, err)
            assert not (out / "summary.json").exists()
        if out.exists():
            assert not list(out.glob(".tmp-*")), i


@pytest.mark.parametrize("sig", [signal.SIGTERM, _sent(signal.SIGHUP)])
@pytest.mark.parametrize("delay_s", [0.0, 0.03, 0.1, 0.25, 0.5])
def test_sigterm_and_sighup_during_parsing_and_start_up_give_130(tmp_path, sig, delay_s):
    proc = _start(tmp_path / "run", *LONG, group=True)
    _wait_for_handlers(proc)
    time.sleep(delay_s)
    if sig == signal.SIGHUP:
        os.killpg(proc.pid, sig)  # a terminal closed: the whole group
    else:
        proc.send_signal(sig)  # `timeout`, a service manager: hrg-run alone
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert f"interrupted ({sig.name})" in err.strip().splitlines()[-1] or "partial results" in err, err


# -- kill -9 of one node: the survivor notices the silence itself ---------------------------------------
@pytest.mark.parametrize("killed, survivor", [("emulator", "controller"), ("controller", "emulator")])
def test_the_survivor_of_a_killed_node_is_recorded_with_its_own_code(tmp_path, killed, survivor):
    out = tmp_path / "run"
    proc = _start_running(out)  # run.silence_timeout_s = 5 s (the default): the old grace was as long
    os.kill(_nodes(proc)[killed], signal.SIGKILL)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 3, err
    s = json.loads((out / "summary.json").read_text())
    assert s["exit_codes"] == {killed: -9, survivor: 3}
    assert "silent" in json.loads((out / f"{survivor}.json").read_text())["error"]


# -- a full disk under --out ----------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=100k", "tmpfs", str(mnt)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a 100 kB tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=True)


def _complete(path: Path) -> None:
    """``path`` reads back whole in its format."""
    if path.name == ".hrg-run.lock":
        assert path.read_text().splitlines()[0].isdigit()
    elif path.suffix == ".json":
        json.loads(path.read_text())
    elif path.suffix == ".npz":
        with np.load(path) as z:
            for k in z.files:
                z[k]
        assert zipfile.ZipFile(path).testzip() is None
    elif path.suffix == ".blf":
        list(can.BLFReader(str(path)))
    elif path.suffix == ".png":
        assert path.read_bytes().endswith(b"IEND\xaeB`\x82")
    elif path.suffix == ".toml":
        assert path.read_text().endswith("\n")
    else:
        raise AssertionError(f"unexpected file {path}")


@pytest.mark.parametrize("extra", [["--set", "run.duration_s=5"], ["--set", "run.duration_s=2", "--log", "bus.blf"]],
                         ids=["traces fill it", "the bus log fills it"])
def test_a_full_disk_gives_one_line_per_program_and_no_truncated_file(small_disk, extra):
    out = small_disk / "run"
    r = subprocess.run([*HARNESS, "loop", "--out", str(out), "--set", "run.require_lock=false", *extra],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ": error: " in ln]
    progs = [ln.split(":", 1)[0] for ln in errors]
    assert len(progs) == len(set(progs)) and "hrg-run" in progs, errors
    assert any("No space left on device" in ln for ln in errors), errors
    assert not [p.name for p in out.iterdir() if p.name.startswith(".tmp-")]
    for path in out.iterdir():
        _complete(path)
    s = json.loads((out / "summary.json").read_text())  # its room was taken before the nodes started
    assert set(s["exit_codes"]) == {"emulator", "controller"}


# -- 6. SIGTERM or SIGHUP to hrg-run left the nodes running ----------------------------------------------
def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def _start_long_run(out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=600"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:  # wait until the emulator runs (it prints its bus)
        if line.startswith("hrg-emulator: bus"):
            break
    time.sleep(1.0)
    return proc


@pytest.mark.parametrize("sig", [signal.SIGTERM, _sent(signal.SIGHUP), signal.SIGINT])
def test_signals_stop_the_nodes_and_write_an_interrupted_summary(tmp_path, sig):
    out = tmp_path / "run"
    proc = _start_long_run(out)
    assert len(_processes_mentioning(str(out))) == 3  # hrg-run and its two nodes
    proc.send_signal(sig)
    rest = proc.stderr.read()
    proc.wait(timeout=60)
    assert proc.returncode == 130, rest
    assert "Traceback" not in rest
    deadline = time.monotonic() + 10
    while _processes_mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _processes_mentioning(str(out)) == []
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] == signal.Signals(sig).name
    assert 0 < s["cycles"] < 600 * 2000
    emu = json.loads((out / "emulator.json").read_text())
    assert emu["interrupted"]


# -- 7. two runs shared one --out; CAN_INTERFACE=udp_multicast chose no private port (localbus: channel) ---
def test_a_second_run_on_the_same_out_is_refused(tmp_path):
    out = tmp_path / "run"
    first = _start_long_run(out)
    try:
        # refused, not queued behind the first run (600 s): a wait is TimeoutExpired
        second = subprocess.run([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=1"],
                                capture_output=True, text=True, timeout=60)
        assert second.returncode == 2
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "another hrg-run" in lines[0] and f"pid {first.pid}" in lines[0], lines
        assert first.poll() is None  # the first run goes on
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=60)
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["scenario"]["run.duration_s"] == 600  # the first run's, untouched


@pytest.mark.parametrize("env, key, shared", [
    ({"CAN_INTERFACE": "udp_multicast"}, "port", 43113),           # python-can's default port
    ({"CAN_INTERFACE": "localbus", "CAN_CHANNEL": "shared"}, "channel", "shared"),
], ids=["udp_multicast", "localbus"])
def test_a_bus_named_by_environment_gets_a_private_channel(tmp_path, env, key, shared):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        runs.append((out, subprocess.Popen([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=1",
                                            "--set", "run.require_lock=false"], stderr=subprocess.PIPE, text=True,
                                           env={**os.environ, **env})))
    got = []
    for out, p in runs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        s = json.loads((out / "summary.json").read_text())
        if key == "port":
            assert s["config"]["bus"]["hop_limit"] == 0
        got.append(s["config"]["bus"][key])
        emu = json.loads((out / "emulator.json").read_text())
        assert emu["bus"][key] == s["config"]["bus"][key]  # the node records the bus it used
    assert got[0] != got[1] and shared not in got  # what the environment names is shared by all runs
