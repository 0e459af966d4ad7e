"""XLA:CPU's option for compiling a whole time-stepping loop as one kernel, set on import.

XLA:CPU runs a loop body one operation (thunk) at a time, at a fixed cost of about 0.1 µs
each, so a step of a few hundred small operations costs 10-300x its arithmetic. Its
small-loop hoisting pass instead compiles a ``while`` loop into a single kernel when the
loop's bytes accessed per trip are under ``xla_cpu_small_while_loop_byte_threshold`` (1 KiB
by default) and the loop holds no scatter (hence the graph's gather-only sums,
:mod:`regionreach_jax.graph`) and no custom call. This package raises the threshold so
that its loops qualify (measured, float64: one RK4 step of the paper scenario 2.5-3x faster,
the B = 1024 ensemble 2.6x; ``benchmarks/step_cost.py``).

The option lives in ``XLA_FLAGS`` (``--xla_backend_extra_options``), read once, when JAX
starts its CPU backend: importing :mod:`regionreach_jax` before running any JAX computation
sets it. A threshold already in ``XLA_FLAGS`` is kept as it is (``...=0`` turns hoisting
off), and other backend options there are kept beside it. The option is process-wide: other
JAX code in the process gets it too (its effect there is the same kind: fewer, larger
kernels for small loops).
"""

from __future__ import annotations

import os
import warnings

THRESHOLD_OPTION = "xla_cpu_small_while_loop_byte_threshold"
LOOP_BYTE_THRESHOLD = 1_000_000_000
"""Bytes accessed per loop trip under which XLA:CPU compiles the loop as one kernel: far above
any loop here, so every loop qualifies (a B = 1024 ensemble block included, measured faster)."""

_EXTRA = "--xla_backend_extra_options="


def with_loop_hoisting(flags: str) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with :data:`THRESHOLD_OPTION` set, unless it is there."""
    if THRESHOLD_OPTION in flags:
        return flags
    option = f"{THRESHOLD_OPTION}={LOOP_BYTE_THRESHOLD}"
    words = flags.split()
    for index, word in enumerate(words):
        if word.startswith(_EXTRA):  # comma-separated key=value entries: add ours
            words[index] = f"{word},{option}" if word != _EXTRA else f"{word}{option}"
            return " ".join(words)
    return " ".join([*words, _EXTRA + option])


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a JAX without the module
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started and started())


def enable_loop_hoisting() -> None:
    """Set the option in ``os.environ["XLA_FLAGS"]``; warn if JAX's backend already started."""
    flags = os.environ.get("XLA_FLAGS", "")
    if THRESHOLD_OPTION in flags:
        return
    os.environ["XLA_FLAGS"] = with_loop_hoisting(flags)
    if _backend_started():
        warnings.warn(
            "regionreach_jax was imported after JAX started its backend, so XLA:CPU compiles its "
            "time-stepping loops operation by operation (about 2.5x slower on a CPU). Import "
            f"regionreach_jax first, or set XLA_FLAGS='{_EXTRA}{THRESHOLD_OPTION}={LOOP_BYTE_THRESHOLD}' "
            "before starting Python.",
            RuntimeWarning,
            stacklevel=2,
        )


enable_loop_hoisting()
