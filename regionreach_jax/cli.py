"""Command line: ``regionreach simulate [FILE | --preset NAME] --out DIR``.

Mirrors the Python API: ``simulate`` is :func:`regionreach_jax.simulate` on
:func:`load_scenario` / :func:`preset`, followed by :meth:`Result.save` and the figures.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import warnings


def _enable_dtype(f32: bool):
    import jax

    if not f32:  # the model is stiff: float64 by default
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    return jnp.float32 if f32 else jnp.float64


def _setup_jax(args):
    """float64 unless --f32, and the persistent compile cache (before the first compile).
    The console script turns the cache on by default; ``main([...])`` from Python only when
    --compile-cache is given, so a caller's process keeps its own JAX settings."""
    dtype = _enable_dtype(args.f32)
    if args.own_process or args.compile_cache is not None:
        from . import compile_cache

        compile_cache.enable(args.compile_cache)
    return dtype


def _load(args):
    from .scenario import load_scenario, preset

    if args.file and args.preset:
        raise ValueError("give a scenario FILE or --preset, not both")
    options = {}
    for name in ("num_robots", "seed"):
        value = getattr(args, name, None)
        if value is not None:
            if args.preset not in ("swarm", "swarm3d"):
                raise ValueError(f"--{name.replace('_', '-')} is an option of --preset swarm or swarm3d")
            options[name] = value
    scenario = load_scenario(args.file) if args.file else preset(args.preset or "paper", **options)
    overrides = {}
    if getattr(args, "interactions", None):
        overrides["options.interactions"] = args.interactions
    if args.t_final is not None:
        overrides["t_final"] = args.t_final
    if args.dt is not None:
        overrides["dt"] = args.dt
    for name in ("integrator", "rtol"):
        if getattr(args, name, None) is not None:
            overrides[f"options.{name}"] = getattr(args, name)
    return scenario.replace(**overrides) if overrides else scenario


def cmd_simulate(args) -> int:
    dtype = _setup_jax(args)
    from . import plotting
    from .simulation import control_inputs, simulate, summary_lines

    scenario = _load(args)
    # The adaptive pairs run on all pairs only, and the recheck's rtol of 1e-8 is below
    # float32's round-off: neighbour-list and --f32 runs keep their own verdict.
    recheck = args.recheck and not args.f32 and not scenario.config().uses_neighbor_list
    result = simulate(scenario, dtype=dtype, progress=not args.quiet, recheck=recheck)
    out = result.save(args.out)
    plotting.fig1(result, out / "figure.png")
    plotting.diagnostics(result, control_inputs(result), out / "diagnostics.png")
    summary = summary_lines(result)
    (out / "summary.txt").write_text("\n".join(summary) + "\n")
    print("\n".join(summary))
    written = "metrics.json, trajectory.npz, scenario.toml, figure.png, diagnostics.png, summary.txt"
    if args.animate:
        from .animation import animate

        written += ", " + animate(out, out / "animation.gif", progress=not args.quiet).name
    print(f"wrote {out}/: {written}")
    return 0


def cmd_animate(args) -> int:
    from .animation import animate

    path = animate(
        args.dir,
        args.out,
        fps=args.fps,
        every=args.every,
        max_frames=args.max_frames,
        max_robots=args.max_robots,
        progress=not args.quiet,
    )
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


def _use_all_cores(args):
    """On CPU one XLA program uses about one core: split ensembles over one host device per
    core (unless the user set XLA_FLAGS). Must run before JAX initialises its backend, so only
    a real command line does it: ``main([...])`` called from Python (a notebook, a test) leaves
    the caller's environment alone, where the flag could no longer take effect anyway."""
    import os

    if not args.own_process:
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        count = os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def _process(args):
    """``--process INDEX COUNT`` or ``--process slurm`` -> ``(index, count)`` (or None)."""
    if not args.process:
        return None
    from .sweeps import slurm_process

    if args.process == ["slurm"]:
        return slurm_process()
    if len(args.process) != 2 or not all(value.isdigit() for value in args.process):
        raise ValueError(f"--process: expected INDEX COUNT or slurm, got {' '.join(args.process)}")
    index, count = map(int, args.process)
    if not 0 <= index < count:
        raise ValueError(f"--process {index} {count}: expected 0 <= INDEX < COUNT")
    return index, count


