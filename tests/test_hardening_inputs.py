"""Hostile and absurd input gets one line naming the problem, never a traceback.

Each ``test_row_*`` reproduces one row of the input-hardening review through the real CLI where the
row is about the CLI; the property tests feed random bytes, text and JSON/TOML-like structures to
the body and study-spec parsers, which must succeed or raise a one-line MorphcompError.
"""

from __future__ import annotations

import io
import json
import math
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from morphcomp.bodies.body import Body
from morphcomp.dataset.validated import load_dataset
from morphcomp.errors import MorphcompError
from morphcomp.evaluation.render import check_render_options
from morphcomp.studies.spec import TOP_LEVEL_KEYS, StudySpec
from morphcomp.training.presets import MAX_TIMESTEPS, resolve_config
from morphcomp.training.spec import MAX_LAYER_SIZE, validate_hidden
from tests.cli_helpers import assert_one_line_error, morphcomp

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _assert_one_line(err: MorphcompError) -> None:
    message = str(err)
    assert message.strip(), "an empty error message"
    assert len(message.splitlines()) == 1, message


def _succeeds_or_one_line(call, *args: Any, **kwargs: Any) -> None:
    """Runs ``call``: success, or a one-line MorphcompError; any other exception fails the test."""
    try:
        call(*args, **kwargs)
    except MorphcompError as err:
        _assert_one_line(err)


def _train_args(tmp_path: Path, *extra: str) -> list[str]:
    return ["train", "--task", "Walker-v0", "--body", "33", "--out", str(tmp_path / "run"), *extra]


def _dataset(n: int = 20) -> pd.DataFrame:
    rng = np.random.default_rng(n)
    return pd.DataFrame(
        {
            "task": "Walker-v0",
            "composite": rng.uniform(0, 1, n),
            "flops": rng.choice([10_000, 40_000, 150_000], n),
            "fitness": rng.normal(size=n),
        }
    )


# --- the rows ---------------------------------------------------------------------------------


def test_row_7_8_18_validate_reads_long_text_and_refuses_bad_files_one_line_each(tmp_path) -> None:
    (tmp_path / "deep.json").write_text("[" * 100_000)
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "huge.json").write_text(json.dumps([[3, 3e300]]))
    bad = {
        "5" * 60: "invalid material codes [5]",
        "3" * 5000: "over the limit of 64 voxels",  # a long text, not a file name (ENAMETOOLONG)
        "x" * 5000: "cannot open body file (File name too long)",
        str(tmp_path / "deep.json"): "nested too deeply",
        str(tmp_path / "empty.npz"): "not a readable .npz file",
        "": "body is empty",
        str(tmp_path / "huge.json"): "invalid material codes [3e+300]",
    }
    result = morphcomp("validate", "3" * 64, *bad)
    assert result.returncode == 2
    assert result.stdout.startswith("ok  333") and len(result.stdout.splitlines()) == 1
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == len(bad), result.stderr
    for line, needle in zip(lines, bad.values(), strict=True):
        assert line.startswith("morphcomp validate: error: ") and needle in line, line
        assert len(line) < 400, line  # a 5,000-character input is quoted cut short


def test_row_7_metrics_of_a_long_body_text_is_one_line() -> None:
    assert_one_line_error(
        morphcomp("metrics", "3" * 30 + "0" + "3" * 30), "body is disconnected: 2 components"
    )
    assert_one_line_error(morphcomp("metrics", "3" * 2500 + "0" + "3" * 2500), "a 1x5001 body's longest side")
    assert Body.parse("3" * 64).shape == (1, 64)
    with pytest.raises(MorphcompError, match="File name too long"):
        Body.parse("33/" * 2000 + ".json")


def test_row_8_npz_files_that_are_no_archives_are_one_line(tmp_path) -> None:
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "notzip.npz").write_bytes(b"PK\x03\x04garbage")
    np.save(tmp_path / "single.npy", np.array([[3, 3]]))
    (tmp_path / "single.npy").rename(tmp_path / "single.npz")
    np.savez(tmp_path / "objects.npz", structure=np.array([[3, None]], dtype=object))
    np.savez(tmp_path / "dates.npz", structure=np.array([[1, 2]], dtype="m8[s]"))
    for name, needle in {
        "empty.npz": "File is not a zip file",
        "notzip.npz": "File is not a zip file",
        "single.npz": "not an .npz archive",
        "objects.npz": "an object array, which could run code when read; it is not loaded",
        "dates.npz": "codes must be numbers",
    }.items():
        with pytest.raises(MorphcompError) as err:
            Body.load(tmp_path / name)
        assert str(err.value).startswith(str(tmp_path / name)) and needle in str(err.value)
        _assert_one_line(err.value)


