"""What a trustworthy verdict costs: a sweep with its adaptive recheck against the same
sweep under RK4 alone, side by side, each in a fresh process (compiles included, as a user's
first sweep pays them), repeats interleaved.

Cases:

- ``literal``: the paper's literal model, 64 (η, γ) members (an 8 x 8 grid of
  ``sweeps/paper_eta_gamma.toml``'s ranges) over 5 s. Every member escapes; the recheck
  must confirm it cheaply (the recheck's ``escape_windows = 2`` stops each escape early).
- ``stabilized``: the first ``--members`` (default 512) members of
  ``sweeps/stabilized_random.toml`` over 10 s, where RK4 calls the stiff members diverged
  and the recheck completes them.

Rows: ``{case, mode, checkout, members, wall_s, wall_s_min, wall_s_max, ratio, statuses}``
(``ratio``: the recheck's median over the same checkout's RK4). ``--baseline DIR`` (a checkout
of another revision, e.g. ``git worktree add /tmp/baseline c79b367``) times that code too, on
the cases of ``--baseline-cases`` (default ``stabilized``: the literal case's recheck took over
25 minutes before escapes were recognised early), interleaved.

    python benchmarks/recheck_cost.py [--cases literal stabilized] [--members 512]
        [--repeats 3] [--baseline DIR [--baseline-cases stabilized]] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from timing import write_json  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]

PROBE = r"""
import dataclasses, json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
try:  # a checkout from before the split (the baseline) named the module sweep
    from regionreach_jax import sweeps as sweep
except ImportError:
    from regionreach_jax import sweep
case, members, recheck = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
if case == "literal":
    data = {"base": "paper", "mode": "grid", "seed": 0, "overrides": {"t_final": 5.0}, "recheck": False,
            "axes": {"gains.eta": {"logspace": [-1, 2, 8]}, "gains.gamma": {"linspace": [1, 50, 8]}}}
    spec = sweep.parse_sweep(data)
else:
    data, text, folder = sweep.read_toml(sys.argv[4])
    data = {**data, "recheck": False}  # the plain sweep; with_recheck below turns it on
    spec = sweep.parse_sweep(data, source=text, base_dir=folder)
    count = min(members, spec.num_members)
    spec = dataclasses.replace(spec, axes={k: v[:count] for k, v in spec.axes.items()}, num_members=count)
if recheck:
    spec = sweep.with_recheck(spec)
t0 = time.perf_counter()
rows = sweep.sweep(spec, progress=False)
wall = time.perf_counter() - t0
statuses = {}
for row in rows:
    statuses[row["status"]] = statuses.get(row["status"], 0) + 1
print(json.dumps({"wall_s": wall, "members": len(rows), "statuses": statuses}))
"""


def run_probe(case: str, members: int, recheck: bool, checkout: pathlib.Path = ROOT) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
    env.pop("REGIONREACH_COMPILE_CACHE", None)
    env["PYTHONPATH"] = str(checkout)
    stabilized = str(ROOT / "sweeps" / "stabilized_random.toml")
    out = subprocess.run(
        [sys.executable, "-c", PROBE, case, str(members), "1" if recheck else "0", stabilized],
        check=True,
        capture_output=True,
        text=True,
        env=env,
        cwd=checkout,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cases = ["literal", "stabilized"]
    parser.add_argument("--cases", nargs="+", choices=cases, default=cases)
    parser.add_argument("--members", type=int, default=512, help="stabilized: members of the sweep file")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline", type=pathlib.Path, help="another checkout, timed side by side")
    parser.add_argument("--baseline-cases", nargs="+", choices=cases, default=["stabilized"])
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    plan = [("this", ROOT, case) for case in args.cases]
    if args.baseline:
        plan += [("baseline", args.baseline.resolve(), case) for case in args.baseline_cases]
    runs: dict = {}
    for repeat in range(args.repeats):
        for checkout, folder, case in plan:
            for recheck in (False, True):
                probe = run_probe(case, args.members, recheck, folder)
                runs.setdefault((checkout, case, recheck), []).append(probe)
                mode = "rk4 + recheck" if recheck else "rk4"
                said = f"{probe['wall_s']:.1f} s {probe['statuses']}"
                print(f"  repeat {repeat + 1}: {checkout} {case} {mode}: {said}", flush=True)
    rows = []
    for checkout, _, case in plan:
        plain = statistics.median(p["wall_s"] for p in runs[(checkout, case, False)])
        for recheck in (False, True):
            probes = runs[(checkout, case, recheck)]
            walls = [p["wall_s"] for p in probes]
            rows.append(
                {
                    "case": case,
                    "mode": "rk4 + recheck" if recheck else "rk4",
                    "checkout": checkout,
                    "members": probes[0]["members"],
                    "wall_s": statistics.median(walls),
                    "wall_s_min": min(walls),
                    "wall_s_max": max(walls),
                    "ratio": statistics.median(walls) / plain,
                    "statuses": probes[-1]["statuses"],
                }
            )
    print(
        f"{'case':>11} {'mode':>14} {'checkout':>9} {'members':>7} {'wall s (median [min-max])':>26} "
        f"{'x rk4':>6}  statuses"
    )
    for r in rows:
        spread = f"{r['wall_s']:.1f} [{r['wall_s_min']:.1f}-{r['wall_s_max']:.1f}]"
        print(
            f"{r['case']:>11} {r['mode']:>14} {r['checkout']:>9} {r['members']:>7} {spread:>26} "
            f"{r['ratio']:>6.2f}  {r['statuses']}"
        )
    figures = {"cpu_count": os.cpu_count(), "repeats": args.repeats, "rows": rows}
    write_json(args.json, figures)
    return figures


if __name__ == "__main__":
    main()
