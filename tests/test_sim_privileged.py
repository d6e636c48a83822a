import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.sim import families as F
from halo_jax.sim import world as W
from halo_jax.sim.loop import SimConfig, make_episode
from halo_jax.sim.privileged import (FEATURE_DIM, N_CLASSES, PrivilegedConfig, PrivilegedEncoder, geometry_trace,
                                     pool_geometry, trace_privileged_features)
from halo_jax.sim.render import GLASS, OBSTACLE, PEDESTRIAN, SKY, default_camera, render_geometry

pytestmark = pytest.mark.usefixtures("fast_compile")  # see tests/conftest.py

CAM = default_camera(size=56)          # 4 x 4 patches of 14 px
POSE = (2.0, 8.03, 0.0)                # off the wall / glass seam, so no pixel's ray grazes it


def _scene():
    """A tall wall fills the upper left of the view, a low glass pane the right, a pedestrian
    stands in front of the pane; sidewalk straight ahead on grass."""
    b = F.WorldBuilder(W.WorldShape(raster_hw=(64, 64), cell_m=0.25, max_boxes=4, max_cylinders=2, max_pedestrians=2),
                       np.random.default_rng(0))
    b.paint(W.SIDEWALK, 0.0, 7.0, 16.0, 9.0)
    b.box(5.1, 9.5, 0.1, 1.5, 3.0, (200, 60, 60))                      # front face x = 5, y in [8, 11]
    b.box(7.05, 6.0, 0.05, 2.0, 1.0, (170, 200, 210), glass=True)      # front face x = 7, y in [4, 8]
    b.ped(4.5, 6.8, 0.0, 0.0)
    return b.build(start=POSE, goal=(14.0, 8.0), family="sidewalk")


def _reference(world, pose, cam):
    """Per-pixel NumPy ray caster (float64 loops, axis-aligned boxes, no culling): depth, class."""
    with np.errstate(divide="ignore", invalid="ignore"):  # axis-parallel rays: slabs of +-inf, as intended
        return _cast(world, pose, cam)


def _cast(world, pose, cam):
    w = {k: np.asarray(v) for k, v in vars(world).items()}
    x, y, yaw = pose
    o = np.array([x + cam.x_m * math.cos(yaw), y + cam.x_m * math.sin(yaw), cam.height_m])
    p = cam.pitch_rad
    fwd, right, down = np.array([math.cos(p), 0, -math.sin(p)]), np.array([0, -1.0, 0]), np.array([-math.sin(p), 0,
                                                                                                      -math.cos(p)])
    depth = np.full((cam.height, cam.width), np.inf)
    cls = np.full((cam.height, cam.width), SKY)
    for r in range(cam.height):
        for c in range(cam.width):
            d = fwd + (c + 0.5 - cam.cx) / cam.fx * right + (r + 0.5 - cam.cy) / cam.fy * down
            assert yaw == 0.0
            hits = []  # (t, class)
            for i in np.flatnonzero(w["box_valid"]):
                lo, hi = 1e-4, np.inf
                for ax in range(2):
                    a = (w["box_center"][i][ax] - w["box_half"][i][ax] - o[ax]) / d[ax]
                    b = (w["box_center"][i][ax] + w["box_half"][i][ax] - o[ax]) / d[ax]
                    lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
                za, zb = (w["box_height"][i] - o[2]) / d[2], -o[2] / d[2]
                lo, hi = max(lo, min(za, zb)), min(hi, max(za, zb))
                if lo <= hi:
                    hits.append((lo, GLASS if w["box_glass"][i] else OBSTACLE))
            for i in np.flatnonzero(w["ped_valid"]):
                m = o[:2] - w["ped_pos"][i]
                a, b, cc = d[0] ** 2 + d[1] ** 2, d[:2] @ m, m @ m - w["ped_radius"][i] ** 2
                disc = b * b - a * cc
                if disc >= 0:
                    t0 = (-b - math.sqrt(disc)) / a
                    zt = o[2] + t0 * d[2]
                    if t0 > 0 and 0 <= zt <= w["ped_height"][i]:
                        hits.append((t0, PEDESTRIAN))
            if d[2] < 0:
                t = -o[2] / d[2]
                gx, gy = o[0] + t * d[0], o[1] + t * d[1]
                j = int(np.clip(np.floor(gx / 0.25), 0, 63))
                i = int(np.clip(np.floor(gy / 0.25), 0, 63))
                hits.append((t, int(w["terrain"][i, j])))
            if hits:
                t, k = min(hits)
                depth[r, c], cls[r, c] = t * np.linalg.norm(d), k
    return depth, cls


