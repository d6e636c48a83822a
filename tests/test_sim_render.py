import math

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.geometry import CameraConfig
from halo_jax.sim import families as F
from halo_jax.sim import world as W
from halo_jax.sim.render import RenderConfig, _first_min, default_camera, render


def _scene():
    """A hand-made scene: a wall ahead, a glass pane, a textured bush, a pole and a pedestrian."""
    b = F.WorldBuilder(W.WorldShape(raster_hw=(64, 64), cell_m=0.25, max_boxes=6, max_cylinders=4, max_pedestrians=2),
                   np.random.default_rng(0))
    b.paint(W.SIDEWALK, 0.0, 6.0, 16.0, 10.0)
    b.box(12.0, 8.0, 0.2, 3.0, 2.0, (200, 60, 60))                      # wall across the path
    b.box(6.0, 7.0, 0.05, 0.8, 1.5, (170, 200, 210), glass=True)        # glass pane, left-ish
    b.box(8.0, 9.3, 0.6, 0.3, 0.5, (60, 60, 200), yaw=0.4)             # low rotated box (top visible)
    b.cyl(7.0, 8.9, 0.5, 0.9, (40, 110, 30), texture=0.35)              # bush
    b.cyl(9.0, 6.8, 0.08, 3.0, (90, 92, 98))                            # pole
    b.ped(10.0, 7.6, 0.0, 0.0)
    return b.build(start=(3.0, 8.0, 0.0), goal=(14.0, 8.0), family="sidewalk")


def _hash(ix, iy, iz):
    ix, iy, iz = (np.asarray(a, np.int64).astype(np.uint32) for a in (ix, iy, iz))
    with np.errstate(over="ignore"):
        h = (ix * np.uint32(73856093)) ^ (iy * np.uint32(19349663)) ^ (iz * np.uint32(83492791))
        h = h ^ (h >> np.uint32(13))
        h = h * np.uint32(0x5BD1E995)
        h = h ^ (h >> np.uint32(15))
    return float(h & np.uint32(0xFFFF)) / 32768.0 - 1.0