def test_row_9_a_non_finite_setting_is_refused_before_training(tmp_path) -> None:
    result = morphcomp(*_train_args(tmp_path, "--timesteps", "128", "--set", "learning_rate=inf"))
    assert_one_line_error(result, "--set learning_rate needs a finite number, got inf")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("algo", "key", "value", "needle"),
    [
        ("ppo", "learning_rate", "inf", "needs a finite number, got inf"),
        ("ppo", "learning_rate", "-inf", "needs a finite number, got -inf"),
        ("ppo", "learning_rate", "nan", "needs a finite number, got nan"),
        ("ppo", "learning_rate", "-0.001", "learning_rate must be > 0"),
        ("ppo", "gamma", "1.5", "gamma must be in [0, 1]"),
        ("ppo", "clip_range", "0", "clip_range must be > 0"),
        ("ppo", "target_kl", "nan", "target_kl needs a finite number"),
        ("ppo", "n_epochs", "0", "n_epochs must be at least 1"),
        ("ppo", "action_noise_std", "inf", "action_noise_std must be >= 0"),
        ("sac", "tau", "0", "tau must be in (0, 1]"),
        ("sac", "ent_coef", "-1", "ent_coef must be >= 0"),
        ("sac", "learning_starts", "-5", "learning_starts must be >= 0"),
        ("td3", "target_policy_noise", "inf", "needs a finite number"),
        ("td3", "gradient_steps", "-2", "gradient_steps must be at least -1"),
    ],
)
def test_row_9_every_numeric_hyperparameter_is_checked_up_front(algo, key, value, needle) -> None:
    with pytest.raises(MorphcompError) as err:
        resolve_config(algo, "paper", overrides={key: value})
    assert needle in str(err.value)


def test_row_9_valid_settings_still_pass() -> None:
    config = resolve_config("sac", "sane", overrides={"ent_coef": "auto", "gradient_steps": "-1", "tau": "1"})
    assert config.hyperparameters["ent_coef"] == "auto" and config.hyperparameters["gradient_steps"] == -1
    assert (
        resolve_config("ppo", "paper", overrides={"gamma": "1", "ent_coef": "0"}).hyperparameters["gamma"]
        == 1.0
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--width", "100000"], "--width needs 16 to 4096 pixels, got 100000"),
        (["--fps", "nan"], "--fps needs a number from 0.01 to 100"),
        (["--out", "x.png"], "the file name must end in .gif, e.g. x.gif"),
    ],
)
def test_row_11_render_options_are_refused_before_rendering(tmp_path, args, needle) -> None:
    options = {"--out": str(tmp_path / "robot.gif"), **dict(zip(args[::2], args[1::2], strict=True))}
    result = morphcomp("render", str(tmp_path / "no-run"), *[x for pair in options.items() for x in pair])
    assert_one_line_error(result, needle)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        ({"every": 0}, "--every needs a whole number"),
        ({"fps": math.inf}, "--fps needs"),
        ({"fps": 0.0}, "--fps needs"),
        ({"fps": 101.0}, "--fps needs"),
        ({"width": 15}, "--width needs"),
        ({"height": 100_000}, "--height needs"),
    ],
)
def test_row_11_render_bounds(tmp_path, options, needle) -> None:
    with pytest.raises(MorphcompError, match=needle):
        check_render_options(
            tmp_path / "a.gif", **{"every": 5, "fps": 25.0, "width": 600, "height": 300, **options}
        )
    check_render_options(tmp_path / "A.GIF", every=1, fps=100.0, width=4096, height=16)


