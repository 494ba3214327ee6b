"""What the memory tests share (tests/test_stopwatch.py, tests/test_trace.py): the peak of Python's allocations."""

import tracemalloc


MB = 1 << 20


def peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
