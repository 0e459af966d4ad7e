"""Timing shared by the benchmarks."""

from __future__ import annotations

import time


def best_time(run, repeats: int) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``run()`` (which must block until its
    result is ready): this shared machine's timings scatter by about 20%."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best
