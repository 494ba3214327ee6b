"""Traces (hrg_node.trace): spooled to disk, their memory does not grow with the run (issue 20; before, a row took
~300 bytes)."""

from hrg_node.trace import Trace

from memory_support import MB, peak


def test_trace_memory_does_not_grow_with_the_run():
    def record(n):
        tr = Trace(tuple("abcdefghijk"), 2000.0, 2000.0)
        for i in range(n):
            tr.record(*(float(i),) * 11)
        return tr
    small, large = peak(lambda: record(50_000)), peak(lambda: record(500_000))
    assert large < 4 * MB and large < 1.2 * small, (small, large)
    arrays = record(200_000).arrays()
    assert len(arrays["a"]) == 200_000 and arrays["k"][-1] == 199_999.0 and arrays["c"][12345] == 12345.0
