"""The runtime refuses what it cannot use correctly (ValueError), so a robot program never gets a
grasp computed from a depth of another size, an unknown unit or type, or broken intrinsics."""

import numpy as np
import pytest
from test_robot_grasp import H, K, W, scene, transform

from mtgrasp_jax.runtime import (
    CameraIntrinsics,
    Detections,
    GraspOptions,
    fit_camera_to_robot,
    grasp_point,
    mean_normal,
    plan_robot_grasp,
    project,
)
from mtgrasp_jax.runtime.depth import check_depth, depth_pixels_in_image, rect_mask


@pytest.mark.parametrize("values,match", [
    ((0.0, 300, 80, 60), "fx must be a positive finite number"),
    ((300, -1.0, 80, 60), "fy must be a positive finite number"),
    ((300, 300, float("nan"), 60), "cx must be a positive finite number"),
    ((300, 300, 80, float("inf")), "cy must be a positive finite number"),
    ((300, 300, 80, None), "cy must be a number"),
    (("a", 300, 80, 60), "fx must be a number"),
    (("300", 300, 80, 60), "fx must be a number"),
    ((True, 300, 80, 60), "fx must be a number"),
])
def test_intrinsics_are_four_positive_finite_numbers(values, match):
    with pytest.raises(ValueError, match=match):
        CameraIntrinsics(*values)


def test_intrinsics_are_stored_as_floats_and_from_matrix_checks_its_shape():
    k = CameraIntrinsics(np.int64(300), 300, np.float32(79.5), 59.5)
    assert type(k.fx) is float and k.fx == 300.0 and k.cx == 79.5
    assert CameraIntrinsics.from_matrix(k.matrix()) == k
    with pytest.raises(ValueError, match="3x3"):
        CameraIntrinsics.from_matrix(np.eye(2))
    with pytest.raises(ValueError, match="fx must be a positive"):
        CameraIntrinsics.from_matrix(np.diag([0.0, 1.0, 1.0]))


@pytest.mark.parametrize("depth,match", [
    (np.ones((4, 5), bool), "bool array"),
    (np.full((4, 5), 800, np.uint16), r"integer values \(uint16\) of unknown unit"),
    (np.full((4, 5), 80, np.uint8), r"integer values \(uint8\)"),
    (np.full((4, 5), 1, np.int64), "integer values"),
    (np.full((4, 5), 1 + 0j), "float array"),
    (np.ones((4, 5, 1)), r"must be an \(H, W\) image, got shape \(4, 5, 1\)"),
    (np.ones(5), r"must be an \(H, W\) image"),
    (np.ones((0, 5)), "empty"),
])
def test_check_depth_refuses_unknown_types_and_ranks(depth, match):
    with pytest.raises(ValueError, match=match):
        check_depth(depth)
    # and so does every function of the runtime that reads a depth image
    with pytest.raises(ValueError, match=match):
        grasp_point(depth, [2, 2, 2, 2, 0])
    with pytest.raises(ValueError, match=match):
        mean_normal(depth, K, 2, 2)


def test_check_depth_size_and_accepted_floats():
    d = check_depth(np.ones((4, 5), np.float32), image_size=(4, 5))
    assert d.dtype == np.float64 and d.shape == (4, 5)
    with pytest.raises(ValueError, match=r"depth is 10x10 pixels \(W x H\) but the image it must "
                                         r"be registered to is 320x240"):
        check_depth(np.ones((10, 10)), image_size=(240, 320))


def test_transposed_depth_is_refused():
    """A (W, H) depth for an (H, W) image has the same pixel count but other pixels: refused,
    not read (a check of the pixel count alone would let it through)."""
    with pytest.raises(ValueError, match=r"depth is 4x5 pixels \(W x H\) but the image it must "
                                         r"be registered to is 5x4"):
        check_depth(np.ones((5, 4)), image_size=(4, 5))
    det, depth = scene()
    assert depth.shape == (H, W) and H != W
    with pytest.raises(ValueError, match=rf"{H}x{W} pixels \(W x H\) but the image it must be "
                                         rf"registered to is {W}x{H}"):
        plan_robot_grasp(det, np.ascontiguousarray(depth.T), K, transform(), "book")


def test_depth_of_another_size_gives_no_grasp():
    """The issue's case: a 10x10 depth for a larger image. The nearest-pixel fallback used to
    read the wrong pixels and plan a grasp elsewhere; now nothing is returned."""
    det, _ = scene()
    small = np.full((10, 10), 0.8)
    for on_missing in ("raise", "nearest"):
        with pytest.raises(ValueError, match=r"10x10 pixels \(W x H\) but the image it must be "
                                             r"registered to is 160x120"):
            plan_robot_grasp(det, small, K, transform(), "book",
                             options=GraspOptions(on_missing_depth=on_missing))
    # the image size comes from the detections or from image_size=; without either, no grasp
    det.image_size = None
    with pytest.raises(ValueError, match=r"pass image_size=\(H, W\)"):
        plan_robot_grasp(det, small, K, transform(), "book")
    with pytest.raises(ValueError, match="160x120"):
        plan_robot_grasp(det, small, K, transform(), "book",
                         options=GraspOptions(image_size=(H, W)))


