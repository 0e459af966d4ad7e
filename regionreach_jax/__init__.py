"""regionreach_jax: distributed region-reaching control with collision avoidance, in JAX.

Public API::

    import regionreach_jax as rr
    result = rr.simulate(rr.preset("paper"))
    result.metrics, result.trajectory, result.event
"""

from .controller import Config, InitialConditions, Params, State, closed_loop, initial_state
from .graph import Graph, lambda_min, make_graph
from .integrate import STATUS_NAMES, Carry, Monitors, init_carry, rk4, rollout
from .metrics import status_names, summarize
from .scenario import Scenario, load_scenario, preset, resolve
from .simulation import Result, fig1_claims, simulate, theorem_condition
from .sweep import load_sweep, parse_sweep
from .tune import TuneResult, load_tune, parse_tune

__all__ = [
    "STATUS_NAMES",
    "Carry",
    "Config",
    "Graph",
    "InitialConditions",
    "Monitors",
    "Params",
    "Result",
    "Scenario",
    "TuneResult",
    "State",
    "closed_loop",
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
    "theorem_condition",
]