@pytest.fixture(scope="module")
def scene():
    world = _scene()
    depth, surface = jax.jit(lambda w, p: render_geometry(w, p, CAM))(world, jnp.asarray(POSE, jnp.float32))
    return world, np.asarray(depth), np.asarray(surface)


def test_geometry_matches_ray_caster(scene):
    world, depth, surface = scene
    # Called outside a trace, render_geometry runs its own compiled frame: the same geometry.
    eager_d, eager_s = render_geometry(world, jnp.asarray(POSE, jnp.float32), CAM)
    np.testing.assert_array_equal(np.asarray(eager_d), depth)
    np.testing.assert_array_equal(np.asarray(eager_s), surface)
    ref_d, ref_c = _reference(world, POSE, CAM)
    assert depth.shape == surface.shape == (56, 56) and depth.dtype == np.float32 and surface.dtype == np.int32
    # Every class of the scene shows up (the test is not vacuous).
    assert set(np.unique(ref_c)) == {W.GRASS, W.SIDEWALK, OBSTACLE, GLASS, PEDESTRIAN, SKY}
    # Float32 vs float64 may flip a pixel exactly on a silhouette or a raster edge; nothing more.
    same = surface == ref_c
    assert same.mean() > 0.998, np.argwhere(~same)
    np.testing.assert_array_equal(np.isinf(depth[same]), np.isinf(ref_d[same]))
    fin = same & np.isfinite(ref_d)
    np.testing.assert_allclose(depth[fin], ref_d[fin], rtol=1e-4)


def test_patches_pool_known_geometry(scene):
    _, depth, surface = scene
    cfg = PrivilegedConfig(image_size=56)
    feats = np.asarray(jax.jit(lambda d, s: pool_geometry(d, s, cfg))(depth, surface))
    assert feats.shape == (16, FEATURE_DIM) == (16, 4 + N_CLASSES)
    # Brute-force pooling: patch (pr, pc) covers rows 14 pr .. and columns 14 pc .., row-major.
    for pr in range(4):
        for pc in range(4):
            dd = np.minimum(depth[14 * pr:14 * pr + 14, 14 * pc:14 * pc + 14], 30.0).ravel() / 30.0
            cc = surface[14 * pr:14 * pr + 14, 14 * pc:14 * pc + 14].ravel()
            want = [dd.mean(), dd.min(), dd.max(), dd.std()] + [np.mean(cc == k) for k in range(N_CLASSES)]
            np.testing.assert_allclose(feats[4 * pr + pc], want, rtol=1e-5, atol=1e-6)
    # The wall (front face 3 m ahead, left of the seam) fills the two upper left patches: all
    # obstacle, depth between the face's nearest point (3 m) and its farthest corner seen.
    for k in (0, 1):
        assert feats[k, 4 + OBSTACLE] == 1.0
        assert 3.0 / 30 <= feats[k, 1] <= feats[k, 0] <= feats[k, 2] < 4.0 / 30
    # Right of the seam, the low pane (5 m ahead) with sky above it (depth scaled to exactly 1);
    # the pedestrian at the right edge, in front of the pane.
    assert feats[2, 4 + SKY] > 0.4 and feats[2, 4 + GLASS] > 0.3 and feats[2, 2] == 1.0
    assert feats[6, 4 + GLASS] > 0.3 and 5.0 / 30 <= feats[6, 2] < 6.0 / 30
    assert feats[3, 4 + PEDESTRIAN] > 0.2 and feats[7, 4 + PEDESTRIAN] > 0.2
    assert all(feats[k, 4 + PEDESTRIAN] == 0 for k in (0, 1, 2, 4, 5, 6))
    # The bottom row sees only ground (grass and sidewalk), within 3 m.
    for k in range(12, 16):
        assert feats[k, 4 + W.GRASS] + feats[k, 4 + W.SIDEWALK] == pytest.approx(1.0)
        assert feats[k, 2] < 3.0 / 30


