"""The static array sizes a batch of bodies is padded to, computed without JAX.

:class:`Padding` is what :mod:`morphcomp.sim.batched` pads every body of a batch to. A study
computes it for each batch of the fast backend from the bodies alone (NumPy), so that a batch
retrained after an interruption runs the same arithmetic, and its driver never imports JAX.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from morphcomp import limits
from morphcomp.errors import MorphcompError
from morphcomp.sim.model import World
from morphcomp.sim.reference import rigid_waves
from morphcomp.sim.tasks import task_world


class Padding(NamedTuple):
    """Static array sizes shared by every body of a batch."""

    points: int
    edges: int
    actuators: int
    voxels: int
    waves: int
    wave_width: int


def checked_padding(sizes: Mapping[str, Any]) -> Padding:
    """A padding from a mapping read from a file (run.json's ``sim_padding``, a study's batch).

    Raises:
        MorphcompError: a field is missing, not a whole number, negative or over
            :data:`morphcomp.limits.PADDING`; one line.
    """
    fields = ", ".join(Padding._fields)
    try:
        values = {name: sizes[name] for name in Padding._fields}
    except (KeyError, TypeError):
        raise MorphcompError(f"sim_padding is not a padding: it needs {fields}") from None
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise MorphcompError(f"sim_padding {name} must be a non-negative integer, got {str(value)[:40]}")
        limits.PADDING.check(value, f"sim_padding {name}")
    return Padding(**values)


def padding_for(worlds: list[World]) -> Padding:
    """The smallest padding that fits every world's robot."""
    waves = [rigid_waves(w) for w in worlds]
    return Padding(
        points=max(w.robot.n_points for w in worlds),
        edges=max(w.robot.edge_a.shape[0] for w in worlds),
        actuators=max(max(w.robot.actuator_voxels.size for w in worlds), 1),
        voxels=max(w.robot.grid.size for w in worlds),
        waves=max(max(len(ws) for ws in waves), 1),
        wave_width=max(max((x.size for x in ws), default=1) for ws in waves),
    )


def grids_padding(task: str, grids: list[np.ndarray]) -> Padding:
    """The smallest padding that fits every body of ``grids`` placed in ``task``'s world."""
    return padding_for([task_world(task, np.asarray(g)) for g in grids])
