"""Single-run cost: the jitted JAX rollout against a plain NumPy implementation, side by side.

The paper preset over 1 s of simulated time (1,000 RK4 steps, dt = 1e-3, float64; the
preset diverges at t = 1.01 s, so all 1,000 steps are before the event). Compile time is
measured separately (``jit(...).lower(...).compile()``); run times are the best of
``--repeats`` runs after warm-up, with ``block_until_ready`` on the outputs.

    python benchmarks/single_run.py [--repeats 5] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import regionreach_jax as rr  # noqa: E402
from regionreach_jax import integrate  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from numpy_reference import NumpyClosedLoop  # noqa: E402
from timing import best_time  # noqa: E402


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t-final", type=float, default=1.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--numpy-steps", type=int, default=None, help="NumPy steps to time (default: all)")
    parser.add_argument("--json", type=pathlib.Path, help="also write the figures as JSON")
    args = parser.parse_args(argv)

    scenario = rr.preset("paper").replace(t_final=args.t_final)
    cfg, params = scenario.config(), scenario.params()
    steps = cfg.num_steps

    run = jax.jit(lambda p: integrate.rollout(cfg, p))
    t0 = time.perf_counter()
    compiled = run.lower(params).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(params))
    jax_s = best_time(lambda: jax.block_until_ready(compiled(params)), args.repeats)

    reference = NumpyClosedLoop(scenario.data)
    numpy_steps = args.numpy_steps or steps
    t0 = time.perf_counter()
    reference.run(scenario.data, numpy_steps, cfg.dt)
    numpy_s = time.perf_counter() - t0

    jax_us = jax_s / steps * 1e6
    numpy_us = numpy_s / numpy_steps * 1e6
    figures = {
        "scenario": "paper",
        "steps": steps,
        "dt": cfg.dt,
        "dtype": "float64",
        "device": str(jax.devices()[0]),
        "machine": platform.processor() or platform.machine(),
        "compile_s": compile_s,
        "jax_run_s": jax_s,
        "jax_us_per_step": jax_us,
        "numpy_steps": numpy_steps,
        "numpy_run_s": numpy_s,
        "numpy_us_per_step": numpy_us,
        "speedup": numpy_us / jax_us,
    }
    print(f"paper preset, {steps} RK4 steps (dt = {cfg.dt}), float64, on {figures['device']}")
    print(f"{'implementation':<24}{'us / step':>12}{'total s':>12}")
    print(f"{'JAX (jit, lax.scan)':<24}{jax_us:>12.1f}{jax_s:>12.3f}")
    print(f"{'NumPy (vectorised)':<24}{numpy_us:>12.1f}{numpy_s:>12.3f}")
    print(f"speed-up per step: {figures['speedup']:.1f}x;  JAX compile: {compile_s:.2f} s")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return figures


if __name__ == "__main__":
    main()
