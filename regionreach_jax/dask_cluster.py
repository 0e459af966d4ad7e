"""Dask as a sweep's distributed engine (``regionreach sweep FILE --out DIR --dask ...``).

Members are independent, so a sweep needs a task scheduler, not collectives: each chunk is
one task (:func:`regionreach_jax.sweeps.chunk_task`), the scheduler hands chunks to whichever
worker is free (no stragglers), reruns a chunk whose worker died, and a chunk that keeps
killing its workers fails alone. ``jax.distributed`` is the wrong tool here: when one of
its processes dies, by design the others abort.

Needs the ``dask`` extra (``pip install -e '.[dask]'``); nothing else in the package
imports dask. ``docs/sweeps.md`` ("Dask on a cluster") shows a Slurm cluster through dask-jobqueue.
"""

from __future__ import annotations

import contextlib
import logging
import os

from . import compile_cache

CONNECT_TIMEOUT_S = 10.0


def parse_target(text: str) -> tuple[str, int | str]:
    """``"local:N"`` -> ``("local", N)``; a scheduler address (``tcp://HOST:PORT``, or any
    ``SCHEME://``) -> ``("address", text)``."""
    if text.startswith("local:"):
        count = text.removeprefix("local:")
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"--dask {text}: local:N needs N >= 1 worker processes")
        return "local", int(count)
    if "://" not in text:
        raise ValueError(f"--dask {text}: expected local:N or a scheduler address such as tcp://HOST:8786")
    return "address", text


def worker_environment(devices_per_worker: int, cache=None) -> dict[str, str]:
    """What a worker process needs before JAX starts: its host-device count in ``XLA_FLAGS``
    (the caller's other XLA flags kept) and the compile cache's root (empty: disabled)."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f]
    flags.append(f"--xla_force_host_platform_device_count={devices_per_worker}")
    root = compile_cache.cache_root(cache)
    return {"XLA_FLAGS": " ".join(flags), compile_cache.ENV_VAR: "" if root is None else str(root)}


def _import_distributed():
    try:
        import dask
        import distributed
    except ImportError as err:
        raise ValueError(
            f"--dask needs dask's distributed scheduler ({err.name} is not installed): "
            "pip install -e '.[dask]'"
        ) from None
    return dask, distributed


def local_cluster(workers: int, *, devices_per_worker: int | None = None, cache=None, **options):
    """A ``distributed.LocalCluster`` of ``workers`` processes, one thread each, the host's
    cores split among them as host devices (``devices_per_worker``, default cores // workers).

    The environment reaches each worker before it starts (the nanny's pre-spawn environment
    and its ``env``, which wins over variables the caller already set), so JAX in the worker
    sees its device count and compile cache. ``options`` go to ``LocalCluster``.
    """
    dask, distributed = _import_distributed()
    if workers < 1:
        raise ValueError(f"workers: need >= 1, got {workers}")
    per_worker = devices_per_worker or max(1, (os.cpu_count() or 1) // workers)
    env = worker_environment(per_worker, cache)
    spawn_env = {**dask.config.get("distributed.nanny.pre-spawn-environ"), **env}
    options = {"dashboard_address": None, "silence_logs": logging.ERROR, **options}
    # A worker holds only the chunk it runs (the default, 1.1, queues a second one there),
    # so a worker's death takes no waiting chunk with it.
    config = {
        "distributed.nanny.pre-spawn-environ": spawn_env,
        "distributed.scheduler.worker-saturation": 1.0,
    }
    with dask.config.set(config):
        return distributed.LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, env=env, **options
        )


@contextlib.contextmanager
def client(target: str, *, cache=None, timeout: float = CONNECT_TIMEOUT_S, **options):
    """A ``distributed.Client`` for ``--dask`` ``target`` (see :func:`parse_target`): a
    local cluster started and closed with the block, or a running scheduler (an error naming
    the address if none answers within ``timeout`` seconds)."""
    kind, value = parse_target(target)
    _, distributed = _import_distributed()
    if kind == "local":
        with local_cluster(value, cache=cache, **options) as cluster, distributed.Client(cluster) as c:
            yield c
        return
    try:
        connection = distributed.Client(value, timeout=timeout)
    except (OSError, TimeoutError) as err:
        raise ValueError(f"--dask {value}: no Dask scheduler answered within {timeout:g} s ({err})") from None
    with connection as c:
        yield c


__all__ = ["parse_target", "worker_environment", "local_cluster", "client", "CONNECT_TIMEOUT_S"]