def _reference(world, pose, cam: CameraConfig, cfg: RenderConfig):
    """Per-pixel NumPy ray caster (float64, plain loops, no culling)."""
    w = {k: np.asarray(v, np.float64) if np.asarray(v).dtype.kind == "f" else np.asarray(v) for k, v in vars(world).items()}
    x, y, yaw = (float(a) for a in pose)
    cy_, sy_ = math.cos(yaw), math.sin(yaw)
    o = np.array([x + cam.x_m * cy_, y + cam.x_m * sy_, cam.height_m])
    sun = np.asarray(cfg.sun) / np.linalg.norm(cfg.sun)
    p = cam.pitch_rad
    fwd = np.array([math.cos(p), 0, -math.sin(p)])
    right = np.array([0, -1.0, 0])
    down = np.array([-math.sin(p), 0, -math.cos(p)])
    img = np.zeros((cam.height, cam.width, 3))
    prims = []  # (kind, index)
    prims += [("box", i) for i in np.flatnonzero(w["box_valid"])]
    prims += [("cyl", i) for i in np.flatnonzero(w["cyl_valid"])]
    prims += [("ped", i) for i in np.flatnonzero(w["ped_valid"])]
    shade = lambda n: cfg.ambient + (1 - cfg.ambient) * max(float(n @ sun), 0.0)  # noqa: E731
    for r in range(cam.height):
        for c in range(cam.width):
            xn = (c + 0.5 - cam.cx) / cam.fx
            yn = (r + 0.5 - cam.cy) / cam.fy
            dr = fwd + xn * right + yn * down
            d = np.array([cy_ * dr[0] - sy_ * dr[1], sy_ * dr[0] + cy_ * dr[1], dr[2]])
            hits = []  # (t, kind, i, normal)
            for kind, i in prims:
                if kind == "box":
                    ctr, half, byaw, hgt = w["box_center"][i], w["box_half"][i], w["box_yaw"][i], w["box_height"][i]
                    rot = np.array([[math.cos(byaw), math.sin(byaw)], [-math.sin(byaw), math.cos(byaw)]])
                    ol, dl = rot @ (o[:2] - ctr), rot @ d[:2]
                    t_in, t_out, n_in = -np.inf, np.inf, None
                    for ax in range(2):
                        if abs(dl[ax]) < 1e-9:
                            if abs(ol[ax]) > half[ax]:
                                t_in, t_out = np.inf, -np.inf
                            continue
                        ta, tb = (-half[ax] - ol[ax]) / dl[ax], (half[ax] - ol[ax]) / dl[ax]
                        lo, hi = min(ta, tb), max(ta, tb)
                        if lo > t_in:
                            nl = np.zeros(2)
                            nl[ax] = -np.sign(dl[ax])
                            t_in, n_in = lo, rot.T @ nl
                        t_out = min(t_out, hi)
                    zt = (hgt - o[2]) / d[2] if d[2] < 0 else np.inf
                    zlo = zt if d[2] < 0 else -np.inf
                    zhi = -o[2] / d[2] if d[2] < 0 else ((hgt - o[2]) / d[2] if d[2] > 0 else np.inf)
                    entry, exit_ = max(t_in, zlo), min(t_out, zhi)
                    if entry <= exit_ and entry > 1e-4:
                        normal = np.array([*n_in, 0.0]) if t_in >= zlo else np.array([0, 0, 1.0])
                        hits.append((entry, kind, i, normal))
                else:
                    key = "cyl" if kind == "cyl" else "ped"
                    ctr = w[f"{key}_center"][i] if kind == "cyl" else w["ped_pos"][i]
                    rad, hgt = w[f"{key}_radius"][i], w[f"{key}_height"][i]
                    m = o[:2] - ctr
                    a, bb, cc = d[:2] @ d[:2], 2 * m @ d[:2], m @ m - rad ** 2
                    disc = bb * bb - 4 * a * cc
                    if disc < 0:
                        continue
                    t0, t1 = (-bb - math.sqrt(disc)) / (2 * a), (-bb + math.sqrt(disc)) / (2 * a)
                    zlo = (hgt - o[2]) / d[2] if d[2] < 0 else -np.inf
                    zhi = -o[2] / d[2] if d[2] < 0 else ((hgt - o[2]) / d[2] if d[2] > 0 else np.inf)
                    entry, exit_ = max(t0, zlo), min(t1, zhi)
                    if entry <= exit_ and entry > 1e-4:
                        ph = o[:2] + entry * d[:2] - ctr
                        normal = np.array([*(ph / rad), 0.0]) if t0 >= zlo else np.array([0, 0, 1.0])
                        hits.append((entry, kind, i, normal))
            t_ground = -o[2] / d[2] if d[2] < 0 else np.inf
            opaque = [h for h in hits if not (h[1] == "box" and w["box_glass"][h[2]])]
            near = min([h for h in opaque if h[0] < t_ground], default=None, key=lambda h: h[0])
            if near is not None:
                t, kind, i, n = near
                hp = o + t * d
                if kind == "box":
                    col = w["box_rgb"][i] * shade(n)
                elif kind == "cyl":
                    tex = _hash(math.floor(hp[0] / 0.08), math.floor(hp[1] / 0.08), math.floor(hp[2] / 0.08))
                    col = w["cyl_rgb"][i] * (1 + w["cyl_texture"][i] * tex) * shade(n)
                else:
                    rz = hp[2] / w["ped_height"][i]
                    base = w["ped_rgb"][i]
                    base = np.array([0.80, 0.64, 0.52]) if rz > 0.86 else (base * 0.35 + 0.08 if rz < 0.47 else base)
                    col = base * shade(n)
                t_near = t
            elif d[2] < 0:
                g = o + t_ground * d
                j = int(np.clip(math.floor(g[0] / w["cell_m"]), 0, w["terrain"].shape[1] - 1))
                ii = int(np.clip(math.floor(g[1] / w["cell_m"]), 0, w["terrain"].shape[0] - 1))
                grain = _hash(math.floor(g[0] / cfg.grain_m), math.floor(g[1] / cfg.grain_m), 0)
                col = w["terrain_rgb"][ii, j] / 255.0 * (1 + cfg.grain * grain) * (cfg.ambient + (1 - cfg.ambient) * sun[2])
                t_near = t_ground
            else:
                s = math.sqrt(min(max(d[2] / np.linalg.norm(d), 0), 1))
                col = w["sky_rgb"][1] * (1 - s) + w["sky_rgb"][0] * s
                t_near = np.inf
            panes = sorted([h for h in hits if h[1] == "box" and w["box_glass"][h[2]] and h[0] < t_near], key=lambda h: h[0])
            if panes:
                keep = (1 - cfg.glass_alpha) ** len(panes)
                col = col * keep + np.asarray(cfg.glass_tint) * (1 - keep)
                n = panes[0][3]
                dn = d / np.linalg.norm(d)
                refl = dn - 2 * (dn @ n) * n
                s = math.sqrt(min(max(refl[2], 0), 1))
                fres = 0.08 + cfg.reflection * (1 - abs(dn @ n)) ** 2
                col = col * (1 - fres) + (w["sky_rgb"][1] * (1 - s) + w["sky_rgb"][0] * s) * fres
            img[r, c] = col * w["light"]
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def test_renderer_matches_numpy_per_pixel_reference():
    world = _scene()
    cfg = RenderConfig()
    cam = CameraConfig.scand_jackal().resized(32, 24)
    for pose in [(3.0, 8.0, 0.0), (4.5, 7.2, 0.35)]:
        got = np.asarray(jax.jit(lambda w, p: render(w, p, cam, None, cfg))(world, jnp.asarray(pose)))
        ref = _reference(world, pose, cam, cfg)
        diff = np.abs(got.astype(int) - ref.astype(int)).max(-1)
        # Edge pixels may flip between two surfaces under float32; everything else agrees to rounding.
        assert np.mean(diff <= 2) >= 0.97, (pose, np.mean(diff <= 2))
        assert np.mean(diff) < 2.0


