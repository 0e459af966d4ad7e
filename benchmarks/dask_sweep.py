"""One process with 2 host devices against Dask with 2 worker processes of 1 device each,
on the same sweep, with a cold and a warm persistent compile cache.

    python benchmarks/dask_sweep.py [--sweep sweeps/paper_random.toml] [--samples N]
        [--repeats 3] [--chunk-size N] [--json PATH]

Each run is a fresh `regionreach sweep` command (what a user types), timed from start to
exit: interpreter and JAX start, the Dask cluster's start, compiles, every chunk and the
table. "cold" runs with an empty compile cache, "warm" right after with the cache the cold
run filled. Repeats interleave the engines; the table gives the median and [min-max].
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib

import tomli_w

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from timing import write_json  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
ENGINES = {
    "1 process x 2 devices": {"env": {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}, "args": []},
    "Dask 2 workers x 1 device": {"env": {}, "args": ["--dask", "local:2"]},
}


def run_once(sweep_file: pathlib.Path, engine: dict, cache: pathlib.Path, out: pathlib.Path, chunk) -> dict:
    command = [sys.executable, "-m", "regionreach_jax.cli", "sweep", str(sweep_file), "--out", str(out)]
    command += ["--quiet", "--compile-cache", str(cache), *engine["args"]]
    if chunk:
        command += ["--chunk-size", str(chunk)]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | engine["env"]
    start = time.perf_counter()
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr}")
    records = [json.loads(p.read_text()) for p in sorted((out / "chunks").glob("chunk_*.json"))]
    seconds = [r["seconds"] for r in records]
    return {
        "wall_s": wall,
        "chunks": len(records),
        "chunk_s": seconds,
        "writers": len({r["writer"]["pid"] for r in records}),
    }


def median_range(values) -> str:
    return f"{statistics.median(values):7.1f} [{min(values):.1f}-{max(values):.1f}]"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", type=pathlib.Path, default=ROOT / "sweeps" / "paper_random.toml")
    parser.add_argument("--samples", type=int, help="override the sweep's random sample count")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--chunk-size", type=int, help="members per chunk (default: the CLI's)")
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    work = pathlib.Path(tempfile.mkdtemp(prefix="dask-sweep-bench-"))
    sweep_file = args.sweep
    data = tomllib.loads(args.sweep.read_text())
    if args.samples:
        data["samples"] = args.samples
        sweep_file = work / args.sweep.name
        sweep_file.write_text(tomli_w.dumps(data))
    members = data.get("samples")
    print(f"{args.sweep.name}: {members} members, {os.cpu_count()} cores, {args.repeats} interleaved repeats")
    runs: dict = {(name, phase): [] for name in ENGINES for phase in ("cold", "warm")}
    for repeat in range(args.repeats):
        for name, engine in ENGINES.items():
            cache = work / f"cache-{repeat}-{len(runs)}-{name.split()[0]}"
            for phase in ("cold", "warm"):
                out = work / f"out-{repeat}-{name.split()[0]}-{phase}"
                runs[name, phase].append(run_once(sweep_file, engine, cache, out, args.chunk_size))
                print(
                    f"  repeat {repeat} {name:<26} {phase}: {runs[name, phase][-1]['wall_s']:.1f} s",
                    flush=True,
                )
    print(f"\n{'engine':<28}{'cache':<7}{'wall s':>22}{'members/s':>12}{'chunks':>8}{'chunk s (sum)':>15}")
    rows = []
    for (name, phase), results in runs.items():
        walls = [r["wall_s"] for r in results]
        rate = members / statistics.median(walls)
        busy = statistics.median(sum(r["chunk_s"]) for r in results)
        print(
            f"{name:<28}{phase:<7}{median_range(walls):>22}{rate:12.1f}{results[0]['chunks']:8d}{busy:15.1f}"
        )
        rows.append(
            {
                "engine": name,
                "cache": phase,
                "wall_s": walls,
                "median_wall_s": statistics.median(walls),
                "members_per_s": rate,
                "chunks": results[0]["chunks"],
                "chunk_seconds": [r["chunk_s"] for r in results],
            }
        )
    return write_json(
        args.json, {"sweep": args.sweep.name, "members": members, "cores": os.cpu_count(), "rows": rows}
    )


if __name__ == "__main__":
    main()