def test_row_12_an_oversized_controller_is_refused_stating_the_bound(tmp_path) -> None:
    result = morphcomp(*_train_args(tmp_path, "--timesteps", "128", "--hidden", "100000,100000"))
    assert_one_line_error(result, "controller [100000, 100000] is too large", "at most 4096 units per layer")
    assert not (tmp_path / "run").exists()
    for hidden in [(MAX_LAYER_SIZE + 1,), (4096, 4096, 4096), (8,) * 65]:
        with pytest.raises(MorphcompError, match="is too large"):
            validate_hidden(hidden)
    assert validate_hidden((4096, 4096)) == (4096, 4096)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
def test_row_12_bodies_into_an_unwritable_folder_is_one_line(tmp_path) -> None:
    result = morphcomp("bodies", "--out", "/proc/xx", "--no-progress")
    assert_one_line_error(result, "--out /proc/xx: cannot write there")


def test_row_12_bodies_out_below_a_file_is_one_line(tmp_path) -> None:
    (tmp_path / "file").write_text("")
    result = morphcomp("bodies", "--out", str(tmp_path / "file" / "archive"), "--no-progress")
    assert_one_line_error(result, "cannot write there (Not a directory)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_row_13_an_endless_budget_is_refused(tmp_path) -> None:
    result = morphcomp(*_train_args(tmp_path, "--timesteps", "1e99"))
    assert_one_line_error(result, "--timesteps must be at most 1,000,000,000 (1e9), got 1e+99")
    with pytest.raises(MorphcompError, match="at most"):
        resolve_config("ppo", "paper", overrides={"timesteps": str(10**500)})
    assert resolve_config("ppo", "paper", timesteps=MAX_TIMESTEPS).settings.timesteps == MAX_TIMESTEPS


SPEC = """
name = "t"
tasks = ["Walker-v0"]
controllers = [[16, 16]]
timesteps = 512
{extra}
[bodies]
source = "folder"
path = "."

[overrides]
{override}
"""


@pytest.mark.parametrize(
    ("extra", "override", "needle"),
    [
        ("", "learning_rate = nan", "--set learning_rate needs a finite number, got nan"),
        ("", "learning_rate = inf", "--set learning_rate needs a finite number, got inf"),
        ("", "batch_size = 0", "--set batch_size must be at least 1, got 0"),
        ("", "gamma = -0.5", "--set gamma must be in [0, 1]"),
        ("timesteps_ = 0", "", "unknown field(s) ['timesteps_']"),
        ("seeds = [4294967296]", "", 'field "seeds" must be a non-empty list of integers in 0..2**32-1'),
        ("", "n_steps = 1979-05-27", 'field "overrides.n_steps" holds a date or time'),
        ("", "n_steps = {a = 1}", 'field "overrides.n_steps" must be a number'),
    ],
)
def test_row_14_a_spec_that_would_fail_every_run_is_refused_at_load(
    tmp_path, extra, override, needle
) -> None:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC.format(extra=extra, override=override))
    with pytest.raises(MorphcompError) as err:
        StudySpec.load(path)
    assert needle in str(err.value)
    _assert_one_line(err.value)


def test_row_14_a_spec_with_a_huge_controller_or_budget_is_refused(tmp_path) -> None:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC.format(extra="", override="").replace("[[16, 16]]", "[[100000, 100000]]"))
    with pytest.raises(MorphcompError, match=r'field "controllers": controller .* is too large'):
        StudySpec.load(path)
    path.write_text(
        SPEC.format(extra="", override="").replace("timesteps = 512", "timesteps = 10_000_000_000")
    )
    with pytest.raises(MorphcompError, match="timesteps must be at most"):
        StudySpec.load(path)


def test_row_17_fitness_too_large_to_fit_is_one_line(tmp_path) -> None:
    frame = _dataset()
    frame.loc[::2, "fitness"] = 1e308
    frame.loc[1::2, "fitness"] = -1e308
    frame.to_csv(tmp_path / "data.csv", index=False)
    result = morphcomp("analyze", str(tmp_path / "data.csv"))
    assert_one_line_error(result, "column 'fitness' has values beyond ±1e+150 in 20 rows", "too large to fit")


