"""Build a Python 3.11 / NumPy 2 wheel of EvoGym 2.0.0 from its PyPI sdist.

EvoGym 2.0.0 as published cannot be installed on Python >= 3.11: its vendored pybind11 2.9
does not compile against 3.11's opaque frame objects, its metadata caps Python below 3.11 and
NumPy below 2, and ``evogym.envs`` imports ``pkg_resources``, which setuptools 82 removed.
This script applies the smallest fix for each and leaves the physics untouched:

1. the vendored pybind11 headers are replaced by those of the pybind11 installed in the
   running interpreter (pinned to 2.13.6 in requirements.lock);
2. the ``requires-python`` and ``numpy`` caps are lifted in ``pyproject.toml``;
3. the ``pkg_resources`` lookup of ``sim_files`` becomes a path relative to the module.

Usage: ``python scripts/build_evogym.py --out DIR``; prints the path of the built wheel.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import pybind11

EVOGYM_VERSION = "2.0.0"
SDIST_NAME = f"evogym-{EVOGYM_VERSION}.tar.gz"
# The sdist on PyPI is byte-identical to tag 2.0.0; refusing anything else keeps the patches honest.
SDIST_SHA256 = "03960296a24548a0c662e06aa4c98b8b5b47b997a004e3a53fa0f7fd03541e70"

PATCHES: dict[str, list[tuple[str, str]]] = {
    "pyproject.toml": [
        ('requires-python = ">=3.7, <3.11"', 'requires-python = ">=3.8"'),
        ('"numpy<2.0.0",', '"numpy>=1.21",'),
    ],
    "evogym/envs/base.py": [
        ("import pkg_resources\n", ""),
        (
            "DATA_PATH = pkg_resources.resource_filename('evogym.envs', os.path.join('sim_files'))",
            "DATA_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'sim_files')",
        ),
    ],
}


class BuildError(RuntimeError):
    """A build step failed; the message says which and why."""


def run(cmd: list[str], cwd: Path | None = None) -> None:
    """Runs a build step with its output on stderr: stdout carries only the wheel's path."""
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    if subprocess.call(cmd, cwd=cwd, stdout=sys.stderr) != 0:
        raise BuildError(f"command failed: {' '.join(cmd)}")


def download_sdist(workdir: Path) -> Path:
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "download",
            "--no-deps",
            "--no-binary",
            ":all:",
            "--ignore-requires-python",
            f"evogym=={EVOGYM_VERSION}",
            "-d",
            str(workdir),
        ]
    )
    sdist = workdir / SDIST_NAME
    digest = hashlib.sha256(sdist.read_bytes()).hexdigest()
    if digest != SDIST_SHA256:
        raise BuildError(f"{SDIST_NAME} has sha256 {digest}, expected {SDIST_SHA256}")
    return sdist


def patch_source(src: Path) -> None:
    for relpath, replacements in PATCHES.items():
        path = src / relpath
        # Every text file of the sdist has CRLF line endings.
        text = path.read_bytes().decode().replace("\r\n", "\n")
        for old, new in replacements:
            if text.count(old) != 1:
                raise BuildError(f"{relpath}: expected exactly one {old!r} to patch")
            text = text.replace(old, new)
        path.write_text(text)
    vendored = src / "evogym/simulator/externals/pybind11/include/pybind11"
    shutil.rmtree(vendored)
    shutil.copytree(Path(pybind11.get_include()) / "pybind11", vendored)


def build(out: Path) -> Path:
    """Builds the wheel in a temporary folder and moves it into ``out`` in one rename, so an
    interrupted build never leaves a truncated wheel that a later set-up would take as cached."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="evogym-build-") as tmp:
        workdir = Path(tmp)
        sdist = download_sdist(workdir)
        with tarfile.open(sdist) as tar:
            tar.extractall(workdir, filter="data")
        src = workdir / f"evogym-{EVOGYM_VERSION}"
        patch_source(src)
        wheel_dir = workdir / "wheel"
        run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
             "-w", str(wheel_dir), str(src)])  # fmt: skip
        wheels = sorted(wheel_dir.glob(f"evogym-{EVOGYM_VERSION}-*.whl"))
        if not wheels:
            raise BuildError(f"pip wheel produced no evogym wheel in {wheel_dir}")
        staged = out / f".{wheels[-1].name}.partial"
        shutil.copyfile(wheels[-1], staged)
        target = out / wheels[-1].name
        os.replace(staged, target)
    return target


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the built wheel")
    args = parser.parse_args()
    try:
        print(build(args.out))
    except BuildError as err:
        print(f"build_evogym: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
