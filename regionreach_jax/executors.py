"""Where a planned sweep's chunks run: this process (sharing the folder with others
through claims), any ``concurrent.futures`` executor whose workers are fresh processes (Dask,
see :mod:`dask_cluster`), or one share of a Slurm job array."""

from __future__ import annotations

import concurrent.futures
import os
import time
from collections.abc import Callable

from .chunks import Claims, Plan, chunk_path


def run_here(run_chunk: Callable[[int], dict], p: Plan, chunk_ids, *, claims: bool, max_chunks, bar) -> int:
    """Run ``chunk_ids`` in this process (``run_chunk(c)`` returns the chunk's record, with
    ``written``); with ``claims``, chunks another live process has claimed are left to it,
    and waited for at the end (or taken over if it dies). Returns how many chunks this
    process wrote."""
    claimer = Claims(p.out) if claims else None
    todo, written = list(chunk_ids), 0
    try:
        while todo:
            waiting = []
            for c in todo:
                if chunk_path(p.out, c).exists():
                    bar.update(len(p.members(c)))
                    continue
                if max_chunks is not None and written >= max_chunks:
                    return written
                if claimer is not None and not claimer.try_claim(c):
                    waiting.append(c)
                    continue
                try:
                    written += run_chunk(c)["written"]
                finally:
                    if claimer is not None:
                        claimer.release(c)
                bar.update(len(p.members(c)))
            todo = waiting
            if todo:
                time.sleep(0.2)
    finally:
        if claimer is not None:
            claimer.close()
    return written


def run_on(executor, task: Callable, arguments: dict[int, tuple], p: Plan, bar) -> dict[int, str]:
    """Submit ``task(*arguments[c])`` for every chunk ``c`` to ``executor``; returns the
    failures (chunk id -> error).

    A worker that dies takes every chunk it held with it, so a poison chunk can fail a
    healthy one that happened to wait on the same worker: chunks lost that way are rerun one
    at a time, where a death names only the chunk that caused it. A chunk whose record is on
    disk is done, whatever its future says (its worker died after writing it)."""
    futures = {executor.submit(task, *args): c for c, args in arguments.items()}
    errors = {}
    for future in concurrent.futures.as_completed(futures):
        c = futures[future]
        try:
            future.result()
        except Exception as err:  # a worker's error or its death: the other chunks go on
            errors[c] = err
        bar.update(len(p.members(c)))
    lost = [c for c, err in sorted(errors.items()) if type(err).__name__ in WORKER_DEATHS]
    if len(lost) > 1:  # a single lost chunk is the one that killed its workers
        for c in (c for c in lost if not chunk_path(p.out, c).exists()):
            try:
                executor.submit(task, *arguments[c]).result()
                del errors[c]
            except Exception as err:  # noqa: BLE001 - this chunk's own failure now
                errors[c] = err
    failed = (c for c in errors if not chunk_path(p.out, c).exists())
    return {c: f"{type(errors[c]).__name__}: {errors[c]}" for c in failed}


WORKER_DEATHS = ("KilledWorker",)
"""Errors an executor raises for a chunk whose worker died (Dask's name), not for an error of
the chunk itself."""


SLURM_VARIABLES = ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_COUNT")


def slurm_process(environ=None) -> tuple[int, int]:
    """``(index, count)`` of this Slurm job array task (``--process slurm``), from the array's
    task id, minimum id, step and count; an error outside a job array."""
    environ = os.environ if environ is None else environ
    missing = [name for name in SLURM_VARIABLES if not environ.get(name)]
    if missing:
        raise ValueError(
            f"--process slurm: {', '.join(missing)} not set: run it as a task of a Slurm job array "
            "(sbatch --array=0-K ...), or give --process INDEX COUNT"
        )
    task, low, count = (int(environ[name]) for name in SLURM_VARIABLES)
    step = int(environ.get("SLURM_ARRAY_TASK_STEP") or 1)
    return (task - low) // step, count


__all__ = ["run_here", "run_on", "slurm_process", "WORKER_DEATHS", "SLURM_VARIABLES"]
