import numpy as np
import pytest

from mtgrasp_jax.runtime.calibration import fit_affine, fit_camera_to_robot
from mtgrasp_jax.runtime.depth import CameraIntrinsics, backproject, project


def _random_affine(rng, d_out, d_in):
    a = rng.normal(size=(d_out, d_in))
    u, _, vt = np.linalg.svd(a, full_matrices=False)
    s = rng.uniform(0.5, 2.0, size=min(d_out, d_in))
    return (u * s) @ vt, rng.normal(size=d_out)


@pytest.mark.parametrize("d_in,d_out", [(2, 2), (2, 3), (3, 3)])
def test_recovers_known_transform_from_noisy_points(d_in, d_out):
    rng = np.random.default_rng(d_in * 10 + d_out)
    a, b = _random_affine(rng, d_out, d_in)
    n, sigma = 200, 1e-3
    src = rng.uniform(-1, 1, size=(n, d_in))
    dst = src @ a.T + b + rng.normal(scale=sigma, size=(n, d_out))
    t = fit_affine(src, dst)
    np.testing.assert_allclose(t.matrix, a, atol=1e-3)
    np.testing.assert_allclose(t.offset, b, atol=1e-3)
    # residual ~ noise level: E||r||^2 = sigma^2 d_out (n - d_in - 1) / n
    expected = sigma * np.sqrt(d_out * (n - d_in - 1) / n)
    assert 0.8 * expected < t.rms_residual < 1.2 * expected
    assert t.max_residual >= t.rms_residual and t.num_points == n
    # mapping and the homogeneous matrix agree with the truth
    x = rng.uniform(-1, 1, size=(5, d_in))
    np.testing.assert_allclose(t(x), x @ a.T + b, atol=5e-3)
    np.testing.assert_allclose(t.homogeneous()[:, :d_in], t.matrix)


def test_exact_fit_from_four_points_has_zero_residual():
    rng = np.random.default_rng(0)
    a, b = _random_affine(rng, 3, 3)
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    t = fit_affine(src, src @ a.T + b)
    assert t.rms_residual < 1e-9
    np.testing.assert_allclose(t.matrix, a, atol=1e-9)


def test_refuses_degenerate_and_too_few_points():
    with pytest.raises(ValueError, match="at least 4"):
        fit_affine(np.eye(3)[:, :2], np.eye(3)[:, :2])
    line = np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]])
    with pytest.raises(ValueError, match="collinear"):
        fit_affine(line, np.random.default_rng(0).normal(size=(4, 3)))
    plane = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1], [2, 3, 1.0]])
    with pytest.raises(ValueError, match="coplanar"):
        fit_affine(plane, plane)
    same = np.ones((5, 2))
    with pytest.raises(ValueError, match="collinear"):
        fit_affine(same, np.ones((5, 2)))
    with pytest.raises(ValueError, match="source points but"):
        fit_affine(np.eye(4)[:, :2], np.eye(5)[:, :2])
    with pytest.raises(ValueError, match="finite"):
        fit_affine(np.array([[0, 0], [1, 0], [0, 1], [np.nan, 1]]), np.zeros((4, 2)))


def test_camera_to_robot_from_pixels_and_depth():
    k = CameraIntrinsics(500.0, 510.0, 320.0, 240.0)
    rng = np.random.default_rng(3)
    # a rigid camera -> robot transform: camera looking down at the table
    rot = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    off = np.array([0.5, 0.0, 1.2])
    cam = np.concatenate([rng.uniform(-0.2, 0.2, (6, 2)), rng.uniform(0.8, 1.1, (6, 1))], axis=1)
    uv = project(cam, k)
    np.testing.assert_allclose(backproject(uv[:, 0], uv[:, 1], cam[:, 2], k), cam)
    t = fit_camera_to_robot(uv, cam[:, 2], k, cam @ rot.T + off)
    np.testing.assert_allclose(t.matrix, rot, atol=1e-9)
    np.testing.assert_allclose(t.offset, off, atol=1e-9)
    assert t.rms_residual < 1e-9
    # all reference points on the table (same depth plane) -> refused
    flat = cam.copy()
    flat[:, 2] = 1.0
    with pytest.raises(ValueError, match="coplanar"):
        fit_camera_to_robot(project(flat, k), flat[:, 2], k, flat)
