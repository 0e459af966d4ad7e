"""Figures (host side only): the paper's Fig. 1 layout and the escape diagnostics."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from .simulation import reference_along  # noqa: E402

_MAX_PAIRS = 64  # beyond this, distances are drawn as the min / percentiles over pairs
_MAX_PATHS = 40  # beyond this, a sample of paths over a density of final positions
_MAX_DISTANCE_PAIRS = 5000  # beyond this, distances among a sample of _MAX_PATHS robots


def _semi_axes(constraint):
    """A bounded constraint's semi-axes, or ``None`` for a half-space (unbounded)."""
    if constraint["shape"] == "halfspace":
        return None
    if constraint["shape"] in ("circle", "ball"):
        return None if "radius" not in constraint else [constraint["radius"]] * 3
    return constraint["axes"]


def _region_outline(constraint, center, num=200):
    """``(x, y)`` of a planar constraint's boundary, or ``None`` for a half-space."""
    axes = _semi_axes(constraint)
    if axes is None:
        return None
    phi = np.linspace(0, 2 * np.pi, num)
    c = np.asarray(center) + np.asarray(constraint["offset"])
    return c[0] + axes[0] * np.cos(phi), c[1] + axes[1] * np.sin(phi)


def _pairwise_distances(x):
    """``[T, P]`` distances of every pair ``i < j`` (vectorised; plotting keeps N small)."""
    i, j = np.triu_indices(x.shape[1], k=1)
    return np.linalg.norm(x[:, i] - x[:, j], axis=-1)


def _nearest_neighbor_distances(x):
    """``[T, N]`` distance from each robot to its nearest other robot, per saved row."""
    from scipy.spatial import cKDTree

    return np.stack([cKDTree(row).query(row, k=2)[0][:, 1] for row in np.asarray(x)])


# Fixed margins for the 2 x 2 panels: tight_layout measured every tick label's extent and
# took half of a figure's time.
_GRID = {"left": 0.06, "right": 0.985, "bottom": 0.06, "top": 0.92, "wspace": 0.16, "hspace": 0.26}


def _lines(ax, x, y, colors=None, lw=0.8, **kwargs):
    """Draw ``y[:, k]`` against ``x[:, k]`` (or a shared ``x [T]``) for every column k as one
    LineCollection: one artist instead of one ``plot`` per robot or pair."""
    y = np.asarray(y, float)
    x = np.broadcast_to(np.asarray(x, float).reshape(len(x), -1), y.shape)
    segments = np.stack([x, y], axis=-1).transpose(1, 0, 2)  # [K, T, 2]
    lines = LineCollection(segments, colors=colors, linewidths=lw, **kwargs)
    ax.add_collection(lines)
    finite = np.isfinite(y) & np.isfinite(x)
    if finite.any():
        ax.update_datalim(np.stack([x[finite], y[finite]], -1))
        ax.autoscale_view()
    return lines


def _default_colors(count):
    return plt.cm.tab10(np.arange(count) % 10)


def _mark_event(ax, result):
    m = result.metrics
    if m["event_time"] is not None:
        ax.axvline(m["event_time"], color="crimson", ls=":", lw=1.2)


def _distances_panel(ax, t, x, r, R, result):
    """Pairwise distances (log) with ``r`` and ``R``; percentiles or nearest neighbours for many robots."""
    n = x.shape[1]
    if n * (n - 1) // 2 <= _MAX_DISTANCE_PAIRS:
        d = _pairwise_distances(x)
        if d.shape[1] <= _MAX_PAIRS:
            ax.set_yscale("log")
            _lines(ax, t, d, colors=_default_colors(d.shape[1]))
        elif d.shape[1]:
            ax.semilogy(t, d.min(-1), color="k", lw=1.2, label="min over pairs")
            ax.fill_between(
                t, np.percentile(d, 1, -1), np.percentile(d, 50, -1), alpha=0.3, label="1-50th percentile"
            )
            ax.legend(fontsize=8)
    else:
        # Big swarms: every robot's nearest-neighbour distance per row (k-d tree, O(N log N));
        # its minimum over robots is the minimum pairwise distance.
        nearest = _nearest_neighbor_distances(x)
        ax.semilogy(t, nearest.min(-1), color="k", lw=1.2, label="min over robots (= min pairwise)")
        ax.fill_between(
            t,
            np.percentile(nearest, 1, -1),
            np.percentile(nearest, 50, -1),
            alpha=0.3,
            label="nearest-neighbour distance, 1-50th percentile",
        )
        ax.legend(fontsize=8)
    ax.axhline(r, color="crimson", lw=1.2, label="r")
    ax.axhline(R, color="tab:orange", lw=1.2, ls="--", label="R")
    ax.text(t[0], r * 1.05, " r", color="crimson")
    ax.text(t[0], R * 1.05, " R", color="tab:orange")
    ax.set_title("(b) pairwise distances")
    ax.set_xlabel("t [s]")
    _mark_event(ax, result)


