"""Gradient tuning against random search, on one tune file's parameter space and budget.

On the same wall-clock budget (compiles included: a user waits for them too), in one run,
each method in a fresh process (so none inherits another's compiled programs):

- **(a) random**: chunks of ``--chunk`` random members (log-uniform over each entry's range)
  through the sweep engine, until the budget is spent;
- **(b) gradient**: a batched multi-start population of ``--members`` (member 0 the file's
  start, the rest drawn in the ranges) descending the tune file's loss until the budget;
- **(c) screen+refine**: random chunks for half the budget, then the top ``--members`` of
  them (ranked by their claims) descending the loss for the other half;
- **(d) cma-es**: CMA-ES (pycma, ``pip install cma``; not a dependency of the package) on
  the batched forward claims loss, ``--popsize`` members a generation, until the budget or
  a loss of 0: the independent reference for
- **(e) tuner**: the tuner's default, ``regionreach tune`` with its own CMA-ES search
  (``regionreach_jax.cmaes``, 32 members a generation) until the budget or the tune file's
  ``stop_when_met`` members at loss 0, then the gradient refinement of its best
  ``--members`` in what is left of the budget.

For each: whether some member meets all four Fig. 1 claims at the tune horizon, and whether
the chosen member (the best claim-meeting one, else the lowest loss; for the tuner's
populations, with the tune file's ``options.confirm_t_final``, first those still meeting
them over that long, as ``regionreach tune`` chooses, its cost after the budget in
``confirm_s``) still meets them when rerun by ``simulate`` over 30 s; the best claims loss
(for (a), of its 16 best-ranked members, measured after the budget); the best velocity
error among claim-meeting members; the rollouts used and the wall time.

    python benchmarks/tune_vs_random.py --tune sweeps/tune_paper.toml --budget 60 240 [--seeds K]
        [--json PATH]

Every method is randomised (its draws, its search), and one run is one draw: with
``--seeds K`` each (method, budget) runs K times with seeds offset by ``0..K-1`` and the
summary gives the median best loss, its min-max and how many runs met the claims.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count()}"
    )

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import regionreach_jax as rr  # noqa: E402
from regionreach_jax import population as pop  # noqa: E402
from regionreach_jax import sweeps as sweep_lib  # noqa: E402
from regionreach_jax import tuning as tune_lib  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from timing import write_json  # noqa: E402

DTYPE = jnp.float64
RANKED = 16  # random members whose claims loss is measured after the budget
SEED_STRIDE = 1000  # seed offsets k of methods that draw consecutive seeds start k * this apart


def _random_rows(spec, budget_s: float, chunk: int, seed0: int) -> tuple[list[dict], int]:
    """Random members in chunks through the sweep engine until ``budget_s`` has passed."""
    axes = {}
    for column, parameter, _ in pop.entries(spec):
        lo, hi = parameter.draw_range()
        axes[column] = {"loguniform" if parameter.transform == "log" else "uniform": [lo, hi]}
    rows, start, seed = [], time.perf_counter(), seed0
    while time.perf_counter() - start < budget_s:
        # Judged by RK4, as the tuner's own rollouts are: no recheck.
        data = dict(spec.sweep_base, mode="random", samples=chunk, seed=seed, axes=axes, recheck=False)
        rows += sweep_lib.sweep(sweep_lib.parse_sweep(data), chunk_size=chunk)
        seed += 1
    return rows, len(rows)


def _met(scenario, metrics: dict) -> bool:
    return all(c.held for c in rr.fig1_claims(scenario, metrics))


def _values_of_rows(spec, rows):
    columns = [c for c, _, _ in pop.entries(spec)]
    return pop._assemble(spec, {c: np.array([float(r[c]) for r in rows]) for c in columns})


def _at_30s(spec, values: dict, member: int) -> bool:
    scenario = tune_lib.tuned_scenario(spec, pop.member_values(values, member)).replace(t_final=30.0)
    return _met(scenario, rr.simulate(scenario, dtype=DTYPE).metrics)


def random_search(spec, budget_s, chunk, seed=1000) -> dict:
    """(a); chunk ``c`` draws with seed ``seed + c``."""
    t0 = time.perf_counter()
    rows, rollouts = _random_rows(spec, budget_s, chunk, seed)
    wall = time.perf_counter() - t0
    data = spec.base.data
    r, R = data["collision"]["r"], data["collision"]["R"]
    ranked = sorted(range(len(rows)), key=lambda i: pop._rank_key(rows[i], "claims", r, R, 0.1))[:RANKED]
    values = _values_of_rows(spec, [rows[i] for i in ranked])
    losses, _, _ = pop.Engine(spec, len(ranked), DTYPE)(
        pop.to_unconstrained(spec, values, DTYPE), gradient=False
    )
    met = [i for i in range(len(rows)) if rows[i]["status"] == "completed" and _met(spec.base, rows[i])]
    best_error = min((rows[i]["final_max_velocity_error"] for i in met), default=None)
    chosen = (
        min(met, key=lambda i: rows[i]["final_max_velocity_error"]) if met else ranked[int(np.argmin(losses))]
    )
    return {
        "method": "random",
        "wall_s": wall,
        "rollouts": rollouts,
        "best_loss": float(np.min(losses)),
        "met_claims": bool(met),
        "members_meeting_claims": len(met),
        "met_claims_30s": _at_30s(spec, _values_of_rows(spec, [rows[chosen]]), 0),
        "best_velocity_error": best_error,
    }


def _descend(spec, starts, budget_s, t0, method, extra_rollouts=0) -> dict:
    result = pop.tune_population(
        spec, starts=starts, steps=10**6, budget_s=budget_s, dtype=DTYPE, finish=False
    )
    return _outcome(spec, result, t0, method, extra_rollouts)


def _outcome(spec, result, t0, method, extra_rollouts=0) -> dict:
    wall = time.perf_counter() - t0
    steps = max(row["step"] for row in result.history)
    size = len(result.losses)
    descended = np.isfinite(result.history[0]["grad_norm"])  # NaN: the search left nothing to descend
    claims = pop.evaluate(spec, result.final, DTYPE)
    meets = [c["met"] for c in claims]
    met = [m for m, ok in enumerate(meets) if ok]
    # The tuner's own choice: with options.confirm_t_final, the members meeting the claims
    # are rerun over that long first (its cost, after the budget, is confirm_s).
    t1 = time.perf_counter()
    confirmed = pop.confirm_members(spec, result.final, meets, DTYPE)
    confirm_s = time.perf_counter() - t1
    chosen = pop.choose_member(result.losses, meets, confirmed)
    return {
        "method": method,
        "wall_s": wall,
        "rollouts": extra_rollouts + size * (steps + int(descended)),
        "steps": steps,
        "best_loss": float(np.min(result.losses)),
        "met_claims": bool(met),
        "members_meeting_claims": len(met),
        "met_claims_30s": _at_30s(spec, result.final, chosen),
        "confirm_s": confirm_s,
        "best_velocity_error": min(
            (claims[m]["metrics"]["final_max_velocity_error"] for m in met), default=None
        ),
    }


def gradient(spec, budget_s, members, seed=0) -> dict:
    t0 = time.perf_counter()
    return _descend(spec, pop.draw(spec, members, seed), budget_s, t0, "gradient")


def screen_refine(spec, budget_s, members, chunk, seed=2000) -> dict:
    t0 = time.perf_counter()
    rows, rollouts = _random_rows(spec, budget_s / 2, chunk, seed)
    data = spec.base.data
    r, R = data["collision"]["r"], data["collision"]["R"]
    ranked = sorted(rows, key=lambda row: pop._rank_key(row, "claims", r, R, 0.1))[:members]
    remaining = budget_s - (time.perf_counter() - t0)
    return _descend(spec, _values_of_rows(spec, ranked), remaining, t0, "screen+refine", rollouts)


def tuner(spec, budget_s, members, popsize, offset=0) -> dict:
    """(e) the tuner's default: ``regionreach tune`` with its CMA-ES search (as many
    rollouts as the budget allows, the tune file's ``stop_when_met``), then the gradient
    refinement of its best ``members`` in what is left of the budget."""
    t0 = time.perf_counter()
    population = tune_lib.dataclasses.replace(
        spec.population,
        search="cma-es",
        top=members,
        screen=10**7,
        popsize=popsize,
        seed=spec.population.seed + offset,
    )
    spec = tune_lib.dataclasses.replace(spec, population=population)
    result = pop.tune(spec, steps=10**6, budget_s=budget_s, dtype=DTYPE, finish=False)
    return _outcome(spec, result, t0, "tuner", result.search["rollouts"]) | {"search": result.search}


def cma_es(spec, budget_s, popsize, seed=3000) -> dict:
    """(d) CMA-ES (pycma) on the batched forward claims loss, in the tune file's unconstrained
    coordinates: from the file's start, each coordinate's initial spread a quarter of its
    draw range's width there; one generation is one batched forward rollout."""
    import cma

    t0 = time.perf_counter()
    start = pop.flat_points(spec, pop.to_unconstrained(spec, pop.single_start(spec), DTYPE))[0]
    options = {"popsize": popsize, "seed": seed, "CMA_stds": pop._spreads(spec), "verbose": -9}
    strategy = cma.CMAEvolutionStrategy(start, pop.SEARCH_SIGMA, options)
    engine = pop.Engine(spec, popsize, DTYPE)
    best_x, best_loss, generations = start, np.inf, 0
    while time.perf_counter() - t0 < budget_s and best_loss > 0:
        xs = np.asarray(strategy.ask())
        losses, _, _ = engine(pop.from_points(spec, xs, DTYPE), gradient=False)
        losses = np.where(np.isfinite(losses), losses, 1e12)  # a stopped member ranks last
        strategy.tell(list(xs), losses.tolist())
        generations += 1
        if losses.min() < best_loss:
            best_loss, best_x = float(losses.min()), xs[int(np.argmin(losses))]
    wall = time.perf_counter() - t0
    values = pop.to_values(spec, pop.from_points(spec, best_x[None], DTYPE))
    (claims,) = pop.evaluate(spec, values, DTYPE)
    return {
        "method": "cma-es",
        "wall_s": wall,
        "rollouts": generations * popsize,
        "steps": generations,
        "best_loss": best_loss,
        "met_claims": claims["met"],
        "members_meeting_claims": int(claims["met"]),
        "met_claims_30s": _at_30s(spec, values, 0),
        "best_velocity_error": claims["metrics"]["final_max_velocity_error"] if claims["met"] else None,
    }


