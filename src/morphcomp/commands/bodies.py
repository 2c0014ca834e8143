"""``morphcomp bodies --out DIR ...``: build a MAP-Elites archive of diverse bodies over the four metrics."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

METRICS = ("heterogeneity", "connectivity", "symmetry", "actuator_distribution")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bodies",
        help="MAP-Elites archive of diverse bodies over the four metrics",
        description="Run MAP-Elites over heterogeneity, connectivity, symmetry and actuator distribution "
        "and write DIR/archive.json, DIR/bodies/<cell>.json, DIR/archive.png and DIR/gallery.png.",
    )
    parser.add_argument(
        "--out", required=True, metavar="DIR", help="output folder (new, empty, or an archive)"
    )
    parser.add_argument("--grid", default="5x5", metavar="HxW", help="body shape (default 5x5)")
    parser.add_argument("--levels", type=int, default=3, help="bins per metric (default 3: 81 cells)")
    parser.add_argument(
        "--bins",
        choices=("quantile", "range", "fixed"),
        default="quantile",
        help="edges from quantiles or the min-max range of random bodies, or fixed --edges (default quantile)",
    )
    parser.add_argument(
        "--edges",
        action="append",
        metavar="NAME=E1,E2|FILE",
        help="with --bins fixed: edges of one metric on its normalised scale, e.g. symmetry=0.6,0.7 "
        "(repeat for all four), or a JSON file with an 'edges' table such as an archive.json",
    )
    parser.add_argument(
        "--population", type=int, default=100, help="initial bodies and offspring per generation"
    )
    parser.add_argument("--generations", type=int, default=1000, help="generations (default 1000)")
    parser.add_argument(
        "--mutation-rate", type=float, default=0.1, help="probability a voxel is redrawn (default 0.1)"
    )
    parser.add_argument("--per-cell", type=int, default=1, help="distinct bodies kept per cell (default 1)")
    parser.add_argument(
        "--reference",
        type=int,
        default=10000,
        help="random bodies that set quantile/range edges (default 10000)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(run=run)


def parse_edges(specs: list[str]) -> dict[str, list[float]]:
    """Reads ``--edges`` values: ``NAME=E1,E2`` items, or one JSON file (with an ``edges`` table or bare).

    Raises:
        MorphcompError: naming the value that cannot be read.
    """
    from morphcomp.errors import MorphcompError

    example = "e.g. --edges symmetry=0.6,0.7 for each metric, or --edges archive.json"
    if len(specs) == 1 and "=" not in specs[0]:
        path = Path(specs[0])
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise MorphcompError(
                f"--edges {specs[0]!r}: no such file and not NAME=E1,E2 ({example})"
            ) from None
        except (OSError, ValueError) as err:  # ValueError: bad JSON or text
            raise MorphcompError(f"--edges {path}: not a readable JSON file ({err})") from None
        except RecursionError:
            raise MorphcompError(f"--edges {path}: not a readable JSON file (nested too deeply)") from None
        edges = data.get("edges", data) if isinstance(data, dict) else data
        if not isinstance(edges, dict):
            raise MorphcompError(f"--edges {path}: expected a JSON table of metric name -> list of edges")
        return edges
    edges: dict[str, list[float]] = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not values.strip():
            raise MorphcompError(f"--edges {spec!r}: expected NAME=E1,E2 ({example})")
        if name not in METRICS:
            raise MorphcompError(
                f"--edges {spec!r}: unknown metric {name!r}; the metrics are {', '.join(METRICS)}"
            )
        if name in edges:
            raise MorphcompError(f"--edges: {name} is given twice")
        try:
            edges[name] = [float(v) for v in values.split(",")]
        except ValueError:
            raise MorphcompError(
                f"--edges {spec!r}: edges must be numbers separated by commas ({example})"
            ) from None
    return edges


def check_out_folder(out: Path) -> None:
    """Refuses an output folder that cannot be written, before MAP-Elites runs for minutes.

    The archive is written into a temporary folder beside ``out`` and renamed into place, so the
    probe makes (and removes) one there, in the nearest folder that already exists.

    Raises:
        MorphcompError: naming the folder and the reason.
    """
    import tempfile

    from morphcomp.errors import MorphcompError

    try:
        if out.exists() and not out.is_dir():
            raise MorphcompError(f"--out {out} exists and is not a folder; choose another output folder")
        parent = out.absolute().parent
        while not parent.exists():
            parent = parent.parent
        tempfile.TemporaryDirectory(dir=parent, prefix=".morphcomp-probe-").cleanup()
    except OSError as err:
        raise MorphcompError(
            f"--out {out}: cannot write there ({err.strerror or err}); choose a folder you can write to"
        ) from None


def run(args: argparse.Namespace) -> int:
    from morphcomp.bodies.map_elites import MapElitesConfig, run_map_elites
    from morphcomp.errors import MorphcompError
    from morphcomp.plots.archive import draw_archive_figures

    config = MapElitesConfig.from_dict(
        {
            "grid": args.grid,
            "levels": args.levels,
            "bins": args.bins,
            "edges": parse_edges(args.edges) if args.edges else None,
            "population": args.population,
            "generations": args.generations,
            "mutation_rate": args.mutation_rate,
            "per_cell": args.per_cell,
            "reference": args.reference,
            "seed": args.seed,
        }
    )
    check_out_folder(Path(args.out))
    archive = run_map_elites(config, progress=not args.no_progress)
    try:
        out = archive.save(args.out, extras=draw_archive_figures)
    except OSError as err:
        # The folder was writable when the run started; the disk may have filled since.
        raise MorphcompError(
            f"--out {args.out}: writing the archive failed ({err.strerror or err})"
        ) from None
    print(
        f"coverage {archive.n_filled}/{config.n_cells} cells ({100 * archive.coverage:.1f}%), "
        f"{len(archive.elites)} bodies, {archive.n_offspring:,} offspring evaluated "
        f"(+{config.population} initial, {archive.n_failed:,} failed mutations) -> {out}"
    )
    return 0
