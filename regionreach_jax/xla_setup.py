"""XLA:CPU options set on import: a whole time-stepping loop compiled as one kernel, and the two
settings that keep such kernels fast (no library calls inside, wide vectors).

XLA:CPU runs a loop body one operation (thunk) at a time, at a fixed cost of about 0.1 µs
each, so a step of a few hundred small operations costs 10-300x its arithmetic. Its
small-loop hoisting pass instead compiles a ``while`` loop into a single kernel when the
loop's bytes accessed per trip are under ``xla_cpu_small_while_loop_byte_threshold`` (1 KiB
by default) and the loop holds no scatter (hence the graph's gather-only sums,
:mod:`regionreach_jax.graph`) and no custom call. This package raises the threshold so
that its loops qualify (measured, float64: one RK4 step of the paper scenario 2.5-3x faster,
the B = 1024 ensemble 2.6x; ``benchmarks/step_cost.py``).

A second option keeps XLA:CPU from handing reductions to YNNPACK (a library fusion, new in
jaxlib 0.10): such a fusion is a library call, and a loop holding one is not hoisted. The
adaptive pairs' stage sums (``Σ_j a_ij k_j``) of a block of 8 or more members were such
reductions, so the recheck's member blocks of 16 ran thunk by thunk (measured, float64, 32
members of ``sweeps/stabilized_random.toml`` under tsit5: 14.2 µs per member-attempt in
blocks of 16, 5.6 µs with the option). The flag is set only for the jaxlib versions in
:data:`YNN_JAXLIB`, since XLA aborts on a flag it does not know.

A third option lets LLVM use 512-bit vectors where the CPU has them (XLA:CPU asks for 256
by default): a member block's elementwise loops run along its 32 members, eight float64 to
a vector instead of four. The arithmetic is the same, bit for bit (tested); LLVM uses no
wider vector than the CPU has, so elsewhere the option is inert. Measured (float64, a 2-core
AMD EPYC with AVX-512, fresh-process pairs): the 1024-member RK4 ensemble 1.2-1.25x the
member-steps/s, a 32-member block's step 1.1x; one run's step unchanged (its arrays hold 8
robots).

The options live in ``XLA_FLAGS``, read once, when JAX starts its CPU backend: importing
:mod:`regionreach_jax` before running any JAX computation sets them. A threshold, a YNN
fusion list or a vector width already in ``XLA_FLAGS`` is kept as it is (``...=0`` turns
hoisting off), and other options there are kept beside them. The options are process-wide:
other JAX code in the process gets them too (their effect there is the same kind: fewer,
larger kernels for small loops, reductions compiled by XLA rather than YNNPACK, wider
vectors).
"""

from __future__ import annotations

import os
import warnings

THRESHOLD_OPTION = "xla_cpu_small_while_loop_byte_threshold"
LOOP_BYTE_THRESHOLD = 1_000_000_000
"""Bytes accessed per loop trip under which XLA:CPU compiles the loop as one kernel: far above
any loop here, so every loop qualifies (a B = 1024 ensemble block included, measured faster)."""

_EXTRA = "--xla_backend_extra_options="

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
YNN_VALUE = "-LIBRARY_FUSION_TYPE_REDUCE"
"""Reductions removed from XLA:CPU's YNNPACK fusions (the other fusion types kept)."""
YNN_JAXLIB = ((0, 10), (0, 11))
"""``[first, past)`` (major, minor) jaxlib versions known to have :data:`YNN_FLAG`."""


VECTOR_FLAG = "--xla_cpu_prefer_vector_width"
VECTOR_WIDTH = 512
"""Bits per vector LLVM may use in XLA:CPU's loops (XLA's default: 256)."""


def _with_flag(flags: str, flag: str, value) -> str:
    """``flags`` with ``flag=value`` appended, unless ``flags`` already sets ``flag``."""
    return flags if flag in flags else " ".join([*flags.split(), f"{flag}={value}"])


def with_wide_vectors(flags: str) -> str:
    """``flags`` with :data:`VECTOR_FLAG` set to :data:`VECTOR_WIDTH`, unless it is there."""
    return _with_flag(flags, VECTOR_FLAG, VECTOR_WIDTH)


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


def knows_ynn_flag(jaxlib_version: tuple[int, int] | None) -> bool:
    """Whether a jaxlib of this (major, minor) is known to have :data:`YNN_FLAG`."""
    first, past = YNN_JAXLIB
    return jaxlib_version is not None and first <= jaxlib_version < past


def with_reductions_outside_ynn(flags: str, jaxlib_version: tuple[int, int] | None) -> str:
    """``flags`` with :data:`YNN_FLAG` set to :data:`YNN_VALUE` where :func:`knows_ynn_flag`,
    unless ``flags`` already sets it."""
    return _with_flag(flags, YNN_FLAG, YNN_VALUE) if knows_ynn_flag(jaxlib_version) else flags


def jaxlib_version() -> tuple[int, int] | None:
    """The installed jaxlib's (major, minor), from its package metadata (no import)."""
    from importlib import metadata

    try:
        major, minor = metadata.version("jaxlib").split(".")[:2]
        return int(major), int(minor)
    except (metadata.PackageNotFoundError, ValueError):
        return None


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a JAX without the module
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started and started())


def enable_loop_hoisting() -> None:
    """Set the options in ``os.environ["XLA_FLAGS"]``; warn if JAX's backend already started."""
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = with_wide_vectors(with_reductions_outside_ynn(with_loop_hoisting(flags), jaxlib_version()))
    if wanted == flags:
        return
    os.environ["XLA_FLAGS"] = wanted
    if _backend_started() and THRESHOLD_OPTION not in flags:
        warnings.warn(
            "regionreach_jax was imported after JAX started its backend, so XLA:CPU compiles its "
            "time-stepping loops operation by operation (about 2.5x slower on a CPU). Import "
            f"regionreach_jax first, or set XLA_FLAGS='{_EXTRA}{THRESHOLD_OPTION}={LOOP_BYTE_THRESHOLD}' "
            "before starting Python.",
            RuntimeWarning,
            stacklevel=2,
        )


enable_loop_hoisting()