def _velocity_panel(ax, t, v, vel, dim, paths, colors, result, label):
    """Component ``dim`` of every shown robot's velocity against the region's."""
    _lines(ax, t, v[:, paths, dim], colors=colors)
    ax.plot(t, vel[:, dim], color="k", lw=2, ls="--", label="region velocity")
    ax.set_title(label)
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    _mark_event(ax, result)
    lim = max(5.0, 2 * np.max(np.abs(vel[:, dim])))
    if np.max(np.abs(v[:, :, dim])) > lim:  # a runaway: keep the readable range, say so
        ax.set_ylim(-lim, lim)
        ax.text(
            0.02,
            0.95,
            f"clipped (max |v| = {np.max(np.abs(v[:, :, dim])):.3g})",
            transform=ax.transAxes,
            fontsize=8,
            va="top",
        )


def _finish(fig, result, title, path):
    """The figure's heading, then the file (closed once written)."""
    fig.suptitle(_heading(result, title))
    return _save(fig, path)


def _heading(result, title):
    event = result.event
    return title or f"{result.scenario.name}: " + (
        "completed"
        if event is None
        else f"{result.metrics['status']} at t = {result.metrics['event_time']:.3f} s"
    )


_AXIS_NAMES = "xyzuvw"


def _axis_name(k: int) -> str:
    return _AXIS_NAMES[k] if k < len(_AXIS_NAMES) else f"x{k + 1}"


def _fig1_any_dimension(result, path, title):
    """Fig. 1 for ``n != 2``: (a) the paths (3-D: an ``mplot3d`` panel with the region's
    centre path and its final ball or ellipsoid; 1-D: position against time; more: the first
    three axes), (b) distances, then one velocity panel per component (at most 6)."""
    from matplotlib.gridspec import GridSpec

    data = result.scenario.data
    traj = result.trajectory
    t, x, v = traj["t"], traj["x"], traj["v"]
    n, dim = x.shape[1], x.shape[2]
    r, R = data["collision"]["r"], data["collision"]["R"]
    constraints = data["region"].get("constraints", [data["region"]])
    paths = np.arange(n) if n <= _MAX_PATHS else np.linspace(0, n - 1, _MAX_PATHS).astype(int)
    colors = _default_colors(n)[paths]
    shown = min(dim, 6)
    fig = plt.figure(figsize=(13, 9))
    grid = GridSpec(2, 6 * shown, figure=fig, **_GRID)
    half = 3 * shown
    centers, vel = reference_along(result.scenario, t)
    if dim == 1:
        ax = fig.add_subplot(grid[0, :half])
        _lines(ax, t, x[:, paths, 0], colors=colors)
        ax.plot(t, centers[:, 0], color="k", lw=2, ls="--", label="region reference")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("x")
        ax.legend(fontsize=8)
    else:
        ax = fig.add_subplot(grid[0, :half], projection="3d")
        for k, robot in enumerate(paths):
            ax.plot(*(x[:, robot, c] for c in range(3)), color=colors[k], lw=0.9)
        ax.scatter(*(x[0, paths, c] for c in range(3)), color=colors, s=10, marker="o")
        ax.scatter(
            *(x[-1, paths, c] for c in range(3)),
            color=colors,
            s=24,
            marker="s" if result.metrics["completed"] else "x",
        )
        ax.plot(*(centers[:, c] for c in range(3)), color="k", lw=1.5, ls="--", label="region reference")
        u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
        for con in constraints:
            axes = _semi_axes(con)
            if axes is None:
                continue
            c = centers[-1, :3] + np.asarray(con["offset"])[:3]
            ax.plot_wireframe(
                c[0] + axes[0] * np.cos(u) * np.sin(w),
                c[1] + axes[1] * np.sin(u) * np.sin(w),
                c[2] + axes[2] * np.cos(w),
                color="0.5",
                lw=0.4,
            )
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        ax.legend(fontsize=8, loc="upper left")
        try:
            ax.set_box_aspect((1, 1, 1))
        except AttributeError:  # pragma: no cover - matplotlib < 3.3
            pass
    ax.set_title("(a) robot paths" + (" (axes x, y, z of the first three)" if dim > 3 else ""))
    _distances_panel(fig.add_subplot(grid[0, half:]), t, x, r, R, result)
    width = 6
    for k in range(shown):
        ax = fig.add_subplot(grid[1, k * width : (k + 1) * width])
        label = f"({chr(ord('c') + k)}) {_axis_name(k)} velocities"
        _velocity_panel(ax, t, v, vel, k, paths, colors, result, label)
    return _finish(fig, result, title, path)


