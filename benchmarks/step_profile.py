"""Where a step's time goes, by part of the model: XLA:CPU's own per-instruction trace.

``step_cost.py`` counts the instructions of a compiled step; this script times them. It runs
a compiled rollout under ``jax.profiler.trace``, in which XLA:CPU's thunk runtime records
every instruction (thunk) it executes, and attributes each one to the part of the package
its root operation comes from (the innermost ``regionreach_jax`` frame of the operation's
stack trace in the optimised HLO): the robot model (``robots.py``), the collision sum
(``collision.py``), the region terms (``regions.py``), the graph sums (``graph.py``), the
controller's own algebra (``controller.py``), the solver and its bookkeeping
(``solvers.py``, ``integrate.py``), and copies of the loop's carry (no source). A fusion
holds operations from several parts and counts for the part of its root.

Rows: ``rk4`` (the paper preset, one run) and ``block`` (``--members`` of them as one member
block, K_11 spread over [2.9, 3.1]); ``tsit5`` (``paper-stabilized`` at rtol 1e-6, one run);
``vjp`` and ``block-vjp`` (the vector field's vjp in the state and every float parameter, as
a reverse stage takes it, one run and one block; a ``custom_vjp``'s backward pass keeps no
source lines, so the tuner's own gradient program cannot be attributed). Times are per step
(per attempt for Tsit5, per vjp) of the loop. The trace's thunk times add up to more than the wall time the
profiler leaves (it costs about a microsecond per recorded thunk, and the runtime runs
independent thunks side by side on two cores), so the table gives each part's share of
the traced thunk time beside the untraced µs per step; read the shares, not the sums.

    python benchmarks/step_profile.py [--members 32] [--steps 300] [--top 8] [--json PATH]
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import pathlib
import re
import sys
import tempfile
import time

# The trace attributes time per operation only where a loop body runs operation by
# operation (a hoisted loop is one kernel and one trace event).
sys.path.insert(0, str(pathlib.Path(__file__).parent))
from timing import best_time, without_loop_hoisting, write_json  # noqa: E402

if __name__ == "__main__":  # as a script only: an importer (a test) keeps its own flags
    without_loop_hoisting()
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from regionreach_jax import integrate, sweeps  # noqa: E402

PARTS = {
    "robots.py": "robot model",
    "collision.py": "collision sum",
    "regions.py": "region terms",
    "graph.py": "graph sums",
    "neighbors.py": "collision sum",
    "controller.py": "controller algebra",
    "solvers.py": "solver, bookkeeping",
    "integrate.py": "solver, bookkeeping",
}
COPIES = "copies (the loop's carry)"
UNNAMED = "no source line"  # a transpose's operations carry none; small plumbing
CONTAINERS = {"while", "conditional", "call"}
ROWS = ("rk4", "block", "tsit5", "vjp", "block-vjp")


def source_parts(hlo_text: str) -> dict[str, tuple[str, str]]:
    """Each instruction of an optimised HLO module -> (part, innermost package source line)."""
    files, functions, locations, frames = {}, {}, {}, {}
    table = None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            table = line
            continue
        if table and not line.strip():
            table = None
            continue
        if table == "FileNames":
            key, name = line.split(" ", 1)
            files[key] = name.strip('"')
        elif table == "FunctionNames":
            key, name = line.split(" ", 1)
            functions[key] = name.strip('"')
        elif table == "FileLocations":
            key = line.split(" ", 1)[0]
            fields = dict(re.findall(r"(\w+)=(\d+)", line))
            locations[key] = (
                files.get(fields["file_name_id"], "?"),
                functions.get(fields["function_name_id"], "?"),
                fields["line"],
            )
        elif table == "StackFrames":
            key = line.split(" ", 1)[0]
            fields = dict(re.findall(r"(\w+)=(\d+)", line))
            frames[key] = (fields["file_location_id"], fields.get("parent_frame_id", "0"))

    def innermost(frame_id: str):
        seen = set()
        while frame_id in frames and frame_id not in seen:
            seen.add(frame_id)
            location, parent = frames[frame_id]
            path, function, line = locations.get(location, ("?", "?", "0"))
            name = pathlib.Path(path).name
            if "regionreach_jax" in path and name in PARTS:
                return PARTS[name], f"{name}:{line} {function}"
            frame_id = parent
        return None

    parts = {}
    for line in hlo_text.splitlines():
        match = re.match(r"^\s+(?:ROOT )?%([\w.\-]+) = (?:\S+|\([^)]*\)) ([\w\-]+)\(", line)
        if not match or match.group(2) in CONTAINERS:  # their thunks' times hold their bodies'
            continue
        frame = re.search(r"stack_frame_id=(\d+)", line)
        found = innermost(frame.group(1)) if frame else None
        if match.group(2) in ("copy", "copy-start", "copy-done"):
            found = (COPIES, "")
        parts[match.group(1)] = found or (UNNAMED, "")
    return parts


def traced_thunks(run, names) -> tuple[dict, dict, float]:
    """Run ``run`` once under the profiler: µs and calls of each instruction in ``names`` (the
    compiled module's, as :func:`source_parts` gives them), and the wall time."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            jax.block_until_ready(run())
        wall = time.perf_counter() - start
        trace = json.load(gzip.open(glob.glob(f"{folder}/**/perfetto_trace.json.gz", recursive=True)[0]))
    micros, calls = collections.Counter(), collections.Counter()
    for event in trace["traceEvents"] if isinstance(trace, dict) else trace:
        if event.get("ph") == "X" and event.get("name") in names:
            micros[event["name"]] += event.get("dur", 0.0)
            calls[event["name"]] += 1
    return micros, calls, wall


def profile(kind: str, members: int, run, steps: int, hlo_text: str, top: int) -> dict:
    """One row: untraced µs per step, each part's share of the traced thunk time, top thunks."""

    def blocking():
        jax.block_until_ready(run())

    blocking()
    untraced = best_time(blocking, 3)
    names = source_parts(hlo_text)
    micros, calls, _ = traced_thunks(run, names)
    total = sum(micros.values())
    by_part = collections.defaultdict(lambda: [0.0, 0])
    for name, value in micros.items():
        part = names[name][0]
        by_part[part][0] += value
        by_part[part][1] += calls[name]
    hottest = [
        dict(
            thunk=name,
            source=names[name][1],
            part=names[name][0],
            us_per_call=micros[name] / calls[name],
            share=micros[name] / total,
        )
        for name, _ in micros.most_common(top)
    ]
    return dict(
        kind=kind,
        members=members,
        steps=steps,
        untraced_us_per_step=untraced / steps * 1e6,
        thunks_per_step=sum(calls.values()) / steps,
        parts=[
            dict(part=part, thunks_per_step=count / steps, share=value / total)
            for part, (value, count) in sorted(by_part.items(), key=lambda kv: -kv[1][0])
        ],
        hottest=hottest,
    )


def rollout_row(kind, base, overrides, members, top, save=False):
    spec = sweeps.parse_sweep(
        {"base": base, "overrides": overrides, "axes": {"gains.K[0]": {"linspace": [2.9, 3.1, members]}}}
    )
    cfg = spec.base.config()
    params = sweeps.member_params(spec, range(members), jnp.float64) if members > 1 else spec.base.params()
    compiled = jax.jit(lambda p: integrate.rollout(cfg, p, save=save)[0]).lower(params).compile()
    carry = compiled(params)
    steps = int(jnp.max(carry.clock.attempts)) if cfg.adaptive else int(jnp.max(carry.monitors.steps_done))
    return profile(kind, members, lambda: compiled(params), steps, compiled.as_text(), top)


def _floats(tree):
    return [leaf for leaf in jax.tree.leaves(tree) if jnp.issubdtype(leaf.dtype, jnp.inexact)]


def field_vjp_row(members, steps, top):
    """The reverse stage's work: the vector field's vjp (in the state and every float
    parameter) at ``paper-stabilized``'s start, ``steps`` times in a loop."""
    axes = {"gains.K[0]": {"linspace": [2.9, 3.1, members]}}
    spec = sweeps.parse_sweep({"base": "paper-stabilized", "axes": axes})
    cfg = spec.base.config()
    params = sweeps.member_params(spec, range(members), jnp.float64) if members > 1 else spec.base.params()
    carry = integrate.init_carry(cfg, params)
    field = integrate._vector_field(cfg)
    args = (params, carry.neighbors)

    def reverse_stages(state):
        def body(_, loop):
            cotangent, totals = loop
            _, pullback = jax.vjp(lambda y, a: field(0.0, y, a)[0], state, args)
            state_bar, args_bar = pullback(cotangent)
            # Summed over the loop as a reverse pass sums its stages' parameter cotangents.
            totals = [total + leaf for total, leaf in zip(totals, _floats(args_bar))]
            return jax.tree.map(lambda leaf: 1e-3 * leaf, state_bar), totals

        return jax.lax.fori_loop(0, steps, body, (state, [jnp.zeros_like(leaf) for leaf in _floats(args)]))

    compiled = jax.jit(reverse_stages).lower(carry.state).compile()
    return profile("field vjp", members, lambda: compiled(carry.state), steps, compiled.as_text(), top)


def print_row(row: dict) -> None:
    print(
        f"\n{row['kind']}, members {row['members']}: {row['untraced_us_per_step']:.1f} µs per step "
        f"untraced, {row['thunks_per_step']:.0f} thunks per step"
    )
    print(f"  {'part':26s} {'thunks/step':>11s} {'share':>7s}")
    for part in row["parts"]:
        print(f"  {part['part']:26s} {part['thunks_per_step']:11.1f} {100 * part['share']:6.1f}%")
    print(f"  hottest thunks: {'µs/call':>8s} {'share':>6s}  source of the root op")
    for hot in row["hottest"]:
        name, share = hot["thunk"][:32], 100 * hot["share"]
        print(f"  {name:32s} {hot['us_per_call']:8.2f} {share:5.1f}%  {hot['source']}")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=32, help="members of the block row (default 32)")
    parser.add_argument("--steps", type=int, default=300, help="steps of dt per row (default 300)")
    parser.add_argument("--top", type=int, default=8, help="hottest thunks listed per row")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--json", type=pathlib.Path, help="write the rows as JSON here")
    args = parser.parse_args(argv)
    t_final = args.steps * 1e-3
    adaptive = {"t_final": t_final, "options.integrator": "tsit5", "options.rtol": 1e-6, "options.atol": 1e-9}
    makers = {
        "rk4": lambda: rollout_row("rk4", "paper", {"t_final": t_final}, 1, args.top),
        "block": lambda: rollout_row("rk4", "paper", {"t_final": t_final}, args.members, args.top),
        "tsit5": lambda: rollout_row("tsit5", "paper-stabilized", adaptive, 1, args.top),
        "vjp": lambda: field_vjp_row(1, args.steps, args.top),
        "block-vjp": lambda: field_vjp_row(args.members, args.steps, args.top),
    }
    rows = []
    for name in args.rows:
        rows.append(makers[name]())
        print_row(rows[-1])
    result = {"backend": jax.default_backend(), "steps": args.steps, "rows": rows}
    return write_json(args.json, result)


if __name__ == "__main__":
    main()
