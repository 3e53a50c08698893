"""Shared fixtures: a tiny config and a tiny synthetic dataset in VMRD layout."""

import os
import shutil
import tempfile

import pytest
from tiny_setup import tiny_config
from xla_test_flags import set_test_xla_flags

# Cheap XLA:CPU compiles at the same arithmetic (tests/xla_test_flags.py). Set before JAX starts
# its backend; inherited by the xdist workers and the tests' subprocesses.
set_test_xla_flags()

# Many tests build the same tiny train step in fresh jit wrappers; XLA:CPU compiles of the whole
# network take seconds, so share them through JAX's persistent compilation cache (per run). The
# process that starts the run (pytest itself, or pytest-xdist's controller with ``-n 2``, the
# README's command) makes a fresh directory and passes it to its xdist workers through the
# environment, so a step compiled by one worker is read back by the other; the same process
# removes the directory when the run ends. ``MTGRASP_TEST_JAX_CACHE`` names a directory of
# your own instead, which is kept.

_RUN_CACHE_VAR = "MTGRASP_TEST_JAX_CACHE_RUN"   # the run's directory, for the xdist workers
_OWN_CACHE: str | None = None                   # set in the process that made the directory


def _cache_dir() -> str:
    global _OWN_CACHE
    if os.environ.get("MTGRASP_TEST_JAX_CACHE"):
        return os.environ["MTGRASP_TEST_JAX_CACHE"]
    if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get(_RUN_CACHE_VAR):
        return os.environ[_RUN_CACHE_VAR]
    _OWN_CACHE = tempfile.mkdtemp(prefix="mtgrasp-jax-cache-")
    os.environ[_RUN_CACHE_VAR] = _OWN_CACHE      # the workers start from this environment
    return _OWN_CACHE


_CACHE = _cache_dir()


def pytest_configure(config):
    import jax

    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    from mtgrasp_jax.data.sources import dataset_root

    root = tmp_path_factory.mktemp("synthetic") / "tiny"
    c = tiny_config(root)
    dataset_root(c)
    return root


@pytest.fixture()
def tiny(tiny_root):
    return tiny_config(tiny_root)


@pytest.fixture(scope="session")
def tiny_workdir(tiny_root, tmp_path_factory):
    """A workdir trained for a few steps on the tiny config (shared, read-only by convention)."""
    from mtgrasp_jax.training import loop

    workdir = tmp_path_factory.mktemp("tiny_run") / "w"
    loop.train(tiny_config(tiny_root), workdir)
    return workdir
