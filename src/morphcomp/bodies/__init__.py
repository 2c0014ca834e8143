"""Bodies: voxel grids (``body``), the four morphology metrics (``metrics``) and the MAP-Elites
archive over them (``map_elites``).

It may import only the foundation (errors, limits, fileio); every later stage may import it
(tests/test_imports.py).
"""