def test_row_18_analyze_reads_the_parquet_that_study_export_writes(tmp_path) -> None:
    _dataset().to_parquet(tmp_path / "data.parquet", index=False)
    result = morphcomp("analyze", str(tmp_path / "data.parquet"))
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"dataset: {tmp_path / 'data.parquet'} (20 runs, 1 tasks)")
    reported = morphcomp("report", str(tmp_path / "data.parquet"), "--no-gif")
    assert reported.returncode == 0, reported.stderr
    assert (tmp_path / "data-report" / "report.html").is_file()
    (tmp_path / "bad.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(MorphcompError, match=r"bad\.parquet: not a readable Parquet dataset") as err:
        load_dataset(tmp_path / "bad.parquet")
    _assert_one_line(err.value)


def test_row_18_a_code_beyond_int64_is_reported_as_given() -> None:
    for grid, needle in [
        ([[3, 3e300]], "[3e+300]"),
        (np.array([[3, 2**64 - 1]], dtype=np.uint64), "[18446744073709551615]"),
        ([[3, -(2**70)]], "[-1.1805916207174113e+21]"),
        ([[3, 10**400]], "beyond 1e308"),
    ]:
        with pytest.raises(MorphcompError) as err:
            Body.from_grid(grid)
        assert needle in str(err.value)


# --- property tests -------------------------------------------------------------------------------

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=30,
)
# Grids that get past the shape checks, so that the code checks are reached too.
GRIDS = st.lists(
    st.lists(
        st.integers(-3, 8) | st.floats() | st.sampled_from([3, 4, 3.0, True, "3", None]),
        min_size=1,
        max_size=4,
    ),
    min_size=1,
    max_size=4,
)


@FUZZ
@given(data=JSON | GRIDS | st.fixed_dictionaries({"grid": JSON | GRIDS}))
def test_body_from_json_on_random_structures(data: Any) -> None:
    _succeeds_or_one_line(Body.from_json, data)


@FUZZ
@given(text=st.text(max_size=40) | st.text(alphabet="0123456789/ \n²", max_size=40))
def test_body_parse_on_random_text(text: str) -> None:
    _succeeds_or_one_line(Body.parse, text)


@FUZZ
@given(
    content=st.binary(max_size=200)
    | JSON.map(lambda data: json.dumps(data).encode())
    | st.sampled_from([b"PK\x03\x04", b"\x93NUMPY", b"[" * 5000, b'{"grid": ' * 3000])
)
def test_body_load_on_random_bytes(content: bytes) -> None:
    with tempfile.TemporaryDirectory() as folder:
        for suffix in (".json", ".npz", ""):
            path = Path(folder) / f"body{suffix}"
            path.write_bytes(content)
            _succeeds_or_one_line(Body.load, path)


@FUZZ
@given(
    array=hnp.arrays(
        dtype=hnp.integer_dtypes()
        | hnp.unsigned_integer_dtypes()
        | hnp.floating_dtypes()
        | hnp.complex_number_dtypes()
        | hnp.datetime64_dtypes()
        | hnp.timedelta64_dtypes()
        | st.just(np.dtype(bool))
        | st.just(np.dtype("U2")),
        shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=4),
    ),
    key=st.sampled_from(["structure", "arr_0", "other"]),
    corrupt=st.integers(0, 400) | st.none(),
)
def test_body_load_on_random_npz_archives(array: np.ndarray, key: str, corrupt: int | None) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **{key: array})
    content = bytearray(buffer.getvalue())
    if corrupt is not None:
        content[corrupt % len(content)] ^= 0xFF  # one flipped byte: a bad CRC, header or length
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "body.npz"
        path.write_bytes(bytes(content))
        _succeeds_or_one_line(Body.load, path)


def test_body_load_of_a_deflated_npz_with_a_broken_stream_is_one_line(tmp_path) -> None:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("structure.npy", b"\x93NUMPY" + b"\x00" * 200)
    content = bytearray(buffer.getvalue())
    content[60:80] = b"\xff" * 20
    (tmp_path / "body.npz").write_bytes(bytes(content))
    _succeeds_or_one_line(Body.load, tmp_path / "body.npz")


