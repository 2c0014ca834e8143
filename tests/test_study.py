"""Study specs: validation errors name the field; planning expands the grid; the hash ignores the executor."""

from __future__ import annotations

import textwrap

import pytest

from morphcomp.bodies.body import Body
from morphcomp.studies.driver import spread_subset
from morphcomp.studies.spec import SpecError, StudySpec, plan_runs

VALID = """
name = "t"
tasks = ["Walker-v0", "BidirectionalWalker-v0"]
controllers = [[16, 16], [8]]
algo = "ppo"
preset = "sane"
timesteps = 512
seeds = [0, 1]

[bodies]
source = "folder"
path = "bodies"

[executor]
kind = "local"
workers = 2
"""


@pytest.fixture
def spec_dir(tmp_path):
    (tmp_path / "bodies").mkdir()
    Body.from_text("333/303").save(tmp_path / "bodies" / "a.json")
    Body.from_text("34").save(tmp_path / "bodies" / "b.json")
    return tmp_path


def _write(spec_dir, text: str):
    path = spec_dir / "spec.toml"
    path.write_text(textwrap.dedent(text))
    return path


def test_a_valid_spec_loads(spec_dir) -> None:
    spec = StudySpec.load(_write(spec_dir, VALID))
    assert spec.tasks == ("Walker-v0", "BidirectionalWalker-v0")
    assert spec.controllers == ((16, 16), (8,))
    assert spec.seeds == (0, 1)
    assert spec.executor.workers == 2
    assert spec.bodies.path == (spec_dir / "bodies").resolve()


BAD_FIELDS = {
    "unknown top-level field": (
        ("seeds = [0, 1]", "seeds = [0, 1]\nepochs = 3"),
        "unknown field(s) ['epochs']",
    ),
    "no name": (('name = "t"', ""), 'field "name"'),
    "tasks not a list": (
        ('tasks = ["Walker-v0", "BidirectionalWalker-v0"]', 'tasks = "Walker-v0"'),
        'field "tasks"',
    ),
    "unknown task": (
        ('tasks = ["Walker-v0", "BidirectionalWalker-v0"]', 'tasks = ["Walkr-v0"]'),
        "Walker-v0",
    ),
    "controllers empty": (("controllers = [[16, 16], [8]]", "controllers = []"), 'field "controllers"'),
    "controller size zero": (
        ("controllers = [[16, 16], [8]]", "controllers = [[16, 0]]"),
        'field "controllers"',
    ),
    "duplicate controller": (("controllers = [[16, 16], [8]]", "controllers = [[8], [8]]"), "twice"),
    "negative seed": (("seeds = [0, 1]", "seeds = [-1]"), 'field "seeds"'),
    "timesteps not int": (("timesteps = 512", 'timesteps = "many"'), 'field "timesteps"'),
    "bad body source": (('source = "folder"', 'source = "random"'), 'field "bodies.source"'),
    "missing folder": (('path = "bodies"', 'path = "nowhere"'), 'field "bodies.path"'),
    "bad executor": (('kind = "local"', 'kind = "slurm"'), 'field "executor.kind"'),
    "zero workers": (("workers = 2", "workers = 0"), 'field "executor.workers"'),
    "unknown executor field": (
        ("workers = 2", "cpus = 2"),
        """section "executor": unknown field(s) ['cpus']""",
    ),
    "zero max_bodies": (('path = "bodies"', 'path = "bodies"\nmax_bodies = 0'), 'field "bodies.max_bodies"'),
    "unknown preset": (('preset = "sane"', 'preset = "fast"'), "fast"),
    "unknown algo": (('algo = "ppo"', 'algo = "dqn"'), "dqn"),
}


@pytest.mark.parametrize("case", BAD_FIELDS)
def test_invalid_specs_name_the_field(spec_dir, case: str) -> None:
    (old, new), needle = BAD_FIELDS[case]
    assert old in VALID
    with pytest.raises(SpecError) as info:
        StudySpec.load(_write(spec_dir, VALID.replace(old, new, 1)))
    message = str(info.value)
    assert needle in message
    assert message.startswith(str(spec_dir / "spec.toml"))
    assert "\n" not in message


def test_bad_toml_and_missing_files_are_one_line(spec_dir) -> None:
    with pytest.raises(SpecError, match="not valid TOML"):
        StudySpec.load(_write(spec_dir, "name = "))
    with pytest.raises(SpecError, match="no such spec file"):
        StudySpec.load(spec_dir / "missing.toml")


def test_map_elites_settings_are_validated(spec_dir) -> None:
    text = VALID.replace(
        'source = "folder"\npath = "bodies"', 'source = "map_elites"\n[bodies.map_elites]\nlevels = 0'
    )
    with pytest.raises(SpecError, match=r'section "bodies\.map_elites"'):
        StudySpec.load(_write(spec_dir, text))


def test_the_executor_is_not_part_of_the_identity(spec_dir) -> None:
    base = StudySpec.load(_write(spec_dir, VALID))
    other_executor = StudySpec.load(_write(spec_dir, VALID.replace("workers = 2", "workers = 1")))
    reformatted = StudySpec.load(_write(spec_dir, VALID.replace("seeds = [0, 1]", "seeds = [ 0,1 ]  # two")))
    more_steps = StudySpec.load(_write(spec_dir, VALID.replace("timesteps = 512", "timesteps = 1024")))
    assert base.spec_hash == other_executor.spec_hash == reformatted.spec_hash
    assert base.spec_hash != more_steps.spec_hash


def test_plan_expands_the_whole_grid(spec_dir) -> None:
    spec = StudySpec.load(_write(spec_dir, VALID))
    bodies = [Body.from_text("333/303"), Body.from_text("34")]
    runs = plan_runs(spec, bodies)
    assert len(runs) == 2 * 2 * 2 * 2  # bodies x tasks x controllers x seeds
    assert len({r.run_key for r in runs}) == len(runs)
    key = f"{Body.from_text('34').key}-Walker-v0-ppo-16x16-s1"
    assert key in {r.run_key for r in runs}


@pytest.mark.parametrize(("n", "limit", "expected"), [(10, None, list(range(10))), (10, 3, [0, 4, 9]),
                                                      (81, 6, [0, 16, 32, 48, 64, 80]), (5, 1, [2]), (3, 7, [0, 1, 2])])  # fmt: skip
def test_spread_subset_is_evenly_spaced(n: int, limit: int | None, expected: list[int]) -> None:
    bodies = list(range(n))
    assert spread_subset(bodies, limit) == expected  # type: ignore[arg-type]


def test_both_executors_satisfy_the_executor_protocol() -> None:
    import inspect

    from morphcomp.studies.executors import Executor, LocalExecutor, RayExecutor

    wanted = inspect.signature(Executor.run)
    for executor in (LocalExecutor, RayExecutor):
        assert inspect.signature(executor.run) == wanted, executor
