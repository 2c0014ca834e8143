"""The package's layers import one way, as docs/architecture.md states them.

- No module imports, at module level, a module that imports it back (directly or through others).
- No module imports, at module level or inside a function, a module of a later stage: the stages
  are :data:`LAYERS`, in the order data flows through them. Imports inside functions are how heavy
  packages are deferred, so they count here as much as any.
- A command module imports only the standard library and the foundation at module level, so that
  ``morphcomp --help`` stays fast and a bad argument is refused before torch, JAX or EvoGym load.

``TYPE_CHECKING`` blocks are not imports at run time. An import names the module it depends on
(``from a.b import c`` depends on ``a.b.c``, a module, or on ``a.b``)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import morphcomp

PACKAGE = Path(morphcomp.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    return isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


# The stages, in the order data flows through them (docs/architecture.md); a module belongs to the
# longest prefix that names it. plots is one package whose modules draw at the level of what they
# draw: its __init__ (colours, save_figure) is foundation, the archive's figures are a body stage's,
# the analyses' figures are the report's.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "foundation",
        ("morphcomp.errors", "morphcomp.limits", "morphcomp.fileio", "morphcomp.children", "morphcomp.plots"),
    ),
    ("bodies", ("morphcomp.bodies", "morphcomp.plots.archive")),
    ("tasks", ("morphcomp.tasks", "morphcomp.sim")),
    ("training", ("morphcomp.training",)),
    ("evaluation", ("morphcomp.evaluation",)),
    ("studies", ("morphcomp.studies",)),
    ("codesign", ("morphcomp.codesign",)),
    ("dataset", ("morphcomp.dataset",)),
    ("analysis", ("morphcomp.analysis",)),
    (
        "report",
        (
            "morphcomp.report",
            "morphcomp.plots.analysis",
            "morphcomp.plots.budget",
            "morphcomp.plots.sweep",
            "morphcomp.plots.codesign",
        ),
    ),
    ("commands", ("morphcomp.commands", "morphcomp.cli", "morphcomp.__main__")),
)
# The package's own __init__ is its public face (Body, the metrics, __version__): above every
# stage as an importer, and importable from anywhere for __version__.
FACADE = "morphcomp"


def layer_of(module: str) -> int:
    """The index in :data:`LAYERS` of the stage ``module`` belongs to."""
    best, index = "", -1
    for position, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > len(best):
                best, index = prefix, position
    assert index >= 0, f"{module} is in no layer of LAYERS: add it"
    return index


def _imports(path: Path, modules: set[str], *, lazy: bool = False) -> set[str]:
    """The package modules ``path`` imports at module level, or anywhere with ``lazy`` (a package
    counts as its __init__)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    pending = list(tree.body)
    while pending:
        node = pending.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            continue
        if isinstance(node, ast.If):
            pending += node.body + node.orelse
        elif isinstance(node, ast.Try):
            pending += node.body + node.orelse + node.finalbody + [h for h in node.handlers]
        elif lazy and not isinstance(node, (ast.Import, ast.ImportFrom)):
            pending += list(ast.iter_child_nodes(node))
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # "from a.b import c" depends on the module a.b.c where there is one, else on a.b.
            for alias in node.names:
                submodule = f"{node.module}.{alias.name}"
                found.add(submodule if submodule in modules else node.module)
    # The packages on the way (a, a.b for a.b.c) run first, but a module depends on what it names.
    return found & modules


def _graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {_module_name(p) for p in paths}
    return {_module_name(p): _imports(p, modules) - {_module_name(p)} for p in paths}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = 1
        stack.append(module)
        for target in sorted(graph[module]):
            if state.get(target) == 1:
                return [*stack[stack.index(target) :], target]
            if target not in state and (found := visit(target)):
                return found
        state[module] = 2
        stack.pop()
        return None

    for module in sorted(graph):
        if module not in state and (found := visit(module)):
            return found
    return None


def test_no_module_level_import_circle_in_the_package() -> None:
    graph = _graph()
    assert "morphcomp.training.run_folder" in graph and "morphcomp.bodies.map_elites" in graph
    cycle = _cycle(graph)
    assert cycle is None, " -> ".join(cycle or [])


