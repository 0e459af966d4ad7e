"""Where the wall time of ``regionreach simulate --preset paper-stabilized`` goes.

Each repeat starts fresh processes, as a user's command does, and the repeats interleave:

- a phase probe: import, the first ``simulate`` (compile + rollout), a second ``simulate``
  (the rollout alone; compile = first - second), ``Result.save``, ``fig1``, ``diagnostics``
  and, with ``--animate``, a 200-frame GIF;
- the whole command, ``regionreach simulate --preset paper-stabilized --quiet``;
- the same with ``--t-final 0.03`` (compile, start-up and figures with almost no rollout).

This checkout runs the probe with the persistent compile cache off, cold (an empty cache
folder) and warm (the folder the cold probe filled), and each command with the cache off
and warm (after one untimed call); a baseline runs without a cache.

Reports the median and the range over repeats; float64, the CLI's default. With
``--baseline DIR`` (a checkout of another revision, e.g. ``git worktree add /tmp/old REV``)
the same probes time that code too, interleaved with this checkout's, side by side.

    python benchmarks/cli_latency.py [--repeats 5] [--animate] [--baseline DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from timing import write_json  # noqa: E402

PROBE = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
if sys.argv[3]:
    from regionreach_jax import compile_cache
    compile_cache.enable(sys.argv[3])
import regionreach_jax as rr
from regionreach_jax import plotting
from regionreach_jax.simulation import control_inputs
t1 = time.perf_counter()
scenario = rr.preset("paper-stabilized")
rr.simulate(scenario, progress=False)
t2 = time.perf_counter()
result = rr.simulate(scenario, progress=False)
t3 = time.perf_counter()
out = result.save(sys.argv[1])
t4 = time.perf_counter()
plotting.fig1(result, out / "figure.png")
t5 = time.perf_counter()
plotting.diagnostics(result, control_inputs(result), out / "diagnostics.png")
t6 = time.perf_counter()
phases = {"import": t1 - t0, "compile": (t2 - t1) - (t3 - t2), "rollout": t3 - t2, "save": t4 - t3,
          "fig1": t5 - t4, "diagnostics": t6 - t5, "figures": t6 - t4}
if sys.argv[2] == "1":
    from regionreach_jax.animation import animate
    animate(out, out / "animation.gif")
    phases["animation"] = time.perf_counter() - t6
print(json.dumps(phases))
"""


ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cli(env: dict, out: str, *extra: str) -> float:
    command = [sys.executable, "-P", "-m", "regionreach_jax.cli", "simulate", "--preset", "paper-stabilized"]
    t0 = time.perf_counter()
    subprocess.run([*command, "--out", out, "--quiet", *extra], check=True, capture_output=True, env=env)
    return time.perf_counter() - t0


def _environment(checkout: pathlib.Path) -> dict:
    """The package imported from ``checkout`` (``-P`` keeps the working folder off sys.path)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = str(checkout)
    return env


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--animate", action="store_true", help="also time a 200-frame GIF")
    parser.add_argument("--baseline", type=pathlib.Path, help="another checkout to time side by side")
    parser.add_argument("--json", type=pathlib.Path, help="also write the figures as JSON")
    args = parser.parse_args(argv)

    versions = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    samples: dict[tuple[str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for version, checkout in versions.items():
                env = _environment(checkout)
                animate = "1" if args.animate and version == "this" else "0"
                caches = {"": ""} if version == "baseline" else {"": "", "[cold]": "fresh", "[warm]": "again"}
                folder = ""
                for label, mode in caches.items():
                    folder = f"{tmp}/cache{repeat}" if mode else ""
                    if mode == "fresh":
                        shutil.rmtree(folder, ignore_errors=True)
                    done = subprocess.run(
                        [
                            sys.executable,
                            "-P",
                            "-c",
                            PROBE,
                            f"{tmp}/probe",
                            animate if not mode else "0",
                            folder,
                        ],
                        check=True,
                        capture_output=True,
                        text=True,
                        env=env,
                    )
                    for key, value in json.loads(done.stdout.strip().splitlines()[-1]).items():
                        samples.setdefault((version, key + label), []).append(value)
                cache = [] if version == "baseline" else ["--compile-cache", ""]
                samples.setdefault((version, "cli_30s"), []).append(_cli(env, f"{tmp}/full", *cache))
                short = _cli(env, f"{tmp}/short", "--t-final", "0.03", *cache)
                samples.setdefault((version, "cli_0.03s"), []).append(short)
                if version == "this":  # the default: the cache on, warm (a first call fills it)
                    warm = ["--compile-cache", folder]
                    _cli(env, f"{tmp}/full", *warm)
                    _cli(env, f"{tmp}/short", "--t-final", "0.03", *warm)
                    samples.setdefault((version, "cli_30s[warm]"), []).append(_cli(env, f"{tmp}/full", *warm))
                    short = _cli(env, f"{tmp}/short", "--t-final", "0.03", *warm)
                    samples.setdefault((version, "cli_0.03s[warm]"), []).append(short)
            print(f"repeat {repeat + 1}/{args.repeats} done", file=sys.stderr)

    rows = [
        {
            "version": version,
            "checkout": str(versions[version]),
            "phase": key,
            "median_s": float(np.median(v)),
            "min_s": float(np.min(v)),
            "max_s": float(np.max(v)),
        }
        for (version, key), v in samples.items()
    ]
    print(f"regionreach simulate --preset paper-stabilized (30 s, 3001 saved rows), {args.repeats} repeats")
    print(f"{'version':<10}{'phase':<20}{'median s':>10}{'range s':>18}")
    phases = list(dict.fromkeys(row["phase"] for row in rows))
    for row in sorted(rows, key=lambda r: (phases.index(r["phase"]), r["version"] != "this")):
        print(
            f"{row['version']:<10}{row['phase']:<20}{row['median_s']:>10.2f}"
            f"{row['min_s']:>9.2f} - {row['max_s']:<6.2f}"
        )
    figures = {
        "scenario": "paper-stabilized",
        "repeats": args.repeats,
        "rows": rows,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }
    return write_json(args.json, figures)


if __name__ == "__main__":
    main()
