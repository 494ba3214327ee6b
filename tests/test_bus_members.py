"""Issue #20 end to end: other runs, other users' and buggy members on a run's localbus channel.  Each run is a
short lock-step loop (deterministic: its finals are bit-identical to a clean run's unless a frame of the
loop was lost, added or changed)."""

from __future__ import annotations

import json
import secrets
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from can_localbus import members, wire

ROOT = Path(__file__).resolve().parents[1]
MEMBER = ROOT / "localbus" / "tests" / "member.py"
RUN = ["--set", "run.duration_s=10", "--set", "run.require_lock=false"]  # ~2 s of wall time: a member joins mid-run
TIMEOUT_S = 300


def hrg_run(out: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hrg_rig.harness",
                             "loop", "--out", str(out), *RUN, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finished(p: subprocess.Popen) -> tuple[int, str]:
    _, err = p.communicate(timeout=TIMEOUT_S)
    return p.returncode, err


def results(out: Path, name: str) -> dict:
    return json.loads((out / f"{name}.json").read_text())


def on_the_bus(channel: str, n: int = 2) -> None:
    """Wait until the run's two nodes are members of ``channel``."""
    end = time.monotonic() + TIMEOUT_S
    while len(members.members(channel)) < n:
        assert time.monotonic() < end, "the run's nodes never joined the channel"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> dict:
    """The finals of a clean run (a channel of its own)."""
    out = tmp_path_factory.mktemp("clean")
    code, err = finished(hrg_run(out))
    assert code == 0, err
    return results(out, "summary")


def channel() -> str:
    return f"trust-{secrets.token_hex(4)}x"


def assert_untouched(out: Path, clean: dict) -> dict:
    summary = results(out, "summary")
    assert summary["final"] == clean["final"] and summary["controller_final"] == clean["controller_final"]
    assert summary["cycles"] == clean["cycles"]
    emulator = results(out, "emulator")
    assert emulator["error"] is None
    return emulator


def test_a_second_run_on_a_busy_channel_is_refused_and_the_first_untouched(tmp_path, clean):
    ch = channel()
    first = hrg_run(tmp_path / "first", "-c", ch)
    on_the_bus(ch)
    second = hrg_run(tmp_path / "second", "-c", ch)
    code, err = finished(second)
    assert code == 2
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith(f"hrg-run: error: localbus channel {ch} is in use")
    code, err = finished(first)
    assert code == 0, err
    assert_untouched(tmp_path / "first", clean)


@pytest.mark.parametrize("mode", ["slow", "hung"])
def test_a_slow_or_hung_member_stalls_no_one(tmp_path, clean, mode):
    """A member reading one frame per 0.9 s, or one that never reads, joins the run: the loop's finals are
    bit-identical, nobody is blamed for the member (no "controller silent"), its losses are counted."""
    ch = channel()
    run = hrg_run(tmp_path, "-c", ch)
    on_the_bus(ch)
    member = subprocess.Popen([sys.executable, str(MEMBER), mode, ch], stdout=subprocess.PIPE, text=True)
    try:
        assert member.stdout.readline().strip() == "ready"
        code, err = finished(run)
    finally:
        member.kill()
        member.wait()
    assert code == 0, err
    emulator = assert_untouched(tmp_path, clean)
    assert emulator["bus_stats"]["undelivered"] > 0  # the member missed frames, counted by the sender


def test_a_bad_member_name_and_a_nan_time_stamp_are_counted_and_the_run_completes(tmp_path, clean):
    """A socket bound as can_localbus/CHANNEL/\\xff with a hint to every bus, and a datagram stamped NaN to
    every member, while the emulator logs .blf: both counted, the run completes as if they were not there."""
    ch = channel()
    run = hrg_run(tmp_path, "-c", ch, "--log", "bus.blf")
    on_the_bus(ch)
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as odd:
        odd.bind(b"\0can_localbus/" + ch.encode() + b"/\xff")
        for name, _ in members.controls(ch):
            odd.sendto(wire.membership(wire.HELLO, "x"), members.control_address(ch, name))
        nan = struct.pack("!BBBBId", wire.FORMAT, wire.FD, 0, 0, 0x123, float("nan"))
        for name, _ in members.members(ch):
            if members.MEMBER_RE.fullmatch(name):
                odd.sendto(nan, members.data_address(ch, name))
        code, err = finished(run)
    assert code == 0, err
    emulator = assert_untouched(tmp_path, clean)
    assert emulator["bus_stats"]["invalid_datagrams"] == 1
    assert emulator["bus_stats"]["refused_members"] == 1
    assert (tmp_path / "bus.blf").stat().st_size > 0
