"""Shared fixtures: a tiny config and a tiny synthetic dataset in VMRD layout."""

import os
import tempfile

import pytest
from tiny_setup import tiny_config

# Many tests build the same tiny train step in fresh jit wrappers; XLA:CPU compiles of the whole
# network take seconds, so share them through JAX's persistent compilation cache (per run). The
# pytest-xdist workers of one run (``-n 2``, the README's command) share one directory, named by
# the run's id, so a step compiled by one worker is read back by the other.


def _cache_dir() -> str:
    if os.environ.get("MTGRASP_TEST_JAX_CACHE"):
        return os.environ["MTGRASP_TEST_JAX_CACHE"]
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if run:
        path = os.path.join(tempfile.gettempdir(), f"mtgrasp-jax-cache-{run}")
        os.makedirs(path, exist_ok=True)
        return path
    return tempfile.mkdtemp(prefix="mtgrasp-jax-cache-")


_CACHE = _cache_dir()


def pytest_configure(config):
    import jax

    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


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