def test_renderer_without_boxes_matches_the_reference():
    # No box in view: the renderer skips the box intersections (a branch), and the frame is
    # still the ray caster's, which tests every primitive.
    world = _scene()
    world = world.replace(box_valid=jnp.zeros_like(world.box_valid))
    cfg = RenderConfig()
    cam = CameraConfig.scand_jackal().resized(32, 24)
    pose = (4.5, 7.2, 0.35)
    got = np.asarray(jax.jit(lambda w, p: render(w, p, cam, None, cfg))(world, jnp.asarray(pose)))
    diff = np.abs(got.astype(int) - _reference(world, pose, cam, cfg).astype(int)).max(-1)
    assert np.mean(diff <= 2) >= 0.97 and np.mean(diff) < 2.0
    # Not a blank frame: with its boxes the scene differs from it in part of the image only
    # (where the wall, the pane and the low box are), the rest is drawn the same.
    full = np.asarray(jax.jit(lambda w, p: render(w, p, cam, None, cfg))(_scene(), jnp.asarray(pose)))
    assert 0.02 < np.mean(np.any(got != full, -1)) < 0.9


def test_first_min_is_argmin_and_its_value_with_ties():
    rng = np.random.default_rng(0)
    # Small integers: many ties, which argmin breaks towards the lower index.
    a = jnp.asarray(rng.integers(0, 3, (4, 6, 50)).astype(np.float32))
    b = jnp.asarray(rng.integers(0, 2, (4, 6, 50)).astype(np.float32))
    for (t, k), x in zip(jax.jit(_first_min)((a, b)), (a, b)):
        ref = np.argmin(np.asarray(x), 1)
        np.testing.assert_array_equal(np.asarray(k), ref)
        np.testing.assert_array_equal(np.asarray(t), np.asarray(x).min(1))
    (t, k), = _first_min((jnp.full((1, 3, 2), 7.0),))
    np.testing.assert_array_equal(np.asarray(k), [[0, 0]])


