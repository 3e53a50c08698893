"""Argument checks shared by the simulator's command lines (``sim.dataset``, ``sim.benchmark``).

Every check runs before any scene is generated or any file written:

* counts and seeds are integers within stated bounds (``bounded_int``, an argparse ``type``:
  argparse then prints its usage line and ``error: argument ...``, exit status 2);
* output paths (:func:`output_file_problem`, :func:`output_folder_problem`) return the one
  sentence that says why a path cannot be written, or None; the command prints it as
  ``error: ...`` and exits with status 2.

Standard library only.
"""

from __future__ import annotations

import argparse
import math
import os
import stat
import sys
import tempfile

MAX_SEED = 2**31 - 1


def bounded_int(lo: int, hi: int):
    """An argparse ``type``: an integer ``lo <= v <= hi`` (decimal digits, optional sign)."""

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(
                f"expected an integer from {lo} to {hi}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


def unit_fraction(text: str) -> float:
    """An argparse ``type``: a number in [0, 1) (a detection score threshold)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and 0.0 <= value < 1.0):
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return value


def _nearest_existing(path: str) -> str:
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.lexists(parent):
        up = os.path.dirname(parent)
        if up == parent:
            break
        parent = up
    return parent


def _writable_folder(folder: str) -> str | None:
    """Why no file can be created in the existing ``folder``, or None (a file is created
    there and removed again: the only test that also holds for ``/proc`` or a read-only
    mount)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".mtgrasp-write-check.", dir=folder)
    except OSError as e:
        return f"cannot write in {folder} ({e.strerror or e})"
    os.close(fd)
    os.unlink(name)
    return None


def _name_problem(path: str, what: str) -> str | None:
    """A name the one-line messages or the atomic writers cannot carry: control characters, a
    folder or file name longer than the file system allows (with room for the temporary
    ``.<name>.<8 random>.tmp<suffix>`` written beside it), or a path longer than it allows."""
    if any(ord(c) < 32 or ord(c) == 127 for c in path):
        return f"{what} {path!r}: the name holds a control character"
    full = os.path.abspath(path)
    folder = _nearest_existing(path)
    try:
        name_max = os.pathconf(folder, "PC_NAME_MAX")
        path_max = os.pathconf(folder, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    parts = [c for c in full.split(os.sep) if c]
    last = parts[-1] if parts else ""
    longest = max((len(os.fsencode(c)) for c in parts[:-1]), default=0)
    if (longest > name_max
            or len(os.fsencode(last)) + 14 + len(os.path.splitext(last)[1]) > name_max):
        return f"{what} {path[:80]}...: a name in the path is too long (over {name_max} bytes)"
    if len(os.fsencode(full)) + 40 > path_max:
        return f"{what} {path[:80]}...: the path is too long (over {path_max} bytes)"
    return None


def output_file_problem(path: str, what: str, may_replace=None,
                        not_ours: str = "was not written by this command") -> str | None:
    """Why ``path`` cannot be written as a regular file (``what``: the option, e.g. ``--out``),
    or None: it names a directory, something other than a regular file (a device, a FIFO, a
    symbolic link), a path under a regular file, a folder where no file can be created, or a
    name with control characters or too long. An existing regular file is replaced only when
    ``may_replace(path)`` says this command wrote it (None: any may be replaced); else the
    message says it ``not_ours``."""
    if not path:
        return f"{what}: empty path"
    problem = _name_problem(path, what)
    if problem is not None:
        return problem
    if path.endswith(("/", os.sep)) or os.path.isdir(path):
        return f"{what} {path}: is a directory (name a file to write)"
    if os.path.lexists(path):
        mode = os.lstat(path).st_mode
        if stat.S_ISLNK(mode):
            return f"{what} {path}: is a symbolic link (name a regular file to write)"
        if not stat.S_ISREG(mode):
            return f"{what} {path}: exists and is not a regular file"
        if may_replace is not None and not may_replace(path):
            return (f"{what} {path}: exists and {not_ours} (choose another name, or remove "
                    "it first)")
    parent = _nearest_existing(path)
    if not os.path.isdir(parent):
        return f"{what} {path}: {parent} is a file, so nothing can be written under it"
    problem = _writable_folder(parent)
    return f"{what} {path}: {problem}" if problem else None


def output_folder_problem(path: str, what: str) -> str | None:
    """Why a folder cannot be made (or replaced) at ``path``, or None: a path that exists and is
    not a folder, a symbolic link, the current folder or one above it, one under a regular
    file, a parent where nothing can be created, or a name with control characters or too
    long. (Whether an existing folder may be replaced is the command's own rule.)"""
    if not path:
        return f"{what}: empty path"
    problem = _name_problem(path, what)
    if problem is not None:
        return problem
    if os.path.islink(path.rstrip("/" + os.sep) or path):
        return f"{what} {path}: is a symbolic link (name a folder)"
    if os.path.lexists(path) and not os.path.isdir(path):
        return f"{what} {path}: exists and is not a folder"
    here, target = os.path.abspath(os.getcwd()), os.path.abspath(path)
    if here == target or here.startswith(target.rstrip(os.sep) + os.sep):
        return f"{what} {path}: is the current folder or a folder above it"
    parent = _nearest_existing(path)
    if not os.path.isdir(parent):
        return f"{what} {path}: {parent} is a file, so nothing can be written under it"
    problem = _writable_folder(parent)
    return f"{what} {path}: {problem}" if problem else None


def fail(message: str) -> int:
    """Print ``message`` as the one error line; the exit status 2 of a bad command line."""
    print(f"error: {message}", file=sys.stderr)
    return 2
