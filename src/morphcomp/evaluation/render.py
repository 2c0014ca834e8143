"""A GIF of one episode of a trained policy, drawn by EvoGym's own renderer.

EvoGym renders with OpenGL through GLFW, which needs an X display even for off-screen images
(``render_mode="rgb_array"``); without a usable one it segfaults. :func:`virtual_display` first
opens ``$DISPLAY`` with Xlib to check that it works; when it is unset or cannot be opened (a stale
SSH forwarding, a display that has gone), it starts an Xvfb server for the duration of the rendering. EvoGym's viewer
also sleeps to hold 50 renders per second; the throttle is switched off here.

A run trained on the fast backend is drawn in EvoGym too (the fast simulator has no renderer), so
the return the GIF reports is EvoGym's, which for a chaotic gait can differ from run.json's
fitness, measured in the fast simulator.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import os
import shutil
import subprocess
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from morphcomp.errors import MorphcompError

_XVFB_START_TIMEOUT_S = 30
MIN_FPS, MAX_FPS = 0.01, 100.0
"""The GIF frame rates :func:`render_gif` writes: a delay of 100 s to 1 cs per frame."""
MIN_SIZE, MAX_SIZE = 16, 4096
"""The image sizes :func:`render_gif` renders, in pixels a side."""


def display_usable(name: str) -> bool:
    """Whether the X display ``name`` (e.g. ``:0``) accepts a connection, opened and closed with Xlib.

    GLFW segfaults on a display it cannot open, so it is probed here first. Without libX11, GLFW's X11
    backend cannot run either, and the display counts as unusable.
    """
    library = ctypes.util.find_library("X11")
    if not name or library is None:
        return False
    xlib = ctypes.CDLL(library)
    xlib.XOpenDisplay.argtypes = [ctypes.c_char_p]
    xlib.XOpenDisplay.restype = ctypes.c_void_p
    xlib.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = xlib.XOpenDisplay(name.encode())
    if not handle:
        return False
    xlib.XCloseDisplay(handle)
    return True


@contextlib.contextmanager
def virtual_display() -> Iterator[str]:
    """Yields the X display to render on: ``$DISPLAY`` if it can be opened, else a new Xvfb server.

    Xvfb picks a free display number itself (``-displayfd``) and accepts local connections only.
    ``$DISPLAY`` is restored afterwards.
    """
    outer = os.environ.get("DISPLAY")
    if outer and display_usable(outer):
        yield outer
        return
    problem = f"$DISPLAY {outer!r} cannot be opened" if outer else "$DISPLAY is unset"
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        raise MorphcompError(
            f"no usable X display ({problem}) and Xvfb is not installed: run scripts/setup.sh "
            "(or apt-get install xvfb), or set DISPLAY to a working display"
        )
    read_fd, write_fd = os.pipe()
    server = subprocess.Popen(
        [xvfb, "-displayfd", str(write_fd), "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
        pass_fds=(write_fd,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write_fd)
    try:
        number = _read_display_number(read_fd, server)
        os.environ["DISPLAY"] = f":{number}"
        yield os.environ["DISPLAY"]
    finally:
        os.close(read_fd)
        if outer is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = outer
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def _read_display_number(read_fd: int, server: subprocess.Popen) -> str:
    """Reads the display number Xvfb writes once it accepts connections."""
    import select

    data = b""
    while not data.endswith(b"\n"):
        ready, _, _ = select.select([read_fd], [], [], _XVFB_START_TIMEOUT_S)
        chunk = os.read(read_fd, 64) if ready else b""
        if not chunk:
            raise MorphcompError(
                f"Xvfb did not start (exit status {server.poll()}): check that it runs, e.g. Xvfb :99"
            )
        data += chunk
    return data.decode().strip()


@dataclass(frozen=True)
class Rendered:
    """What :func:`render_gif` wrote: the file, its frame count, and the episode it shows."""

    path: Path
    frames: int
    steps: int
    total_return: float


def check_render_options(out_path: Path, *, every: int, fps: float, width: int, height: int) -> None:
    """Raises MorphcompError for options :func:`render_gif` cannot honour, before anything is loaded.

    The bounds: ``every >= 1``; ``fps`` in [:data:`MIN_FPS`, :data:`MAX_FPS`], since a GIF stores
    each frame's delay in whole centiseconds of at most 655.35 s; a size of
    :data:`MIN_SIZE`..:data:`MAX_SIZE` pixels a side, as OpenGL renders at most a few thousand a side.
    """
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise MorphcompError(f"--every needs a whole number of env steps >= 1, got {every!r}")
    if not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise MorphcompError(
            f"--fps needs a number from {MIN_FPS:g} to {MAX_FPS:g} (a GIF's range), got {fps!r}"
        )
    for name, pixels in (("width", width), ("height", height)):
        if not MIN_SIZE <= pixels <= MAX_SIZE:
            raise MorphcompError(f"--{name} needs {MIN_SIZE} to {MAX_SIZE} pixels, got {pixels!r}")
    try:
        is_dir = out_path.is_dir()
    except OSError as err:
        raise MorphcompError(f"--out {out_path}: cannot write there ({err.strerror})") from None
    if is_dir:
        raise MorphcompError(
            f"--out {out_path} is a folder: name the GIF file to write, e.g. {out_path}/robot.gif"
        )
    if out_path.suffix.lower() != ".gif":
        raise MorphcompError(
            f"--out {out_path}: render writes a GIF, so the file name must end in .gif, "
            f"e.g. {out_path.with_suffix('.gif').name}"
        )


def render_gif(
    run_dir: Path,
    out_path: Path,
    *,
    which: str = "best",
    every: int = 5,
    fps: float = 25.0,
    width: int = 600,
    height: int = 300,
) -> Rendered:
    """Renders one deterministic episode of a run's policy to a GIF, through EvoGym's renderer.

    The episode is the first evaluation episode (same reset seed), so its return is the first
    return of that policy's evaluation.

    Args:
        run_dir: a folder written by :func:`morphcomp.training.train`.
        out_path: the GIF to write (atomically).
        which: ``best`` or ``final`` policy.
        every: keep one frame every this many env steps (one step is 3 ms of simulated time).
        fps: frames per second of the GIF.
        width: image width in pixels.
        height: image height in pixels.
    """
    run_dir, out_path = Path(run_dir), Path(out_path)
    check_render_options(out_path, every=every, fps=fps, width=width, height=height)

    import imageio.v3 as iio
    import torch

    from morphcomp.evaluation.replay import load_policy, run_env
    from morphcomp.fileio import atomic_write_bytes
    from morphcomp.tasks import native_stdout_to_stderr
    from morphcomp.training.episodes import NonFiniteObservation, run_episode
    from morphcomp.training.run_folder import load_run

    run = load_run(run_dir)
    model = load_policy(run_dir, run, which)
    frames = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with virtual_display():
        env = run_env(run, render_mode="rgb_array")
        viewer = env.unwrapped.default_viewer
        viewer.set_target_rps(None)
        viewer.set_resolution((width, height))
        calls = 0

        def on_frame() -> None:
            nonlocal calls
            if calls % every == 0:
                # EvoGym prints its OpenGL banner on the first render; gymnasium warns that EvoGym
                # declares no render_fps, which a GIF sets itself.
                with native_stdout_to_stderr(), warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=".*render fps.*")
                    frames.append(env.render())
            calls += 1

        try:
            episode = run_episode(model, env, seed=run["eval_seed"], on_frame=on_frame)
        except NonFiniteObservation as err:
            raise MorphcompError(f"{run_dir}: rendering the {which} policy failed: {err}") from None
        finally:
            env.close()
            torch.set_num_threads(threads)
    data = iio.imwrite("<bytes>", frames, extension=".gif", duration=1000.0 / fps, loop=0)
    atomic_write_bytes(out_path, data)
    return Rendered(
        path=out_path, frames=len(frames), steps=episode.length, total_return=episode.total_return
    )
