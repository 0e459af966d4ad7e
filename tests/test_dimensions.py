"""The controller in n dimensions: 3-D runs against the independent NumPy model, symmetries in
3-D, n-D regions and references, user-defined robot models and their errors."""

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import NumpyClosedLoop

import regionreach_jax as rr
from regionreach_jax import collision, controller, neighbors, regions, robots

ROOT = pathlib.Path(__file__).resolve().parents[1]
USER_MODEL = f"{ROOT / 'sweeps' / 'user_model.py'}:underwater_vehicle"


def _points_3d(seed=1, count=8, spread=3.0):
    return (np.random.default_rng(seed).uniform(-1, 1, (count, 3)) * spread).tolist()


def damped_point_masses_3d(t_final=1.0, gamma_matrix=(1.0, 1.0), **robots_table) -> rr.Scenario:
    """8 damped point masses in 3-D reaching a ball moving per axis (the literal controller)."""
    data = {
        "name": "point-masses-3d",
        "t_final": t_final,
        "save_every": 100,
        "robots": {
            "model": "damped_point_mass",
            "dim": 3,
            "x0": _points_3d(),
            "v0": np.zeros((8, 3)).tolist(),
            "theta": [1.2, 0.4],
            "theta_hat0": [1.0, 0.3],
        }
        | robots_table,
        "graph": {"kind": "ring", "pinned": [0, 4]},
        "region": {
            "shape": "ball",
            "radius": 1.5,
            "reference": {
                "speed": [0.5, 0.0, 0.2],
                "amplitude": [0.0, 1.0, 0.5],
                "omega": [1.0, 1.0, 2.0],
                "phase": [0.0, 0.0, 0.3],
            },
        },
        "gains": {"K": [3.0, 3.0, 3.0], "Gamma": list(gamma_matrix)},
    }
    return rr.Scenario.from_dict(data)


def _assert_matches_numpy(scenario, rtol, atol):
    result = rr.simulate(scenario)
    assert result.metrics["completed"]
    every = scenario.data["save_every"]
    steps = int(round(scenario.data["t_final"] / scenario.data["dt"]))
    states = NumpyClosedLoop(scenario.data).run(scenario.data, steps, scenario.data["dt"])[::every]
    for name in controller.STATE_FIELDS:
        ref = np.stack([s[name] for s in states])
        np.testing.assert_allclose(result.trajectory[name], ref, rtol=rtol, atol=atol, err_msg=name)
    return result


def test_3d_damped_point_masses_equal_the_numpy_model_over_one_second():
    """The issue's check: 8 damped point masses in 3-D, 1 s, float64, to 1e-9 (they interact:
    the closest pair comes within R, so the collision and 1/ρ terms are exercised)."""
    result = _assert_matches_numpy(damped_point_masses_3d(), rtol=1e-9, atol=1e-9)
    assert result.metrics["min_distance"] < damped_point_masses_3d().data["collision"]["R"]


@pytest.mark.parametrize(
    "region, model, rho_mode",
    [
        (  # an ellipsoid cut by a half-space, a static reference; double integrators
            {
                "constraints": [
                    {"shape": "ellipsoid", "axes": [2.0, 1.5, 1.0], "offset": [0.1, 0.0, -0.2]},
                    {"shape": "halfspace", "normal": [0.0, 1.0, 1.0], "offset": 0.3},
                ],
                "reference": {"kind": "static", "offset": [0.5, -0.2, 0.1]},
            },
            {"model": "double_integrator", "theta": [1.5], "theta_hat0": [0.0]},
            "with_region",
        ),
        (  # a slab of two half-spaces and the paper's scalar reference form in 3-D
            {
                "constraints": [
                    {"shape": "halfspace", "normal": [0.0, 0.0, 1.0], "offset": 0.5},
                    {"shape": "halfspace", "normal": [0.0, 0.0, -2.0], "offset": 0.5},
                    {"shape": "ball", "radius": 2.0},
                ],
                "reference": {"speed": 1.0, "amplitude": 1.0, "omega": 1.0},
            },
            {"theta_hat0": [0.5, 0.0]},
            "neighbors",
        ),
    ],
)
def test_3d_regions_and_references_equal_the_numpy_model(region, model, rho_mode):
    data = damped_point_masses_3d(t_final=0.2).data
    data["robots"] |= model
    if model.get("model") == "double_integrator":
        data["gains"]["Gamma"] = [2.0]
    data["region"] = region
    data["gains"]["l"] = [0.3] * len(region["constraints"])
    data["options"]["rho_mode"] = rho_mode
    data["save_every"] = 20
    _assert_matches_numpy(rr.Scenario.from_dict(data), rtol=1e-10, atol=1e-11)