def fig1(result, path=None, title=None):
    """(a) paths with the region at several times, (b) pairwise distances (log) with r and R,
    (c) x and (d) y velocities with the region's velocity. A stopped run ends at its event.
    Other dimensions than 2: a 3-D paths panel and one velocity panel per component."""
    if result.trajectory["x"].shape[2] != 2:
        return _fig1_any_dimension(result, path, title)
    data = result.scenario.data
    traj = result.trajectory
    t, x, v = traj["t"], traj["x"], traj["v"]
    n = x.shape[1]
    r, R = data["collision"]["r"], data["collision"]["R"]
    constraints = data["region"].get("constraints", [data["region"]])
    fig, axes = plt.subplots(2, 2, figsize=(12, 9), gridspec_kw=_GRID)
    ax = axes[0, 0]
    paths = np.arange(n) if n <= _MAX_PATHS else np.linspace(0, n - 1, _MAX_PATHS).astype(int)
    colors = _default_colors(n)[paths]
    if n > _MAX_PATHS:
        ax.hexbin(x[-1, :, 0], x[-1, :, 1], gridsize=60, cmap="Greys", mincnt=1)
    _lines(ax, x[:, paths, 0], x[:, paths, 1], colors=colors, lw=1)
    ax.scatter(x[0, paths, 0], x[0, paths, 1], color=colors, s=16, marker="o")
    ax.scatter(
        x[-1, paths, 0],
        x[-1, paths, 1],
        color=colors,
        s=36,
        marker="s" if result.metrics["completed"] else "x",
    )
    centers, _ = reference_along(result.scenario, np.linspace(t[0], t[-1], 5).astype(t.dtype))
    outlines = [(k, _region_outline(con, c)) for k, c in enumerate(centers) for con in constraints]
    styles = ["--" if k < len(centers) - 1 else "-" for k, o in outlines if o is not None]
    outlines = [o for _, o in outlines if o is not None]
    if outlines:
        _lines(
            ax,
            np.stack([o[0] for o in outlines], 1),
            np.stack([o[1] for o in outlines], 1),
            "0.4",
            1,
            linestyles=styles,
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("(a) robot paths and the region at 5 times")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if n <= 10:
        handles = [Line2D([], [], color=colors[k], lw=1) for k in range(len(paths))]
        ax.legend(handles, [f"robot {i}" for i in paths], fontsize=7, loc="best")

    _distances_panel(axes[0, 1], t, x, r, R, result)
    _, vel = reference_along(result.scenario, t)
    for ax, dim, label in ((axes[1, 0], 0, "(c) x velocities"), (axes[1, 1], 1, "(d) y velocities")):
        _velocity_panel(ax, t, v, vel, dim, paths, colors, result, label)
    return _finish(fig, result, title, path)


def diagnostics(result, tau, path=None):
    """ρ_i, α_i, β_i and |τ_i| against time (where a user looks when a run escapes)."""
    traj = result.trajectory
    t = traj["t"]
    eta = result.scenario.data["gains"]["eta"]
    n = traj["x"].shape[1]
    show = range(n) if n <= _MAX_PATHS else np.linspace(0, n - 1, _MAX_PATHS).astype(int)
    series = [
        ("rho_i = exp(-eta I_i)", np.exp(-eta * traj["I"])),
        ("alpha_i", traj["alpha"]),
        ("beta_i", traj["beta"]),
        ("|tau_i|", np.linalg.norm(tau, axis=-1)),
    ]
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True, gridspec_kw=_GRID)
    for ax, (label, values) in zip(axes.flat, series):
        positive = values[np.isfinite(values)]
        if positive.size and positive.min() > 0 and positive.max() / max(positive.min(), 1e-300) > 100:
            ax.set_yscale("log")
        _lines(ax, t, values[:, show], colors=_default_colors(n)[show])
        ax.set_title(label)
        ax.set_xlabel("t [s]")
        _mark_event(ax, result)
    fig.suptitle(
        f"{result.scenario.name}: diagnostics" + (f" ({result.event.split(':')[0]})" if result.event else "")
    )
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def sweep_map(rows, x_axis, y_axis, metric, path=None, log=None):
    """Heatmap (grid sweeps) or scatter (others) of ``metric`` over two axes.

    Members that stopped (diverged, crossed the barrier, stalled) are drawn distinctly (grey
    with a marker), members whose verdict comes from a sweep's adaptive recheck are ringed, and
    a second panel maps when each member stopped (its event time; completed members at t_final).
    """
    for key in (x_axis, y_axis, metric):
        if key not in rows[0]:
            raise ValueError(f"{key!r} is not a column of the results (columns: {list(rows[0])})")
    xs = np.array([float(r[x_axis]) for r in rows])
    ys = np.array([float(r[y_axis]) for r in rows])
    values = np.array([np.nan if r[metric] in (None, "") else float(r[metric]) for r in rows])
    bad = np.array([r["status"] != "completed" for r in rows])
    rechecked = np.array([str(r.get("rechecked", "")) == "True" for r in rows])
    stop = np.array(
        [
            float(r["event_time"]) if r["event_time"] not in (None, "") else float(r["final_time"])
            for r in rows
        ]
    )
    ux, uy = np.unique(xs), np.unique(ys)
    is_grid = len(ux) * len(uy) == len(rows) and len({(a, b) for a, b in zip(xs, ys)}) == len(rows)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    log = log if log is not None else {ax: _looks_log(v) for ax, v in ((x_axis, ux), (y_axis, uy))}
    if is_grid:
        ix, iy = np.searchsorted(ux, xs), np.searchsorted(uy, ys)
        grid_value = np.full((len(uy), len(ux)), np.nan)
        grid_stop = np.full((len(uy), len(ux)), np.nan)
        grid_bad = np.zeros((len(uy), len(ux)), bool)
        grid_value[iy, ix] = np.where(bad, np.nan, values)
        grid_stop[iy, ix] = stop
        grid_bad[iy, ix] = bad
        for ax, data, label, cmap in (
            (axes[0], grid_value, metric, "viridis"),
            (axes[1], grid_stop, "stop time [s] (event or t_final)", "magma"),
        ):
            ax.set_facecolor("0.75")  # diverged / crossed members: grey
            mesh = ax.pcolormesh(
                _edges(ux, log[x_axis]),
                _edges(uy, log[y_axis]),
                np.ma.masked_invalid(data),
                cmap=cmap,
                shading="flat",
            )
            fig.colorbar(mesh, ax=ax, label=label)
        yy, xx = np.nonzero(grid_bad)
        axes[0].plot(ux[xx], uy[yy], "x", color="crimson", ms=4, label="diverged / crossed")
        if len(xx):
            axes[0].legend(fontsize=8, loc="upper right")
    else:
        sc = axes[0].scatter(xs[~bad], ys[~bad], c=values[~bad], s=12, cmap="viridis")
        axes[0].scatter(xs[bad], ys[bad], marker="x", color="0.5", s=10, label="diverged / crossed")
        fig.colorbar(sc, ax=axes[0], label=metric)
        axes[0].legend(fontsize=8)
        sc = axes[1].scatter(xs, ys, c=stop, s=12, cmap="magma")
        fig.colorbar(sc, ax=axes[1], label="stop time [s] (event or t_final)")
    if rechecked.any():  # verdicts that come from the adaptive rerun, not RK4
        for ax in axes:
            ax.scatter(
                xs[rechecked],
                ys[rechecked],
                s=30,
                facecolors="none",
                edgecolors="deepskyblue",
                linewidths=0.8,
                label=f"rechecked adaptively ({rechecked.sum()})",
            )
        axes[1].legend(fontsize=8, loc="upper right")
    for ax in axes:
        ax.set_xlabel(x_axis)
        ax.set_ylabel(y_axis)
        if log[x_axis]:
            ax.set_xscale("log")
        if log[y_axis]:
            ax.set_yscale("log")
    axes[0].set_title(f"{metric} (completed members)")
    axes[1].set_title("survival: when each member stopped")
    fig.suptitle(f"{sum(~bad)} of {len(rows)} members completed")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def _looks_log(values) -> bool:
    values = np.asarray(values, float)
    if len(values) < 3 or np.any(values <= 0):
        return False
    ratios = values[1:] / values[:-1]
    return bool(np.allclose(ratios, ratios[0], rtol=1e-6) and ratios[0] > 1.05)


