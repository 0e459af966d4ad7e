"""Animation of a saved run (host side): the moving region, the robots, their estimates.

``animate(run_dir, "run.gif")`` reads a run's ``trajectory.npz``, ``scenario.toml`` and
``metrics.json`` (what ``regionreach simulate`` writes) and draws, in a view that follows the
region's reference point, per frame:

- the true region (every constraint's outline) at that time;
- each robot's estimate ``z_i`` of the region's centre, faint, joined to its robot;
- the robots with a short trail, the communication edges, the pinned robots ringed;
- a faint circle of radius R about each robot, red while the robot is within r of another;
- the time, and the event once the run has stopped.

Runs with ``n = 3`` draw in an ``mplot3d`` view that follows the region and turns slowly about
the vertical axis (half a turn over the animation): the region's balls and ellipsoids as
wireframes, the robots with their trails, the pinned robots ringed and robots within ``r``
of another in red.

GIF goes through Pillow (matplotlib's own writer). MP4 needs an ffmpeg binary: one on the
PATH, or the one the optional ``imageio-ffmpeg`` package ships (``pip install
'regionreach-jax[video]'``). Swarms above ``max_robots`` draw every robot as a faint dot and
the details for an evenly spaced sample, so time and memory per frame stay bounded.
"""

from __future__ import annotations

import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation as mpl_animation  # noqa: E402
from matplotlib.collections import EllipseCollection, LineCollection  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from .plotting import _default_colors, _region_outline, _semi_axes  # noqa: E402
from .scenario import load_scenario  # noqa: E402
from .simulation import reference_along  # noqa: E402

TRAIL_SECONDS = 1.0  # how much of each robot's past path a frame shows
FORMATS = (".gif", ".mp4")


def frame_rows(num_rows: int, every: int | None = None, max_frames: int = 200) -> np.ndarray:
    """Saved rows drawn as frames: every ``every``-th row (default: as many as ``max_frames``
    allows), at most ``max_frames`` of them, and always the last row (where a run ends)."""
    if max_frames < 1:
        raise ValueError(f"max_frames: expected >= 1, got {max_frames}")
    if every is not None and every < 1:
        raise ValueError(f"every: expected >= 1, got {every}")
    if max_frames == 1:
        return np.array([num_rows - 1])
    step = every or max(1, -(-num_rows // max_frames))
    rows = np.arange(0, num_rows, step)
    if rows[-1] != num_rows - 1:
        rows = np.r_[rows, num_rows - 1]
    if len(rows) > max_frames:  # thin evenly, keeping the first and the last row
        rows = rows[np.linspace(0, len(rows) - 1, max_frames).round().astype(int)]
    return rows


def load_run(run_dir) -> tuple:
    """``(scenario, trajectory, metrics)`` of a folder written by ``regionreach simulate``."""
    run_dir = pathlib.Path(run_dir)
    missing = [n for n in ("trajectory.npz", "scenario.toml") if not (run_dir / n).exists()]
    if missing:
        raise FileNotFoundError(
            f"{run_dir}: no {' or '.join(missing)} (is it a `regionreach simulate` folder?)"
        )
    scenario = load_scenario(run_dir / "scenario.toml")
    with np.load(run_dir / "trajectory.npz") as data:
        trajectory = {key: data[key] for key in ("t", "x", "z") if key in data}
    metrics_path = run_dir / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    return scenario, trajectory, metrics


def _edges(scenario, shown: np.ndarray) -> np.ndarray:
    """``[E, 2]`` undirected edges (i < j) among the shown robots."""
    graph = scenario.params().graph
    pairs = np.stack([np.asarray(graph.receivers), np.asarray(graph.senders)], 1)
    pairs = pairs[pairs[:, 0] < pairs[:, 1]]
    keep = np.isin(pairs, shown).all(1)
    position = {robot: k for k, robot in enumerate(shown)}
    return np.array([[position[i], position[j]] for i, j in pairs[keep]], int).reshape(-1, 2)


def _nearest(x_all: np.ndarray, shown: np.ndarray) -> np.ndarray:
    """Distance from each shown robot to its nearest other robot (all robots count)."""
    if len(x_all) < 2:
        return np.full(len(shown), np.inf)
    from scipy.spatial import cKDTree

    distances, _ = cKDTree(x_all).query(x_all[shown], k=2)
    return distances[:, 1]


def _writer(out: pathlib.Path, fps: int):
    if out.suffix == ".gif":
        return mpl_animation.PillowWriter(fps=fps)
    if not mpl_animation.FFMpegWriter.isAvailable():
        try:
            import imageio_ffmpeg

            matplotlib.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        except ImportError:
            raise ValueError(
                f"{out.name}: MP4 needs ffmpeg, and there is none on the PATH; install the optional "
                "one with pip install 'regionreach-jax[video]' (imageio-ffmpeg), or write a .gif"
            ) from None
    return mpl_animation.FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])