def test_one_dimensional_robots_equal_the_numpy_model():
    data = {
        "t_final": 0.2,
        "save_every": 20,
        "robots": {
            "model": "double_integrator",
            "dim": 1,
            "x0": [[-2.0], [-0.5], [0.3], [1.5]],
            "v0": [[0.0]] * 4,
        },
        "graph": {"kind": "path", "pinned": [1]},
        "region": {"radius": 0.8, "reference": {"speed": 0.5, "amplitude": 0.3, "omega": 2.0}},
        "gains": {"K": [3.0]},
    }
    _assert_matches_numpy(rr.Scenario.from_dict(data), rtol=1e-10, atol=1e-11)


def _rotation(seed=3):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_rotating_robots_and_region_together_rotates_the_result():
    """Double integrators (no gravity, isotropic K), a ball moving on a straight line: any
    rotation R of the initial state and the reference maps the run to R times itself."""
    rot = _rotation()
    base = damped_point_masses_3d(t_final=0.5).replace(
        **{
            "robots.model": "double_integrator",
            "robots.theta": [1.3],
            "robots.theta_hat0": [0.2],
            "gains.Gamma": [1.0],
            "robots.x0": _points_3d(seed=2, spread=1.2),
            "robots.v0": (np.random.default_rng(5).normal(size=(8, 3)) * 0.3).tolist(),
            "region.reference.amplitude": [0.0, 0.0, 0.0],
            "region.reference.offset": [0.3, -0.4, 0.2],
            "estimator.z0": [0.1, 0.2, 0.3],
        }
    )
    d = base.data

    def turn(value):
        return (np.asarray(value) @ rot.T).tolist()

    ref = d["region"]["reference"]
    turned = base.replace(
        **{
            "robots.x0": turn(d["robots"]["x0"]),
            "robots.v0": turn(d["robots"]["v0"]),
            "estimator.z0": turn(d["estimator"]["z0"]),
            "region.reference.speed": turn(ref["speed"]),
            "region.reference.offset": turn(ref["offset"]),
        }
    )
    a, b = rr.simulate(base), rr.simulate(turned)
    assert a.metrics["min_distance"] < d["collision"]["R"]  # the collision term takes part
    for name in controller.STATE_FIELDS:
        expected = a.trajectory[name] @ rot.T if name in ("x", "v", "z", "w") else a.trajectory[name]
        np.testing.assert_allclose(b.trajectory[name], expected, rtol=1e-9, atol=1e-10, err_msg=name)


def test_relabelling_robots_permutes_the_3d_result():
    perm = np.array([3, 7, 0, 5, 1, 6, 2, 4])
    inv = np.argsort(perm)
    base = damped_point_masses_3d(t_final=0.3)
    d = base.data
    ring = [[float(inv[i]), float(inv[(i + 1) % 8]), 1.0] for i in range(8)]
    permuted = base.replace(
        **{
            "robots.x0": np.asarray(d["robots"]["x0"])[perm].tolist(),
            "robots.v0": np.asarray(d["robots"]["v0"])[perm].tolist(),
        }
    )
    data = permuted.data
    data["graph"] = {"kind": "edges", "edges": ring, "pinned": sorted(int(inv[k]) for k in (0, 4))}
    a, b = rr.simulate(base), rr.simulate(rr.Scenario.from_dict(data))
    for name in controller.STATE_FIELDS:
        np.testing.assert_allclose(b.trajectory[name], a.trajectory[name][:, perm], rtol=1e-10, atol=1e-12)


