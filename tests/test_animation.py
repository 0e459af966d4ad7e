"""Animations: frames chosen from the saved rows, GIFs written, bad requests refused."""

import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

import regionreach_jax as rr
from regionreach_jax import animation, cli


@settings(max_examples=200, deadline=None)
@given(
    rows=st.integers(1, 5000),
    every=st.one_of(st.none(), st.integers(1, 400)),
    max_frames=st.integers(1, 300),
)
def test_frames_are_increasing_rows_within_the_cap_ending_on_the_last(rows, every, max_frames):
    frames = animation.frame_rows(rows, every, max_frames)
    assert 1 <= len(frames) <= max_frames
    assert frames[-1] == rows - 1 and (frames[0] == 0 or max_frames == 1)
    assert np.all(np.diff(frames) > 0)
    if every is not None and -(-rows // every) < max_frames:  # the cap is not binding
        assert set(range(0, rows, every)) <= set(frames.tolist())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, paper_short):
    return rr.simulate(paper_short).save(tmp_path_factory.mktemp("run") / "paper")


def test_a_gif_has_the_frames_and_size_asked_for(run_dir, tmp_path):
    out = animation.animate(run_dir, tmp_path / "short.gif", max_frames=5, dpi=50)
    expected = animation.frame_rows(101, None, 5)  # SHORT = 0.1 s saved every step
    with Image.open(out) as gif:
        assert gif.n_frames == len(expected) == 5
        assert gif.size == (320, 320)  # 6.4 x 6.4 inches at 50 dpi
        first = np.asarray(gif.convert("RGB"))
        gif.seek(4)
        last = np.asarray(gif.convert("RGB"))
    assert first.std() > 0 and np.any(first != last)  # something is drawn, and it moves


def test_the_cli_animates_a_folder_and_simulate_can_too(run_dir, tmp_path, capsys):
    out = tmp_path / "cli.gif"
    assert cli.main(["animate", str(run_dir), "--out", str(out), "--max-frames", "3", "--quiet"]) == 0
    assert "cli.gif" in capsys.readouterr().out
    with Image.open(out) as gif:
        assert gif.n_frames == 3
    assert cli.main(["animate", str(tmp_path / "nowhere"), "--quiet"]) == 2
    assert "no trajectory.npz or scenario.toml" in capsys.readouterr().err
    # The same run length as test_scenario's CLI run: the compiled program is reused.
    run = tmp_path / "sim"
    assert (
        cli.main(
            ["simulate", "--preset", "paper", "--t-final", "0.1", "--out", str(run), "--quiet", "--animate"]
        )
        == 0
    )
    assert "animation.gif" in capsys.readouterr().out
    with Image.open(run / "animation.gif") as gif:
        assert gif.n_frames == 11  # 0.1 s saved every 10 steps: 11 rows, all of them frames


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"out": "run.avi"}, "unknown animation format '.avi'"),
        ({"fps": 0}, "fps: expected >= 1"),
        ({"max_frames": 0}, "max_frames: expected >= 1"),
        ({"every": 0}, "every: expected >= 1"),
    ],
)
def test_bad_requests_get_clear_errors(run_dir, tmp_path, kwargs, message):
    if "out" in kwargs:
        kwargs = dict(kwargs, out=tmp_path / kwargs["out"])
    with pytest.raises(ValueError, match=message):
        animation.animate(run_dir, **{"out": tmp_path / "a.gif", **kwargs})


def test_mp4_without_ffmpeg_says_how_to_get_it(run_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(animation.mpl_animation.FFMpegWriter, "isAvailable", classmethod(lambda cls: False))
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails
    with pytest.raises(ValueError, match=r"MP4 needs ffmpeg.*regionreach-jax\[video\]"):
        animation.animate(run_dir, tmp_path / "run.mp4", max_frames=2)


def test_a_ten_thousand_robot_swarm_animates_from_a_sample(tmp_path):
    """A hand-made 10,000-robot trajectory: every robot is a dot, the details are drawn for
    200 of them, and the frames stay few (bounded time and memory)."""
    scenario = rr.preset("swarm", num_robots=10_000)
    run = tmp_path / "swarm"
    run.mkdir()
    scenario.save(run / "scenario.toml")
    x0 = np.asarray(scenario.data["robots"]["x0"])
    t = np.linspace(0.0, 1.0, 11)
    x = x0[None] + t[:, None, None] * np.array([1.0, 0.0])
    np.savez(run / "trajectory.npz", t=t, x=x, z=np.zeros_like(x))
    start = time.perf_counter()
    out = animation.animate(run, max_frames=4, dpi=40)
    elapsed = time.perf_counter() - start
    with Image.open(out) as gif:
        assert gif.n_frames == 4
    print(f"10,000 robots, 4 frames: {elapsed:.1f} s")  # measured, not asserted
