"""Analysis: the statistics on a study's dataset (:mod:`morphcomp.dataset`).

It owns the OLS fit every regression is (``ols``: :func:`fit_ols`, refused with reasons,
clustered by body where bodies repeat), the paper's regression, sensitivity and Pareto front (``regression``), the
analyses beyond the paper's (``budget``: budget sensitivity and the noise ceiling;
``comparisons``: the interaction model, designs, paired runs, transfer, a sweep's means) and the
text tables ``morphcomp analyze`` prints (``tables``).

It may import the foundation, ``bodies``, ``tasks``, ``training`` (presets' names), ``studies``
and ``dataset``; never ``report``, ``plots`` or ``commands``: no analysis
draws (tests/test_imports.py).
"""