def _summary(rows: list[dict]) -> list[dict]:
    """Per (method, budget): the median best loss over the seeds, its min-max, and how many
    runs met the claims at the horizon and at 30 s."""
    out = []
    for key in dict.fromkeys((row["method"], row["budget_s"]) for row in rows):
        group = [row for row in rows if (row["method"], row["budget_s"]) == key]
        losses = [row["best_loss"] for row in group]
        out.append(
            {
                "method": key[0],
                "budget_s": key[1],
                "runs": len(group),
                "best_loss_median": float(np.median(losses)),
                "best_loss_min": float(np.min(losses)),
                "best_loss_max": float(np.max(losses)),
                "met_claims": sum(bool(row["met_claims"]) for row in group),
                "met_claims_30s": sum(bool(row["met_claims_30s"]) for row in group),
            }
        )
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tune", type=pathlib.Path, required=True, help="a tune file (its parameter space)")
    parser.add_argument("--budget", type=float, nargs="+", default=[60.0, 240.0], help="seconds")
    parser.add_argument("--members", type=int, default=16, help="gradient population size")
    parser.add_argument("--chunk", type=int, default=256, help="random members per sweep chunk")
    parser.add_argument(
        "--popsize", type=int, default=32, help="CMA-ES members a generation, pycma's and the tuner's"
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        default=["random", "gradient", "screen+refine", "cma-es", "tuner"],
        choices=["random", "gradient", "screen+refine", "cma-es", "tuner"],
    )
    parser.add_argument(
        "--seeds", type=int, default=1, help="runs per method and budget, seeds offset 0..K-1"
    )
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--one", nargs=3, help=argparse.SUPPRESS)  # child process: METHOD BUDGET OFFSET
    args = parser.parse_args(argv)
    spec = tune_lib.load_tune(args.tune)
    if spec.population is None:
        spec = tune_lib.dataclasses.replace(spec, population=tune_lib.Population(size=args.members))
    if args.one:
        method, budget = args.one[0], float(args.one[1])
        k = int(args.one[2])  # seed offset: chunks of random seeds lie SEED_STRIDE apart
        if method == "random":
            row = random_search(spec, budget, args.chunk, 1000 + SEED_STRIDE * k)
        elif method == "gradient":
            row = gradient(spec, budget, args.members, SEED_STRIDE * k)
        elif method == "cma-es":
            row = cma_es(spec, budget, args.popsize, 3000 + k)
        elif method == "tuner":
            row = tuner(spec, budget, args.members, args.popsize, k)
        else:
            row = screen_refine(spec, budget, args.members, args.chunk, 2000 + SEED_STRIDE * k)
        print(json.dumps(row | {"seed_offset": k}))
        return {}
    rows = []
    print(f"{args.tune}: {len(pop.entries(spec))} entries, horizon {spec.base.data['t_final']} s")
    head = f"{'method':<15}{'budget s':>9}{'seed':>5}{'wall s':>8}{'rollouts':>10}{'best loss':>11}"
    print(head + f"{'met':>6}{'met 30 s':>9}{'best v err':>11}")
    runs = [(b, k, m) for b in args.budget for k in range(args.seeds) for m in args.methods]
    for budget, k, method in runs:  # the methods interleaved within each seed
        command = [sys.executable, __file__, "--tune", str(args.tune), "--one", method, str(budget), str(k)]
        command += [
            "--members",
            str(args.members),
            "--chunk",
            str(args.chunk),
            "--popsize",
            str(args.popsize),
        ]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{method} at {budget} s failed:\n{done.stderr[-3000:]}")
        row = json.loads(done.stdout.strip().splitlines()[-1])
        row["budget_s"] = budget
        rows.append(row)
        error = row["best_velocity_error"]
        print(
            f"{row['method']:<15}{budget:>9.0f}{k:>5}{row['wall_s']:>8.0f}{row['rollouts']:>10}"
            f"{row['best_loss']:>11.4g}{str(row['met_claims']):>6}{str(row['met_claims_30s']):>9}"
            f"{error if error is None else round(error, 4)!s:>11}",
            flush=True,
        )
    summary = _summary(rows)
    if args.seeds > 1:
        head = f"\n{'method':<15}{'budget s':>9}{'runs':>5}{'median loss':>13}{'min-max':>20}"
        print(head + f"{'met':>6}{'met 30 s':>9}")
        for s in summary:
            spread = f"{s['best_loss_min']:.3g}-{s['best_loss_max']:.3g}"
            print(
                f"{s['method']:<15}{s['budget_s']:>9.0f}{s['runs']:>5}{s['best_loss_median']:>13.4g}"
                f"{spread:>20}{s['met_claims']:>6}{s['met_claims_30s']:>9}"
            )
    result = {
        "tune": str(args.tune),
        "members": args.members,
        "seeds": args.seeds,
        "rows": rows,
        "summary": summary,
        "machine": {
            "cpus": os.cpu_count(),
            "devices": len(jax.local_devices()),
            "python": platform.python_version(),
        },
    }
    return write_json(args.json, result)


if __name__ == "__main__":
    main()
