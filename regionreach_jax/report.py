"""The reproduction report: every number and figure of ``docs/REPRODUCTION.md`` from one call.

``reproduction(out_dir)`` (CLI: ``regionreach report reproduction --out docs/``) runs the
literal model, finds what runs away first, maps its survival over (η, γ) and over α0, runs
each modification alone, the ``paper-stabilized`` set and the set minus each of its parts,
checks the working set at dt and dt/2 and over seeded initial perturbations, searches the
literal model's gains at random, and writes the markdown, its figures and a JSON of every
number. Raw sweep tables go to ``data_dir`` (resumable, like any sweep).

One module for one document (about 690 lines): each section's runs sit beside the text that
reports them, so a number and its sentence change together.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from . import plotting
from .integrate import STATUS_NAMES
from .scenario import Scenario, preset
from .simulation import Result, control_inputs, fig1_claims, reference_along, simulate, theorem_condition
from .sweeps import parse_sweep, recheck_summary, sweep

LAST_WINDOW = 5.0  # seconds over which the "last-5-s" velocity error is taken

# One modification at a time on the literal model: (name, what it is, dotted overrides).
ALONE = [
    ("estimator_kappa = 300", "position feedback −κ e_i in ẇ_i", {"modifications.estimator_kappa": 300.0}),
    ("coupling = none", "drop (1/ρ_i) Δω_i from ẇ_i", {"modifications.coupling": "none"}),
    (
        "coupling = floored, ρ_min = 0.5",
        "(1/max(ρ_i, ρ_min)) Δω_i",
        {"modifications.coupling": "floored", "modifications.rho_min": 0.5},
    ),
    ("gain_law = frozen", "α_i, β_i held at α0, β0", {"modifications.gain_law": "frozen"}),
    (
        "gain_law = projection [0.5, 3]",
        "smooth projection of α̇, β̇ onto [g_min, g_max]",
        {
            "modifications.gain_law": "projection",
            "modifications.gain_min": 0.5,
            "modifications.gain_max": 3.0,
        },
    ),
    (
        "gain_law = sigma, σ = 1",
        "leakage −σ(α_i − α0), −σ(β_i − β0)",
        {"modifications.gain_law": "sigma", "modifications.sigma": 1.0},
    ),
    ("region_margin = 0.35", "aim at the region shrunk by 0.35", {"modifications.region_margin": 0.35}),
    ("repulsion_range = 0.7", "repel within R_c = 0.7 > R", {"modifications.repulsion_range": 0.7}),
    ("K = 10, Γ = 10", "retuned gains only", {"gains.K": [10.0, 10.0], "gains.Gamma": [10.0] * 4}),
]

# The working set minus one part (each row puts one part back to the paper's reading).
MINUS_ONE = [
    ("without estimator_kappa", {"modifications.estimator_kappa": 0.0}),
    ("coupling = paper", {"modifications.coupling": "paper"}),
    (
        "coupling = floored (ρ_min = 0.5) instead of none",
        {"modifications.coupling": "floored", "modifications.rho_min": 0.5},
    ),
    ("gain_law = paper", {"modifications.gain_law": "paper"}),
    (
        "gain_law = sigma (σ = 1) instead of frozen",
        {"modifications.gain_law": "sigma", "modifications.sigma": 1.0},
    ),
    (
        "gain_law = projection [0.5, 3] instead of frozen",
        {
            "modifications.gain_law": "projection",
            "modifications.gain_min": 0.5,
            "modifications.gain_max": 3.0,
        },
    ),
    ("without region_margin", {"modifications.region_margin": 0.0}),
    ("without repulsion_range", {"modifications.repulsion_range": 0.0}),
    ("paper gains K = 3, Γ = 1", {"gains.K": [3.0, 3.0], "gains.Gamma": [1.0] * 4}),
]

TABLE_COLUMNS = [
    ("survival [s]", "survival"),
    ("min dist", "min_distance"),
    ("inside at end", "fraction_inside_final"),
    ("final min dist", "final_min_distance"),
    ("final vel err", "final_max_velocity_error"),
    ("last-5-s vel err", "last_window_velocity_error"),
    ("max α", "max_alpha"),
    ("max β", "max_beta"),
    ("claims", "claims_held"),
]


def last_window_velocity_error(result: Result, window: float = LAST_WINDOW) -> float | None:
    """``max_{t >= t_final - window} max_i |v_i(t) − ẋ_0(t)|`` on the saved trajectory, or
    ``None`` if the run stopped before that window began."""
    traj = result.trajectory
    t_final = result.config.num_steps * result.config.dt
    if not result.metrics["completed"]:
        return None
    keep = traj["t"] >= t_final - window - 1e-9
    _, xd0 = reference_along(result.scenario, traj["t"][keep])
    return float(np.max(np.linalg.norm(traj["v"][keep] - xd0[:, None, :], axis=-1)))


def run_row(name: str, scenario: Scenario, dtype=None) -> tuple[dict, Result]:
    """Simulate ``scenario`` and return its table row (the report's columns) and result."""
    result = simulate(scenario, dtype=dtype)
    m = result.metrics
    claims = fig1_claims(scenario, m)
    row = {
        "name": name,
        "survival": m["event_time"] if m["event_time"] is not None else m["final_time"],
        "completed": m["completed"],
        "event": result.event,
        "last_window_velocity_error": last_window_velocity_error(result),
        "claims_held": sum(c.held for c in claims) if m["completed"] else 0,
        "all_claims": m["completed"] and all(c.held for c in claims),
    }
    for key in (
        "min_distance",
        "fraction_inside_final",
        "final_min_distance",
        "final_max_velocity_error",
        "max_alpha",
        "max_beta",
        "min_rho",
        "max_abs_tau",
    ):
        row[key] = m[key]
    return row, result


def escape_analysis(result: Result, factor: float = 1e3) -> dict:
    """When each candidate quantity first grew ``factor``-fold (over max(1, its value at t = 0)).

    Quantities (max over robots): ``1/ρ_i = exp(η I_i)``, ``α_i``, ``β_i``, the estimator
    offsets ``‖z_i − x_0‖`` and ``‖w_i − ẋ_0‖``, and the speed ``‖v_i‖`` (no ``|`` in the
    names: they go into markdown tables).
    """
    traj = result.trajectory
    t = traj["t"]
    eta = result.scenario.data["gains"]["eta"]
    x0, xd0 = reference_along(result.scenario, t)
    with np.errstate(over="ignore"):
        series = {
            "1/ρ_i": np.max(np.exp(eta * traj["I"]), axis=1),
            "alpha": np.max(np.abs(traj["alpha"]), axis=1),
            "beta": np.max(np.abs(traj["beta"]), axis=1),
            "‖z_i − x_0‖": np.max(np.linalg.norm(traj["z"] - x0[:, None], axis=-1), axis=1),
            "‖w_i − ẋ_0‖": np.max(np.linalg.norm(traj["w"] - xd0[:, None], axis=-1), axis=1),
            "‖v_i‖": np.max(np.linalg.norm(traj["v"], axis=-1), axis=1),
        }
    out = {}
    for name, values in series.items():
        scale = max(1.0, float(values[0]))
        over = np.nonzero(values > factor * scale)[0]
        out[name] = {
            "initial": float(values[0]),
            "final": float(values[-1]),
            "time_grown": float(t[over[0]]) if len(over) else None,
        }
    order = sorted((v["time_grown"], k) for k, v in out.items() if v["time_grown"] is not None)
    return {"factor": factor, "quantities": out, "order": [k for _, k in order], "last_time": float(t[-1])}


_REUSED: list[str] = []  # sweeps whose chunks were already on disk in this run


RECHECK = {"max_steps": 20_000}
"""The report's sweeps recheck every RK4 stop adaptively (tsit5, rtol 1e-8, dt_min 1e-10);
a literal member that turns very stiff before it escapes would crawl through millions of
tiny steps, so the budget stops it (status ``max_steps``: not completed either way)."""


def _sweep_rows(data: dict, out: pathlib.Path, progress: bool) -> list[dict]:
    if (out / "chunks").exists() and any((out / "chunks").iterdir()):
        _REUSED.append(out.name)
    return sweep(parse_sweep(data | {"recheck": RECHECK}, source=str(out)), out, progress=progress)


def recheck_counts(rows: list[dict]) -> dict:
    """RK4's verdicts against the recheck's, for the report."""
    final = {name: sum(r["status"] == name for r in rows) for name in STATUS_NAMES.values()}
    rk4 = {name: sum(r["rk4_status"] == name for r in rows) for name in STATUS_NAMES.values()}
    return {"rk4": rk4, "final": final} | recheck_summary(rows)


def _claims_of_row(row: dict, r: float, R: float) -> bool:
    return (
        row["status"] == "completed"
        and row["min_distance"] > r
        and row["fraction_inside_final"] >= 1.0
        and row["final_min_distance"] > R
        and row["final_max_velocity_error"] <= 0.1
    )


def _survival_plot_1d(rows, key, path):
    import matplotlib.pyplot as plt

    xs = np.array([float(r[key]) for r in rows])
    stop = np.array(
        [float(r["event_time"] if r["event_time"] not in (None, "") else r["final_time"]) for r in rows]
    )
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogx(xs, stop, "o-", ms=3)
    ax.set_xlabel(key)
    ax.set_ylabel("survival time [s]")
    ax.set_title(f"literal model: survival time over {key}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclasses.dataclass
class Settings:
    """Sizes of the report's studies (``quick`` shrinks them for tests)."""

    t_final: float = 30.0
    map_size: int = 32
    map_t_final: float = 5.0
    alpha0_count: int = 48
    perturbations: int = 64
    x_scale: float = 0.2
    v_scale: float = 0.5
    search_samples: int = 256
    tune_t_final: float = 3.0
    tune_steps: int = 30

    @classmethod
    def quick(cls) -> Settings:
        return cls(
            t_final=2.0,
            map_size=4,
            map_t_final=1.5,
            alpha0_count=4,
            perturbations=4,
            search_samples=4,
            tune_steps=5,  # a look at the tuning study, not its result
        )


def reproduction(
    out_dir, *, data_dir=None, settings: Settings | None = None, progress: bool = True, log=print
) -> dict:
    """Regenerate the reproduction report into ``out_dir`` (markdown, figures, JSON)."""
    settings = settings or Settings()
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = pathlib.Path(data_dir) if data_dir is not None else out / "reproduction_data"
    data.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    _REUSED.clear()
    horizon = {"t_final": settings.t_final}
    report: dict = {"settings": dataclasses.asdict(settings), "backend": jax.default_backend()}

    log("1/7 literal model")
    paper = preset("paper").replace(**horizon)
    literal_row, literal = run_row("paper (literal)", paper)
    report["literal"] = {"row": literal_row, "metrics": literal.metrics, "escape": escape_analysis(literal)}
    report["theorem"] = theorem_condition(paper)
    plotting.fig1(literal, out / "repro_literal_fig1.png", title="paper preset (literal model)")
    plotting.diagnostics(literal, control_inputs(literal), out / "repro_literal_diagnostics.png")

    log("2/7 survival maps of the literal model")
    n = settings.map_size
    eta_gamma = _sweep_rows(
        {
            "base": "paper",
            "overrides": {"t_final": settings.map_t_final},
            "axes": {"gains.eta": {"logspace": [-1, 2, n]}, "gains.gamma": {"logspace": [0, 2, n]}},
        },
        data / "eta_gamma",
        progress,
    )
    plotting.sweep_map(
        eta_gamma,
        "gains.eta",
        "gains.gamma",
        "final_max_velocity_error",
        out / "repro_survival_eta_gamma.png",
    )
    alpha0 = _sweep_rows(
        {
            "base": "paper",
            "overrides": {"t_final": settings.map_t_final},
            "axes": {"gains.alpha0": {"logspace": [-2, 2, settings.alpha0_count]}},
        },
        data / "alpha0",
        progress,
    )
    _survival_plot_1d(alpha0, "gains.alpha0", out / "repro_survival_alpha0.png")

    def survival_summary(rows):
        stop = [r["event_time"] if r["event_time"] not in (None, "") else r["final_time"] for r in rows]
        best = int(np.argmax(stop))
        # How far the recheck's verdict moved each RK4 stop in time (rows as dicts or CSV cells).
        rechecked = [r for r in rows if r.get("rechecked") in (True, "True")]
        shift = [float(r["event_time"]) - float(r["rk4_event_time"]) for r in rechecked]
        return {
            "members": len(rows),
            "recheck_shift": [float(np.median(shift)), min(shift), max(shift)] if shift else None,
            "completed": sum(r["status"] == "completed" for r in rows),
            "median_survival": float(np.median(stop)),
            "longest_survival": float(stop[best]),
            "longest_member": rows[best],
            "recheck": recheck_counts(rows),
        }

    report["survival_eta_gamma"] = survival_summary(eta_gamma)
    report["survival_alpha0"] = survival_summary(alpha0)

    log("3/7 modifications one at a time, and the working set minus each part")
    stabilized = preset("paper-stabilized").replace(**horizon)
    rows_alone = [run_row(name, paper.replace(**ov))[0] | {"what": what} for name, what, ov in ALONE]
    work_row, working = run_row("paper-stabilized", stabilized)
    rows_minus = [run_row(name, stabilized.replace(**ov))[0] for name, ov in MINUS_ONE]
    report["alone"], report["stabilized"], report["minus_one"] = rows_alone, work_row, rows_minus
    plotting.fig1(working, out / "repro_stabilized_fig1.png", title="paper-stabilized")
    plotting.diagnostics(working, control_inputs(working), out / "repro_stabilized_diagnostics.png")

    log("4/7 the working set at dt and dt/2")
    half_row, half = run_row("paper-stabilized, dt/2", stabilized.replace(dt=stabilized.data["dt"] / 2))
    x_dt, x_half = working.trajectory["x"][-1], half.trajectory["x"][-1]
    report["dt_check"] = {
        "dt": stabilized.data["dt"],
        "row_half": half_row,
        "max_final_position_difference": float(np.max(np.linalg.norm(x_dt - x_half, axis=-1))),
    }

    log("5/7 robustness over seeded initial perturbations")
    r, R = stabilized.data["collision"]["r"], stabilized.data["collision"]["R"]
    robust = _sweep_rows(
        {
            "base": "paper-stabilized",
            "overrides": horizon,
            "initial_conditions": {
                "perturbations": settings.perturbations,
                "x_scale": settings.x_scale,
                "v_scale": settings.v_scale,
            },
        },
        data / "robustness",
        progress,
    )
    held = [_claims_of_row(row, r, R) for row in robust]
    report["robustness"] = {
        "members": len(robust),
        "all_claims": int(sum(held)),
        "share": float(np.mean(held)),
        "completed": sum(row["status"] == "completed" for row in robust),
        "worst_velocity_error": max(float(row["final_max_velocity_error"]) for row in robust),
        "worst_min_distance": min(float(row["min_distance"]) for row in robust),
        "x_scale": settings.x_scale,
        "v_scale": settings.v_scale,
        "recheck": recheck_counts(robust),
    }

    log("6/7 can retuning alone rescue the literal model? (random gain search)")
    search = _sweep_rows(
        {
            "base": "paper",
            "mode": "random",
            "samples": settings.search_samples,
            "seed": 1,
            "overrides": horizon,
            "axes": {
                "gains.eta": {"loguniform": [0.01, 100.0]},
                "gains.gamma": {"loguniform": [0.5, 200.0]},
                "gains.K[0]": {"loguniform": [0.5, 100.0]},
                "gains.K[1]": {"loguniform": [0.5, 100.0]},
                "gains.l[0]": {"loguniform": [0.01, 10.0]},
                "gains.alpha0": {"loguniform": [0.01, 10.0]},
                "gains.beta0": {"loguniform": [0.01, 10.0]},
            },
        },
        data / "literal_search",
        progress,
    )
    report["literal_search"] = survival_summary(search) | {
        "all_claims": int(sum(_claims_of_row(row, r, R) for row in search))
    }

    log("7/7 can the tuner rescue the literal model? (gradient descent on its gains)")
    report["literal_tuning"] = _tune_literal(settings, data / "literal_tuning", progress, horizon)

    log("writing the report")
    report["elapsed_s"] = time.perf_counter() - started
    report["reused_sweeps"] = list(_REUSED)
    (out / "reproduction.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    (out / "REPRODUCTION.md").write_text(render_markdown(report))
    log(f"wrote {out}/REPRODUCTION.md and its figures in {report['elapsed_s']:.0f} s")
    return report


def _tune_literal(settings: Settings, out: pathlib.Path, progress: bool, horizon: dict) -> dict:
    """Gradient descent on the literal model's gains over a short horizon, then the tuned
    gains over the full one."""
    from .population import member_values, tune
    from .tuning import parse_tune, tuned_scenario

    spec = parse_tune(
        {
            "base": "paper",
            "overrides": {"t_final": settings.tune_t_final},
            "parameters": {
                k: {}
                for k in ("gains.eta", "gains.gamma", "gains.K", "gains.alpha0", "gains.beta0", "gains.l[0]")
            },
            "loss": {"violation": 0.01, "window": min(1.0, settings.tune_t_final), "effort": 0.0},
            "optimizer": {"learning_rate": 0.1, "steps": settings.tune_steps},
            "options": {"checkpoint_every": 250},
        }
    )
    result = tune(spec, out, progress=progress, finish=False)  # one start: a population of one
    first, last = result.history[0], result.history[-1]
    tuned = member_values(result.final, 0)
    full_row, _ = run_row("literal model, tuned gains", tuned_scenario(spec, tuned).replace(**horizon))
    return {
        "horizon": settings.tune_t_final,
        "steps": last["step"],
        "loss_start": first["loss"],
        "loss_final": last["loss"],
        "t_stop_start": first["t_stop"],
        "t_stop_final": last["t_stop"],
        "completed_final": last["completed"],
        "tuned": tuned,
        "full_horizon": full_row,
    }


def _reused_note(report: dict) -> str:
    reused = report.get("reused_sweeps") or []
    return f" (reusing the finished sweeps {', '.join(reused)} from docs/reproduction_data)" if reused else ""


def _cell(value) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def _table(rows: list[dict], first: str = "variant") -> list[str]:
    head = [first] + [label for label, _ in TABLE_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["name"]] + [
            f"{row[key]}/4" if key == "claims_held" else _cell(row[key]) for _, key in TABLE_COLUMNS
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _tuning_paragraph(lt: dict, t_final: float) -> str:
    full = lt["full_horizon"]

    def show(v):
        return str([round(x, 3) for x in v]) if isinstance(v, list) else _cell(v)

    gains = ", ".join(f"{k} = {show(v)}" for k, v in lt["tuned"].items())
    outcome = (
        f"completes {t_final:g} s" if full["completed"] else f"still stops at t = {full['survival']:.3g} s"
    )
    ending = "completing" if lt["completed_final"] else f"stopping at t = {lt['t_stop_final']:.3g} s"
    return (
        f"Gradient descent (the tuner, Adam, {lt['steps']} steps) on η, γ, K, α0, β0, l_1 of the "
        f"literal model over a {lt['horizon']:g} s horizon takes the loss from {lt['loss_start']:.4g} "
        f"(the run stops at t = {lt['t_stop_start']:.3g} s) to {lt['loss_final']:.4g} ({ending}); "
        f"tuned gains: {gains}. Over the full {t_final:g} s the tuned literal model {outcome} and "
        f"meets {full['claims_held']}/4 claims."
        + (
            ""
            if lt["completed_final"]
            else " A run that stops gives the loss no gradient through its stop time, so while every "
            "run stops the descent wanders (the loss per step is in "
            "`reproduction_data/literal_tuning/history.csv`) and where it ends is not robust."
        )
    )


def _recheck_paragraph(report: dict) -> str:
    studies = {
        "η × γ map": report["survival_eta_gamma"]["recheck"],
        "α0 scan": report["survival_alpha0"]["recheck"],
        "random gain search": report["literal_search"]["recheck"],
        "robustness (paper-stabilized)": report["robustness"]["recheck"],
    }
    lines = [
        "### Are these verdicts the controller's or RK4's?",
        "",
        "Every member that stopped under RK4 (dt = 1e-3) in the sweeps of this report was rerun "
        "with the adaptive integrator (tsit5, rtol 1e-8, atol 1e-10, dt_min 1e-10, at most "
        f'{RECHECK["max_steps"]:,} step attempts; docs/simulate.md, "Integrators"). RK4\'s verdicts against '
        "the recheck's:",
        "",
        "| study | members | RK4 stops | still stopped after the recheck | now completed |",
        "|---|---|---|---|---|",
    ]
    for name, r in studies.items():
        stops = r["rk4"]["diverged"] + r["rk4"]["barrier_crossed"]
        completed = r["transitions"].get("diverged -> completed", 0) + r["transitions"].get(
            "barrier_crossed -> completed", 0
        )
        still = {}
        for key, n in r["transitions"].items():
            after = key.split(" -> ")[1]
            if after != "completed":
                still[after] = still.get(after, 0) + n
        kinds = ", ".join(f"{n} {after}" for after, n in sorted(still.items()))
        lines.append(
            f"| {name} | {sum(r['rk4'].values())} | {stops} | {stops - completed} "
            f"({kinds or 'none'}) | {completed} |"
        )
    literal_completed = sum(
        studies[k]["transitions"].get("diverged -> completed", 0)
        for k in ("η × γ map", "α0 scan", "random gain search")
    )
    lines += [
        "",
        (
            "The literal model's escapes hold: no RK4 stop of the literal model becomes a "
            "completed run under error control. Stalled: a finite-time escape, recognised from "
            "the accepted steps' windows shrinking toward a finite time (the escape watch) or from "
            "8 steps in a row forced at dt_min. Diverged: the state left the finite or threshold "
            "range under error control. max_steps: the step budget ran out first, the pair crawling at "
            "tiny steps as the 1/ρ_i coupling makes the loop ever stiffer before it escapes; that "
            "is not a completed run either, but strictly it is 'no verdict within the budget'."
            if literal_completed == 0
            else f"{literal_completed} literal-model members that RK4 called diverged complete under "
            "error control: those verdicts were RK4's, not the model's."
        ),
    ]
    return "\n".join(lines)


def render_markdown(report: dict) -> str:
    """The markdown of ``docs/REPRODUCTION.md`` from the report's numbers."""
    lit, esc, th = report["literal"], report["literal"]["escape"], report["theorem"]
    lm = lit["metrics"]
    s = report["settings"]
    work, dtc, rob = report["stabilized"], report["dt_check"], report["robustness"]
    eg, a0, search = report["survival_eta_gamma"], report["survival_alpha0"], report["literal_search"]
    grown = [f"{name} at t = {esc['quantities'][name]['time_grown']:.3f} s" for name in esc["order"]] or [
        "none"
    ]
    L = [
        "# Reproduction of the paper's Fig. 1",
        "",
        "Generated by `regionreach report reproduction --out docs/` "
        f"in {report['elapsed_s'] / 60:.1f} min{_reused_note(report)} on "
        f"{report['backend'].upper()} (float64, RK4 with an adaptive recheck of every stop, "
        f"dt = {dtc['dt']:g} s, t_final = {s['t_final']:g} s). Every number below comes from "
        "`docs/reproduction.json`, written by the same run.",
        "",
        "## The paper's claims (Fig. 1, Section 3 example)",
        "",
        "1. every pairwise distance stays above r = 0.1 over 0–30 s;",
        "2. all 8 robots end inside the moving unit circle centred at (t, sin t);",
        "3. at the end every pairwise distance exceeds R = 0.5;",
        "4. the robots' velocities converge to the region's velocity (1, cos t); "
        "we count max_i |v_i − ẋ_0| ≤ 0.1 at t = 30 s as converged.",
        "",
        "## The literal model",
        "",
        "The `paper` preset (the model exactly as written, readings [C1]–[C9]) "
        + (
            "completes."
            if lm["completed"]
            else f"stops at **t = {lm['event_time']:.3f} s**: {lit['row']['event']}."
        ),
        "",
        f"What runs away first (the first time each quantity exceeds {esc['factor']:g}× "
        f"max(1, its value at t = 0), max over robots): {'; '.join(grown)}.",
        "",
        "| quantity | at t = 0 | at the last good state |",
        "|---|---|---|",
    ]
    for name, q in esc["quantities"].items():
        L.append(f"| {name} | {q['initial']:.3g} | {q['final']:.3g} |")
    L += [
        "",
        "Why: ρ_i = exp(−η I_i) can only decrease (İ_i ≥ 0), so the estimator's collision "
        "coupling (1/ρ_i)Δω_i in ẇ_i grows like exp(η I_i) whenever two robots are within R. "
        "The first runaway is therefore 1/ρ_i; it drives w_i (the estimate of ẋ_0) away from ẋ_0, "
        "and through v_ri = w_i − … and a_ri = ẇ_i − … the torques and velocities follow. "
        f"The adaptive gains stay moderate until the end (max α = {esc['quantities']['alpha']['final']:.3g}, "
        f"max β = {esc['quantities']['beta']['final']:.3g} at the last good state): their laws "
        "α̇_i = −α_i e_i·(Δω_i + Δξ̂_i + v_i − w_i), β̇_i = −β_i(Δω_i + e_i)·Δξ̂_i are "
        "exponential in themselves, so once v_i and e_i are huge they overflow within the final "
        "step (the event line above lists the values in that step). No law bounds ρ_i, α_i or β_i.",
        "",
        "![literal model](repro_literal_fig1.png)",
        "",
        "![literal diagnostics](repro_literal_diagnostics.png)",
        "",
        "### The theorem's condition",
        "",
        f"The sufficient condition η ≥ δ0/λ_min(L + Λ) with δ0 = √N sup|ẍ_0| = {th['delta0']:.4g} "
        f"and λ_min = {th['lambda_min']:.4g} needs η ≥ {th['required_eta']:.4g}; the paper uses "
        f"η = {th['eta']:g}, so the condition is **{'met' if th['holds'] else 'not met'}** for the "
        "paper's own example.",
        "",
        "### Survival of the literal model over its gains",
        "",
        f"A {s['map_size']}×{s['map_size']} grid over η ∈ [0.1, 100] and γ ∈ [1, 100] (log), "
        f"{s['map_t_final']:g} s each: {eg['completed']} of {eg['members']} members survive; "
        f"median survival {eg['median_survival']:.3g} s, longest {eg['longest_survival']:.3g} s "
        f"(η = {float(eg['longest_member']['gains.eta']):.3g}, "
        f"γ = {float(eg['longest_member']['gains.gamma']):.3g}). A member's survival is the "
        "time of its verdict: the recheck's where RK4 stopped"
        + (
            " (the recheck's verdict time minus RK4's: median {:.3g} s, from {:.3g} to {:.3g} s).".format(
                *eg["recheck_shift"]
            )
            if eg.get("recheck_shift")
            else "."
        ),
        "",
        "![survival over eta and gamma](repro_survival_eta_gamma.png)",
        "",
        f"Over α0 ∈ [0.01, 100] ({s['alpha0_count']} values): {a0['completed']} survive "
        f"{s['map_t_final']:g} s; longest {a0['longest_survival']:.3g} s at "
        f"α0 = {float(a0['longest_member']['gains.alpha0']):.3g}.",
        "",
        "![survival over alpha0](repro_survival_alpha0.png)",
        "",
        "### Can retuning alone rescue it?",
        "",
        f"{search['members']} log-uniform random gain sets over η, γ, K_x, K_y, l_1, α0, β0 "
        f"(each over two to four decades), {s['t_final']:g} s each, no modification: "
        f"{search['completed']} complete, {search['all_claims']} meet all four claims; median "
        f"survival {search['median_survival']:.3g} s, longest {search['longest_survival']:.3g} s. "
        + (
            "Gains alone do not rescue the literal model in this search."
            if search["all_claims"] == 0
            else "Some gain sets do meet the claims (see `docs/reproduction_data/literal_search`)."
        ),
        "",
        _tuning_paragraph(report["literal_tuning"], s["t_final"]),
        "",
        _recheck_paragraph(report),
        "",
        "## Modifications",
        "",
        "Each is an option of `[modifications]` (off by default; see docs/MODEL.md for the equations "
        "and their origin). First, each alone on the literal model:",
        "",
    ]
    L += _table(report["alone"], "literal model +")
    L += [
        "",
        "The working set, `--preset paper-stabilized`: estimator_kappa = 300, coupling = none, "
        "gain_law = frozen, region_margin = 0.35, repulsion_range = 0.7, with K = 10 and Γ = 10 "
        "(all other values are the paper's). Below, the set itself and the set with one part "
        "put back (or swapped):",
        "",
    ]
    L += _table([work] + report["minus_one"], "paper-stabilized")
    L += [
        "",
        f"The set meets {work['claims_held']}/4 claims: min distance {_cell(work['min_distance'])}, "
        f"share inside {_cell(work['fraction_inside_final'])}, final min distance "
        f"{_cell(work['final_min_distance'])}, velocity error {_cell(work['final_max_velocity_error'])} "
        f"at t = {s['t_final']:g} s and {_cell(work['last_window_velocity_error'])} over the last "
        f"{LAST_WINDOW:g} s. Its peak |τ_i| is {_cell(work['max_abs_tau'])} (the first instants, when "
        "the estimates are far off; the paper imposes no torque limit).",
        "",
        "![paper-stabilized](repro_stabilized_fig1.png)",
        "",
        "![paper-stabilized diagnostics](repro_stabilized_diagnostics.png)",
        "",
        "### Verification at dt and dt/2",
        "",
        f"At dt/2 = {dtc['dt'] / 2:g} s the same set meets {dtc['row_half']['claims_held']}/4 claims "
        f"(velocity error {_cell(dtc['row_half']['final_max_velocity_error'])}); final positions "
        f"differ from the dt run by at most **{dtc['max_final_position_difference']:.2e}**.",
        "",
        "### Robustness",
        "",
        f"{rob['members']} seeded perturbations of the initial conditions (x0 by N(0, "
        f"{rob['x_scale']:g}²), v0 by N(0, {rob['v_scale']:g}²), robots kept more than r apart): "
        f"**{rob['all_claims']} of {rob['members']} ({100 * rob['share']:.0f} %)** meet all four "
        f"claims; {rob['completed']} complete; worst final velocity error "
        f"{rob['worst_velocity_error']:.3g}, worst min distance {rob['worst_min_distance']:.3g}.",
        "",
        "## How to regenerate",
        "",
        "```bash",
        "make report   # = .venv/bin/regionreach report reproduction --out docs/",
        "```",
        "",
        "Raw sweep tables go to `docs/reproduction_data/` (not committed; resumable: a rerun "
        "skips finished sweep chunks, delete the folder to recompute). This run took "
        f"{report['elapsed_s'] / 60:.0f} minutes on a 2-core CPU{_reused_note(report)}.",
        "",
    ]
    return "\n".join(L)