def cmd_sweep(args) -> int:
    if args.dask and args.process:
        raise ValueError("--dask and --process: give one (Dask's scheduler shares the chunks out itself)")
    process = _process(args)
    if args.dask:
        from .dask_cluster import parse_target

        parse_target(args.dask)  # a bad target fails before JAX starts
    else:
        _use_all_cores(args)  # with --dask the workers compute, each with its own devices
    dtype = _setup_jax(args)
    from . import sweeps as sweep_lib

    spec = sweep_lib.load_sweep(args.file)
    if args.recheck is not None:  # asked for on the command line: on (the file's options) or off
        spec = sweep_lib.with_recheck(spec, (spec.recheck or True) if args.recheck else False)
    options = {"chunk_size": args.chunk_size, "dtype": dtype, "progress": not args.quiet}
    try:
        if args.dask:
            from .dask_cluster import client

            with client(args.dask, cache=args.compile_cache) as dask_client:
                executor = dask_client.get_executor(retries=args.retries)
                rows = sweep_lib.sweep(spec, args.out, executor=executor, **options)
        else:
            rows = sweep_lib.sweep(spec, args.out, process=process, **options)
    except sweep_lib.ChunksFailed as err:
        print(f"regionreach: error: {err}", file=sys.stderr)
        return 1
    print("\n".join(sweep_lib.summary_lines(rows, metric=args.metric)))
    if process is not None and process[1] > 1:
        state = sweep_lib.read_state(args.out)
        print(
            f"process {process[0]} of {process[1]}: its chunks are done; {len(rows)} of "
            f"{spec.num_members} members are in {args.out}/chunks/. Once every process has ended: "
            f"regionreach sweep-collect {args.out} ({state['num_chunks']} chunks)"
        )
        return 0
    print(f"wrote {args.out}/results.csv ({len(rows)} rows), sweep.toml, base_scenario.toml")
    return 0


def cmd_sweep_collect(args) -> int:
    from . import sweeps as sweep_lib

    rows = sweep_lib.collect(None, args.dir)
    print("\n".join(sweep_lib.summary_lines(rows, metric=args.metric)))
    print(f"wrote {args.dir}/results.csv ({len(rows)} rows)")
    return 0


def cmd_plot_sweep(args) -> int:
    import csv

    from . import plotting

    folder = pathlib.Path(args.dir)
    table = folder / "results.csv"
    if not table.exists():
        raise ValueError(f"{table} not found: run `regionreach sweep FILE --out {folder}` first")
    with table.open() as fh:
        rows = list(csv.DictReader(fh))
    name = f"sweep_{args.metric}_{args.x}_{args.y}.png".replace("/", "_")
    plotting.sweep_map(rows, args.x, args.y, args.metric, folder / name)
    print(f"wrote {folder / name}")
    return 0


def cmd_tune(args) -> int:
    _use_all_cores(args)
    dtype = _setup_jax(args)
    from . import population
    from . import tuning as tune_lib

    spec = tune_lib.load_tune(args.file)
    options = {"steps": args.steps, "dtype": dtype, "progress": not args.quiet}
    options |= {"screen": args.screen, "search": args.search, "confirm_t_final": args.confirm_t_final}
    result = population.tune(spec, args.out, **options)
    print("\n".join(population.summary_lines(result)))
    print(
        f"wrote {args.out}/: history.csv, population.csv, tuned.toml, final_metrics.json, "
        "tune_summary.json, loss_curve.png, before_after.png, checkpoint.npz"
        + "".join(f", {d}/" for d in ("search", "screen") if (pathlib.Path(args.out) / d).exists())
    )
    return 0


BENCHMARKS = (
    "scaling",
    "sweep_throughput",
    "gradient_cost",
    "single_run",
    "integrators",
    "diffrax_comparison",
    "cli_latency",
    "dask_sweep",
)


def cmd_bench(args, extra) -> int:
    """Run a script of the checkout's ``benchmarks/`` folder (they are not installed)."""
    import subprocess

    script = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / f"{args.name}.py"
    if not script.exists():
        raise ValueError(f"{script} not found: `regionreach bench` runs from a source checkout")
    command = [sys.executable, str(script), *extra]
    if args.json:
        command += ["--json", args.json]
    return subprocess.call(command)


def cmd_report(args) -> int:
    _use_all_cores(args)
    args.f32 = False
    _setup_jax(args)
    from . import report

    settings = report.Settings.quick() if args.quick else report.Settings()
    report.reproduction(args.out, data_dir=args.data, settings=settings, progress=not args.quiet)
    return 0


