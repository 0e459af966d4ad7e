"""Timing shared by the benchmarks."""

from __future__ import annotations

import json
import os
import pathlib
import time


def without_loop_hoisting() -> None:
    """Keep XLA:CPU from compiling a loop as one kernel (``regionreach_jax.xla_setup`` asks for
    it), for a benchmark of the runtime that executes a loop body operation by operation.
    Call it before JAX starts, from a script's ``__main__`` only: ``XLA_FLAGS`` is inherited
    by every process started afterwards (a test importing the benchmark once turned the
    hoisting off in the sweeps and Dask workers it started, and their tables differed)."""
    option = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {option}".strip()


def best_time(run, repeats: int) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``run()`` (which must block until its
    result is ready): this shared machine's timings scatter by about 20%."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best


def paired_times(first, second, rounds: int) -> tuple[list[float], list[float]]:
    """Seconds of ``rounds`` calls of ``first()`` and of ``second()``, made in pairs back to
    back (both must block until their results are ready). This VM's speed moves in phases of
    seconds, by up to 2x, so a ratio of two best times taken minutes apart can move by more
    than the effect; the ratio within one pair of calls does not."""
    first_times, second_times = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        first()
        t1 = time.perf_counter()
        second()
        first_times.append(t1 - t0)
        second_times.append(time.perf_counter() - t1)
    return first_times, second_times


def write_json(path: pathlib.Path | None, figures: dict) -> dict:
    """Write a benchmark's figures to ``path`` (if given; folders created) and return them."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(figures, indent=2) + "\n")
    return figures
