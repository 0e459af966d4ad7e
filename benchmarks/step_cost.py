"""The cost of one time step: instructions in the compiled loop body, time per step, and the
floor the arithmetic sets, for this checkout and (``--baseline DIR``) another, side by side.

On XLA:CPU a compiled loop body runs one instruction (mostly fusions) at a time at a fixed
cost each, so a small step costs what its instruction count does, not its flops, unless
XLA hoists the whole loop into one kernel (this package's loops, since
``regionreach_jax.xla_setup``; the baseline's, not). Rows:

* ``rk4`` (members 1): the paper preset over 1 s (1,000 RK4 steps, all before its escape),
  ``integrate.rollout`` without saving rows; µs per accepted step.
* ``tsit5`` (members 1): ``paper-stabilized`` with Tsit5 at rtol 1e-6 over 2 s, saving every
  0.01 s; µs per attempt.
* ``rk4`` (members B): the ensemble engine (``ensemble.run_members``) on B members of the paper
  preset (K_11 spread over [2.9, 3.1]) over 0.9 s; member-steps per second of the call.
  Instructions: the loop body of one member block (``ensemble.MEMBER_BLOCK`` members).
* ``sweep_call`` (members B): the same B members through a whole in-process
  ``sweep.sweep()`` (parsing, member set-up, chunks written to a temporary folder).

Instructions are counted in the optimised HLO of the largest while-loop body (the attempt),
split into fusions, copies, custom calls and others (parameters, tuple plumbing and
constants left out). The floor is XLA's cost analysis of one attempt (flops) over the peak
of a dense float64 matmul measured in the same process, per robot.

Each repeat runs every checkout in a fresh process, one after the other (interleaved), and
the table gives the median and the spread (min-max) over repeats. The processes get one host
device per core (``--devices K``: K; 1 is a plain Python process, the API's default, where
this package steps member blocks in a lane per core, ``ensemble.dispatch_lanes``).

    python benchmarks/step_cost.py [--members 1024] [--repeats 3] [--baseline DIR] [--devices K] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

HLO_PLUMBING = {"get-tuple-element", "parameter", "tuple", "constant", "bitcast"}


# Loops this short inside a step are the solver's stage loop (RK4: 4, Tsit5/DOPRI5: 6 stages);
# their bodies run that many times per step, so they count that many times.
INNER_TRIPS = 8
KNOWN_TRIPS = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')


def stage_trips(hlo_text: str) -> int:
    """Trips of the stage loop in an optimised HLO module (1: no stage loop, stages written out)."""
    return max([n for n in map(int, KNOWN_TRIPS.findall(hlo_text)) if n <= INNER_TRIPS], default=1)


def loop_body_counts(hlo_text: str) -> dict:
    """Instructions one iteration of the step loop executes, by kind, from an optimised HLO
    module: the while body with the most, counting a nested loop of at most
    :data:`INNER_TRIPS` known trips (the stage loop) once per trip. Conditional branches
    (the rare bookkeeping) are not counted; a ``call`` counts as what it calls."""
    computations, name = {}, None
    for line in hlo_text.splitlines():
        header = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if header and not line.startswith(" "):
            name = header.group(1)
            computations[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None and " = " in line:
            computations[name].append(line)

    def executed(body: str) -> list[str]:
        ops = []
        for line in computations[body]:
            op = re.search(r"= (?:\S+|\([^)]*\)) ([\w\-]+)\(", line)
            if not op or op.group(1) in HLO_PLUMBING:
                continue
            called = re.search(r"to_apply=%?([\w.\-]+)", line)
            if op.group(1) == "call" and called:  # XLA:CPU wraps some loops in a call
                ops += executed(called.group(1))
                continue
            ops.append(op.group(1))
            inner = re.search(r"body=%?([\w.\-]+)", line)
            trips = KNOWN_TRIPS.search(line)
            if op.group(1) == "while" and inner and trips and int(trips.group(1)) <= INNER_TRIPS:
                ops += executed(inner.group(1)) * int(trips.group(1))
        return ops

    bodies = {m.group(1) for m in re.finditer(r"body=%?([\w.\-]+)", hlo_text)}
    best = max((executed(body) for body in bodies & set(computations)), key=len, default=[])
    counts = {
        "instructions": len(best),
        "fusions": best.count("fusion"),
        "copies": best.count("copy"),
        "custom_calls": best.count("custom-call"),
    }
    counts["others"] = counts["instructions"] - counts["fusions"] - counts["copies"] - counts["custom_calls"]
    return counts


WORKER = r"""
import json, os, sys, tempfile, time
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import regionreach_jax as rr
from regionreach_jax import integrate
try:  # a checkout from before the split (the baseline) kept the engine in its module sweep
    from regionreach_jax import ensemble, sweeps as sweep
