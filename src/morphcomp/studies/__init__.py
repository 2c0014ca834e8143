"""Studies: a study spec and its runs, from the TOML file to the SQLite store.

It owns the spec and its plan (``spec``: :class:`StudySpec`, ``plan_runs``, ``RunPlan``), the
store (``store``: :class:`StudyStore`, one SQLite file per study, with its tables in ``schema``),
the worker that trains a batch or measures a run's outcomes (``workers``), the executors that schedule them (``executors``), the
outcome stage (``outcome_stage``) and the driver that ties them together and resumes
(``driver``: ``open_study``, ``run_study``, ``study_status``); the store's rows as a dataset
are the next stage's (:mod:`morphcomp.dataset`).

It may import the foundation, ``bodies``, ``tasks``, ``sim``, ``training``, ``evaluation`` and
``plots`` (drawing only); never ``analysis``, ``report`` or ``commands`` (tests/test_imports.py).
"""
