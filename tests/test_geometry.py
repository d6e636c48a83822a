import dataclasses
import math
from pathlib import Path

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.geometry import (
    CameraConfig,
    cell_ground_points,
    encoder_resize,
    ground_homography,
    project_ground,
    project_trajectories,
    rollout_from_pose,
    rollout_unicycle,
    trajectory_mask,
    trajectory_masks,
)
from halo_jax.preferences import action_grid

JACKAL = CameraConfig.scand_jackal()
SPOT = CameraConfig.scand_spot()
DOCS_IMG = Path(__file__).resolve().parents[1] / "docs" / "img"
# Called eagerly, the mask code runs op by op and XLA compiles every op; jitted, each is one
# program, shared by the tests that call it with the same shapes (the camera is static).
masks_jit = jax.jit(trajectory_masks, static_argnums=1)
mask_jit = jax.jit(trajectory_mask, static_argnums=1, static_argnames=("horizon_s",))
grid_jit = jax.jit(action_grid)


def project_np(camera, pts):
    """Independent projection: build the camera pose explicitly, transform, divide."""
    p = camera.pitch_rad
    # Rows: camera x (right), y (down), z (forward) axes expressed in the robot frame.
    rot = np.array([[0, -1, 0], [-math.sin(p), 0, -math.cos(p)], [math.cos(p), 0, -math.sin(p)]])
    centre = np.array([camera.x_m, 0.0, camera.height_m])
    world = np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)
    cam = (world - centre) @ rot.T
    u = camera.fx * cam[:, 0] / cam[:, 2] + camera.cx
    v = camera.fy * cam[:, 1] / cam[:, 2] + camera.cy
    return np.stack([u, v], 1), cam[:, 2]


def test_presets():
    assert (JACKAL.fx, JACKAL.fy, JACKAL.cx, JACKAL.cy) == (640.0, 637.0, 640.0, 360.0)
    assert (JACKAL.width, JACKAL.height, JACKAL.height_m) == (1280, 720, 0.40)
    assert JACKAL.pitch_rad == pytest.approx(math.radians(12.5))
    assert SPOT.height_m == 0.76 and SPOT.pitch_rad == 0.0 and SPOT.x_m == 0.0
    with pytest.raises(ValueError, match="unknown camera preset"):
        CameraConfig.preset("husky-cam")


@pytest.mark.parametrize("camera", [JACKAL, SPOT, CameraConfig(500, 510, 300, 200, 640, 400, 1.1, 0.3, 0.2)])
def test_homography_matches_explicit_projection(camera):
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(1, 20, 50), rng.uniform(-5, 5, 50)], 1)
    H = np.asarray(ground_homography(camera), np.float64)
    hom = np.concatenate([pts, np.ones((50, 1))], 1) @ H.T
    uv = hom[:, :2] / hom[:, 2:]
    ref, depth = project_np(camera, pts)
    assert np.all(depth > 0)
    np.testing.assert_allclose(uv, ref, rtol=1e-4, atol=1e-2)


def test_homography_hand_values():
    # A level camera 0.76 m high sees the ground point 7.6 m ahead on its centre column,
    # fy * 0.76 / 7.6 = 63.7 px below the principal point.
    H = np.asarray(ground_homography(SPOT), np.float64)
    u, v, w = H @ np.array([7.6, 0.0, 1.0])
    assert u / w == pytest.approx(640.0, abs=1e-3)
    assert v / w == pytest.approx(360.0 + 63.7, abs=1e-3)
    # 1 m to the left at 10 m appears fx * 1 / 10 = 64 px left of centre.
    u, v, w = H @ np.array([10.0, 1.0, 1.0])
    assert u / w == pytest.approx(640.0 - 64.0, abs=1e-3)


def rollout_np(v, w, horizon, dt, sub=2000):
    """Euler integration with tiny sub-steps: an independent check of the exact arcs."""
    x = y = th = 0.0
    out = [(0.0, 0.0, 0.0)]
    h = dt / sub
    for _ in range(int(round(horizon / dt))):
        for _ in range(sub):
            x += v * math.cos(th + 0.5 * w * h) * h
            y += v * math.sin(th + 0.5 * w * h) * h
            th += w * h
        out.append((x, y, th))
    return np.array(out)


@pytest.mark.parametrize("v,w", [(1.0, 0.0), (1.2, 0.7), (0.5, -1.3), (0.8, 1e-7), (0.0, 1.0)])
def test_rollout_against_integration(v, w):
    poses = np.asarray(rollout_unicycle(jnp.array([v, w]), 3.0, 0.5))
    assert poses.shape == (7, 3)
    np.testing.assert_allclose(poses, rollout_np(v, w, 3.0, 0.5), atol=1e-4)