# A valid spec, of which the property test replaces a few fields, so that most examples get past
# the first field checks to the later ones (bodies, training options, executor).
VALID_SPEC = {
    "name": "t",
    "tasks": ["Walker-v0"],
    "controllers": [[16, 16]],
    "timesteps": 512,
    "bodies": {"source": "folder", "path": "."},
}
SPEC_VALUES = {
    "name": st.text(max_size=5) | JSON,
    "tasks": st.lists(st.sampled_from(["Walker-v0", "Carrier-v0", "Walker-v9", ""]), max_size=3) | JSON,
    "controllers": st.lists(st.lists(st.integers(-2, 5000), max_size=3), max_size=3) | JSON,
    "algo": st.sampled_from(["ppo", "sac", "td3", "dqn"]) | JSON,
    "preset": st.sampled_from(["paper", "sane", ""]) | JSON,
    "timesteps": st.integers() | JSON,
    "seeds": st.lists(st.integers(), max_size=3) | JSON,
    "bodies": st.fixed_dictionaries(
        {"source": st.sampled_from(["map_elites", "folder", "x"])},
        optional={
            "path": st.sampled_from([".", "nowhere", "a\x00b", "x" * 5000]) | JSON,
            "max_bodies": st.integers() | JSON,
            "map_elites": st.dictionaries(
                st.sampled_from(
                    [
                        "grid",
                        "levels",
                        "bins",
                        "edges",
                        "population",
                        "generations",
                        "mutation_rate",
                        "seed",
                        "x",
                    ]
                ),
                st.sampled_from(["5x5", "0x3", "99999x99999", "quantile", "fixed"]) | st.integers() | JSON,
                max_size=3,
            )
            | JSON,
        },
    )
    | JSON,
    "overrides": st.dictionaries(
        st.sampled_from(
            [
                "learning_rate",
                "batch_size",
                "n_steps",
                "gamma",
                "ent_coef",
                "train_freq",
                "timesteps",
                "target_kl",
                "zz",
            ]
        ),
        JSON | st.sampled_from(["nan", "inf", "auto", "1e99", "-1", "0"]),
        max_size=3,
    )
    | JSON,
    "backend": st.sampled_from(["evogym", "fast", "gpu"]) | JSON,
    "executor": st.dictionaries(
        st.sampled_from(["kind", "workers", "ray_address", "max_attempts", "x"]),
        st.sampled_from(["local", "ray"]) | JSON,
        max_size=3,
    )
    | JSON,
}
# One to three fields of the valid spec replaced; or all fields random; or any structure at all.
CHANGES = st.lists(
    st.sampled_from(sorted(SPEC_VALUES)).flatmap(
        lambda key: SPEC_VALUES[key].map(lambda value: (key, value))
    ),
    min_size=1,
    max_size=3,
).map(dict)
SPECS = CHANGES.map(lambda changes: {**VALID_SPEC, **changes}) | st.one_of(
    st.fixed_dictionaries({}, optional=SPEC_VALUES),
    st.dictionaries(st.text(max_size=6), JSON, max_size=4),
    JSON,
)


@FUZZ
@given(data=SPECS)
# Found by this test: MapElitesConfig quoted an unknown key with a line break (\x85) unescaped.
@example(data={"name": "t", "bodies": {"source": "map_elites", "map_elites": {"\x85": None}}})
def test_study_spec_from_dict_on_random_structures(data: Any) -> None:
    with tempfile.TemporaryDirectory() as folder:
        _succeeds_or_one_line(StudySpec.from_dict, data, base_dir=Path(folder))


@FUZZ
@given(
    text=st.text(max_size=80)
    | st.lists(st.sampled_from(sorted(TOP_LEVEL_KEYS))).map(lambda keys: "\n".join(f"{k} = 1" for k in keys))
    | st.sampled_from(["a = " + "[" * 5000, "a = " + "1" * 5000, "[bodies]\npath = 1979-05-27"])
)
def test_study_spec_load_on_random_text(text: str) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "spec.toml"
        path.write_text(text)
        _succeeds_or_one_line(StudySpec.load, path)


def test_an_unknown_map_elites_key_with_a_line_break_is_one_line_when_read_directly() -> None:
    from morphcomp.bodies.map_elites import MapElitesConfig

    with pytest.raises(MorphcompError, match=r"map-elites 'grid\\nx': unknown setting") as err:
        MapElitesConfig.from_dict({"grid\nx": 1})
    _assert_one_line(err.value)
