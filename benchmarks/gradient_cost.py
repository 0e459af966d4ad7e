"""Gradient cost: forward vs reverse-mode gradient time and peak memory of the tuning loss.

The loss is the tuner's (``regionreach_jax.tuning.make_loss``) on the ``paper-stabilized``
preset, differentiated with respect to its gains (K, Γ, γ, α0, β0, l_1, κ). Each case runs
in its own process, so its peak resident memory is its own:

    python benchmarks/gradient_cost.py [--steps 1000 30000] [--chunk 200] [--json PATH]

Cases: every step count with checkpointing (nested scan, ``jax.checkpoint`` per chunk of
``--chunk`` steps) and without (one scan that stores every step's residuals); and a batched
row (``--members P`` over ``--batched-steps``): the population engine of
``regionreach_jax.population`` (member-minor, ``shard_map`` over the host devices, member
blocks), its gradient against its own forward pass, both per member. Times are the best of
``--repeats`` runs after compiling; compile time is reported separately. Every row has
``members`` (1 for a single run) and ``ratio`` (gradient / forward).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import subprocess
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from timing import best_time  # noqa: E402

KEYS = [
    "gains.K",
    "gains.Gamma",
    "gains.gamma",
    "gains.alpha0",
    "gains.beta0",
    "gains.l[0]",
    "modifications.estimator_kappa",
]


RANGES = {  # where the batched row's members are drawn (log-uniform), around the preset
    "gains.K": [3.0, 30.0],
    "gains.Gamma": [1.0, 30.0],
    "gains.gamma": [5.0, 30.0],
    "gains.alpha0": [0.3, 3.0],
    "gains.beta0": [0.3, 3.0],
    "gains.l[0]": [0.03, 0.3],
    "modifications.estimator_kappa": [100.0, 1000.0],
}


def run_batched(steps: int, members: int, chunk: int, repeats: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from regionreach_jax import population
    from regionreach_jax import tuning as tune

    spec = tune.parse_tune(
        {
            "base": "paper-stabilized",
            "overrides": {"t_final": steps * 1e-3},
            "parameters": {k: {"range": RANGES[k]} for k in KEYS},
            "loss": {"kind": "claims", "window": 0.5},
            "options": {"checkpoint_every": chunk},
            "population": {"size": members},
        }
    )
    u = population.to_unconstrained(spec, population.draw(spec, members, 0), jnp.float64)
    engine = population.Engine(spec, members, jnp.float64)

    def timed(gradient):
        t0 = time.perf_counter()
        engine(u, gradient=gradient)
        first = time.perf_counter() - t0
        best = best_time(lambda: engine(u, gradient=gradient), repeats)
        return first - best, best

    fwd_compile, fwd = timed(False)
    grad_compile, grad = timed(True)
    return {
        "steps": steps,
        "members": members,
        "devices": len(jax.local_devices()),
        "checkpoint": True,
        "chunk": chunk,
        "forward_s": fwd,
        "gradient_s": grad,
        "forward_per_member_s": fwd / members,
        "gradient_per_member_s": grad / members,
        "ratio": grad / fwd,
        "forward_compile_s": fwd_compile,
        "gradient_compile_s": grad_compile,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def run_case(steps: int, checkpoint: bool, chunk: int, repeats: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from regionreach_jax import tuning as tune

    spec = tune.parse_tune(
        {
            "base": "paper-stabilized",
            "overrides": {"t_final": steps * 1e-3},
            "parameters": {k: {} for k in KEYS},
            "loss": {"effort": 1e-6, "window": 0.5},
            "options": {"checkpoint_every": chunk if checkpoint else steps},
        }
    )
    u0 = {
        p.key: jnp.asarray(p.to_unconstrained(v))
        for p, v in zip(spec.parameters, spec.start_values().values())
    }
    fun = tune.objective(spec)
    forward = jax.jit(lambda u: fun(u)[0])
    gradient = jax.jit(jax.grad(lambda u: fun(u)[0]))

    def timed(f):
        t0 = time.perf_counter()
        jax.block_until_ready(f(u0))
        first = time.perf_counter() - t0
        best = best_time(lambda: jax.block_until_ready(f(u0)), repeats)
        return first - best, best

    fwd_compile, fwd = timed(forward)
    grad_compile, grad = timed(gradient)
    return {
        "steps": steps,
        "members": 1,
        "checkpoint": checkpoint,
        "chunk": chunk if checkpoint else None,
        "forward_s": fwd,
        "gradient_s": grad,
        "ratio": grad / fwd,
        "forward_compile_s": fwd_compile,
        "gradient_compile_s": grad_compile,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _line(row: dict) -> str:
    return (
        f"{row['steps']:>7}{str(row['checkpoint']):>6}{row['forward_s']:>11.3f}{row['gradient_s']:>12.3f}"
        f"{row['ratio']:>7.2f}{row['gradient_compile_s']:>11.1f}{row['peak_rss_mb']:>9.0f}"
    )


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[1000, 30000])
    parser.add_argument("--chunk", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--no-plain", action="store_true", help="skip the cases without checkpointing")
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--members", type=int, default=64, help="members of the batched row (0: none)")
    parser.add_argument("--batched-steps", type=int, default=10000)
    parser.add_argument("--case", nargs=2, help=argparse.SUPPRESS)  # child process: STEPS CHECKPOINT
    parser.add_argument("--batched-case", type=int, help=argparse.SUPPRESS)  # child process: STEPS
    args = parser.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(int(args.case[0]), args.case[1] == "1", args.chunk, args.repeats)))
        return {}
    if args.batched_case:
        print(json.dumps(run_batched(args.batched_case, args.members, args.chunk, args.repeats)))
        return {}
    rows = []
    print("paper-stabilized, gradient of the tuning loss w.r.t. 10 gain entries, float64")
    head = f"{'steps':>7}{'ckpt':>6}{'forward s':>11}{'gradient s':>12}{'ratio':>7}"
    print(head + f"{'compile s':>11}{'peak MB':>9}")
    for steps in args.steps:
        for checkpoint in (True, False):
            if not checkpoint and args.no_plain:
                continue
            cmd = [
                sys.executable,
                __file__,
                "--case",
                str(steps),
                "1" if checkpoint else "0",
                "--chunk",
                str(args.chunk),
                "--repeats",
                str(args.repeats),
            ]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                row = {
                    "steps": steps,
                    "checkpoint": checkpoint,
                    "forward_s": None,
                    "gradient_s": None,
                    "peak_rss_mb": None,
                    "error": done.stderr.strip().splitlines()[-1:],
                }
                print(f"{steps:>7}{str(checkpoint):>6}  failed: {row['error']}")
            else:
                row = json.loads(done.stdout.strip().splitlines()[-1])
                print(_line(row))
            rows.append(row)
    if args.members:
        import os

        # One host device per core, as the CLI's sweeps and tunes use them.
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={os.cpu_count()}")
        cmd = [
            sys.executable,
            __file__,
            "--batched-case",
            str(args.batched_steps),
            "--members",
            str(args.members),
        ]
        cmd += ["--chunk", str(args.chunk), "--repeats", str(args.repeats)]
        done = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if done.returncode != 0:
            print(f"batched: failed: {done.stderr.strip().splitlines()[-1:]}")
        else:
            row = json.loads(done.stdout.strip().splitlines()[-1])
            print(
                _line(row) + f"   <- {row['members']} members on {row['devices']} devices: "
                f"{row['forward_per_member_s'] * 1e3:.1f} ms forward, "
                f"{row['gradient_per_member_s'] * 1e3:.1f} ms gradient per member"
            )
            rows.append(row)
    result = {"rows": rows}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