def test_rollout_stable_near_zero_omega():
    grad = jax.jit(jax.jacfwd(lambda a: rollout_unicycle(a, 2.0, 0.5)))(jnp.array([1.0, 0.0]))
    assert np.all(np.isfinite(np.asarray(grad)))
    # d y(T) / d omega at omega = 0 is v T^2 / 2.
    assert float(grad[-1, 1, 1]) == pytest.approx(2.0, rel=1e-4)
    straight = rollout_unicycle(jnp.array([1.0, 0.0]), 2.0, 0.5)
    almost = rollout_unicycle(jnp.array([1.0, 1e-6]), 2.0, 0.5)
    np.testing.assert_allclose(straight, almost, atol=1e-5)


def corridor_polygon(action, horizon=3.0, width=0.6, n=120):
    """Outline of the swept corridor in the robot frame (left edge out, right edge back)."""
    # 20 sub-steps of 1.25 ms already put the outline within micrometres of the exact arc (the
    # mid-step heading makes the error third order); 2000 would cost seconds of pure Python.
    poses = rollout_np(action[0], action[1], horizon, horizon / n, sub=20)
    normal = np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], 1)
    left = poses[:, :2] + 0.5 * width * normal
    right = poses[:, :2] - 0.5 * width * normal
    return np.concatenate([left, right[::-1]], 0)


def fillpoly_mask(camera, action, hw=(32, 32)):
    """OpenCV reference: project the corridor (clipped in front of the camera), fill, sample cell centres."""
    poly = corridor_polygon(action)
    # Keep the part of the corridor that is in front of the camera.
    poly = poly[poly[:, 0] > camera.x_m + 0.05]
    uv, _ = project_np(camera, poly)
    canvas = np.zeros((camera.height, camera.width), np.uint8)
    cv2.fillPoly(canvas, [np.round(uv * 8).astype(np.int32)], 1, shift=3)
    rows = ((np.arange(hw[0]) + 0.5) * camera.height / hw[0]).astype(int)
    cols = ((np.arange(hw[1]) + 0.5) * camera.width / hw[1]).astype(int)
    return canvas[np.ix_(rows, cols)].astype(np.float32)


def iou(a, b):
    inter = np.logical_and(a > 0.5, b > 0.5).sum()
    union = np.logical_or(a > 0.5, b > 0.5).sum()
    return inter / max(union, 1)


@pytest.mark.parametrize("reference", [(1.0, 0.0), (1.0, 0.5)], ids=["straight", "turning"])
def test_masks_match_fillpoly(reference):
    grid = np.asarray(grid_jit(jnp.array(reference)))
    masks = np.asarray(masks_jit(grid, JACKAL))
    assert masks.shape == (25, 32, 32) and masks.dtype == np.float32
    assert set(np.unique(masks)) <= {0.0, 1.0}
    ious = []
    for a, m in zip(grid, masks):
        if a[0] <= 0:
            continue  # in-place rotation: the corridor is under the robot, out of view
        ref = fillpoly_mask(JACKAL, a)
        ious.append(iou(m, ref))
    assert min(ious) >= 0.8, ious
    # Save the grid's masks for the docs: 5 x 5 tiles.
    tiles = masks.reshape(5, 5, 32, 32).transpose(0, 2, 1, 3).reshape(160, 160)
    DOCS_IMG.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(DOCS_IMG / f"masks_{'straight' if reference[1] == 0 else 'turning'}.png"),
                cv2.resize((tiles * 255).astype(np.uint8), (320, 320), interpolation=cv2.INTER_NEAREST))


