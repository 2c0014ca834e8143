"""Report: a study's report.html and report.md.

``writer`` (:func:`write_report`) builds the folder atomically from ``inputs`` (what a report is
made from), with ``sections`` (one function per section) written on a ``page`` (Markdown and HTML
at once), and the best run's GIF from a child process (``gif``).

It may import every stage below it (bodies, tasks, sim, training, evaluation, studies, analysis)
and ``plots``; only ``commands`` may import it (tests/test_imports.py).
"""
