"""Atomic file writes: readers see the old file or the whole new one, never a partial one.

Every writer of the package goes through :func:`atomic_path`: a temporary file (or folder) in
the destination's own folder, filled by the caller, fsynced, then ``os.replace``d onto the
destination; on any error the temporary is removed and the destination is left as it was.
The commands that write a folder accept one by :func:`output_folder_problem`'s rule: a new
folder, or one the same command made before (recognised by its own marker file), which is then
replaced whole; never a workdir, a dataset root or a folder with other content.
Standard library only (the NumPy runtime uses it without JAX).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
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


# -- output folders: new, or one the same command made before ---------------------------------

#: Entries that make a folder a training workdir, and a dataset root (docs/data.md's layout).
WORKDIR_ENTRIES = ("config.json", "checkpoints")
DATASET_ENTRIES = ("ImageSets", "Annotations", "JPEGImages")


def _nearest_existing(path: Path) -> Path:
    """The nearest folder above ``path`` that exists, or a (broken) link on the way there."""
    for parent in path.absolute().parents:
        if os.path.lexists(parent):
            return parent
    return Path(path.absolute().anchor)


def cannot_create_in(folder: str | os.PathLike) -> str | None:
    """Why nothing can be created in the existing folder ``folder`` (an empty folder made and
    removed at once tells: permissions, a read-only or special file system), or None."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".write-check.", dir=folder))
    except OSError as e:
        return e.strerror or type(e).__name__
    return None


def output_folder_problem(path: str | os.PathLike, not_made_here: Callable[[Path], str | None],
                          command: str, flag: str | None = "--out") -> str | None:
    """Why ``command`` may not write the folder ``path`` (one line), or None.

    The rule of every command that writes a folder: ``path`` is new (nothing exists there; the
    folders above it are created), an empty folder, or a folder this command made before,
    which is then replaced whole (:func:`atomic_path` with ``directory=True``, or
    :func:`atomic_output_folder`). ``not_made_here(folder)`` says why an existing, non-empty
    folder is not one this command made (its own marker file missing, or an entry the command
    does not write), or None when it is. Refused with a line naming ``flag`` (or, when None,
    starting with the path): ``.``, ``..`` or ``/``, a symbolic link, a file, a path under a
    file or inside a training workdir's ``checkpoints/``, a parent folder in which nothing can
    be created, a training workdir (it holds ``config.json`` or ``checkpoints/``), a dataset
    root (``ImageSets/``, ``Annotations/`` or ``JPEGImages/``), and any other folder that is not
    this command's; also a path the system refuses (an embedded NUL, a name too long).
    """
    text = os.fspath(path)
    label = f"{flag} {text}" if flag else text
    if not text:
        return f"{flag}: an empty path; name a folder" if flag else "an empty output path"
    if "\0" in text:
        return f"{flag or 'output path'} {text!r}: not a usable path (it holds a NUL character)"
    try:
        return _output_folder_problem(Path(text), label, not_made_here, command)
    except (OSError, ValueError) as e:   # an embedded NUL, a name too long, ...
        return f"{label}: not a usable path ({getattr(e, 'strerror', None) or e})"


def _output_folder_problem(p: Path, label: str, not_made_here, command: str) -> str | None:
    if p.name in ("", ".."):
        return f"{label}: names no folder of its own (., .. or /); name the output folder"
    if p.is_symlink():
        return f"{label}: is a symbolic link; name the folder itself"
    if p.exists() and not p.is_dir():
        return f"{label}: is a file, not a folder"
    parent = _nearest_existing(p)
    if parent.is_symlink() and not parent.exists():
        return f"{label}: {parent} is a broken symbolic link"
    if not parent.is_dir():
        return f"{label}: {parent} is a file, not a folder"
    for above in p.absolute().parents:
        if above.name == "checkpoints" and (above.parent / "config.json").is_file():
            return (f"{label}: lies inside the checkpoints folder of the training workdir "
                    f"{above.parent}; name a folder outside it")
    if not p.exists():
        why = cannot_create_in(parent)
        return None if why is None else f"{label}: cannot create a folder in {parent} ({why})"
    try:
        entries = sorted(e.name for e in p.iterdir())
    except OSError as e:
        return f"{label}: cannot be read ({e.strerror or type(e).__name__})"
    if entries:
        why = not_made_here(p)
        if why is not None:
            for kind, names in (("a training workdir", WORKDIR_ENTRIES),
                                ("a dataset root", DATASET_ENTRIES)):
                held = [n for n in names if n in entries]
                if held:
                    return (f"{label}: {kind} (it holds {held[0]}), not a folder the {command} "
                            f"made; the {command} replaces its folder whole, so name a new "
                            "folder")
            return (f"{label}: a folder that is not an earlier {command} ({why}); the "
                    f"{command} replaces it whole, so name a new folder")
    why = cannot_create_in(p.absolute().parent)
    return None if why is None else f"{label}: cannot replace it ({why})"


def foreign_entries(folder: Path, own: Callable[[str], bool]) -> str | None:
    """``"it holds NAME"`` (``" and N more"``) for the entries of ``folder`` whose names
    ``own(name)`` refuses, the first by name; None when every entry is ``own``."""
    others = sorted(e.name for e in folder.iterdir() if not own(e.name))
    if not others:
        return None
    more = f" and {len(others) - 1} more" if len(others) > 1 else ""
    return f"it holds {others[0]}{more}"


class OutputFolderChanged(FileExistsError):
    """The output folder changed while the work ran and may no longer be replaced; the message
    is the command's one line."""


@contextlib.contextmanager
def atomic_output_folder(path: str | os.PathLike,
                         problem: Callable[[], str | None] | None = None) -> Iterator[Path]:
    """:func:`atomic_path` with ``directory=True``; ``problem()`` (the command's
    :func:`output_folder_problem`) is asked again just before the swap, so a file put into the
    folder while the work ran is not lost: ``FileExistsError`` with that line instead, and the
    folder is left as it is."""
    with atomic_path(path, directory=True) as tmp:
        yield tmp
        why = problem() if problem is not None else None
        if why is not None:
            raise OutputFolderChanged(why)