except ImportError:
    from regionreach_jax import sweep
    ensemble = sweep
sys.path.insert(0, sys.argv[2])
from step_cost import loop_body_counts, stage_trips

members = int(sys.argv[1])
rows = []


def timed(fn, repeats=5):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter(); fn(); times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def peak_flops():
    a = jnp.ones((768, 768)); f = jax.jit(lambda a: a @ a).lower(a).compile()
    seconds = timed(lambda: f(a).block_until_ready(), 9)
    return 2 * 768**3 / seconds


def flops(compiled):
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", float("nan")))


def attempt_flops(cfg, params):
    # XLA's cost analysis counts a loop body once: where the stages run as a loop, the other
    # stages' vector-field evaluations are added.
    carry = integrate.init_carry(cfg, params)
    compiled = jax.jit(integrate.make_attempt(cfg)).lower(params, carry).compile()
    stages = stage_trips(compiled.as_text())
    field = integrate._vector_field(cfg)
    field_fn = jax.jit(lambda y: field(0.0, y, (params, carry.neighbors)))
    field_cost = flops(field_fn.lower(carry.state).compile())
    return flops(compiled) + (stages - 1) * field_cost


peak = peak_flops()


def single(kind, scenario):
    cfg, params = scenario.config(), scenario.params()
    run = jax.jit(lambda p: integrate.rollout(cfg, p, save=False)[0])
    compiled = run.lower(params).compile()
    counts = loop_body_counts(compiled.as_text())
    carry = compiled(params)
    units = int(carry.clock.attempts) if cfg.adaptive else int(carry.monitors.steps_done)
    seconds = timed(lambda: jax.block_until_ready(compiled(params)))
    floor = attempt_flops(cfg, params) / peak / cfg.num_robots * 1e9
    rows.append(dict(kind=kind, members=1, **counts, us_per_step=seconds / units * 1e6,
                     member_steps_per_s=units / seconds, floor_ns_per_robot_step=floor))


single("rk4", rr.preset("paper").replace(t_final=1.0))
single("tsit5", rr.preset("paper-stabilized").replace(
    t_final=2.0, **{"options.integrator": "tsit5", "options.rtol": 1e-6, "options.atol": 1e-9}))

sweep_file = {"base": "paper", "overrides": {"t_final": 0.9},
              "axes": {"gains.K[0]": {"linspace": [2.9, 3.1, members]}}}
spec = sweep.parse_sweep(sweep_file)
cfg = spec.base.config()
params = sweep.member_params(spec, range(members), jnp.float64)
seconds = timed(lambda: ensemble.run_members(cfg, params), 3)
block = sweep.member_params(spec, range(min(members, ensemble.MEMBER_BLOCK)), jnp.float64)
block_run = jax.jit(lambda p: integrate.rollout(cfg, p, save=False)[0]).lower(block).compile()
floor = attempt_flops(cfg, block) / block.gamma.shape[-1] / peak / cfg.num_robots * 1e9
rows.append(dict(kind="rk4", members=members, **loop_body_counts(block_run.as_text()),
                 us_per_step=seconds / cfg.num_steps * 1e6,
                 member_steps_per_s=members * cfg.num_steps / seconds, floor_ns_per_robot_step=floor))


def whole_sweep():
    with tempfile.TemporaryDirectory() as out:
        sweep.sweep(sweep.parse_sweep(sweep_file), out, progress=False)


seconds = timed(whole_sweep, 3)
rows.append(dict(kind="sweep_call", members=members, instructions=None, fusions=None, copies=None,
                 custom_calls=None, others=None, us_per_step=seconds / cfg.num_steps * 1e6,
                 member_steps_per_s=members * cfg.num_steps / seconds, floor_ns_per_robot_step=None))