def test_3d_neighbor_list_equals_all_pairs():
    rng = np.random.default_rng(0)
    for spread in (1.0, 3.0, 40.0):
        x = jnp.asarray(rng.uniform(0, spread, (60, 3)))
        cap = neighbors.initial_capacity(np.asarray(x), 0.5, 0.1)
        nl = neighbors.build(x, 0.5, cap)
        assert not bool(nl.overflow)
        full = collision.all_pairs_forces(x, 0.1, 0.5)
        np.testing.assert_allclose(collision.neighbor_forces(x, nl, 0.1, 0.5), full, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- user models


def _restated_damped_point_mass(name="restated_dpm", dim=3, **changes):
    functions = {
        "mass_matrix": lambda q, th: th[0] * jnp.eye(dim, dtype=q.dtype),
        "damping": lambda q, th: th[1] * jnp.eye(dim, dtype=q.dtype),
        "gravity": lambda q, th: jnp.zeros(dim, q.dtype).at[-1].set(robots.GRAVITY * th[0]),
    } | changes
    return rr.define_model(name, dim=dim, num_params=2, default_theta=(1.0, 0.5), **functions)


def test_a_user_model_equal_to_the_built_in_it_restates():
    _restated_damped_point_mass()
    built_in = rr.simulate(damped_point_masses_3d(t_final=0.5))
    restated = rr.simulate(damped_point_masses_3d(t_final=0.5, model="restated_dpm"))
    for name in controller.STATE_FIELDS:
        np.testing.assert_allclose(
            restated.trajectory[name], built_in.trajectory[name], rtol=1e-12, atol=1e-13, err_msg=name
        )


def test_a_user_model_from_a_file_runs_by_name_and_its_regressor_is_the_jacobian():
    scenario = damped_point_masses_3d(
        t_final=0.3,
        gamma_matrix=[1.0] * 4,
        model=USER_MODEL,
        theta=[1.0, 0.4, 0.8, 9.0],
        theta_hat0=[0.5, 0.0, 0.0, 0.0],
    )
    assert rr.simulate(scenario).metrics["completed"]
    model = robots.get_model(USER_MODEL, 3)
    rng = np.random.default_rng(0)
    x, v, a, y = (jnp.asarray(rng.normal(size=(5, 3))) for _ in range(4))
    Y = np.asarray(robots.regressor(model, x, v, a, y))  # [5, 3, 4], by autodiff
    hand = np.zeros((5, 3, 4))
    hand[:, :, 0] = np.asarray(a) + np.array([0.0, 0.0, 9.81])  # m (a + g0 e_z)
    hand[:, :2, 1] = np.asarray(y)[:, :2]  # d_h on x, y
    hand[:, 2, 2] = np.asarray(y)[:, 2]  # d_v on z
    hand[:, 2, 3] = -1.0  # buoyancy
    np.testing.assert_allclose(Y, hand, atol=1e-14)
    theta = jnp.asarray(rng.uniform(0.5, 2.0, (5, 4)))
    tau = jnp.asarray(rng.normal(size=(5, 3)))
    acc = robots.acceleration(model, theta, x, v, tau)
    np.testing.assert_allclose(robots.left_side(model, theta, x, v, acc, v), tau, atol=1e-12)


def test_a_dense_user_mass_matrix_is_solved_exactly():
    """A 4-D model with a full, configuration-dependent M: the written-out elimination."""

    def mass(q, th):
        b = jnp.stack([jnp.cos(q), jnp.sin(q), q, jnp.ones_like(q)])
        return th[0] * jnp.eye(4, dtype=q.dtype) + th[1] * (b @ b.T)

    model = rr.define_model("dense4", dim=4, num_params=2, default_theta=(2.0, 0.3), mass_matrix=mass)
    rng = np.random.default_rng(1)
    x, v, tau = (jnp.asarray(rng.normal(size=(6, 4))) for _ in range(3))
    theta = jnp.asarray([[2.0, 0.3]] * 6)
    acc = robots.acceleration(model, theta, x, v, tau)
    M = np.stack([np.asarray(mass(x[k], theta[k])) for k in range(6)])
    np.testing.assert_allclose(acc, np.linalg.solve(M, np.asarray(tau)[..., None])[..., 0], rtol=1e-11)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"mass_matrix": lambda q, th: th[0] * jnp.eye(2)}, r"mass_matrix must return shape \(3, 3\)"),
        ({"gravity": lambda q, th: jnp.zeros(3).at[-1].set(9.81 * th[0] + 1.0)}, "gravity is not linear"),
        ({"damping": lambda q, th: th[1] ** 2 * jnp.eye(3)}, "damping is not linear"),
        ({"mass_matrix": lambda q, th: -th[0] * jnp.eye(3)}, "not positive definite"),
        (
            {"mass_matrix": lambda q, th: th[0] * (jnp.eye(3) + jnp.triu(jnp.ones((3, 3)), 1))},
            "not symmetric",
        ),
        ({"mass_matrix": lambda q, th: th[0] * jnp.eye(3) @ jnp.ones(2)}, "mass_matrix failed"),
    ],
)
def test_a_bad_user_model_is_refused_at_definition(changes, message):
    with pytest.raises(ValueError, match=message):
        _restated_damped_point_mass(name="bad_model", **changes)


