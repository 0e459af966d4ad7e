"""Scaling with the number of robots: time per RK4 step of the ``swarm`` preset (2-D) and the
``swarm3d`` preset (3-D damped point masses), all pairs vs the neighbour list, float32 and
float64, each case in its own process (its own peak memory).

    python benchmarks/scaling.py [--sizes 8 64 512 4096 32768 131072] [--steps 200]
                                 [--dims 2 3] [--json PATH] [--plot PATH]
    regionreach bench scaling [--json PATH]          (the same)

All pairs is run up to ``--max-all-pairs`` robots (its N^2 arrays; above 512 robots over
``--big-steps`` steps and one timed run, since a step then takes about a second). The fitted exponent is
the slope of log(time per step) against log(N) for the neighbour list over 4096..131072, per
dimension.
The reference line is jax-md's neighbour-list soft-sphere force per particle on the same
machine, measured when jax-md is importable (``pip install jax-md``; it is not a dependency)
or by the interpreter given with ``--jaxmd-python``.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import resource
import subprocess
import sys
import time

PRESETS = {2: "swarm", 3: "swarm3d"}


def run_case(n: int, interactions: str, dtype_name: str, steps: int, repeats: int = 2, dim: int = 2) -> dict:
    import jax

    if dtype_name == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import regionreach_jax as rr
    from regionreach_jax import integrate

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    t0 = time.perf_counter()
    scenario = rr.preset(PRESETS[dim], num_robots=n).replace(
        t_final=steps * 1e-3, save_every=steps, **{"options.interactions": interactions}
    )
    cfg, params = scenario.config(), scenario.params(dtype)
    setup = time.perf_counter() - t0

    carry0 = integrate.start(params, cfg=cfg)
    t0 = time.perf_counter()
    # Ahead-of-time compile, timed on its own (run_segment's static arguments are bound here).
    compiled = integrate.run_segment.lower(params, carry0, cfg=cfg, blocks=1, save=False).compile()
    compile_s = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry, _ = compiled(params, carry0)
        jax.block_until_ready(carry)
        best = min(best, time.perf_counter() - t0)
    overflow = bool(carry.neighbors.overflow) if carry.neighbors is not None else False
    return {
        "N": n,
        "dim": dim,
        "interactions": interactions,
        "dtype": dtype_name,
        "steps": steps,
        "us_per_step": 1e6 * best / steps,
        "us_per_robot_step": 1e6 * best / steps / n,
        "compile_s": compile_s,
        "setup_s": setup,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "status": int(carry.monitors.status),
        "overflow": overflow,
    }


def run_jaxmd(dtype_name: str = "float32", n: int = 32768, steps: int = 50) -> dict:
    """jax-md's neighbour-list soft-sphere force at the swarm's density, per particle."""
    import jax

    if dtype_name == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax_md import energy, partition, space

    spacing = 0.84
    side = math.ceil(math.sqrt(n))
    box = side * spacing
    key = jax.random.PRNGKey(0)
    grid = np.stack(np.divmod(np.arange(n), side), axis=1) * spacing
    x = jnp.asarray(
        grid + np.asarray(jax.random.uniform(key, (n, 2), minval=-0.1, maxval=0.1)) + 0.5 * spacing
    )
    displacement, _ = space.periodic(box)
    neighbor_fn, energy_fn = energy.soft_sphere_neighbor_list(
        displacement,
        box,
        sigma=0.7,
        format=partition.NeighborListFormat.Dense,  # cutoff sigma = R_c
    )
    force_fn = jax.jit(lambda x, nbrs: -jax.grad(energy_fn)(x, neighbor=nbrs))
    nbrs = neighbor_fn.allocate(x)
    jax.block_until_ready(force_fn(x, nbrs))
    t0 = time.perf_counter()
    for _ in range(steps):
        f = force_fn(x, nbrs)
    jax.block_until_ready(f)
    return {"N": n, "dtype": dtype_name, "us_per_particle": 1e6 * (time.perf_counter() - t0) / steps / n}


def _child(args_list: list[str], python: str = sys.executable) -> dict | None:
    done = subprocess.run([python, __file__, *args_list], capture_output=True, text=True)
    if done.returncode != 0:
        print(f"  failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        return None
    return json.loads(done.stdout.strip().splitlines()[-1])


def _points(rows, interactions, dtype, dim, lo=0, hi=math.inf):
    """``(N, us_per_step)`` of the rows of one case, sorted by N."""
    return sorted(
        (r["N"], r["us_per_step"])
        for r in rows
        if r
        and r["interactions"] == interactions
        and r["dtype"] == dtype
        and r.get("dim", 2) == dim
        and lo <= r["N"] <= hi
    )


def fit_exponent(rows, lo=4096, hi=131072, interactions="neighbor-list", dtype="float64", dim=2):
    import numpy as np

    pts = _points(rows, interactions, dtype, dim, lo, hi)
    if len(pts) < 2:
        return None
    n, t = np.log(np.array(pts, float)).T
    return float(np.polyfit(n, t, 1)[0])


def plot(rows, path, exponents):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for dim in sorted({r.get("dim", 2) for r in rows if r}):
        for interactions, marker in (("all-pairs", "s"), ("neighbor-list", "o")):
            for dtype, ls in (("float64", "-"), ("float32", "--")):
                pts = _points(rows, interactions, dtype, dim)
                if pts:
                    style = {"marker": marker, "ls": ls, "alpha": 1.0 if dim == 2 else 0.7}
                    ax.loglog(*zip(*pts), **style, label=f"{dim}-D, {interactions}, {dtype}")
    ax.set_xlabel("robots N")
    ax.set_ylabel("µs per RK4 step")
    title = "swarm presets, time per step"
    fits = [f"{dim}-D N^{e:.2f}" for dim, e in sorted(exponents.items()) if e is not None]
    if fits:
        title += f" (neighbour list, float64, 4096..131072: {', '.join(fits)})"
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 64, 512, 4096, 32768, 131072])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 3], choices=sorted(PRESETS))
    parser.add_argument("--max-all-pairs", type=int, default=4096)
    parser.add_argument(
        "--big-steps",
        type=int,
        default=20,
        help="steps (and one timed run) for all-pairs cases above 512 robots",
    )
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument(
        "--plot",
        type=lambda text: pathlib.Path(text) if text else None,
        default=pathlib.Path("benchmarks/scaling.png"),
        help="where to draw the figure ('' for none)",
    )
    parser.add_argument("--jaxmd-python", help="a Python with jax-md installed, for the reference line")
    parser.add_argument("--case", nargs=4, help=argparse.SUPPRESS)  # child: N INTERACTIONS DTYPE DIM
    parser.add_argument("--jaxmd-case", help=argparse.SUPPRESS)  # child: DTYPE
    args = parser.parse_args(argv)
    if args.case:
        big = args.case[1] == "all-pairs" and int(args.case[0]) > 512
        steps, repeats = (args.big_steps, 1) if big else (args.steps, 2)
        n, interactions, dtype, dim = args.case
        print(json.dumps(run_case(int(n), interactions, dtype, steps, repeats, int(dim))))
        return {}
    if args.jaxmd_case:
        print(json.dumps(run_jaxmd(args.jaxmd_case)))
        return {}
    rows = []
    print(f"swarm presets (2-D: swarm, 3-D: swarm3d), {args.steps} RK4 steps per case")
    head = f"{'dim':>4}{'N':>8}{'interactions':>15}{'dtype':>9}{'us/step':>12}{'us/robot-step':>15}"
    print(head + f"{'compile s':>11}{'peak MB':>9}")
    cases = [(dim, n) for dim in args.dims for n in args.sizes]
    for dim, n in cases:
        for interactions in ("all-pairs", "neighbor-list"):
            if interactions == "all-pairs" and n > args.max_all_pairs:
                continue
            for dtype in args.dtypes:
                row = _child(
                    [
                        "--case",
                        str(n),
                        interactions,
                        dtype,
                        str(dim),
                        "--steps",
                        str(args.steps),
                        "--big-steps",
                        str(args.big_steps),
                    ]
                )
                if row is None:
                    continue
                rows.append(row)
                print(
                    f"{dim:>4}{n:>8}{interactions:>15}{dtype:>9}{row['us_per_step']:>12.1f}{row['us_per_robot_step']:>15.3f}"
                    f"{row['compile_s']:>11.1f}{row['peak_rss_mb']:>9.0f}"
                    + ("  OVERFLOW" if row["overflow"] else "")
                )
    exponent = fit_exponent(rows)
    exponent32 = fit_exponent(rows, dtype="float32")
    exponents_3d = {dtype: fit_exponent(rows, dtype=dtype, dim=3) for dtype in ("float64", "float32")}
    jaxmd = {}
    python = sys.executable
    try:
        import jax_md  # noqa: F401
    except ImportError:
        python = args.jaxmd_python
    if python:
        for dtype in args.dtypes:
            row = _child(["--jaxmd-case", dtype], python=python)
            if row:
                jaxmd[dtype] = row["us_per_particle"]
    print(f"fitted exponent (2-D neighbour list, 4096..131072): float64 {exponent}, float32 {exponent32}")
    print(
        "fitted exponent (3-D neighbour list, 4096..131072): "
        f"float64 {exponents_3d['float64']}, float32 {exponents_3d['float32']}"
    )
    for dtype, cost in jaxmd.items():
        ours = [
            r
            for r in rows
            if r["N"] == max(args.sizes) and r["interactions"] == "neighbor-list" and r["dtype"] == dtype
        ]
        ratio = f", ours at N = {max(args.sizes)}: {ours[0]['us_per_robot_step'] / cost:.1f}x" if ours else ""
        print(f"jax-md neighbour-list force ({dtype}): {cost:.3f} us per particle{ratio}")
    if not jaxmd:
        print("jax-md not importable: reference line skipped (pip install jax-md, or --jaxmd-python)")
    result = {
        "rows": rows,
        "exponent_4096_131072": exponent,
        "exponent_4096_131072_float32": exponent32,
        "exponent_3d_4096_131072": exponents_3d["float64"],
        "exponent_3d_4096_131072_float32": exponents_3d["float32"],
        "jaxmd_us_per_particle": jaxmd.get("float64", jaxmd.get("float32")),
        "jaxmd_us_per_particle_by_dtype": jaxmd or None,
    }
    if args.plot:
        plot(rows, args.plot, {2: exponent, 3: exponents_3d["float64"]})
        print(f"wrote {args.plot}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