print("ROWS " + json.dumps(rows))
"""


def run_worker(checkout: pathlib.Path, members: int, devices: int) -> list[dict]:
    """One fresh process importing the package from ``checkout``; its rows. ``devices``: host
    devices; 1 leaves ``XLA_FLAGS`` unset, as a plain Python process has it."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "REGIONREACH_COMPILE_CACHE")}
    env["PYTHONPATH"] = str(checkout)
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as script:
        script.write(WORKER)
    try:
        done = subprocess.run(
            [sys.executable, "-P", script.name, str(members), str(ROOT / "benchmarks")],
            capture_output=True,
            text=True,
            env=env,
            check=False,
        )
    finally:
        os.unlink(script.name)
    if done.returncode != 0:
        raise RuntimeError(f"worker for {checkout} failed:\n{done.stderr[-3000:]}")
    line = next(line for line in done.stdout.splitlines() if line.startswith("ROWS "))
    return json.loads(line[5:])


def _spread(values):
    values = [v for v in values if v is not None]
    if not values:
        return None, None, None
    return statistics.median(values), min(values), max(values)


def _with_spread(row: dict, key: str, spec: str) -> str:
    return f"{row[key]:{spec}} [{row[key + '_min']:{spec}}-{row[key + '_max']:{spec}}]"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline", type=pathlib.Path, help="another checkout to time side by side")
    parser.add_argument("--json", type=pathlib.Path, help="also write the figures as JSON")
    parser.add_argument(
        "--devices",
        type=int,
        help="host devices per worker (default: one per core; 1: a plain Python process)",
    )
    args = parser.parse_args(argv)
    devices = args.devices or os.cpu_count() or 1
    checkouts = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    samples: dict[tuple, list[dict]] = {}
    for repeat in range(args.repeats):
        for name, path in checkouts.items():
            for row in run_worker(path, args.members, devices):
                samples.setdefault((row["kind"], row["members"], name), []).append(row)
            print(f"repeat {repeat + 1}/{args.repeats}: {name} done", file=sys.stderr)
    rows = []
    for (kind, members, name), runs in samples.items():
        row = {"kind": kind, "members": members, "checkout": name, "repeats": len(runs)}
        for key in ("instructions", "fusions", "copies", "custom_calls", "others"):
            row[key] = runs[0][key]
        for key in ("us_per_step", "member_steps_per_s", "floor_ns_per_robot_step"):
            median, low, high = _spread([r[key] for r in runs])
            row[key], row[f"{key}_min"], row[f"{key}_max"] = median, low, high
        rows.append(row)
    rows.sort(key=lambda r: (r["kind"], r["members"], r["checkout"] != "this"))

    print(
        f"float64, {os.cpu_count()} cores, {devices} host devices; "
        f"median [min-max] of {args.repeats} interleaved repeats"
    )
    print(
        f"{'kind':<11}{'B':>6}{'checkout':>10}{'instr':>7}{'fusion':>7}{'copy':>6}"
        f"{'us/step':>27}{'member-steps/s':>30}{'floor ns/robot-step':>21}"
    )
    for r in rows:
        counts = "".join(
            f"{'-' if r[key] is None else r[key]:>{width}}"
            for key, width in (("instructions", 7), ("fusions", 7), ("copies", 6))
        )
        floor = r["floor_ns_per_robot_step"]
        print(
            f"{r['kind']:<11}{r['members']:>6}{r['checkout']:>10}{counts}"
            f"{_with_spread(r, 'us_per_step', '.1f'):>27}{_with_spread(r, 'member_steps_per_s', '.3g'):>30}"
            f"{'-' if floor is None else format(floor, '.2f'):>21}"
        )
    if args.baseline:
        print("this checkout against the baseline (medians):")
        for r in rows:
            base = next(
                (
                    b
                    for b in rows
                    if b["checkout"] == "baseline" and (b["kind"], b["members"]) == (r["kind"], r["members"])
                ),
                None,
            )
            if r["checkout"] != "this" or base is None:
                continue
            line = (
                f"  {r['kind']:<11}B = {r['members']:<6} {base['us_per_step'] / r['us_per_step']:.2f}x faster"
            )
            if r["instructions"] is not None:
                line += f", instructions {base['instructions']} -> {r['instructions']}"
            print(line)
    from timing import write_json

    write_json(
        args.json, {"members": args.members, "repeats": args.repeats, "devices": devices, "rows": rows}
    )
    return {"rows": rows}


if __name__ == "__main__":
    main()
