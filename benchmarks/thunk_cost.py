"""What one operation of a compiled loop body costs on XLA:CPU, below and above the 512-byte
buffers at which its runtime stops running a body as a plain sequence.

XLA:CPU executes a loop body one thunk (mostly one fusion) at a time. A body whose buffers
are all at most 512 bytes, or that has at most 8 thunks, runs as a plain sequence on the
calling thread; any other body runs as a dependency graph that can hand ready thunks to the
intra-op thread pool (a constant of ``xla::cpu::ThunkExecutor``, not a flag). The step of
one 8-robot run sits below the threshold (its largest leaf, ``theta_hat``, is 320 bytes),
an ensemble block or a gradient above it. Each row times a ``fori_loop`` of 2,000
iterations whose body holds ``--ops`` operations on float64 arrays of one size:

* ``independent``: ``--ops`` arrays, each updated elementwise (one fusion each, none
  depending on another: the graph executor may run two at once on two cores);
* ``chain``: one array through ``--ops`` dependent reduce-then-update pairs (each pair is
  two fusions that cannot merge: the shape of a vector field's dependent operations).

Rounds interleave the sizes; the table gives the loop body's instructions and the median
and min time per instruction (µs).

A second table (``--copies``) asks what a body's size does to each instruction's cost:
``paper-stabilized``'s vector field (forward, and its vjp in the state and every float
parameter, as a reverse stage computes it) evaluated ``k`` times per iteration, each on
the last one's output, either ``written out`` (``k`` copies of the field's code in one
body, as unrolled stages are) or ``looped`` (one copy in an inner loop of ``k`` trips, as
the stage loop is). It gives µs per evaluation and ns per executed instruction.

    python benchmarks/thunk_cost.py [--sizes 8 64 65 128 512 4096] [--ops 50] [--copies 1 2 4 8]
        [--rounds 7] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

# This benchmark measures the runtime that executes a loop body operation by operation.
sys.path.insert(0, str(pathlib.Path(__file__).parent))
from timing import without_loop_hoisting  # noqa: E402

if __name__ == "__main__":  # as a script only: an importer (a test) keeps its own flags
    without_loop_hoisting()
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
from step_cost import loop_body_counts  # noqa: E402

ITERATIONS = 2_000
THRESHOLD_BYTES = 512


def loop(kind: str, size: int, ops: int):
    """``(compiled, args, instructions per iteration)`` for one row (counted in the optimised
    HLO of the loop body, as ``step_cost.py`` counts a step's)."""

    def independent(_, xs):
        return [x * 1.0001 + j for j, x in enumerate(xs)]

    def chain(_, x):
        for j in range(ops):
            x = x * 0.9999 + jnp.sum(x) * 1e-9 + j * 1e-12  # a reduce, then an update using it
        return x

    if kind == "independent":
        args, body = [jnp.full(size, float(k)) for k in range(ops)], independent
    else:
        args, body = jnp.ones(size), chain
    compiled = jax.jit(lambda a: jax.lax.fori_loop(0, ITERATIONS, body, a)).lower(args).compile()
    return compiled, args, loop_body_counts(compiled.as_text())["instructions"]


def field_loop(mode: str, layout: str, copies: int):
    """``(compiled, args, instructions per iteration)``: ``paper-stabilized``'s field
    (``mode`` ``"forward"`` or ``"vjp"``) ``copies`` times per iteration, ``layout``
    ``"written out"`` or ``"looped"``."""
    import numpy as np

    import regionreach_jax as rr
    from regionreach_jax import integrate, solvers

    scenario = rr.preset("paper-stabilized")
    cfg, params = scenario.config(), scenario.params(np.float64)
    field = integrate._vector_field(cfg)
    leaves, rebuild, _ = solvers._differentiable((params, None))
    state = integrate.init_carry(cfg, params).state
    accumulate = jax.tree.map(jnp.zeros_like, leaves)

    def one(t, loop):
        y, total = loop
        if mode == "forward":
            rate, _ = field(t, y, rebuild(leaves))
            return jax.tree.map(lambda a, b: a + 1e-3 * b, y, rate), total
        (rate, aux), pull = jax.vjp(lambda yy, ll: field(t, yy, rebuild(ll)), y, leaves)
        y_bar, leaves_bar = pull((jax.tree.map(lambda a: 1e-9 * a, y), jax.tree.map(jnp.zeros_like, aux)))
        return jax.tree.map(lambda a, b: a + 1e-3 * b, y, y_bar), jax.tree.map(jnp.add, total, leaves_bar)

    def body(i, loop):
        t = i * 1e-3
        if layout == "looped":
            return jax.lax.fori_loop(0, copies, lambda j, c: one(t + j * 1e-4, c), loop)
        for j in range(copies):
            loop = one(t + j * 1e-4, loop)
        return loop

    args = (state, accumulate)
    compiled = jax.jit(lambda a: jax.lax.fori_loop(0, ITERATIONS, body, a)).lower(args).compile()
    return compiled, args, loop_body_counts(compiled.as_text())["instructions"]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 64, 65, 128, 512, 4096])
    parser.add_argument("--ops", type=int, default=50)
    parser.add_argument("--copies", type=int, nargs="*", default=[1, 2, 4, 8])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--json")
    args = parser.parse_args(argv)

    cases = {}
    for kind in ("independent", "chain"):
        for size in args.sizes:
            compiled, inputs, count = loop(kind, size, args.ops)
            jax.block_until_ready(compiled(inputs))
            cases[kind, size] = (compiled, inputs, count, [])
    fields = {}
    for mode in ("forward", "vjp"):
        for copies in args.copies:
            for layout in ("written out", "looped"):
                compiled, inputs, count = field_loop(mode, layout, copies)
                jax.block_until_ready(compiled(inputs))
                fields[mode, copies, layout] = (compiled, inputs, count, [])
    for _ in range(args.rounds):
        for compiled, inputs, count, times in cases.values():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(inputs))
            times.append((time.perf_counter() - t0) / ITERATIONS / count * 1e6)
        for compiled, inputs, _, times in fields.values():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(inputs))
            times.append((time.perf_counter() - t0) / ITERATIONS * 1e6)

    rows = []
    header = f"{'pattern':<13}{'floats':>8}{'bytes':>8}{'executor':>10}{'instr':>7}"
    print(header + f"{'µs/instr median':>17}{'min':>8}")
    for (kind, size), (_, _, count, times) in cases.items():
        executor = "sequence" if size * 8 <= THRESHOLD_BYTES else "graph"
        row = {
            "pattern": kind,
            "floats": size,
            "bytes": size * 8,
            "executor": executor,
            "instructions": count,
            "us_per_instruction": statistics.median(times),
            "us_per_instruction_min": min(times),
            "us_per_instruction_max": max(times),
        }
        rows.append(row)
        median, least = row["us_per_instruction"], row["us_per_instruction_min"]
        print(f"{kind:<13}{size:>8}{size * 8:>8}{executor:>10}{count:>7}{median:>17.3f}{least:>8.3f}")
    field_rows = []
    if fields:
        head = f"{'field':<9}{'copies':>7}{'layout':>13}{'instr':>7}"
        print(f"\n{head}{'µs/eval median':>16}{'min':>8}{'ns/instr':>10}")
    for (mode, copies, layout), (_, _, count, times) in fields.items():
        median = statistics.median(times)
        row = {
            "field": mode,
            "copies": copies,
            "layout": layout,
            "instructions": count,
            "us_per_evaluation": median / copies,
            "us_per_evaluation_min": min(times) / copies,
            "ns_per_instruction": median / count * 1e3,
        }
        field_rows.append(row)
        print(
            f"{mode:<9}{copies:>7}{layout:>13}{count:>7}{row['us_per_evaluation']:>16.2f}"
            f"{row['us_per_evaluation_min']:>8.2f}{row['ns_per_instruction']:>10.0f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"rounds": args.rounds, "iterations": ITERATIONS, "rows": rows, "field_rows": field_rows},
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