def test_unusable_depth_and_intrinsics_give_no_grasp():
    det, depth = scene()
    t = transform()
    with pytest.raises(ValueError, match="no valid pixel"):
        plan_robot_grasp(det, np.full((H, W), np.nan), K, t, "book",
                         options=GraspOptions(on_missing_depth="nearest"))
    with pytest.raises(ValueError, match="bool array"):
        plan_robot_grasp(det, depth > 0.9, K, t, "book")
    with pytest.raises(ValueError, match="unknown unit"):
        plan_robot_grasp(det, (np.nan_to_num(depth) * 1000).astype(np.uint16), K, t, "book")
    # intrinsics of another resolution: the principal point lies outside this image
    k2 = CameraIntrinsics(600.0, 600.0, 319.5, 239.5)
    with pytest.raises(ValueError, match=r"principal point \(319.5, 239.5\) lies outside the "
                                         r"160x120 image"):
        plan_robot_grasp(det, depth, k2, t, "book")
    with pytest.raises(TypeError, match="CameraIntrinsics"):
        plan_robot_grasp(det, depth, (300, 300, 79.5, 59.5), t, "book")


def test_depth_of_another_resolution_with_its_own_intrinsics():
    """Every other pixel of the registered depth (80x60), with its intrinsics: the same grasp as
    at full resolution, up to the coarser pixel grid; without them it is refused."""
    det, depth = scene()
    t = transform()
    full = plan_robot_grasp(det, depth, K, t, "book")
    half = depth[::2, ::2]
    kd = CameraIntrinsics(K.fx / 2, K.fy / 2, K.cx / 2, K.cy / 2)
    with pytest.raises(ValueError, match="80x60 pixels"):
        plan_robot_grasp(det, half, K, t, "book")
    g = plan_robot_grasp(det, half, K, t, "book", options=GraspOptions(depth_intrinsics=kd))
    assert g.object_index == full.object_index == 0 and g.grasp_index == full.grasp_index
    assert g.depth == pytest.approx(0.85)
    # the depth pixel lies in the box top (pixels 55..85 x 45..75 at full resolution)
    assert 55 <= 2 * g.pixel[0] <= 85 and 45 <= 2 * g.pixel[1] <= 75
    # one half-resolution pixel is 2 full pixels: 2 * 0.85 / 300 m
    np.testing.assert_allclose(g.position, full.position, atol=2 * 2 * 0.85 / 300)
    np.testing.assert_allclose(g.approach, full.approach, atol=1e-6)
    assert g.width == pytest.approx(full.width, rel=1e-9)      # from the image's intrinsics


def test_depth_pixels_in_image_maps_through_the_shared_rays():
    kd = CameraIntrinsics(150.0, 150.0, 39.75, 29.75)
    coords = depth_pixels_in_image((60, 80), kd, K)
    assert coords.shape == (60, 80, 2)
    # a camera-frame point projects to the same place through either camera
    p = np.array([0.1, -0.05, 0.9])
    ud, vd = project(p, kd)
    u, v = project(p, K)
    r, c = 10, 70
    np.testing.assert_allclose(coords[r, c], [K.fx * (c - kd.cx) / kd.fx + K.cx,
                                              K.fy * (r - kd.cy) / kd.fy + K.cy])
    np.testing.assert_allclose(
        [K.fx * (ud - kd.cx) / kd.fx + K.cx, K.fy * (vd - kd.cy) / kd.fy + K.cy], [u, v])
    # a rectangle around (u, v) in the image selects the depth pixels around (ud, vd)
    mask = rect_mask([u, v, 4, 4, 0], (60, 80), coords)
    rows, cols = np.nonzero(mask)
    assert mask.sum() > 0
    assert np.all(np.abs(cols - ud) <= 1.01) and np.all(np.abs(rows - vd) <= 1.01)


def test_calibration_refuses_bad_reference_points():
    cam = np.array([[0, 0, 1.0], [0.1, 0, 0.9], [0, 0.1, 1.1], [0.1, 0.1, 0.8]])
    uv = project(cam, K)
    z = cam[:, 2].copy()
    fit_camera_to_robot(uv, z, K, cam)                       # fine
    with pytest.raises(ValueError, match="depths must be positive and finite"):
        fit_camera_to_robot(uv, np.where(np.arange(4) == 1, -0.9, z), K, cam)
    with pytest.raises(ValueError, match="depths must be positive and finite"):
        fit_camera_to_robot(uv, np.where(np.arange(4) == 1, np.nan, z), K, cam)
    with pytest.raises(ValueError, match="arrays of numbers"):
        fit_camera_to_robot([["a", 1]] * 4, z, K, cam)
    with pytest.raises(ValueError, match="at least 4"):
        fit_camera_to_robot(uv[:3], z[:3], K, cam[:3])
    with pytest.raises(TypeError, match="CameraIntrinsics"):
        fit_camera_to_robot(uv, z, (300, 300, 80, 60), cam)


def test_detections_image_size_is_checked_and_kept():
    det, _ = scene()
    assert det.image_size == (H, W)
    assert det.subset([0, 2]).image_size == (H, W)
    for bad in ((120,), (0, 160), (120.5, 160)):
        with pytest.raises(ValueError, match="image_size must be"):
            Detections(boxes=det.boxes, classes=det.classes, scores=det.scores,
                       grasps=det.grasps, grasp_scores=det.grasp_scores,
                       relation_probs=det.relation_probs, class_names=det.class_names,
                       image_size=bad)


def test_nearest_depth_fallback_is_reported():
    det, depth = scene()
    t = transform()
    assert not plan_robot_grasp(det, depth, K, t, "book").depth_fallback
    far = np.full((H, W), np.nan)
    far[100:120, 0:20] = 1.0                       # valid only far from the box's grasps
    with pytest.raises(ValueError, match="no valid depth inside the grasp rectangle"):
        plan_robot_grasp(det, far, K, t, "book")
    g = plan_robot_grasp(det, far, K, t, "book",
                         options=GraspOptions(on_missing_depth="nearest"))
    assert g.depth_fallback and g.depth == 1.0
    assert 0 <= g.pixel[0] < 20 and 100 <= g.pixel[1] < 120