def animate(
    run,
    out=None,
    *,
    fps: int = 20,
    every: int | None = None,
    max_frames: int = 200,
    max_robots: int = 200,
    dpi: int = 80,
    progress: bool = False,
) -> pathlib.Path:
    """Write an animation of a run to ``out`` (``.gif`` or ``.mp4``; default
    ``RUN_DIR/animation.gif``) and return its path.

    Args:
      run: a folder written by ``regionreach simulate`` (or :meth:`Result.save`).
      fps: frames per second of the file.
      every, max_frames: which saved rows become frames (:func:`frame_rows`).
      max_robots: above this, details are drawn for a sample of this many robots.
      dpi: resolution (the figure is 6.4 x 6.4 inches).
    """
    run = pathlib.Path(run)
    out = pathlib.Path(out) if out is not None else run / "animation.gif"
    if out.suffix not in FORMATS:
        raise ValueError(f"{out.name}: unknown animation format {out.suffix!r} (use one of {FORMATS})")
    if fps < 1:
        raise ValueError(f"fps: expected >= 1, got {fps}")
    writer = _writer(out, fps)
    scenario, traj, run_metrics = load_run(run)
    rows = frame_rows(len(traj["t"]), every, max_frames)
    t_all, x_all = traj["t"], traj["x"]
    n, dim = x_all.shape[1:]
    if dim not in (2, 3):
        raise ValueError(f"animate: draws runs with robots.dim = 2 or 3, this one has {dim}")
    if dim == 3:
        fig, draw = _scene_3d(scenario, traj, run_metrics, rows, max_robots, dpi)
        return _write(fig, draw, rows, out, writer, dpi, progress)
    shown = np.arange(n) if n <= max_robots else np.linspace(0, n - 1, max_robots).astype(int)
    data = scenario.data
    r, R = data["collision"]["r"], data["collision"]["R"]
    constraints = data["region"].get("constraints", [data["region"]])
    centers, _ = reference_along(scenario, t_all[rows])
    pinned = np.flatnonzero(np.asarray(scenario.params().graph.pin) > 0)
    pinned_shown = np.flatnonzero(np.isin(shown, pinned))
    edges = _edges(scenario, shown)
    colors = _default_colors(n)[shown] if n <= 10 else np.tile(plt.cm.tab10(0), (len(shown), 1))
    trail_rows = (
        max(1, int(round(TRAIL_SECONDS / max(np.median(np.diff(t_all)), 1e-12)))) if len(t_all) > 1 else 1
    )

    # A view that follows the region, wide enough for the run's spread about it (a runaway
    # robot is let go beyond ten times the region's size).
    region_extent = max(_outline_extent(c) for c in constraints)
    spread = np.linalg.norm(x_all[rows][:, shown] - centers[:, None], axis=-1)
    spread = spread[np.isfinite(spread)]
    half = 1.1 * min(max(region_extent, spread.max(initial=0.0)), 10 * region_extent) + R

    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=dpi)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.07, top=0.93)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    for axis in (ax.xaxis, ax.yaxis):  # the view moves: few tick labels to lay out per frame
        axis.set_major_locator(MaxNLocator(4))
    first = x_all[rows[0]]
    crowd = ax.scatter(*first.T, s=2, color="0.6", alpha=0.5, lw=0) if n > max_robots else None
    outlines = [ax.plot([], [], color="0.25", lw=1.5)[0] for _ in constraints]
    edge_lines = ax.add_collection(LineCollection([], colors="0.75", linewidths=0.8, zorder=1))
    estimate_lines = ax.add_collection(LineCollection([], colors=colors, linewidths=0.6, alpha=0.25))
    estimates = ax.scatter(*first[shown].T, s=14, marker="+", color=colors, alpha=0.4, visible="z" in traj)
    trails = ax.add_collection(LineCollection([], colors=colors, linewidths=1.0, alpha=0.6))
    circles = ax.add_collection(
        EllipseCollection(
            np.full(len(shown), 2 * R), np.full(len(shown), 2 * R), np.zeros(len(shown)),
            units="xy", offsets=first[shown], offset_transform=ax.transData,
            facecolors="none", edgecolors="0.8", linewidths=0.6,
        )
    )  # fmt: skip
    robots = ax.scatter(*first[shown].T, s=30, color=colors, zorder=3)
    rings = ax.scatter([], [], s=110, facecolors="none", edgecolors="k", lw=1.2, zorder=3, label="pinned")
    if len(pinned_shown):
        ax.legend(loc="upper right", fontsize=8)
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10)
    event_time = run_metrics.get("event_time")
    event_text = (
        f"{run_metrics.get('status', 'stopped')} at t = {event_time:.3f} s"
        if event_time is not None
        else None
    )
    title = ax.set_title(scenario.name)

    def draw(k):
        row = rows[k]
        x = x_all[row]
        center = centers[k]
        for line, con in zip(outlines, constraints):
            outline = _region_outline(con, center)
            if outline is not None:
                line.set_data(*outline)
        xs = x[shown]
        robots.set_offsets(xs)
        rings.set_offsets(xs[pinned_shown] if len(pinned_shown) else np.empty((0, 2)))
        circles.set_offsets(xs)
        close = _nearest(x, shown) <= r
        circles.set_edgecolors(np.where(close[:, None], [[0.86, 0.08, 0.24, 1.0]], [[0.8, 0.8, 0.8, 1.0]]))
        edge_lines.set_segments(xs[edges] if len(edges) else [])
        if "z" in traj:
            zs = traj["z"][row][shown]
            estimates.set_offsets(zs)
            estimate_lines.set_segments(np.stack([zs, xs], 1))
        start = max(0, row - trail_rows)
        trails.set_segments(np.transpose(x_all[start : row + 1, shown], (1, 0, 2)))
        if crowd is not None:
            crowd.set_offsets(x)
        ax.set_xlim(center[0] - half, center[0] + half)
        ax.set_ylim(center[1] - half, center[1] + half)
        clock.set_text(f"t = {t_all[row]:.2f} s")
        if event_text and (t_all[row] >= event_time or k == len(rows) - 1):
            title.set_text(f"{scenario.name}: {event_text}")
            title.set_color("crimson")
        return ()

    return _write(fig, draw, rows, out, writer, dpi, progress)


