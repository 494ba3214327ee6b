"""The emulator's stopwatch (emulator/hrg_emulator/stopwatch.py): its memory does not grow with the run (issue 20:
it keeps a window of cycles and a histogram; before, it took 16 bytes per cycle, 160 GB for the longest run the
keys allow, 1e5 s at 40 kHz, and 3.2 GB at 2 kHz); its distribution is the exact one's; unanswered and unsent
cycles are NaN."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hrg_emulator.stopwatch import ANSWER_WINDOW, MONOTONIC, Stopwatch, distribution_us

from memory_support import MB, peak


class Frame:
    timestamp = 0.0


def test_stopwatch_of_the_longest_run_is_small():
    assert peak(lambda: Stopwatch(10 ** 10, MONOTONIC, 1e-5, per_cycle=True)) < 4 * MB


def _drive(cycles: int, per_cycle: bool) -> Stopwatch:
    sw = Stopwatch(cycles, MONOTONIC, 1e-3, per_cycle=per_cycle)
    for k in range(cycles):
        sw.on_sent(k, Frame, 0.0)
        if k % 7:                       # every 7th cycle unanswered
            sw.on_answer(k, 0.0)
    return sw


@pytest.mark.parametrize("per_cycle", [False, True], ids=["lockstep", "realtime"])
def test_stopwatch_memory_does_not_grow_with_the_run(per_cycle):
    small = peak(lambda: _drive(ANSWER_WINDOW * 2, per_cycle))
    large = peak(lambda: _drive(ANSWER_WINDOW * 5, per_cycle))
    assert large < 4 * MB and large < 1.2 * small, (small, large)


def test_stopwatch_distribution_matches_the_exact_one():
    rng = np.random.default_rng(1)
    lat = rng.lognormal(math.log(80e-6), 0.8, 50_000)
    sw = Stopwatch(len(lat), MONOTONIC, 500e-6, per_cycle=True)
    sw.kernel = True   # the answer's time stamp is taken as given: exact latencies
    for k, x in enumerate(lat):
        f = Frame()
        f.timestamp = 1000.0 + k
        sw.on_sent(k, f, 0.0)
        sw.on_answer(k, 1000.0 + k + x)
    got, exact = sw.summary(), distribution_us(lat)
    for key, value in exact.items():
        assert got[key] == pytest.approx(value, rel=1e-3), key
    assert got["over_one_cycle"] == int((lat > 500e-6).sum())
    per = sw.latency_us()
    assert per.shape == (len(lat),) and np.allclose(per, lat * 1e6, rtol=1e-6, atol=1e-4)


def test_unanswered_and_unsent_cycles_are_nan():
    sw = Stopwatch(10, MONOTONIC, 1e-3, per_cycle=True)
    for k in range(10):
        if k != 3:
            sw.on_sent(k, Frame, float(k))
        if k not in (3, 5):
            sw.on_answer(k, 0.0)
    per = sw.latency_us()
    assert np.isnan(per[[3, 5]]).all() and np.isfinite(np.delete(per, [3, 5])).all()
    assert sw.summary()["sent"] == 9 and sw.summary()["answered"] == 8
