"""Fixtures for the data tests: a small synthetic dataset (generated once per session)."""

import pytest


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    """12 trainval + 4 test synthetic images at 128 x 128 (generated once per session)."""
    from mtgrasp_jax.data.synthetic import ensure_dataset

    root = tmp_path_factory.mktemp("data") / "syn128"
    return ensure_dataset(root, num_train=12, num_test=4, image_size=(128, 128), workers=1)


@pytest.fixture(scope="session")
def synthetic_records(synthetic_root):
    from mtgrasp_jax.data.vmrd import VMRDReader
    from mtgrasp_jax.labels import SYNTHETIC_CLASSES

    return VMRDReader(synthetic_root, classes=SYNTHETIC_CLASSES).read_split("trainval")
