"""The dataset: one row per done run, the stage between a study's store and its analyses.

It owns the store's rows as records, columns and exported files (``rows``: :func:`study_frame`,
``morphcomp study export``) and the validated :class:`Dataset` that every analysis and the report
read, from a study directory, a CSV or a Parquet file (``validated``: :func:`load_dataset`).

It may import the foundation, ``bodies``, ``training`` and ``studies`` (its store); never
``analysis``, ``report`` or ``commands`` (tests/test_imports.py).
"""
