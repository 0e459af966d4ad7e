"""Sweep throughput: member-steps per second of the batched ensemble, side by side with a
Python loop of jitted single rollouts and with the NumPy implementation.

Members are the paper preset with K_11 spread over [2.9, 3.1], 1,000 RK4 steps each (the
preset escapes near t = 1.0 s, so the horizon is cut at 0.9 s to keep every member
running: stopped members would make the ensemble look faster than it is).

    python benchmarks/sweep_throughput.py [--batches 1 64 1024 4096] [--f32] [--json PATH]

"vmap" in the table is the batched ensemble (``ensemble.run_members``): members laid out
member-minor (the physics is written for trailing member axes), split over the host devices
with ``shard_map`` and stepped in cache-sized blocks of ``ensemble.MEMBER_BLOCK`` members.
"loop" calls the jitted single rollout once per member. Each figure is the best of
``--repeats`` timed runs, the same for both.

Run it as a fresh process: the host-device count (one per core, as the CLI sets it) must
be fixed before JAX starts.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import sys
import time

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import regionreach_jax as rr  # noqa: E402
from regionreach_jax import ensemble, integrate  # noqa: E402
from regionreach_jax import sweeps as sweep  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from numpy_reference import NumpyClosedLoop  # noqa: E402
from timing import best_time  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--loop-batches", type=int, nargs="+", default=[64, 1024])
    parser.add_argument("--steps", type=int, default=900)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per case; the best counts")
    parser.add_argument("--f32", action="store_true")
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    if not args.f32:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float32 if args.f32 else jnp.float64
    base = rr.preset("paper").replace(t_final=args.steps * 1e-3)
    cfg = base.config()
    rows = []
    print(
        f"paper preset, {cfg.num_steps} steps, {jnp.dtype(dtype).name}, "
        f"{len(jax.local_devices())} host devices"
    )
    print(f"{'B':>6}{'vmap m-steps/s':>16}{'loop m-steps/s':>16}{'ratio':>8}{'compile s':>11}{'peak MB':>9}")
    single = jax.jit(lambda p: integrate.rollout(cfg, p, save=False)[0])
    for B in args.batches:
        spec = sweep.parse_sweep(
            {
                "base": "paper",
                "overrides": {"t_final": args.steps * 1e-3},
                "axes": {"gains.K[0]": {"linspace": [2.9, 3.1, B]}},
            }
        )
        params = sweep.member_params(spec, range(B), dtype)
        t0 = time.perf_counter()
        batched = ensemble.run_members(cfg, params)  # compiles, then runs
        first_s = time.perf_counter() - t0
        vmap_s = best_time(lambda p=params: ensemble.run_members(cfg, p), args.repeats)
        compile_s = first_s - vmap_s
        assert bool(batched["completed"].all()), "every benchmark member must run the whole horizon"
        vmap_rate = B * cfg.num_steps / vmap_s
        loop_rate = None
        if B in args.loop_batches:
            singles = [ensemble.select_member(params, i) for i in range(B)]
            jax.block_until_ready(single(singles[0]))
            loop_s = best_time(
                lambda ps=singles: [jax.block_until_ready(single(p)) for p in ps], args.repeats
            )
            loop_rate = B * cfg.num_steps / loop_s
        row = {
            "B": B,
            "vmap_member_steps_per_s": vmap_rate,
            "loop_member_steps_per_s": loop_rate,
            "compile_s": compile_s,
            "peak_rss_mb": peak_rss_mb(),
        }
        rows.append(row)
        ratio = f"{vmap_rate / loop_rate:8.2f}" if loop_rate else f"{'':>8}"
        loop_txt = f"{loop_rate:16.0f}" if loop_rate else f"{'-':>16}"
        print(f"{B:>6}{vmap_rate:16.0f}{loop_txt}{ratio}{compile_s:11.2f}{row['peak_rss_mb']:9.0f}")
    reference = NumpyClosedLoop(base.data)
    numpy_steps = 50
    t0 = time.perf_counter()
    reference.run(base.data, numpy_steps, cfg.dt)
    numpy_rate = numpy_steps / (time.perf_counter() - t0)
    print(f"NumPy (one member at a time; B = 64 costs 64x): {numpy_rate:.0f} member-steps/s")
    result = {
        "rows": rows,
        "numpy_member_steps_per_s": numpy_rate,
        "dtype": jnp.dtype(dtype).name,
        "devices": len(jax.local_devices()),
        "steps": cfg.num_steps,
    }
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
