"""regionreach_jax: distributed region-reaching control with collision avoidance, in JAX.

Public API (the CLI calls the same functions)::

    import regionreach_jax as rr
    result = rr.simulate(rr.preset("paper"))               # regionreach simulate
    result.metrics, result.trajectory, result.event
    rows = rr.sweep(rr.load_sweep("sweeps/paper_K_l.toml"), "out/K_l")   # regionreach sweep
    tuned = rr.tune(rr.load_tune("sweeps/tune_paper.toml"), "out/tune")  # regionreach tune
    rr.animate("out/paper")                                 # regionreach animate
    rr.define_model("arm3", dim=3, num_params=..., ...)     # a user's robot, by name

The modules hold one job each: ``scenario`` (scenario files, presets), ``simulation``
(one run), ``sweeps`` (sweep files, members, rows), ``ensemble`` (the batched engine),
``chunks`` and ``executors`` (a sweep's folder and where its chunks run), ``tuning`` (tune
files, the loss), ``population`` (the tuner), ``integrate`` and ``solvers`` (the
time-stepping core), ``controller``, ``robots``, ``graph``, ``regions``, ``collision``,
``neighbors`` (the model). Importing the package sets XLA:CPU options (``xla_setup``: a
time-stepping loop compiled as one kernel), so import it before running JAX computations;
``malloc_setup`` holds opt-in glibc malloc options (large temporaries reuse their memory).
"""

from . import malloc_setup, xla_setup  # noqa: F401  (first: before JAX's backend and threads start)
from .controller import Config, InitialConditions, Params, State, closed_loop, initial_state
from .graph import Graph, lambda_min, make_graph
from .integrate import STATUS_NAMES, Carry, Monitors, init_carry, rk4, rollout
from .metrics import status_names, summarize
from .population import TuneResult, tune
from .robots import RobotModel, define_model
from .scenario import Scenario, load_scenario, preset, resolve
from .simulation import Result, fig1_claims, simulate, theorem_condition
from .sweeps import load_sweep, parse_sweep, sweep
from .tuning import load_tune, parse_tune


def __getattr__(name):
    # animate needs matplotlib's animation writers: imported on first use, not with the package.
    if name == "animate":
        from .animation import animate

        return animate
    raise AttributeError(f"module 'regionreach_jax' has no attribute {name!r}")


__all__ = [
    "STATUS_NAMES",
    "Carry",
    "Config",
    "Graph",
    "InitialConditions",
    "Monitors",
    "Params",
    "Result",
    "RobotModel",
    "Scenario",
    "TuneResult",
    "State",
    "animate",
    "closed_loop",
    "define_model",
    "fig1_claims",
    "init_carry",
    "initial_state",
    "lambda_min",
    "load_scenario",
    "load_sweep",
    "load_tune",
    "make_graph",
    "parse_sweep",
    "parse_tune",
    "preset",
    "resolve",
    "rk4",
    "rollout",
    "simulate",
    "status_names",
    "summarize",
    "sweep",
    "theorem_condition",
    "tune",
]