@pytest.mark.parametrize(
    "robots_table, message",
    [
        (
            {"model": "two_link", "theta": [7.0, 2.0, 2.0, 2.0], "theta_hat0": [0.0] * 4},
            "two_link' is a planar arm",
        ),
        ({"x0": [[0.0, 0.0], [1.0, 1.0]]}, r"robots.x0: expected shape \('any', 3\)"),
        ({"model": "no_such_model"}, "robots.model: 'no_such_model' is not one of"),
        ({"model": "no_such_module_xyz:arm"}, "robots.model: cannot load"),
        ({"model": f"{ROOT / 'sweeps' / 'user_model.py'}:nothing_here"}, "cannot load"),
        ({"dim": 0}, "robots.dim: must be > 0"),
    ],
)
def test_dimension_and_model_mismatches_name_the_problem(robots_table, message):
    with pytest.raises(ValueError, match=message):
        damped_point_masses_3d(**robots_table)


def test_a_user_model_defined_for_3d_refuses_another_dimension():
    _restated_damped_point_mass(name="restated_dpm")
    data = rr.preset("paper").data
    data["robots"] |= {"model": "restated_dpm", "theta": [1.0, 0.5], "theta_hat0": [0.0, 0.0]}
    data["gains"]["Gamma"] = [1.0, 1.0]
    with pytest.raises(ValueError, match="defined for robots.dim = 3, got robots.dim = 2"):
        rr.Scenario.from_dict(data)


def test_built_in_names_cannot_be_redefined():
    with pytest.raises(ValueError, match="built-in"):
        _restated_damped_point_mass(name="double_integrator")


def test_nd_region_shapes_and_their_errors():
    base = damped_point_masses_3d(t_final=0.1).data
    for region, message in [
        ({"shape": "ellipsoid", "axes": [1.0, 2.0]}, r"region.axes: expected shape \(3,\)"),
        ({"shape": "halfspace"}, r"region.normal: a halfspace needs normal = \[a1, a2, a3\]"),
        ({"shape": "halfspace", "normal": [0.0, 0.0, 0.0]}, "must not be zero"),
        ({"shape": "halfspace", "normal": [1.0, 0.0, 0.0], "radius": 1.0}, "takes normal, not radius"),
        (
            {"shape": "ball", "radius": 1.0, "reference": {"speed": [1.0, 0.0]}},
            r"speed: expected shape \(3,\)",
        ),
    ]:
        data = dict(base, region=region)
        with pytest.raises(ValueError, match=message):
            rr.Scenario.from_dict(data)
    # A half-space is stored as its unit normal and b n̂: f = n̂ · (x - x_0) - b.
    data = dict(base, region={"shape": "halfspace", "normal": [0.0, 3.0, 4.0], "offset": 2.0})
    params = rr.Scenario.from_dict(data).params()
    f = regions.constraint_values(("halfspace",), params.region, jnp.asarray([[0.0, 3.0, 4.0]]), jnp.zeros(3))
    np.testing.assert_allclose(f, [[5.0 - 2.0]])


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_the_paper_form_of_the_reference_is_the_per_axis_one(dim):
    """Numbers (the paper's form, its own static kind: one sine per member) and the same
    reference written per axis give the same x_0, ẋ_0, ẍ_0."""
    from regionreach_jax.scenario import reference_kind, reference_numbers

    paper_form = {
        "kind": "sine",
        "speed": 1.3,
        "amplitude": 0.7,
        "omega": 2.0,
        "phase": 0.4,
        "offset": [0.5] * dim,
    }
    axis = 1 if dim > 1 else 0
    per_axis = paper_form | {
        "speed": [1.3] + [0.0] * (dim - 1),
        "amplitude": [0.7 if c == axis else 0.0 for c in range(dim)],
        "omega": [2.0] * dim,
        "phase": [0.4] * dim,
    }
    assert reference_kind(paper_form) == "sine" and reference_kind(per_axis) == "sine_axes"

    def params(reference):
        numbers = reference_numbers(reference, dim)
        return regions.ReferenceParams(**{k: jnp.asarray(v, jnp.float64) for k, v in numbers.items()})

    for t in (0.0, 0.37, 2.5):
        a = regions.reference_state("sine", params(paper_form), t)
        b = regions.reference_state("sine_axes", params(per_axis), t)
        for left, right in zip(a, b):
            assert left.shape == (dim,)
            np.testing.assert_allclose(left, right, rtol=1e-15, atol=1e-15)


