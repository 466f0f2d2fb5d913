"""The one timing rule of every benchmark: a warm-up call, then the median of ``repeats`` calls."""

from __future__ import annotations

import statistics
import time


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (imports, allocator, thread pools)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)
