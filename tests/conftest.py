"""Shared fixtures and hypothesis strategies."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st

# One persistent XLA cache for the whole suite, set before anything imports JAX and inherited by
# every xdist worker and every study's child process: the same batched trainer is compiled for the
# same shapes in dozens of processes, and a compile costs seconds (a fast study's kill-and-resume
# test: 135 s without the cache, 102 s with it cold). A size bound turns on JAX's file lock, so
# that processes writing the same entry at once do not read each other's half-written file.
_JAX_CACHE = Path(__file__).resolve().parent.parent / ".cache" / "jax-tests"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_JAX_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 * 2**30))

settings.register_profile("ci", max_examples=200, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=100, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


def _grow_connected(rng: np.random.Generator, height: int, width: int, size: int) -> np.ndarray:
    """A random 4-connected set of ``size`` cells, grown cell by cell from a random start."""
    mask = np.zeros((height, width), dtype=bool)
    mask[rng.integers(height), rng.integers(width)] = True
    while mask.sum() < size:
        frontier = np.zeros_like(mask)
        frontier[1:, :] |= mask[:-1, :]
        frontier[:-1, :] |= mask[1:, :]
        frontier[:, 1:] |= mask[:, :-1]
        frontier[:, :-1] |= mask[:, 1:]
        cells = np.argwhere(frontier & ~mask)
        r, c = cells[rng.integers(len(cells))]
        mask[r, c] = True
    return mask


@st.composite
def valid_grids(draw: st.DrawFn, max_side: int = 6, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Valid bodies up to ``max_side`` (or of ``shape``): connected, with at least one actuator."""
    height, width = shape or (draw(st.integers(1, max_side)), draw(st.integers(1, max_side)))
    size = draw(st.integers(1, height * width))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    mask = _grow_connected(rng, height, width, size)
    grid = np.where(mask, rng.integers(1, 5, size=(height, width)), 0)
    cells = np.argwhere(mask)
    r, c = cells[rng.integers(len(cells))]
    grid[r, c] = draw(st.sampled_from([3, 4]))
    return grid


def tiny_spec(*, name: str = "tiny", controllers: str = "[[8]]", workers: int = 1, extra: str = "") -> str:
    """The smallest real study: one body folder's bodies on Walker-v0, an 8-unit controller, 256 steps
    of the sane preset, one worker; ``extra`` is appended after the executor's ``workers`` (an
    executor setting, or an ``[outcomes]`` table)."""
    return f"""
name = "{name}"
tasks = ["Walker-v0"]
controllers = {controllers}
preset = "sane"
timesteps = 256
seeds = [0]

[bodies]
source = "folder"
path = "bodies"

[overrides]
eval_interval = 256

[executor]
workers = {workers}
{extra}"""


TINY_STUDY_SPEC = tiny_spec()


@pytest.fixture(scope="session")
def tiny_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-run study on real EvoGym (Walker-v0, 8 hidden units, 256 steps), made by the CLI; copy
    it before changing it."""
    from morphcomp.bodies.body import Body
    from tests.cli_helpers import morphcomp

    root = tmp_path_factory.mktemp("tiny-study")
    (root / "bodies").mkdir()
    Body.from_text("333/303").save(root / "bodies" / "a.json")
    (root / "spec.toml").write_text(TINY_STUDY_SPEC)
    result = morphcomp("study", "run", str(root / "spec.toml"), "--out", str(root / "study"), "--no-progress")
    assert result.returncode == 0, result.stderr
    return root / "study"


@pytest.fixture(scope="session")
def tiny_run(tiny_study: Path) -> Path:
    """The one run folder of :func:`tiny_study`."""
    (run,) = (tiny_study / "runs").iterdir()
    return run