def test_scene_content_is_where_it_should_be():
    world = _scene()
    cam = CameraConfig.scand_jackal().resized(64, 36)
    fn = jax.jit(lambda w, p, k: render(w, p, cam, k))
    img = np.asarray(jax.jit(lambda w, p: render(w, p, cam))(world, jnp.asarray([3.0, 8.0, 0.0])))
    # The red wall straight ahead fills the image centre above the ground's far edge.
    centre = img[7:11, 29:33].reshape(-1, 3).astype(int)
    assert np.all(centre[:, 0] > centre[:, 2] + 40)
    # Nothing above the wall's top edge but sky (blue above red and green).
    sky = img[0:3].reshape(-1, 3).astype(int)
    assert np.all(sky[:, 2] > sky[:, 0])
    # Low light darkens and noise perturbs, deterministically per key.
    dark = world.replace(light=jnp.float32(0.3), noise=jnp.float32(0.05))
    a = np.asarray(fn(dark, jnp.asarray([3.0, 8.0, 0.0]), jax.random.key(1)))
    b = np.asarray(fn(dark, jnp.asarray([3.0, 8.0, 0.0]), jax.random.key(1)))
    np.testing.assert_array_equal(a, b)
    assert a.mean() < 0.5 * img.mean()


def test_sensor_noise_only_where_the_world_has_noise():
    # A noise-free world draws no noise (a branch per frame): with a key it renders exactly the
    # key-less frame; a noisy world in the same batch still gets its own key's noise.
    world = _scene()
    cam = CameraConfig.scand_jackal().resized(64, 36)
    pose = jnp.asarray([3.0, 8.0, 0.0])
    clean = world.replace(light=jnp.float32(0.6), noise=jnp.float32(0.0))
    noisy = clean.replace(noise=jnp.float32(0.05))
    keyless = np.asarray(jax.jit(lambda w, p: render(w, p, cam))(clean, pose))
    one = jax.jit(lambda w, p, k: render(w, p, cam, k))
    np.testing.assert_array_equal(np.asarray(one(clean, pose, jax.random.key(3))), keyless)
    alone = np.asarray(one(noisy, pose, jax.random.key(4)))
    # Called outside a trace, render runs its own compiled frame: the same pixels.
    np.testing.assert_array_equal(np.asarray(render(clean, pose, cam)), keyless)
    np.testing.assert_array_equal(np.asarray(render(noisy, pose, cam, jax.random.key(4))), alone)
    diff = alone.astype(int) - keyless.astype(int)
    assert np.mean(diff != 0) > 0.5 and 4.0 < diff.std() < 20.0  # N(0, 0.05) x 255 = 12.75, clipped
    both = W.stack_worlds([clean, noisy])
    keys = jnp.stack([jax.random.key(3), jax.random.key(4)])
    imgs = np.asarray(jax.jit(jax.vmap(lambda w, k: render(w, pose, cam, k)))(both, keys))
    np.testing.assert_array_equal(imgs[0], keyless)
    np.testing.assert_array_equal(imgs[1], alone)


def test_render_vmaps_over_worlds_and_poses():
    ws = W.stack_worlds([F.make_world("sidewalk", s) for s in range(2)])
    cam = default_camera(size=32)
    fn = lambda w, p: render(w, p, cam)  # noqa: E731
    imgs = jax.jit(jax.vmap(fn))(ws, ws.start)
    assert imgs.shape == (2, 32, 32, 3) and imgs.dtype == jnp.uint8
    one = jax.jit(fn)(W.unstack_world(ws, 1), ws.start[1])
    diff = np.abs(np.asarray(imgs[1]).astype(int) - np.asarray(one).astype(int))
    assert np.mean(diff > 1) < 0.01  # jit vs eager float32 rounding at surface edges only
