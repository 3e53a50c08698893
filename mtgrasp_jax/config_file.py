"""The one loader of a config file by path: ``train.py --config=FILE`` and ``python -m
mtgrasp_jax.weights import-authors --config FILE`` read configs with it.

A config file is a Python file with a ``get_config()`` that returns an
``ml_collections.ConfigDict`` (the checkout's ``configs/*.py``; by name, code imports them as
the package ``configs``: ``from configs import get_config``); ``train.py``'s
``--config=FILE:ARG`` passes ``ARG`` to ``get_config`` (as ``ml_collections.config_flags``
reads it). A file in a package folder (a folder with an ``__init__.py``, as ``configs/``) may
import its siblings through the package (``configs/sim.py``: ``from configs import
synthetic``): the folder above the package is on ``sys.path`` while the file runs.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import sys
import traceback
from pathlib import Path

from ml_collections import ConfigDict


class ConfigFileError(ValueError):
    """A config file that cannot be read; the message is one line naming the file (and the
    line of the file's own code that failed)."""


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _package_parent(path: Path) -> Path | None:
    """The folder above the outermost package folder holding ``path``, or None."""
    parent = None
    folder = path.resolve().parent
    while (folder / "__init__.py").is_file():
        parent = folder = folder.parent
    return parent


def load_config_file(path: str, arg: str | None = None, flag: str | None = None) -> ConfigDict:
    """``get_config()`` (``get_config(arg)`` when ``arg`` is given) of the config file ``path``.

    Args:
      path: the file.
      arg: the argument of ``get_config``, or None for none.
      flag: how the messages name the argument (default ``--config=PATH``).
    Returns:
      the file's ``ConfigDict``.
    Raises:
      ConfigFileError: no file, a folder, a syntax error or an exception in the file (its line),
        no ``get_config()``, or a value that is not a ``ConfigDict``; one line each.
    """
    path = str(path)
    flag = flag or f"--config={path}"
    if not path:
        raise ConfigFileError(f"{flag}: no config file given")
    if not os.path.isfile(path):
        where = "" if os.path.isabs(path) else f" (relative to {os.getcwd()})"
        what = "is a folder, not a config file" if os.path.isdir(path) else "no such file"
        raise ConfigFileError(f"{flag}: {what}{where}")
    package_parent = _package_parent(Path(path))
    added = package_parent is not None and str(package_parent) not in sys.path
    if added:
        sys.path.insert(0, str(package_parent))
    try:
        loader = importlib.machinery.SourceFileLoader(f"_config_file_{Path(path).stem}", path)
        module = importlib.util.module_from_spec(importlib.util.spec_from_loader(loader.name,
                                                                                 loader))
        loader.exec_module(module)
        if not callable(getattr(module, "get_config", None)):
            raise ConfigFileError(f"{path}: no get_config() function (a config file defines one)")
        config = module.get_config(*([] if arg is None else [arg]))
    except ConfigFileError:
        raise
    except SyntaxError as e:
        raise ConfigFileError(f"{e.filename}, line {e.lineno}: {e.msg} (the --config file)"
                              ) from None
    except Exception as e:  # the config file's own code failed: name its line
        frames = [f for f in traceback.extract_tb(e.__traceback__)
                  if os.path.abspath(f.filename) == os.path.abspath(path)]
        where = f"{path}, line {frames[-1].lineno}" if frames else path
        raise ConfigFileError(f"{where}: {type(e).__name__}: {_first_line(e)} (the --config "
                              "file)") from None
    finally:
        if added:
            sys.path.remove(str(package_parent))
    if not isinstance(config, ConfigDict):
        raise ConfigFileError(f"{path}: get_config() returned {type(config).__name__}, not an "
                              "ml_collections.ConfigDict")
    return config
