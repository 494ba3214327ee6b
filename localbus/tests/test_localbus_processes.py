"""localbus between processes: many members at once, one killed with SIGKILL, one joining late, a burst of
100 000 frames with none lost.  Every member is a process of its own (``member.py``)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from can_localbus import members
from localbus_fixtures import localbuses  # noqa: F401 (fixture)
from member import DATA_ID, GO_ID, seq_frame

MEMBER = Path(__file__).with_name("member.py")
TIMEOUT_S = 120


def start(*args: object) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, str(MEMBER), *map(str, args)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    return p


def report(p: subprocess.Popen) -> dict:
    out, _ = p.communicate(timeout=TIMEOUT_S)
    assert p.returncode == 0
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture
def procs():
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_many_members_each_hear_every_other_in_order(localbuses, procs):
    n, count = 8, 500
    go = localbuses(receive=False)  # sends only: no member the chorus must send to
    procs += [start("chorus", localbuses.channel, i, n, count) for i in range(n)]
    go.send(can.Message(arbitration_id=GO_ID, is_extended_id=False))
    for i, p in enumerate(procs):
        r = report(p)
        assert r["in_order_complete"], r
        assert r["undelivered"] == 0


def test_a_member_killed_with_sigkill_is_dropped_and_the_others_lose_nothing(localbuses, procs):
    tx = localbuses()
    listener = start("listen", localbuses.channel, 2000)
    victim = start("idle", localbuses.channel)
    procs += [listener, victim]
    for k in range(1000):
        tx.send(seq_frame(DATA_ID, k))
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    for k in range(1000, 2000):
        tx.send(seq_frame(DATA_ID, k))
    assert report(listener) == {"first": 0, "n": 2000, "consecutive": True}
    assert len(tx.peers) == 1 and tx.undelivered == 0  # the dead one dropped (ECONNREFUSED), the listener kept


def test_a_member_joining_late_gets_every_frame_sent_after_it_joined(localbuses, procs):
    """The guarantee: a frame sent after a member's constructor returned reaches it (here: after its
    "ready" line was read), and from its first frame on it misses none."""
    tx = localbuses()
    sent = [0]
    stop = threading.Event()

    def sender():
        while not stop.is_set():
            tx.send(seq_frame(DATA_ID, sent[0]))
            sent[0] += 1

    t = threading.Thread(target=sender)
    t.start()
    try:
        time.sleep(0.05)
        late = start("listen", localbuses.channel, 3000)
        procs.append(late)
        seen_at_join = sent[0]
        r = report(late)
    finally:
        stop.set()
        t.join()
    assert r["n"] == 3000 and r["consecutive"], r
    assert r["first"] <= seen_at_join, r
    assert tx.undelivered == 0


def test_a_burst_of_100000_frames_none_lost(localbuses, procs):
    count = 100_000
    go = localbuses(receive=False)
    listener = start("listen", localbuses.channel, count)
    sender = start("burst", localbuses.channel, count)
    procs += [listener, sender]
    go.send(can.Message(arbitration_id=GO_ID, is_extended_id=False))
    assert report(sender) == {"sent": count, "undelivered": 0}
    assert report(listener) == {"first": 0, "n": count, "consecutive": True}


def test_members_are_found_in_the_kernel_and_leave_no_trace(localbuses, procs):
    a = localbuses()
    p = start("idle", localbuses.channel)
    procs.append(p)
    assert len(members.members(localbuses.channel)) == 2
    assert {"interface": "localbus", "channel": localbuses.channel} in can.detect_available_configs("localbus")
    p.send_signal(signal.SIGKILL)
    p.wait()
    a.shutdown()
    assert members.members(localbuses.channel) == []


INTRUDER = Path(__file__).with_name("intruder.py")
SYSTEM_PYTHON = "/usr/bin/python3"


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv") or not os.path.exists(SYSTEM_PYTHON),
                    reason="needs root, setpriv and the system's Python to run a process as user nobody")
@pytest.mark.parametrize("group", [None, "nogroup"])
def test_another_users_member_is_refused_and_counted(localbuses, procs, group):
    """Issue #20: user nobody, the system's Python, no python-can, joins a root run's channel.  Refused: no
    frame goes to it, its frame is not read, both counted.  Admitted with group= naming its group."""
    tx, rx = localbuses(group=group), localbuses(group=group)
    intruder = subprocess.Popen(["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", SYSTEM_PYTHON,
                                 "-I", "-c", INTRUDER.read_text(), localbuses.channel, rx.member],
                                stdout=subprocess.PIPE, text=True)
    procs.append(intruder)
    assert intruder.stdout.readline().strip() == "ready"
    for k in range(5):
        tx.send(seq_frame(DATA_ID, k))
    got = [rx.recv(1.0) for _ in range(5 if group is None else 6)]
    heard = int(intruder.communicate(timeout=TIMEOUT_S)[0].strip())
    ids = [m.arbitration_id for m in got]
    if group is None:
        assert ids == [DATA_ID] * 5 and rx.recv(0.05) is None
        assert heard == 0
        assert list(tx.refused.values()) == [65534] and tx.stats["refused_members"] == 1
        assert rx.stats["refused_datagrams"] == 1  # the intruder's frame
        assert tx.stats["refused_datagrams"] == 1  # its HELLO hint
    else:
        assert sorted(ids) == [DATA_ID] * 5 + [0x666]
        assert heard == 5 and tx.stats["refused_members"] == 0