def test_closed_loop_geometry_mode_and_encoder(scene):
    world = scene[0]
    enc = PrivilegedEncoder(PrivilegedConfig(image_size=56))
    assert enc.out_shape == (16, FEATURE_DIM) and enc.name == "privileged" and len(enc.weights_sha256) == 64
    cfg = SimConfig(camera=CAM, image_mode="geometry", max_steps=3, record_images=True)

    def policy(obs, carry):
        feats = enc(obs.image[None])[0]
        return jnp.array([0.5, 0.2]) + 0.0 * feats.sum(), carry

    final, trace, _ = jax.jit(make_episode(policy, cfg))(world, jnp.float32(0), jax.random.key(0))
    assert trace.image.shape == (3, 56, 56, 2) and trace.image.dtype == jnp.float32
    # The observation is render_geometry at the step's pose and pedestrians, and the drive moved.
    assert float(jnp.abs(trace.pose[-1] - trace.pose[0]).sum()) > 0.01
    d, s = geometry_trace(world, trace.pose, trace.ped_pos, CAM)
    # The loop's render and `geometry_trace` are two programs: depths agree to float32 rounding
    # (a wrong pose or pedestrian moves them by centimetres); surface classes exactly.
    np.testing.assert_allclose(np.asarray(trace.image[..., 0]), d, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(trace.image[..., 1]), s.astype(np.float32))
    # The encoder of the loop's images equals the drive's features computed offline.
    f_loop = np.asarray(enc(trace.image))
    f_trace = trace_privileged_features(world, trace.pose, trace.ped_pos, CAM, chunk=2)
    assert f_trace.shape == (3, 16, FEATURE_DIM)
    np.testing.assert_allclose(f_loop, f_trace, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="geometry"):
        enc(jnp.zeros((1, 56, 56, 3), jnp.uint8))
    with pytest.raises(ValueError, match="image_mode"):
        SimConfig(image_mode="depth")


def test_recorded_drive_features_match_its_steps(tmp_path):
    from halo_jax.data.episode import read_episode
    from halo_jax.data.extract import ExtractConfig, extract_bag
    from halo_jax.errors import InputError
    from halo_jax.sim.privileged import episode_privileged_features
    from halo_jax.sim.record import record_drive

    world = _scene()
    cfg = SimConfig(camera=None, max_steps=12)
    _, trace, _ = jax.jit(make_episode(lambda obs, c: (jnp.array([0.6, 0.3]), c), cfg))(world, jnp.float32(0),
                                                                                      jax.random.key(0))
    bag = record_drive(tmp_path / "d_Jackal.bag", world, trace, 12, default_camera(size=32), dt=cfg.dt)
    res = extract_bag(bag, tmp_path / "eps", ExtractConfig(rate_hz=5.0), robot="jackal")
    ep_dir = tmp_path / "eps" / res.episodes[0]
    stamps = read_episode(ep_dir).stamps
    k = np.rint((stamps - stamps[0]) / cfg.dt).astype(int)
    assert len(k) >= 5 and k[-1] > k[0]
    feats = episode_privileged_features(ep_dir, bag, CAM, chunk=4)
    want = trace_privileged_features(world, np.asarray(trace.pose)[k], np.asarray(trace.ped_pos)[k], CAM)
    assert feats.shape == (len(k), 16, FEATURE_DIM) and feats.dtype == np.float32
    np.testing.assert_allclose(feats, want, rtol=1e-6, atol=1e-7)
    assert not np.allclose(feats[0], feats[-1])  # the frames differ: the drive turned
    # No sidecar, or an episode of another drive: refused with the file named.
    (tmp_path / "d_Jackal.bag.sim.npz").rename(tmp_path / "gone.npz")
    with pytest.raises(InputError, match="sidecar"):
        episode_privileged_features(ep_dir, bag, CAM)
    (tmp_path / "gone.npz").rename(tmp_path / "d_Jackal.bag.sim.npz")
    short = record_drive(tmp_path / "s_Jackal.bag", world, trace, 3, default_camera(size=32), dt=cfg.dt)
    with pytest.raises(InputError, match="do not belong"):
        episode_privileged_features(ep_dir, short, CAM)
