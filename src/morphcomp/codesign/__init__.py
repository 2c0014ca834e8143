"""Co-design: quality-diversity search over body and controller size with trained fitness, which maps
the trade-off plane of morphological against control complexity (docs/codesign.md).

It owns the co-design spec (``spec``: :class:`CodesignSpec`), the search (``search``: descriptors,
the scoring archive on pyribs, MAP-Elites, EvoGym's GA and random search) and the driver that
trains each generation as batches in a study store and resumes (``driver``: ``run_codesign``).

It may import the foundation, ``bodies``, ``tasks``, ``sim``, ``training``, ``evaluation`` and
``studies``; never ``analysis``, ``report`` or ``commands`` (tests/test_imports.py).
"""
