"""Small files that claim or inflate to huge arrays: the decompression bombs of the hardening tests."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np


def npy_header(shape: tuple[int, ...], dtype: str) -> bytes:
    """The header of an ``.npy`` file (magic and all) for an array of ``shape`` and ``dtype``."""
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape}
    )
    return buffer.getvalue()


def zip_of_zeros(path: Path, entry: str, size: int, *, header: bytes = b"", mode: str = "w") -> None:
    """A zip whose deflated ``entry`` is ``header`` then ``size`` zero bytes: a few hundred KB on
    disk, written in 1 MiB chunks so that the test itself never holds it."""
    chunk = bytes(1 << 20)
    with (
        zipfile.ZipFile(path, mode, compression=zipfile.ZIP_DEFLATED) as archive,
        archive.open(entry, "w", force_zip64=True) as member,
    ):
        member.write(header)
        for _ in range(size >> 20):
            member.write(chunk)
        member.write(bytes(size % (1 << 20)))
