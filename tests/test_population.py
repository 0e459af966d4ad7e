"""Batched multi-start tuning: the claims loss, populations, ranking, resumption, bad input."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import regionreach_jax as rr
from regionreach_jax import population as pop
from regionreach_jax import solvers
from regionreach_jax import tuning as tune_lib

ENTRIES = {
    "gains.K": {"range": [1.0, 100.0]},
    "gains.Gamma": {"range": [0.1, 100.0]},
    "gains.beta0": {"range": [0.1, 10.0]},
    "modifications.estimator_kappa": {"range": [1.0, 1000.0], "bounds": [0.5, 2000.0]},
}
COLUMNS = [f"gains.K[{i}]" for i in range(2)] + [f"gains.Gamma[{i}]" for i in range(4)]
COLUMNS += ["gains.beta0", "modifications.estimator_kappa"]


def tune_data(**extra):
    data = {
        "base": "paper-stabilized",
        "overrides": {"t_final": 0.3, "gains.K": [3.0, 3.0], "modifications.estimator_kappa": 20.0},
        "parameters": ENTRIES,
        "loss": {"kind": "claims", "window": 0.1},
        "optimizer": {"steps": 3, "learning_rate": 0.1},
        "options": {"checkpoint_every": 50},
        "population": {"size": 3, "block_size": 2},
    }
    for key, value in extra.items():
        data[key] = data.get(key, {}) | value if isinstance(value, dict) else value
    return data


def test_a_population_starts_from_the_file_and_draws_within_the_ranges():
    spec = tune_lib.parse_tune(tune_data(population={"size": 64, "seed": 3}))
    starts = pop.draw(spec, 64, 3)
    assert starts["gains.K"].shape == (2, 64) and starts["gains.beta0"].shape == (64,)
    assert starts["gains.K"][:, 0].tolist() == [3.0, 3.0]  # member 0: the file's own start
    assert starts["modifications.estimator_kappa"][0] == 20.0
    for key, table in ENTRIES.items():
        lo, hi = table["range"]
        assert np.all((starts[key][..., 1:] >= lo) & (starts[key][..., 1:] <= hi)), key
    again = pop.draw(spec, 64, 3)
    assert all(np.array_equal(starts[k], again[k]) for k in starts)  # deterministic for a seed
    assert [c for c, _, _ in pop.entries(spec)] == COLUMNS


def test_the_claims_score_ranks_sweep_rows():
    good = {"status": "completed", "min_distance": 0.4, "final_max_violation": -0.2}
    good |= {"final_min_distance": 0.6, "final_max_velocity_error": 0.05}
    assert pop.claims_score(good, 0.1, 0.5, 0.1) == 0.0
    assert pop.claims_score(good | {"status": "diverged"}, 0.1, 0.5, 0.1) == float("inf")
    slow = pop.claims_score(good | {"final_max_velocity_error": 0.2}, 0.1, 0.5, 0.1)
    outside = pop.claims_score(good | {"final_max_violation": 0.3}, 0.1, 0.5, 0.1)
    assert slow == pytest.approx(1.0) and outside == pytest.approx(0.09)


def _results(path, rows):
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_init_from_takes_the_top_rows_of_a_sweep(tmp_path):
    rows = []
    for m, error in enumerate([0.5, 0.05, 0.2, 0.01]):
        row = {"member": m} | {c: float(m + 1) for c in COLUMNS}
        row |= {"status": "completed", "min_distance": 0.4, "final_max_violation": -0.2}
        row |= {"final_min_distance": 0.6, "final_max_velocity_error": error}
        rows.append(row)
    rows[3]["status"] = "diverged"
    _results(tmp_path / "results.csv", rows)
    spec = tune_lib.parse_tune(tune_data(population={"size": 0, "init_from": str(tmp_path), "top": 2}))
    starts = pop.from_results(spec, spec.population.init_from, 2)
    assert starts["gains.beta0"].tolist() == [2.0, 3.0]  # members 1 and 2; 3 diverged, 0 is slow
    by_error = pop.from_results(spec, tmp_path, 2, rank_by="final_max_velocity_error")
    assert by_error["gains.beta0"].tolist() == [4.0, 2.0]


@pytest.mark.parametrize(
    "extra, message",
    [
        ({"population": {"size": 0}}, r"population.size: expected an integer >= 1, got 0"),
        ({"population": {"size": 4, "top": 0}}, r"population.top: expected an integer >= 1"),
        ({"population": {"size": 4, "colour": 1}}, r"population.colour: unknown key"),
        ({"population": {"size": 0, "init_from": "nowhere"}}, r"has no results.csv"),
        (
            {"population": {"size": 0, "screen": 64, "search": "grid"}},
            r"population.search: expected 'cma-es'",
        ),
        (
            {"population": {"size": 0, "screen": 64, "popsize": 3}},
            r"population.popsize: expected an integer >= 4",
        ),
        (
            {"population": {"size": 4, "block_size": 0}},
            r"population.block_size: expected an integer >= 1, got 0",
        ),
        ({"loss": {"margin_distance": -0.1}}, r"loss.margin_distance: must be >= 0"),
        ({"loss": {"margin_spacing": -1.0}}, r"loss.margin_spacing: must be >= 0"),
        ({"loss": {"kind": "fancy"}}, r"loss.kind: 'fancy' is not one of"),
        (
            {"parameters": {"gains.beta0": {"range": [0.0, 1.0]}}},
            r"parameters.gains.beta0.range: need lo < hi",
        ),
        (
            {"parameters": {"gains.beta0": {"range": [0.1, 10.0], "bounds": [0.5, 5.0]}}},
            r"strictly inside any bounds",
        ),
    ],
)
def test_bad_population_settings_get_clear_errors(extra, message):
    with pytest.raises(ValueError, match=message):
        tune_lib.parse_tune(tune_data(**extra))


def test_the_member_block_is_the_files_or_the_sweeps():
    """A file's block_size is kept (at most a device's share); without one the tuner steps
    members in the sweeps' blocks (``ensemble.member_block``: at most 48 on a CPU, a GPU's whole share)."""
    from regionreach_jax import ensemble

    def share(members):  # members per device, as the engine splits them
        return -(-members // min(len(jax.local_devices()), members))

    unset = tune_data(population={"size": 80})
    del unset["population"]["block_size"]
    spec = tune_lib.parse_tune(unset)
    assert spec.population.block_size is None
    lanes = ensemble.lane_count()
    assert pop.Engine(spec, 80, jnp.float64).block_size == ensemble.member_block(share(80), lanes=lanes)
    assert ensemble.member_block(80, "cpu") == 40 and ensemble.member_block(80, "gpu") == 80
    assert pop.Engine(tune_lib.parse_tune(tune_data()), 3, jnp.float64).block_size == min(2, share(3))


def test_the_engines_thread_lanes_change_no_number(monkeypatch):
    """Four members in blocks of two, as one lane or two (a thread each, on one CPU device):
    the same losses and terms, bit for bit, frozen members included."""
    spec = tune_lib.parse_tune(tune_data(overrides={"t_final": 0.05}))
    u = pop.to_unconstrained(spec, pop.draw(spec, 4, 0), jnp.float64)
    frozen = np.array([False, True, False, False])
    results = []
    for lanes in ("1", "2"):
        monkeypatch.setenv("REGIONREACH_LANES", lanes)
        engine = pop.Engine(spec, 4, jnp.float64)
        assert engine.threads == int(lanes) and engine.padded == 4
        results.append(engine(u, frozen, gradient=False))
    (one_values, one_terms, _), (two_values, two_terms, _) = results
    np.testing.assert_array_equal(two_values, one_values)
    for key in one_terms:
        np.testing.assert_array_equal(two_terms[key], one_terms[key], err_msg=key)


def test_bad_starting_tables_get_clear_errors(tmp_path):
    spec = tune_lib.parse_tune(tune_data())
    rows = [{"member": 0, "gains.eta": 1.0, "status": "completed"}]
    _results(tmp_path / "results.csv", rows)
    with pytest.raises(ValueError, match=r"the sweep's axes \['gains.eta'\] are not the tune parameters"):
        pop.from_results(spec, tmp_path, 1)
    rows = [{"member": 0} | {c: 1.0 for c in COLUMNS} | {"status": "completed"}]
    _results(tmp_path / "results.csv", rows)
    with pytest.raises(ValueError, match=r"population.top: 2 is more than the 1 rows"):
        pop.from_results(spec, tmp_path, 2)
    with pytest.raises(ValueError, match=r"--screen 4: too few members to pick the top 8"):
        pop.screen_then_refine(tune_lib.parse_tune(tune_data(population={"size": 3, "top": 8})), members=4)
    unranged = tune_lib.parse_tune(tune_data(parameters={"gains.beta0": {}}))
    with pytest.raises(ValueError, match=r"parameters.gains.beta0: a population needs a range"):
        pop.draw(unranged, 4, 0)


def test_a_cma_es_search_resumes_to_the_identical_history_and_hands_its_best_on(tmp_path):
    """Two generations, then a rerun asked for three continues the saved search: the same
    rollouts and rows as three in one go; the refinement starts from its lowest losses."""
    spec = tune_lib.parse_tune(tune_data(population={"size": 0, "screen": 8, "top": 2, "popsize": 4}))
    whole = pop.cma_search(spec, 12, tmp_path / "whole", popsize=4, seed=1)
    pop.cma_search(spec, 8, tmp_path / "resumed", popsize=4, seed=1)
    resumed = pop.cma_search(spec, 12, tmp_path / "resumed", popsize=4, seed=1)
    assert whole["generations"] == resumed["generations"] == 3 and len(whole["losses"]) == 12
    for key in ("points", "losses"):
        np.testing.assert_array_equal(resumed[key], whole[key])
    history = (tmp_path / "whole" / "history.csv").read_text()
    assert (tmp_path / "resumed" / "history.csv").read_text() == history
    assert history.count("\n") == 13 and history.startswith("generation,member,loss,")
    with pytest.raises(ValueError, match=r"this search belongs to another tune"):
        pop.cma_search(spec, 12, tmp_path / "whole", popsize=4, seed=2)
    starts, (losses, terms) = pop.from_search(spec, whole, 2, jnp.float64)
    assert losses.tolist() == sorted(whole["losses"])[:2]
    best = int(np.argmin(whole["losses"]))
    u_best = pop.from_points(spec, whole["points"][best : best + 1], jnp.float64)
    for key, value in pop.to_values(spec, u_best).items():
        np.testing.assert_allclose(starts[key][..., 0], value[..., 0], rtol=1e-12)
    # The search's coordinates are the tuner's unconstrained values, entry by entry.
    u = pop.to_unconstrained(spec, starts, jnp.float64)
    np.testing.assert_array_equal(
        pop.flat_points(spec, pop.from_points(spec, pop.flat_points(spec, u), jnp.float64)),
        pop.flat_points(spec, u),
    )
    with pytest.raises(ValueError, match=r"population.top: 13 is more than the 12 members the search"):
        pop.from_search(spec, whole, 13, jnp.float64)


def test_a_search_that_met_the_stop_leaves_no_gradient_to_compute():
    """When the search's best already meet ``stop_when_met``, the refinement takes their
    known losses and stops: no gradient (its history says NaN), no step."""
    spec = tune_lib.parse_tune(tune_data(population={"size": 2, "stop_when_met": 2}))
    starts = pop.draw(spec, 2, 0)
    terms = {name: np.zeros(2) for name in ("distance", "inside", "spacing", "matching")} | {
        "completed": np.ones(2)
    }
    result = pop.tune_population(spec, starts=starts, known=(np.zeros(2), terms), finish=False)
    assert [row["step"] for row in result.history] == [0, 0]
    assert all(np.isnan(row["grad_norm"]) for row in result.history)
    assert result.losses.tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match=r"--search: a search needs its size"):
        pop.tune(spec, search="cma-es")


def test_the_choice_prefers_members_that_still_meet_the_claims_over_the_longer_run():
    losses = np.array([0.0, 0.0, 0.0, 1e-3, 0.0])
    met = [True, True, True, False, True]
    assert pop.choose_member(losses, met) == 0  # lowest loss, then lowest index
    longer = {0: {"met": False}, 1: {"met": False}, 2: {"met": True}, 4: {"met": True}}
    assert pop.choose_member(losses, met, longer) == 2
    assert pop.choose_member(losses, met, {m: {"met": False} for m in longer}) == 0  # none holds
    assert pop.choose_member(np.array([3.0, 2.0]), [False, False], {}) == 1  # none met at all
    spec = tune_lib.parse_tune(tune_data())
    with pytest.raises(ValueError, match=r"--confirm-t-final: 0.2 is not longer than the tune horizon"):
        pop.tune(spec, confirm_t_final=0.2)


def test_the_finish_reruns_only_the_members_meeting_the_claims_over_the_longer_run(monkeypatch):
    """``options.confirm_t_final``: the members meeting every claim at the horizon (0 and 2
    here) are rerun, batched, over the longer run; the one that still meets them is chosen
    although its loss is higher, and the summary and population table say so."""
    spec = tune_lib.parse_tune(tune_data(options={"confirm_t_final": 0.6}))
    values = pop.draw(spec, 3, 0)
    calls = []

    def evaluate(spec, subset, dtype, *, t_final=None):
        members = next(iter(subset.values())).shape[-1]
        calls.append((t_final, members))
        if t_final is None:
            return [{"met": m != 1, "claims": [m != 1] * 4, "metrics": {}} for m in range(members)]
        longer = [{"met": m == 1, "claims": [m == 1] * 4} for m in range(members)]
        return [entry | {"metrics": {"min_distance": 0.3}} for entry in longer]

    monkeypatch.setattr(pop, "evaluate", evaluate)
    result = pop.TuneResult(
        history=[{"member": m, "step": 0} for m in range(3)],
        start=values,
        final=values,
        losses=np.array([0.0, 0.0, 1e-4]),
        best=0,
    )
    pop._finish(spec, result, None, jnp.float64)
    assert calls == [(None, 3), (0.6, 2)]
    assert result.best == 2 and sorted(result.confirmed) == [0, 2]
    confirm = result.summary["confirm"]
    assert confirm["members_checked"] == 2 and confirm["members_meeting_all_claims"] == 1
    assert confirm["best_meets_all_claims"] is True and confirm["best_metrics"] == {"min_distance": 0.3}
    assert "rerun over 0.6 s: 1 of the 2 members" in "\n".join(pop.summary_lines(result))


def test_the_backward_guard_is_per_member():
    """One member's non-finite step zeroes that member's gradient only."""

    def step(t, y):
        return y / t  # member 1 divides by zero

    safe = solvers.nonfinite_safe(step)
    t = jnp.array([2.0, 0.0])
    grads = jax.grad(lambda y: jnp.sum(jnp.where(jnp.isfinite(safe(t, y)), safe(t, y), 0.0)))(
        jnp.ones((3, 2))
    )
    assert np.all(np.isfinite(grads))
    np.testing.assert_allclose(grads[:, 0], 0.5)
    np.testing.assert_allclose(grads[:, 1], 0.0)


# ----------------------------------------------------------------------------- slow: compiles


@pytest.fixture(scope="module")
def spec():
    return tune_lib.parse_tune(tune_data())


@pytest.mark.slow  # two gradient compiles (batched and single), ~1.5 min on 2 cores
def test_claims_gradients_batched_single_and_central_differences_agree(spec):
    starts = pop.draw(spec, 3, 0)
    u = pop.to_unconstrained(spec, starts, jnp.float64)
    engine = pop.Engine(spec, 3, jnp.float64)
    values, terms, grads = engine(u)
    assert values.shape == (3,) and set(terms) >= {"distance", "inside", "spacing", "matching"}
    single = tune_lib.objective(spec, gradient=True)
    forward = tune_lib.objective(spec)
    eps = 1e-5
    for m in range(3):
        u_m = {k: v[..., m] for k, v in u.items()}
        (value, _), g_single = single(u_m)
        assert float(value) == pytest.approx(values[m], rel=1e-12)
        for key in u_m:
            np.testing.assert_allclose(grads[key][..., m], g_single[key], rtol=1e-9, atol=1e-12, err_msg=key)
            flat = np.atleast_1d(np.asarray(u_m[key]))
            for i in range(flat.size):  # every tunable entry, central differences in u
                bumped = []
                for sign in (1.0, -1.0):
                    shifted = flat.copy()
                    shifted[i] += sign * eps
                    trial = u_m | {key: jnp.asarray(shifted.reshape(np.shape(u_m[key])))}
                    bumped.append(float(forward(trial)[0]))
                fd = (bumped[0] - bumped[1]) / (2 * eps)
                exact = float(np.atleast_1d(np.asarray(g_single[key]))[i])
                assert exact == pytest.approx(fd, rel=2e-5, abs=1e-7), (m, key, i, exact, fd)


@pytest.mark.slow  # reuses the batched gradient compile above
def test_a_killed_batched_tune_resumes_to_the_identical_history(spec, tmp_path, capsys):
    from regionreach_jax import cli

    whole = pop.tune_population(spec, tmp_path / "whole", finish=False)
    killed = tmp_path / "killed"
    pop.tune_population(spec, killed, max_steps=1, finish=False)
    assert max(r["step"] for r in csv.DictReader((killed / "history.csv").open())) == "1"
    resumed = pop.tune_population(spec, killed, finish=False)
    assert resumed.history == whole.history
    assert (killed / "history.csv").read_text() == (tmp_path / "whole" / "history.csv").read_text()
    assert {row["member"] for row in whole.history} == {0, 1, 2} and len(whole.history) == 3 * 4
    other = tune_lib.parse_tune(tune_data(population={"size": 3, "seed": 9}))
    with pytest.raises(ValueError, match=r"checkpoint belongs to another tune"):
        pop.tune_population(other, killed, finish=False)
    # The CLI end to end: a population tune file, its outputs.
    path = tmp_path / "tune.toml"
    import tomli_w

    path.write_text(tomli_w.dumps(tune_data()))
    out = tmp_path / "cli"
    assert cli.main(["tune", str(path), "--out", str(out), "--quiet", "--confirm-t-final", "0.4"]) == 0
    printed = capsys.readouterr().out
    assert "3 members, 3 gradient steps" in printed and "rerun over 0.4 s" in printed
    summary = json.loads((out / "tune_summary.json").read_text())
    population_rows = list(csv.DictReader((out / "population.csv").open()))
    assert len(population_rows) == 3 and "met_all_claims" in population_rows[0]
    assert summary["members_meeting_all_claims"] == sum(
        r["met_all_claims"] == "True" for r in population_rows
    )
    rerun = [r["met_all_claims_0.4s"] for r in population_rows]  # blank: not rerun
    assert summary["confirm"]["members_checked"] == sum(v != "" for v in rerun)
    assert summary["confirm"]["members_meeting_all_claims"] == rerun.count("True")
    assert rr.load_scenario(out / "tuned.toml").data["gains"]["K"] == summary["tuned"]["gains.K"]


@pytest.mark.slow  # the batched gradient compile of the test above (3 members, blocks of 2)
def test_the_cli_searches_by_cma_es_then_refines(tmp_path, capsys):
    import tomli_w

    from regionreach_jax import cli

    data = tune_data(population={"size": 0, "screen": 8, "top": 3, "popsize": 4}, optimizer={"steps": 1})
    path = tmp_path / "tune.toml"
    path.write_text(tomli_w.dumps(data))
    out = tmp_path / "cli"
    assert cli.main(["tune", str(path), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "search: cma-es, 8 rollouts (2 generations of 4)" in printed
    assert "3 members, 1 gradient steps" in printed and "search/" in printed
    summary = json.loads((out / "tune_summary.json").read_text())
    assert summary["search"]["method"] == "cma-es" and summary["search"]["rollouts"] == 8
    assert summary["start"]["gains.K"] == [3.0, 3.0]  # the file's start, where the search began
    searched = list(csv.DictReader((out / "search" / "history.csv").open()))
    refined = [row for row in csv.DictReader((out / "history.csv").open()) if row["step"] == "0"]
    best_searched = sorted(float(row["loss"]) for row in searched)[:3]
    np.testing.assert_allclose(sorted(float(row["loss"]) for row in refined), best_searched, rtol=1e-9)
    assert (
        cli.main(["tune", str(path), "--out", str(tmp_path / "random"), "--quiet", "--search", "random"]) == 0
    )
    assert "search: random, 8 rollouts" in capsys.readouterr().out
    assert (tmp_path / "random" / "screen" / "results.csv").exists()