def _write(fig, draw, rows, out, writer, dpi, progress) -> pathlib.Path:
    movie = mpl_animation.FuncAnimation(fig, draw, frames=len(rows), blit=False)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(rows), desc=f"animate {out.name}", unit="frame")
    out.parent.mkdir(parents=True, exist_ok=True)
    movie.save(
        out, writer=writer, dpi=dpi, progress_callback=(lambda i, total: bar.update(1)) if bar else None
    )
    if bar is not None:
        bar.close()
    plt.close(fig)
    return out


def _outline_extent(constraint) -> float:
    axes = _semi_axes(constraint)
    if axes is None:  # a half-space: no size of its own
        return 0.0
    return max(axes) + float(np.max(np.abs(constraint["offset"])))


def _scene_3d(scenario, traj, run_metrics, rows, max_robots, dpi):
    """The figure and per-frame ``draw`` of a 3-D run (see the module's docstring)."""
    t_all, x_all = traj["t"], traj["x"]
    n = x_all.shape[1]
    shown = np.arange(n) if n <= max_robots else np.linspace(0, n - 1, max_robots).astype(int)
    data = scenario.data
    r, R = data["collision"]["r"], data["collision"]["R"]
    constraints = [c for c in data["region"].get("constraints", [data["region"]]) if _semi_axes(c)]
    centers, _ = reference_along(scenario, t_all[rows])
    pinned = np.isin(shown, np.flatnonzero(np.asarray(scenario.params().graph.pin) > 0))
    colors = _default_colors(n)[shown] if n <= 10 else np.tile(plt.cm.tab10(0), (len(shown), 1))
    trail_rows = (
        max(1, int(round(TRAIL_SECONDS / max(np.median(np.diff(t_all)), 1e-12)))) if len(t_all) > 1 else 1
    )
    extent = max([_outline_extent(c) for c in constraints] + [R])
    spread = np.linalg.norm(x_all[rows][:, shown] - centers[:, None], axis=-1)
    spread = spread[np.isfinite(spread)]
    half = 1.1 * min(max(extent, spread.max(initial=0.0)), 10 * extent) + R
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 20), np.linspace(0, np.pi, 10))
    sphere = np.stack([np.cos(u) * np.sin(w), np.sin(u) * np.sin(w), np.cos(w)])

    fig = plt.figure(figsize=(6.4, 6.4), dpi=dpi)
    ax = fig.add_subplot(projection="3d")
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.93)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    try:
        ax.set_box_aspect((1, 1, 1))
    except AttributeError:  # pragma: no cover - matplotlib < 3.3
        pass
    first = x_all[rows[0]]
    robots = ax.scatter(*first[shown].T, s=22, color=colors, depthshade=False)
    rings = ax.scatter(*first[shown][pinned].T, s=90, facecolors="none", edgecolors="k", lw=1.0)
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    trails = ax.add_collection(Line3DCollection([], colors=colors, linewidths=0.8, alpha=0.6))
    clock = ax.text2D(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10)
    title = ax.set_title(scenario.name)
    event_time = run_metrics.get("event_time")
    event_text = (
        f"{run_metrics.get('status', 'stopped')} at t = {event_time:.3f} s"
        if event_time is not None
        else None
    )
    wires = []

    def draw(k):
        row = rows[k]
        x = x_all[row]
        center = centers[k]
        for wire in wires:
            wire.remove()
        wires.clear()
        for con in constraints:
            c = center + np.asarray(con["offset"])
            surface = c[:, None, None] + np.asarray(_semi_axes(con))[:3, None, None] * sphere
            wires.append(ax.plot_wireframe(*surface, color="0.55", lw=0.4))
        xs = x[shown]
        robots._offsets3d = tuple(xs.T)
        rings._offsets3d = tuple(xs[pinned].T)
        close = _nearest(x, shown) <= r
        robots.set_color(np.where(close[:, None], [[0.86, 0.08, 0.24, 1.0]], colors))
        start = max(0, row - trail_rows)
        trails.set_segments(np.transpose(x_all[start : row + 1, shown], (1, 0, 2)))
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), center):
            setter(c - half, c + half)
        ax.view_init(elev=22, azim=-60 + 180 * k / max(1, len(rows) - 1))  # half a turn in all
        clock.set_text(f"t = {t_all[row]:.2f} s")
        if event_text and (t_all[row] >= event_time or k == len(rows) - 1):
            title.set_text(f"{scenario.name}: {event_text}")
            title.set_color("crimson")
        return ()

    return fig, draw
