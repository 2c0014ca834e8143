"""Evaluation: what a trained run's saved policy does, read back from its run folder.

It owns replaying a run's policy (``replay``: :func:`evaluate_run`, ``load_policy``, with no
unpickling), drawing it as a GIF (``render``), and the outcomes of a run folder: energy,
robustness and the transfer to EvoGym (``outcomes``, docs/outcomes.md), built on the pure
formulas (``measures``) and the episode players of both simulators (``players``).

It may import the foundation, ``bodies``, ``tasks``, ``sim``, ``training`` and ``plots``; never
``studies``, ``analysis``, ``report`` or ``commands`` (tests/test_imports.py).
"""

from morphcomp.evaluation.replay import evaluate_run

__all__ = ["evaluate_run"]
