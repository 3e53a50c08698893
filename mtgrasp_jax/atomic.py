"""Atomic file writes: readers see the old file or the whole new one, never a partial one.

Every writer of the package goes through :func:`atomic_path`: a temporary file (or folder) in
the destination's own folder, filled by the caller, fsynced, then ``os.replace``d onto the
destination; on any error the temporary is removed and the destination is left as it was.
Standard library only (the NumPy runtime uses it without JAX).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write; on success it replaces ``path``.

    ``directory``: the temporary is an (empty, existing) folder, and an existing folder at
    ``path`` is replaced whole. The temporary keeps ``path``'s suffix (so that writers that pick
    the format by extension, such as OpenCV's, still see it). Parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}."
    if directory:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=path.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=".tmp" + path.suffix, dir=path.parent)
        os.close(fd)
        tmp = Path(name)
    try:
        yield tmp
        if directory:
            if path.exists():
                old = Path(tempfile.mkdtemp(prefix=prefix, suffix=".old", dir=path.parent))
                os.replace(path, old / "data")
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
        else:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
            os.replace(tmp, path)
    except BaseException:
        if directory:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | os.PathLike, obj, indent: int | None = 2) -> None:
    """``obj`` as JSON (no NaN or infinity: ``ValueError``), newline-terminated."""
    write_text_atomic(path, json.dumps(obj, indent=indent, allow_nan=False) + "\n")