def _add_run_options(command) -> None:
    """Options shared by the commands that run simulations."""
    command.add_argument("--f32", action="store_true", help="float32 (default float64)")
    command.add_argument("--quiet", action="store_true", help="no progress bar")
    command.add_argument(
        "--compile-cache",
        metavar="DIR",
        help="persistent compile cache folder ('' disables; default $REGIONREACH_COMPILE_CACHE, "
        "else the user cache folder: see the README)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="regionreach", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run one scenario and write metrics, trajectory and figures")
    sim.add_argument("file", nargs="?", help="scenario file (.toml or .json)")
    sim.add_argument("--preset", help="built-in scenario, e.g. 'paper'")
    sim.add_argument("--out", required=True, help="output folder")
    sim.add_argument("--t-final", type=float, help="override t_final [s]")
    sim.add_argument("--dt", type=float, help="override the RK4 step (adaptive: the save grid's unit)")
    sim.add_argument(
        "--integrator", choices=["rk4", "tsit5", "dopri5"], help="override options.integrator (default rk4)"
    )
    sim.add_argument("--rtol", type=float, help="override options.rtol (adaptive integrators)")
    sim.add_argument("--num-robots", type=int, help="--preset swarm/swarm3d: number of robots")
    sim.add_argument(
        "--seed", type=int, help="--preset swarm/swarm3d: seed of the lattice jitter and the pinned robots"
    )
    sim.add_argument(
        "--interactions",
        choices=["auto", "all-pairs", "neighbor-list"],
        help="collision sums over all pairs or a neighbour list (default: the scenario's, auto by N)",
    )
    sim.add_argument("--animate", action="store_true", help="also write animation.gif (see `animate`)")
    sim.add_argument(
        "--no-recheck",
        dest="recheck",
        action="store_false",
        help="keep a stopped RK4 run's verdict without rerunning it adaptively (default: rerun "
        "with tsit5, rtol 1e-8, and report both verdicts)",
    )
    _add_run_options(sim)
    sim.set_defaults(func=cmd_simulate)

    an = sub.add_parser("animate", help="animate a `simulate` output folder as a GIF or MP4")
    an.add_argument("dir", help="a folder written by `regionreach simulate`")
    an.add_argument("--out", help="FILE.gif or FILE.mp4 (default DIR/animation.gif; MP4 needs ffmpeg)")
    an.add_argument("--fps", type=int, default=20, help="frames per second (default 20)")
    an.add_argument("--every", type=int, help="one frame every K saved rows (default: fit --max-frames)")
    an.add_argument("--max-frames", type=int, default=200, help="at most this many frames (default 200)")
    an.add_argument("--max-robots", type=int, default=200, help="details for a sample of this many robots")
    an.add_argument("--quiet", action="store_true", help="no progress bar")
    an.set_defaults(func=cmd_animate)
    sw = sub.add_parser("sweep", help="run a batched sweep of scenarios (resumable)")
    sw.add_argument("file", help="sweep file (.toml)")
    sw.add_argument("--out", required=True, help="output folder (rerun with the same folder to resume)")
    sw.add_argument("--chunk-size", type=int, help="members per compiled batch (default: from memory)")
    sw.add_argument("--metric", default="final_max_velocity_error", help="rank members by this metric")
    sw.add_argument(
        "--process",
        nargs="+",
        metavar="INDEX COUNT | slurm",
        help="run chunks INDEX, INDEX+COUNT, ... of a sweep that COUNT processes share through --out "
        "(slurm: from the job array's task id and count); then `regionreach sweep-collect DIR`",
    )
    sw.add_argument(
        "--dask",
        metavar="local:N | tcp://HOST:PORT",
        help="run the chunks on Dask: a local cluster of N worker processes (the cores split among "
        "them), or a running scheduler; needs pip install -e '.[dask]'",
    )
    sw.add_argument(
        "--retries", type=int, default=1, help="--dask: reruns of a chunk that raised (default 1)"
    )
    recheck = sw.add_mutually_exclusive_group()
    recheck.add_argument(
        "--recheck",
        action="store_true",
        default=None,
        help="rerun every member that stops under RK4 with the adaptive integrator (tsit5, rtol 1e-8); "
        "its verdict becomes `status`, RK4's is kept as `rk4_status` (the default unless the file "
        "sets recheck, the base is adaptive or uses a neighbour list, or --f32)",
    )
    recheck.add_argument(
        "--no-recheck",
        dest="recheck",
        action="store_false",
        help="keep RK4's verdicts without rerunning the stopped members",
    )
    _add_run_options(sw)
    sw.set_defaults(func=cmd_sweep)
    sc = sub.add_parser("sweep-collect", help="write results.csv of a sweep whose chunks ran elsewhere")
    sc.add_argument("dir", help="a sweep's output folder (e.g. after a Slurm job array)")
    sc.add_argument("--metric", default="final_max_velocity_error", help="rank members by this metric")
    sc.set_defaults(func=cmd_sweep_collect)
    ps = sub.add_parser("plot-sweep", help="heatmap (grid) or scatter (random) of a sweep's results")
    ps.add_argument("dir", help="a sweep's output folder")
    ps.add_argument("--x", required=True, help="axis on x (a column of results.csv)")
    ps.add_argument("--y", required=True, help="axis on y")
    ps.add_argument("--metric", default="final_max_velocity_error", help="metric to colour by")
    ps.set_defaults(func=cmd_plot_sweep)
    tu = sub.add_parser(
        "tune", help="tune gains: a CMA-ES search, then gradient descent through the rollout (resumable)"
    )
    tu.add_argument("file", help="tune file (.toml)")
    tu.add_argument("--out", required=True, help="output folder (rerun with the same folder to resume)")
    tu.add_argument("--steps", type=int, help="optimiser steps (default: the file's optimizer.steps)")
    tu.add_argument(
        "--screen",
        type=int,
        metavar="N",
        help="first a search of N rollouts (population.search), then refine its top k by gradients",
    )
    tu.add_argument(
        "--search",
        choices=["cma-es", "random"],  # tuning.SEARCHES (not imported: the parser stays jax-free)
        help="the search before the refinement (default: the file's population.search, else cma-es)",
    )
    tu.add_argument(
        "--confirm-t-final",
        type=float,
        metavar="T",
        help="rerun the members meeting every claim at the horizon over T s and prefer those that "
        "still do (default: the file's options.confirm_t_final)",
    )
    _add_run_options(tu)
    tu.set_defaults(func=cmd_tune)
    be = sub.add_parser("bench", help="run a benchmark of benchmarks/ (further options go to the script)")
    be.add_argument("name", choices=BENCHMARKS)
    be.add_argument("--json", help="also write the figures as JSON")
    be.set_defaults(func=cmd_bench)
    rep = sub.add_parser("report", help="regenerate a report (reproduction: docs/REPRODUCTION.md)")
    rep.add_argument("name", choices=["reproduction"], help="which report")
    rep.add_argument("--out", required=True, help="folder for the markdown, figures and JSON (e.g. docs/)")
    rep.add_argument("--data", help="folder for the raw sweep tables (default OUT/reproduction_data)")
    rep.add_argument("--quick", action="store_true", help="tiny sizes and 2 s horizons (a smoke test)")
    rep.add_argument("--quiet", action="store_true", help="no progress bars")
    rep.add_argument("--compile-cache", metavar="DIR", help="persistent compile cache folder ('' disables)")
    rep.set_defaults(func=cmd_report)
    return parser


def _terse(show):
    """``warnings.showwarning`` printing the package's own warnings as one line, as errors are
    (a source line of ``simulation.py`` tells a command-line user nothing); others as before."""
    package = pathlib.Path(__file__).resolve().parent

    def shown(message, category, filename, lineno, file=None, line=None):
        if package in pathlib.Path(filename).resolve().parents:
            print(f"regionreach: warning: {message}", file=sys.stderr)
        else:
            show(message, category, filename, lineno, file, line)

    return shown


def main(argv=None) -> int:
    args, extra = build_parser().parse_known_args(argv)
    args.own_process = argv is None  # the console script, not a call from Python
    if extra and args.func is not cmd_bench:
        build_parser().parse_args(argv)  # reports the unknown arguments and exits
    with warnings.catch_warnings():
        warnings.showwarning = _terse(warnings.showwarning)
        try:
            return args.func(args, extra) if args.func is cmd_bench else args.func(args)
        except (ValueError, FileNotFoundError) as err:
            print(f"regionreach: error: {err}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
