"""Analysis: the dataset of a study's runs and the statistics on it.

It owns the validated dataset every analysis reads (``dataset``: :class:`Dataset`,
``load_dataset``), the paper's regression, sensitivity and Pareto front (``regression``), the
analyses beyond the paper's (``budget``: budget sensitivity and the noise ceiling;
``comparisons``: the interaction model, designs, paired runs, transfer, a sweep's means) and the
text tables ``morphcomp analyze`` prints (``tables``).

It may import the foundation, ``bodies``, ``tasks``, ``training`` (presets' names) and
``studies.store`` (to read a study); never ``report``, ``plots`` or ``commands``: no analysis
draws (tests/test_imports.py).
"""