def _edges(centers, log):
    c = np.log10(centers) if log else np.asarray(centers, float)
    if len(c) == 1:
        e = np.array([c[0] - 0.5, c[0] + 0.5])
    else:
        mid = 0.5 * (c[1:] + c[:-1])
        e = np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]])
    return 10**e if log else e


def loss_curve(history, path=None, search=None):
    """Tuning loss and its terms against the optimiser step (log scale; a loss of 0 sits at
    the bottom of a linear band). With ``search`` (the search's rows: ``generation``,
    ``loss``), a panel before it: every member's loss by generation and the best so far."""
    steps = [row["step"] for row in history]
    refined = not search or max(steps) > 0  # a search that met the stop leaves no steps to draw
    panels = 1 + bool(search and refined)
    fig, axes = plt.subplots(1, panels, figsize=(8 * panels, 4.5), squeeze=False)
    if search:
        ax = axes[0, 0]
        generations = np.array([row["generation"] for row in search])
        losses = np.array([row["loss"] for row in search], float)
        ax.plot(generations, losses, ".", color="0.6", ms=3, label="members")
        each = np.unique(generations)
        best = np.minimum.accumulate([np.nanmin(losses[generations == g]) for g in each])
        ax.plot(each, best, color="k", lw=2, label="best so far")
        ax.set_xlabel("CMA-ES generation")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(f"search: {len(search)} rollouts" + ("" if refined else "; no gradient steps needed"))
        _loss_axis(ax, losses)
        if not refined:
            fig.tight_layout()
            return _save(fig, path)
    ax = axes[0, -1]
    losses = np.array([row["loss"] for row in history], float)
    ax.plot(steps, losses, color="k", lw=2, marker="o" if len(steps) == 1 else None, label="loss")
    names = ("violation", "velocity", "effort", "safety", "distance", "inside", "spacing", "matching")
    for term in (name for name in names if name in history[0]):
        values = np.array([row[term] for row in history], float)
        if np.any(values > 0):
            ax.plot(steps, np.where(values > 0, values, np.nan), lw=1, label=term)
    rejected = [row["step"] for row in history if row.get("rejected")]
    for s in rejected:
        ax.axvline(s, color="crimson", lw=0.6, ls=":")
    ax.set_xlabel("optimiser step")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(
        "tuning loss" + (f" ({len(rejected)} steps retried after a non-finite loss)" if rejected else "")
    )
    _loss_axis(ax, losses)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path):
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def _loss_axis(ax, losses):
    finite = losses[np.isfinite(losses) & (losses > 0)]
    if np.any(losses == 0):  # log above the smallest positive loss, linear down to 0
        ax.set_yscale("symlog", linthresh=float(finite.min()) if finite.size else 1e-6)
        ax.set_ylim(bottom=0.0)
    else:
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")


