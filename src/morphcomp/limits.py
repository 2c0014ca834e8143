"""Every size morphcomp accepts from a user, a spec or a file, bounded in one place.

A size beyond its limit is refused in one line, before anything is allocated, naming the limit and
how to raise it. The limits are chosen from what a 2-core, 24 GiB machine and EvoGym can do
(docs/studies.md, "Limits"): each is far beyond what a study needs and below what would exhaust the
machine's memory or never finish. Each can be raised for one process by setting the environment
variable ``MORPHCOMP_LIMIT_<NAME>`` (for example ``MORPHCOMP_LIMIT_ENVS=8192``) to a positive integer.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from morphcomp.errors import MorphcompError


@dataclass(frozen=True)
class Limit:
    """One bound.

    Args:
        name: the suffix of its environment variable, e.g. ``ENVS``.
        default: the bound when the variable is not set.
        what: what it bounds, for the message.
    """

    name: str
    default: int
    what: str

    @property
    def variable(self) -> str:
        return f"MORPHCOMP_LIMIT_{self.name}"

    @property
    def value(self) -> int:
        """The bound in force: the environment variable's value where it is a positive integer."""
        text = os.environ.get(self.variable)
        if text is None:
            return self.default
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise MorphcompError(f"{self.variable} must be a positive integer, got {text[:40]!r}")
        return value

    def check(
        self, value: int | float, label: str | None = None, *, error: type[MorphcompError] = MorphcompError
    ) -> None:
        """Raises a one-line ``error`` if ``value`` is over the bound.

        Args:
            value: the size asked for (a float such as ``1e9`` from TOML is compared as it is).
            label: what the value is called where the user wrote it; default :attr:`what`.
            error: the exception to raise (a MorphcompError subclass, such as InvalidBodyError).
        """
        bound = self.value
        if value > bound:
            raise error(
                f"{label or self.what} is {shown_count(value)}, over the limit of {bound:,} {self.what}; "
                f"use a smaller value, or raise the limit with {self.variable}=N"
            )


def shown_count(value: int | float) -> str:
    """A size for a message: digits up to 1e15, then ``1e+99`` (never a 400-digit number); a
    number beyond floats by its count of digits."""
    try:
        return f"{value:,}" if abs(value) < 10**15 else f"{value:.3g}"
    except OverflowError:
        return f"a {len(str(abs(int(value))))}-digit number"


ENVS = Limit("ENVS", 4096, "parallel environments per run")
"""``n_envs``: a fast batch holds lanes × envs simulators at once."""
BATCH_ENVS = Limit("BATCH_ENVS", 65_536, "environments in one batch (lanes × envs)")
ROLLOUT = Limit("ROLLOUT", 1 << 20, "env steps per run's rollout (n_envs × n_steps)")
"""The rollout buffer holds this many observations, actions and values: 1M steps of a 100-wide
observation is 0.4 GB in float32."""
BATCH_ROLLOUT = Limit("BATCH_ROLLOUT", 1 << 22, "env steps per batch's rollout (lanes × n_envs × n_steps)")
EPOCHS = Limit("EPOCHS", 10_000, "gradient epochs or steps per update")
REPLAY = Limit("REPLAY", 10_000_000, "transitions in a replay buffer")
EPISODES = Limit("EPISODES", 10_000, "evaluation episodes")
GENERATIONS = Limit("GENERATIONS", 10_000_000, "MAP-Elites generations")
POPULATION = Limit("POPULATION", 1_000_000, "bodies per MAP-Elites generation")
PER_CELL = Limit("PER_CELL", 10_000, "bodies per MAP-Elites cell")
REFERENCE = Limit("REFERENCE", 10_000_000, "reference bodies for the bin edges")
LEVELS = Limit("LEVELS", 64, "levels per metric")
SEEDS = Limit("SEEDS", 10_000, "seeds")
RUNS = Limit("RUNS", 1_000_000, "runs in one study")
BODY_SIDE = Limit("BODY_SIDE", 64, "voxels along a body's side")
"""EvoGym's task worlds are a few dozen voxels high; its own examples use 5×5 bodies."""
ARRAY_ELEMENTS = Limit("ARRAY_ELEMENTS", 1 << 26, "elements in one array of a file")
"""64M elements, 512 MiB of float64: far more than any policy, checkpoint or body morphcomp writes
(a 2×256 policy has 80k weights; a paper-scale batch checkpoint a few MB)."""
FILE_BYTES = Limit("FILE_BYTES", 1 << 29, "uncompressed bytes in one archive")
"""Every entry of an ``.npz`` or ``.zip`` added up, nested archives included."""
PADDING = Limit("PADDING", 100_000, "points of simulator padding")