def test_the_3d_user_model_files_sweep_and_tune(monkeypatch):
    """sweeps/underwater_3d*.toml (a user model named by file) through the sweep engine and
    the tuner, shortened; the model's path is relative to the working directory."""
    from regionreach_jax import tuning

    monkeypatch.chdir(ROOT)
    short = {"t_final": 0.2, "save_every": 50}
    spec = rr.parse_sweep(
        {
            "base": "underwater_3d.toml",
            "overrides": short,
            "axes": {"gains.K": {"values": [[3.0, 3.0, 3.0], [10.0, 10.0, 10.0]]}},
        },
        base_dir=ROOT / "sweeps",
    )
    rows = rr.sweep(spec)
    assert [row["status"] for row in rows] == ["completed", "completed"]
    alone = rr.simulate(spec.base.replace(**{"gains.K": [10.0, 10.0, 10.0]}))
    assert rows[1]["min_distance"] == pytest.approx(alone.metrics["min_distance"], rel=1e-9)

    data, _, folder = rr.sweeps.read_toml(ROOT / "sweeps" / "tune_underwater_3d.toml")
    data["overrides"] |= short
    data["loss"]["window"] = 0.1
    data["population"] = {"size": 2, "block_size": 2}
    data["optimizer"]["steps"] = 2
    tuned = rr.tune(tuning.parse_tune(data, base_dir=folder))
    assert np.all(np.isfinite(tuned.losses)) and len(tuned.losses) == 2
    assert {row["step"] for row in tuned.history} >= {0, 1}


def test_a_3d_run_draws_its_figure_and_animates(tmp_path):
    from PIL import Image

    from regionreach_jax import animation, plotting

    result = rr.simulate(damped_point_masses_3d(t_final=0.3).replace(save_every=10))
    run = result.save(tmp_path / "run")
    fig = plotting.fig1(result, run / "figure.png")
    assert (run / "figure.png").stat().st_size > 10_000
    del fig
    out = animation.animate(run, tmp_path / "turning.gif", max_frames=4, dpi=40)
    with Image.open(out) as gif:
        assert gif.n_frames == 4 and gif.size == (256, 256)
        first = np.asarray(gif.convert("RGB"))
        gif.seek(3)
        last = np.asarray(gif.convert("RGB"))
    assert first.std() > 0 and np.any(first != last)


def test_a_4d_run_refuses_to_animate_but_draws_its_figure(tmp_path):
    from regionreach_jax import animation, plotting

    x0 = (np.random.default_rng(0).uniform(-2, 2, (3, 4))).tolist()
    data = {
        "t_final": 0.05,
        "save_every": 10,
        "robots": {"model": "double_integrator", "dim": 4, "x0": x0, "v0": np.zeros((3, 4)).tolist()},
        "graph": {"kind": "complete"},
    }
    result = rr.simulate(rr.Scenario.from_dict(data))
    plotting.fig1(result, tmp_path / "figure.png")
    with pytest.raises(ValueError, match="robots.dim = 2 or 3"):
        animation.animate(result.save(tmp_path / "run4"))


def test_the_guide_s_3d_scenario_resolves_and_runs():
    import re
    import tomllib

    text = (ROOT / "docs/dimensions.md").read_text()
    block = re.findall(r"```toml\n(.*?)```", text, re.S)[0]
    scenario = rr.Scenario.from_dict(tomllib.loads(block)).replace(t_final=0.2)
    assert scenario.dim == 3 and rr.simulate(scenario).metrics["completed"]


@pytest.mark.parametrize(
    "axes",
    [
        {
            "region.reference.speed[2]": {"values": [0.1, 0.4]},
            "region.reference.omega": {"values": [[1.0, 2.0, 3.0], [0.5, 0.5, 0.5]]},
        },
        {"gains.K": {"values": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]}, "region.radius": {"values": [1.2, 2.0]}},
    ],
)
def test_3d_members_built_as_arrays_equal_resolved_members(axes, monkeypatch):
    from test_members import assert_same_params

    from regionreach_jax import sweeps as sw

    monkeypatch.chdir(ROOT)
    spec = rr.parse_sweep(
        {"base": "underwater_3d.toml", "mode": "zip", "overrides": {"t_final": 0.1}, "axes": axes},
        base_dir=ROOT / "sweeps",
    )
    from regionreach_jax import members

    columns = {key: axis["values"] for key, axis in axes.items()}
    assert members.build(spec.base, columns, jnp.float64) is not None  # the array path, not a fallback
    indices = list(range(spec.num_members))
    built = sw.member_params(spec, indices, jnp.float64)
    assert_same_params(built, sw._resolved_member_params(spec, indices, jnp.float64))