def before_after(before, after, path=None):
    """Paths, pairwise distances and velocity error of two runs side by side (tuning)."""
    fig, axes = plt.subplots(3, 2, figsize=(12, 12))
    for col, (label, result) in enumerate((("before", before), ("after", after))):
        traj = result.trajectory
        t, x, v = traj["t"], traj["x"], traj["v"]
        n = x.shape[1]
        data = result.scenario.data
        constraints = data["region"].get("constraints", [data["region"]])
        centers, vel = reference_along(result.scenario, t)
        ax = axes[0, col]
        for i in range(min(n, _MAX_PATHS)):
            ax.plot(x[:, i, 0], x[:, i, 1], lw=0.9)
        for con in constraints:
            ax.plot(*_region_outline(con, centers[-1]), color="0.3", lw=1)
        ax.set_aspect("equal", adjustable="datalim")
        status = "completed" if result.metrics["completed"] else result.metrics["status"]
        ax.set_title(f"{label}: paths ({status}, t = {t[-1]:.3g} s)")
        d = _pairwise_distances(x if n <= 40 else x[:, :40])
        axes[1, col].semilogy(t, d.min(-1), color="k")
        axes[1, col].axhline(data["collision"]["r"], color="crimson", label="r")
        axes[1, col].axhline(data["collision"]["R"], color="tab:orange", ls="--", label="R")
        axes[1, col].set_title(f"{label}: min pairwise distance")
        axes[1, col].legend(fontsize=8)
        err = np.linalg.norm(v - vel[:, None, :], axis=-1).max(-1)
        axes[2, col].semilogy(t, np.maximum(err, 1e-12), color="tab:blue")
        axes[2, col].set_title(f"{label}: max_i |v_i - dx0/dt|")
        axes[2, col].set_xlabel("t [s]")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig
