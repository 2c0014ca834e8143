"""``morphcomp render``: a GIF through EvoGym's own renderer, on a self-started Xvfb display."""

from __future__ import annotations

import os

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image, ImageSequence

from morphcomp.bodies.body import Body
from morphcomp.training import train
from tests.cli_helpers import MORPHCOMP, assert_one_line_error, morphcomp

# EvoGym's renderer colours: horizontal actuator orange, vertical actuator blue (plots.MATERIAL_COLORS).
H_ACT_RGB = np.array([0xFC, 0x8A, 0x32])
V_ACT_RGB = np.array([0x6B, 0xAB, 0xDB])


def _near(frame: np.ndarray, rgb: np.ndarray) -> int:
    """Pixels within a small distance of ``rgb`` (the renderer shades voxels slightly)."""
    return int((np.abs(frame.astype(int) - rgb).max(axis=-1) < 40).sum())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "run"
    train(
        body=Body.from_text("33333/30303/40404"),
        task="Walker-v0",
        out_dir=out,
        preset="sane",
        timesteps=128,
        progress=False,
    )
    return out


def test_render_writes_a_gif_that_shows_the_robot(run_dir, tmp_path) -> None:
    import subprocess

    env = {key: value for key, value in os.environ.items() if key != "DISPLAY"}
    gif = tmp_path / "robot.gif"
    result = subprocess.run(
        [
            MORPHCOMP,
            "render",
            str(run_dir),
            "--out",
            str(gif),
            "--every",
            "10",
            "--width",
            "400",
            "--height",
            "200",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    # Walker-v0 runs 500 steps; a frame after the reset and after every 10th step: 51 frames.
    assert result.stdout.strip().startswith(f"wrote {gif}: 51 frames of a 500-step episode (return ")
    frames = iio.imread(gif, index=None)
    assert frames.shape[1:] == (200, 400, 3)
    # The GIF encoder merges identical consecutive frames (the robot at rest) into one longer frame,
    # so the total duration, 40 ms per frame at the default 25 fps, is what is kept.
    with Image.open(gif) as image:
        durations = [frame.info["duration"] for frame in ImageSequence.Iterator(image)]
    assert len(durations) == len(frames) <= 51
    assert sum(durations) == 51 * 40
    for frame in (frames[0], frames[-1]):
        # Both actuator colours of the body are on screen, each over a sizeable area.
        assert _near(frame, H_ACT_RGB) > 200 and _near(frame, V_ACT_RGB) > 50
    # The robot moves: the frames differ.
    assert not np.array_equal(frames[0], frames[-1])


def test_render_of_a_folder_that_is_no_run_is_one_line(tmp_path) -> None:
    assert_one_line_error(
        morphcomp("render", str(tmp_path), "--out", str(tmp_path / "x.gif")), "not a run directory"
    )


def _free_display() -> str:
    """A display number no X server listens on here (no socket in /tmp/.X11-unix)."""
    number = next(n for n in range(987, 1100) if not os.path.exists(f"/tmp/.X11-unix/X{n}"))
    return f":{number}"


def test_an_unusable_display_is_detected_and_xvfb_started_instead(monkeypatch) -> None:
    from morphcomp.evaluation.render import display_usable, virtual_display

    bad = _free_display()
    assert not display_usable(bad) and not display_usable("")
    monkeypatch.setenv("DISPLAY", bad)
    with virtual_display() as name:
        assert name != bad and os.environ["DISPLAY"] == name
        assert display_usable(name)
    # The caller's $DISPLAY is put back, unusable or not.
    assert os.environ["DISPLAY"] == bad


def test_render_with_an_unusable_display_does_not_crash(run_dir, tmp_path) -> None:
    import subprocess

    # GLFW segfaulted (exit 139) on a $DISPLAY it could not open.
    gif = tmp_path / "robot.gif"
    result = subprocess.run(
        [
            MORPHCOMP,
            "render",
            str(run_dir),
            "--out",
            str(gif),
            "--every",
            "100",
            "--width",
            "64",
            "--height",
            "32",
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "DISPLAY": _free_display()},
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"wrote {gif}: 6 frames of a 500-step episode")
    assert iio.imread(gif, index=None).shape[1:] == (32, 64, 3)


def test_render_to_an_existing_folder_is_refused_before_rendering(tmp_path, capsys) -> None:
    from morphcomp.cli import main

    # Checked first: the run folder is not even read.
    assert main(["render", str(tmp_path / "no-run"), "--out", str(tmp_path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"--out {tmp_path} is a folder" in lines[0]


def test_render_of_a_run_json_without_settings_is_one_line(run_dir, tmp_path, capsys) -> None:
    import json
    import shutil

    from morphcomp.cli import main

    broken = tmp_path / "run"
    shutil.copytree(run_dir, broken)
    run = json.loads((broken / "run.json").read_text())
    del run["settings"]
    (broken / "run.json").write_text(json.dumps(run))
    assert main(["render", str(broken), "--out", str(tmp_path / "x.gif")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "run.json lacks settings" in lines[0]
    assert not (tmp_path / "x.gif").exists()


def test_render_with_a_diverging_simulation_is_one_line(run_dir, tmp_path, capsys, monkeypatch) -> None:
    from morphcomp.cli import main
    from morphcomp.tasks import EvoGymTaskWrapper

    real_step = EvoGymTaskWrapper.step
    calls = {"n": 0}

    def corrupting_step(self, action):
        obs, reward, terminated, truncated, info = real_step(self, action)
        calls["n"] += 1
        return (np.full_like(obs, np.nan) if calls["n"] == 20 else obs), reward, terminated, truncated, info

    monkeypatch.setattr(EvoGymTaskWrapper, "step", corrupting_step)
    monkeypatch.delenv("DISPLAY", raising=False)
    args = ["render", str(run_dir), "--out", str(tmp_path / "x.gif"), "--width", "64", "--height", "32"]
    assert main(args) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "rendering the best policy failed: non-finite observation" in lines[0]
    assert not (tmp_path / "x.gif").exists() and "DISPLAY" not in os.environ
