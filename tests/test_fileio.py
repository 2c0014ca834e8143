"""Atomic file and folder replacement."""

from __future__ import annotations

import pytest

from morphcomp import fileio
from morphcomp.fileio import atomic_write_text, replace_folder


def _folder(path, **files: str):
    path.mkdir()
    for name, text in files.items():
        (path / name).write_text(text)
    return path


def test_replace_folder_puts_the_new_folder_in_place(tmp_path) -> None:
    target = _folder(tmp_path / "run", old="1", both="old")
    new = _folder(tmp_path / ".run.new", both="new", added="2")
    replace_folder(new, target)
    assert sorted(p.name for p in target.iterdir()) == ["added", "both"]
    assert (target / "both").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing left beside it


def test_replace_folder_without_a_previous_folder(tmp_path) -> None:
    new = _folder(tmp_path / ".x.new", a="1")
    replace_folder(new, tmp_path / "x")
    assert (tmp_path / "x" / "a").read_text() == "1"


def test_the_fallback_without_an_atomic_exchange_gives_the_same_result(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(fileio, "exchange_paths", lambda a, b: False)  # as on a system without renameat2
    target = _folder(tmp_path / "run", old="1")
    replace_folder(_folder(tmp_path / ".run.new", new="2"), target)
    assert [p.name for p in target.iterdir()] == ["new"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_the_exchange_is_atomic_on_this_system(tmp_path) -> None:
    a = _folder(tmp_path / "a", x="a")
    b = _folder(tmp_path / "b", x="b")
    assert fileio.exchange_paths(a, b)  # Linux with a local file system, as in CI
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"
    with pytest.raises(FileNotFoundError):
        fileio.exchange_paths(a, tmp_path / "missing")


def test_atomic_write_leaves_no_temporary_file(tmp_path) -> None:
    atomic_write_text(tmp_path / "f.txt", "hello")
    atomic_write_text(tmp_path / "f.txt", "again")
    assert (tmp_path / "f.txt").read_text() == "again"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]