def test_mask_semantics():
    straight = np.asarray(mask_jit(jnp.array([1.0, 0.0]), JACKAL))
    left = np.asarray(mask_jit(jnp.array([1.0, 0.8]), JACKAL))
    right = np.asarray(mask_jit(jnp.array([1.0, -0.8]), JACKAL))
    # The horizon of a camera pitched 12.5 deg down is at v = cy - fy tan(12.5 deg) = 218.8 px,
    # i.e. mask row 9 (rows of 22.5 px): nothing at or above it.
    horizon_row = int((360 - 637 * math.tan(math.radians(12.5))) // 22.5)
    assert straight[: horizon_row + 1].sum() == 0 and left[: horizon_row + 1].sum() == 0
    # A straight corridor is left-right symmetric about the centre column; turns are mirror images.
    np.testing.assert_array_equal(straight, straight[:, ::-1])
    np.testing.assert_array_equal(left, right[:, ::-1])
    # Left turns occupy the left half of the image (omega > 0 is left).
    assert left[:, :16].sum() > left[:, 16:].sum()
    # Standing still covers nothing; a longer horizon covers a superset.
    assert np.asarray(mask_jit(jnp.array([0.0, 0.0]), JACKAL)).sum() == 0
    short = np.asarray(mask_jit(jnp.array([1.0, 0.3]), JACKAL, horizon_s=1.5))
    long = np.asarray(mask_jit(jnp.array([1.0, 0.3]), JACKAL, horizon_s=3.0))
    assert np.all(long >= short) and long.sum() > short.sum()


def test_masks_vmapped_equal_loop():
    rng = np.random.default_rng(1)
    actions = np.stack([rng.uniform(-0.5, 2.0, (3, 4)), rng.uniform(-1.5, 1.5, (3, 4))], -1).astype(np.float32)
    batched = np.asarray(masks_jit(actions, SPOT))
    assert batched.shape == (3, 4, 32, 32)
    for idx in np.ndindex(3, 4):
        np.testing.assert_array_equal(batched[idx], np.asarray(mask_jit(actions[idx], SPOT)))


def test_cell_ground_points_roundtrip():
    points, valid = cell_ground_points(JACKAL)
    points, valid = np.asarray(points), np.asarray(valid)
    uv, depth = project_np(JACKAL, points[valid])
    assert np.all(depth > 0)
    jj, ii = np.meshgrid(np.arange(32), np.arange(32))
    centres = np.stack([(jj + 0.5) * 40, (ii + 0.5) * 22.5], -1)[valid]
    np.testing.assert_allclose(uv, centres, atol=1e-2)


def test_masks_jit_no_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(a):
        return trajectory_masks(a, JACKAL)

    rng = np.random.default_rng(2)
    for _ in range(3):
        f(jnp.asarray(rng.uniform(0, 1, (8, 25, 2)), jnp.float32)).block_until_ready()


def test_encoder_resize_keeps_dinov2s_ratio_and_is_encoder_views_default():
    # 256 / 224 by hand: 224 -> 256, 112 -> 128, 56 -> 64, 98 -> 112; 70 -> 80, 100 -> 114.29 -> 114.
    assert [encoder_resize(s) for s in (224, 112, 56, 98, 70, 100)] == [256, 128, 64, 112, 80, 114]
    for size in (224, 112, 56, 100):
        assert JACKAL.encoder_view(size) == JACKAL.center_cropped(size, encoder_resize(size))
    assert JACKAL.encoder_view(56, 80) == JACKAL.center_cropped(56, 80)
    assert JACKAL.encoder_view(56) != JACKAL.encoder_view(56, 80)


def test_encoder_view_matches_crop_of_resized_image():
    # Resizing 1280x720 to a 256 short side gives 455x256 (torchvision truncates); the centre
    # 224 crop starts at column round(231 / 2) = 116 and row 16.
    view = JACKAL.encoder_view()
    assert (view.width, view.height) == (224, 224)
    scaled = JACKAL.resized(455, 256)
    assert view.cx == pytest.approx(scaled.cx - 116) and view.cy == pytest.approx(scaled.cy - 16)
    assert view.fx == pytest.approx(640 * 455 / 1280) and view.fy == pytest.approx(637 * 256 / 720)
    # A ground point projects to the same place in the crop as in the resized image, shifted.
    H_view = np.asarray(ground_homography(view), np.float64)
    H_scaled = np.asarray(ground_homography(scaled), np.float64)
    p = np.array([4.0, 0.5, 1.0])
    a, b = H_view @ p, H_scaled @ p
    np.testing.assert_allclose(a[:2] / a[2], b[:2] / b[2] - np.array([116, 16]), atol=1e-3)
    # Without a separate resize, the short side goes straight to the crop size.
    assert JACKAL.center_cropped(224).fx == pytest.approx(640 * 398 / 1280)


def test_rollout_from_pose_moves_the_local_arc():
    pose = jnp.array([2.0, -1.0, 0.7])
    out = np.asarray(rollout_from_pose(pose, jnp.array([1.2, -0.4]), 2.0, 0.5))
    local = rollout_np(1.2, -0.4, 2.0, 0.5)[1:]
    c, s = math.cos(0.7), math.sin(0.7)
    expected = np.stack([2.0 + c * local[:, 0] - s * local[:, 1], -1.0 + s * local[:, 0] + c * local[:, 1],
                         0.7 + local[:, 2]], 1)
    assert out.shape == (4, 3)
    np.testing.assert_allclose(out, expected, atol=1e-4)


def test_project_ground_hand_computed_pinhole():
    # Level camera 1 m up, f = 100 px, principal point (50, 40): the ground point 2 m ahead and
    # 0.5 m left lies at Xc = -0.5 (right is -y), Yc = 1 (down), Zc = 2, so
    # u = 50 + 100 * (-0.5 / 2) = 25 and v = 40 + 100 * (1 / 2) = 90.
    cam = CameraConfig(100.0, 100.0, 50.0, 40.0, 100, 80, 1.0, 0.0)
    uv, depth = project_ground(jnp.array([[2.0, 0.5], [4.0, 0.0]]), cam)
    np.testing.assert_allclose(np.asarray(uv), [[25.0, 90.0], [50.0, 65.0]], atol=1e-4)
    np.testing.assert_allclose(np.asarray(depth), [2.0, 4.0], atol=1e-6)
    # Pitched down by atan(1 / 2): the point 2 m ahead is on the optical axis, at the principal
    # point, at depth sqrt(1 + 4); a camera 0.5 m forward of the origin sees it 0.5 m closer.
    pitched = dataclasses.replace(cam, pitch_rad=math.atan2(1.0, 2.0))
    uv, depth = project_ground(jnp.array([2.0, 0.0]), pitched)
    np.testing.assert_allclose(np.asarray(uv), [50.0, 40.0], atol=1e-4)
    np.testing.assert_allclose(float(depth), math.sqrt(5.0), rtol=1e-6)
    forward = dataclasses.replace(cam, x_m=0.5)
    _, depth = project_ground(jnp.array([2.0, 0.0]), forward)
    np.testing.assert_allclose(float(depth), 1.5, rtol=1e-6)
    # Behind the camera the depth is negative (callers drop those points).
    _, depth = project_ground(jnp.array([-1.0, 0.0]), cam)
    assert float(depth) < 0


def test_project_trajectories_is_the_arc_projected():
    cam = CameraConfig(100.0, 100.0, 50.0, 40.0, 100, 80, 1.0, 0.0)
    actions = jnp.array([[1.0, 0.0], [0.5, 0.4]])
    uv, depth = project_trajectories(actions, cam, horizon_s=2.0, dt=0.5)
    assert uv.shape == (2, 5, 2) and depth.shape == (2, 5)
    # Straight ahead at 1 m/s: at t = 2 s the point (2, 0) is at (50, 90), depth 2.
    np.testing.assert_allclose(np.asarray(uv[0, -1]), [50.0, 90.0], atol=1e-4)
    np.testing.assert_allclose(np.asarray(depth[0]), [0.0, 0.5, 1.0, 1.5, 2.0], atol=1e-6)
    poses = rollout_unicycle(actions[1], 2.0, 0.5)
    uv1, _ = project_ground(poses[:, :2], cam)
    np.testing.assert_allclose(np.asarray(uv[1]), np.asarray(uv1), atol=1e-4)
    # Against the independent projection of this file (the Jackal camera, pitched).
    uvj, dj = project_trajectories(actions, JACKAL)
    pts = np.asarray(jax.vmap(lambda a: rollout_unicycle(a))(actions)[..., :2]).reshape(-1, 2)
    ref, ref_depth = project_np(JACKAL, pts)
    np.testing.assert_allclose(np.asarray(dj).reshape(-1), ref_depth, rtol=1e-5, atol=1e-5)
    ok = ref_depth > 0.1
    np.testing.assert_allclose(np.asarray(uvj).reshape(-1, 2)[ok], ref[ok], rtol=1e-4, atol=1e-2)


@pytest.mark.parametrize("call,match", [
    (lambda: rollout_unicycle(jnp.array([1, 0])), "float"),                   # int action
    (lambda: rollout_unicycle(jnp.array([[1.0, 0.0]])), "shape"),
    (lambda: rollout_from_pose(jnp.zeros(2), jnp.array([1.0, 0.0]), 1.0, 0.5), "shape"),
    (lambda: trajectory_mask(jnp.array([1.0, 0.0, 0.0]), JACKAL), "shape"),
    (lambda: trajectory_masks(jnp.zeros((4, 3)), JACKAL), "2"),
    (lambda: trajectory_masks(jnp.zeros((4, 2), jnp.int32), JACKAL), "float"),
    (lambda: project_ground(jnp.zeros((3, 2), bool), JACKAL), "float"),
    (lambda: project_trajectories(jnp.zeros(2), JACKAL), "rank"),
])
def test_wrong_rank_or_dtype_is_refused(call, match):
    with pytest.raises(AssertionError, match=match):
        call()
