"""Wall-clock timing shared by the benchmarks and the built-in ensemble's model card."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

from sotif.errors import InputError


def call_times_ms(fn: Callable[[], object], repeats: int) -> list[float]:
    """Wall time of each of ``repeats`` calls of ``fn()`` in milliseconds, after one warm-up call
    (imports, allocator)."""
    if repeats < 1:
        raise InputError(f"repeats must be at least 1, got {repeats}")
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def median_call_ms(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` in milliseconds (:func:`call_times_ms`)."""
    return statistics.median(call_times_ms(fn, repeats))
