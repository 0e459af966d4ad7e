"""The tuner's member block: forward and gradient time of its batched engine per block size.

The tuner's ``Engine`` (``regionreach_jax.population``) splits its members over the host
devices and steps ``block_size`` of them together on each (``population.block_size``;
without one, the sweeps' member block, ``ensemble.member_block``: 32 on a CPU). This times
its forward rollout of the claims loss and its gradient on ``paper-stabilized`` for each
``--blocks`` size, the engines compiled first and then timed interleaved (``--rounds``
rounds in one process), so the sizes are compared on the same machine state:

    python benchmarks/tuner_blocks.py [--members 32 64] [--steps 2000] [--blocks 8 16 32]
        [--rounds 3] [--json PATH]

Rows: ``members, block, forward_s, gradient_s`` (the best of the rounds, with the median
beside it) and ``ratio`` (gradient / forward, of the best times).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import time

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (  # one host device per core, as the CLI's tunes use them
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count()}"
    )

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from regionreach_jax import ensemble, population  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from gradient_cost import batched_spec  # noqa: E402
from timing import write_json  # noqa: E402


def engine(members: int, steps: int, block: int):
    spec = batched_spec(steps, members, 200, block)
    u = population.to_unconstrained(spec, population.draw(spec, members, 0), jnp.float64)
    return population.Engine(spec, members, jnp.float64), u


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--blocks", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    devices = len(jax.local_devices())
    print(f"paper-stabilized, {args.steps} RK4 steps, float64, {devices} host devices")
    print(f"{'members':>8}{'block':>7}{'fwd s':>9}{'(median)':>10}{'grad s':>9}{'(median)':>10}{'ratio':>7}")
    rows = []
    for members in args.members:
        blocks = sorted({min(b, -(-members // devices)) for b in args.blocks})
        engines = {}
        for block in blocks:
            eng, u = engine(members, args.steps, block)
            eng(u, gradient=False), eng(u, gradient=True)  # compile both
            engines[block] = (eng, u)
        times = {block: ([], []) for block in blocks}
        for _ in range(args.rounds):
            for block, (eng, u) in engines.items():
                for gradient, store in ((False, times[block][0]), (True, times[block][1])):
                    t0 = time.perf_counter()
                    eng(u, gradient=gradient)  # returns NumPy arrays: the work is done
                    store.append(time.perf_counter() - t0)
        for block, (fwd, grad) in times.items():
            row = {
                "members": members,
                "block": block,
                "steps": args.steps,
                "devices": devices,
                "forward_s": min(fwd),
                "forward_median_s": statistics.median(fwd),
                "gradient_s": min(grad),
                "gradient_median_s": statistics.median(grad),
                "ratio": min(grad) / min(fwd),
            }
            rows.append(row)
            print(
                f"{members:>8}{block:>7}{row['forward_s']:>9.3f}{row['forward_median_s']:>10.3f}"
                f"{row['gradient_s']:>9.3f}{row['gradient_median_s']:>10.3f}{row['ratio']:>7.2f}",
                flush=True,
            )
    return write_json(args.json, {"rows": rows, "member_blocks": ensemble.MEMBER_BLOCKS})


if __name__ == "__main__":
    main()