def test_the_cycle_finder_finds_a_circle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_module_imports_a_later_stage_even_inside_a_function() -> None:
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {_module_name(p) for p in paths}
    upward = [
        f"{_module_name(p)} ({LAYERS[layer_of(_module_name(p))][0]}) imports {target} ({LAYERS[layer_of(target)][0]})"
        for p in paths
        if _module_name(p) != FACADE
        for target in sorted(_imports(p, modules, lazy=True) - {FACADE})
        if layer_of(target) > layer_of(_module_name(p))
    ]
    assert not upward, "\n".join(upward)


# What a command may not load to build its parser: the frameworks a run, an analysis or a report
# needs, each of them seconds to import. A command imports them inside its run(args).
HEAVY_PACKAGES = (
    "torch", "jax", "evogym", "stable_baselines3", "numba", "matplotlib", "pandas", "statsmodels", "ray",
)  # fmt: skip


def test_building_every_commands_parser_loads_no_framework() -> None:
    # A fresh interpreter: this test process has imported everything already.
    probe = (
        "import sys\n"
        "from morphcomp import cli\n"
        "cli.build_parser()\n"
        f"print(','.join(name for name in {HEAVY_PACKAGES!r} if name in sys.modules))\n"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=PACKAGE.parent
    ).stdout.strip()
    assert loaded == "", f"building the CLI parser imported {loaded}"


def test_the_layer_check_sees_an_import_inside_a_function(tmp_path) -> None:
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from morphcomp.report import writer\n")
    assert _imports(module, {"morphcomp.report.writer"}, lazy=True) == {"morphcomp.report.writer"}
    assert _imports(module, {"morphcomp.report.writer"}) == set()
    assert (
        layer_of("morphcomp.report.writer")
        > layer_of("morphcomp.analysis.budget")
        > layer_of("morphcomp.bodies")
    )


MAX_MODULE_LINES = 600


def test_no_module_is_over_600_lines() -> None:
    long = {
        str(path.relative_to(PACKAGE)): n
        for path in sorted(PACKAGE.rglob("*.py"))
        if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert long == {}, f"split these modules by what they do: {long}"


# Where a backend's name may be written as a literal: its own module (the registry entry's name),
# and the demo command, whose --backend choices are the two bundled demo specs.
NAMES_BACKENDS = {"training/fast.py", "training/sb3.py"}


def test_only_the_registry_names_a_backend() -> None:
    """Everything else asks ``training.backends`` (a string constant equal to a backend's name
    would be a branch on it); docstrings and messages, which are longer strings, may mention one.
    The default backend is left out: "evogym" is also the library's package name."""
    from morphcomp.training.backends import BACKENDS, EVOGYM

    named = {
        f"{path.relative_to(PACKAGE)}:{node.lineno}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if str(path.relative_to(PACKAGE)) not in NAMES_BACKENDS
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Constant) and node.value in set(BACKENDS) - {EVOGYM}
    }
    assert named == set(), f"use training.backends (get_backend, a TrainingBackend field): {sorted(named)}"


def test_the_architecture_figure_names_every_module() -> None:
    """docs/architecture.md's figure of the layers is the package's module map: a module it does
    not name is one a reader of the docs cannot place."""
    import re

    doc = (PACKAGE.parents[1] / "docs" / "architecture.md").read_text()
    figure = doc.split("## The layers", 1)[1].split("```", 2)[1]
    named = set(re.findall(r"[A-Za-z_][A-Za-z_0-9]*", figure))
    unnamed = sorted(
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*.py")
        if path.name != "__init__.py" and path.stem not in named
    )
    assert unnamed == [], f"add these modules to docs/architecture.md's figure: {unnamed}"


MAX_FUNCTION_LINES = 100


def test_no_function_is_over_100_lines() -> None:
    long = {
        f"{path.relative_to(PACKAGE)}:{node.name}": n
        for path in sorted(PACKAGE.rglob("*.py"))
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and (n := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES
    }
    assert long == {}, f"split these functions by what they do: {long}"
