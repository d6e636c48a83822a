"""Camera renderer: a pinhole camera on the robot looking at a `World`.

Per pixel (all pixels at once, no loops):
  * ground: the inverse of `halo_jax.geometry.ground_homography(camera)` maps the pixel to the
    ground point it sees (robot frame), which is moved into the world frame and looked up in the
    terrain raster (nearest cell), with a fine procedural grain on top;
  * obstacles and pedestrians: vertical prisms (boxes, cylinders) intersected with the pixel's
    ray by the slab method (the 2-D footprint slab or circle, and the height slab [0, h]); the
    nearest hit in front of the ground wins (depth ordering);
  * glass boxes are not opaque: every pane in front of the nearest opaque surface tints what is
    behind it (alpha per pane) and the nearest pane adds a view-dependent reflection of the sky;
  * nothing hit above the horizon: a sky (or ceiling) gradient;
  * lighting: Lambert shading with an ambient term, scaled by the world's light level; low light
    adds Gaussian sensor noise of the world's noise level (when a key is given).

The image is cut into vertical strips `strip_px` wide; per strip only the `max_boxes` /
`max_circles` nearest primitives whose bounding circles overlap the strip's range of ray
directions are intersected (static sizes, exact unless more than that many overlap one strip),
which keeps a 224 x 224 frame cheap. Camera pose: the optical centre sits
`camera.x_m` ahead of the robot origin at `camera.height_m`, pitched down by `camera.pitch_rad`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.geometry import CameraConfig, ground_homography

__all__ = ["RenderConfig", "default_camera", "render", "render_geometry", "pixel_rays", "hash_unit", "SURFACE_NAMES",
           "OBSTACLE", "GLASS", "PEDESTRIAN", "SKY"]

_EPS = 1e-6
_BIG = 1e9


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Renderer settings (all ours).

    Attributes:
      strip_px: width of the vertical image strips primitives are culled per (pixels, default 8).
      max_boxes: boxes intersected per strip, the nearest overlapping it (default 6).
      max_circles: cylinders + pedestrians intersected per strip, the nearest overlapping it (default 6).
      draw_range_m: primitives farther than this are not drawn (m, default 30).
      ambient: ambient light fraction (default 0.55).
      sun: direction towards the light, world frame (normalised inside; default (0.4, 0.3, 0.86)).
      glass_alpha: opacity of one glass pane (default 0.3).
      glass_tint: colour a pane mixes in (RGB in [0, 1]; default pale blue-green).
      reflection: strength of a pane's sky reflection at grazing view (default 0.45).
      grain: amplitude of the ground's fine procedural grain (default 0.06).
      grain_m: size of one grain cell (m, default 0.04).
    """

    strip_px: int = 8
    max_boxes: int = 6
    max_circles: int = 6
    draw_range_m: float = 30.0
    ambient: float = 0.55
    sun: tuple[float, float, float] = (0.4, 0.3, 0.86)
    glass_alpha: float = 0.3
    glass_tint: tuple[float, float, float] = (0.72, 0.88, 0.9)
    reflection: float = 0.45
    grain: float = 0.06
    grain_m: float = 0.04


def default_camera(preset: str = "jackal", size: int = 224) -> CameraConfig:
    """The robot preset's camera as the encoder sees it (`CameraConfig.encoder_view`: DINOv2's
    resize 256 + centre crop 224), scaled to `size` x `size` for smaller renders."""
    return CameraConfig.preset(preset).encoder_view(size)


@functools.lru_cache(maxsize=32)
def _ray_table(camera: CameraConfig):
    """Per-pixel ray directions in the robot frame (H*W, 3), ground points (H*W, 2), fov half-angle."""
    u = np.arange(camera.width) + 0.5
    v = np.arange(camera.height) + 0.5
    uu, vv = np.meshgrid(u, v)
    xn = (uu - camera.cx) / camera.fx
    yn = (vv - camera.cy) / camera.fy
    s, c = math.sin(camera.pitch_rad), math.cos(camera.pitch_rad)
    d = np.stack([c - yn * s, -xn, -s - yn * c], axis=-1).reshape(-1, 3)
    with jax.ensure_compile_time_eval():
        h = np.asarray(ground_homography(camera), np.float64)
    h_inv = np.linalg.inv(h)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1).reshape(-1, 3)
    g = pix @ h_inv.T
    below = d[:, 2] < -_EPS
    w = np.where(np.abs(g[:, 2]) > 1e-12, g[:, 2], 1.0)
    ground = np.where(below[:, None], g[:, :2] / w[:, None], 0.0)
    half_fov = float(np.max(np.abs(np.arctan2(d[:, 1], np.maximum(d[:, 0], 1e-3)))))
    return d.astype(np.float32), ground.astype(np.float32), below, half_fov


def pixel_rays(camera: CameraConfig) -> np.ndarray:
    """(H, W, 3) unnormalised ray directions in the robot frame (x forward, y left, z up)."""
    d, _, _, _ = _ray_table(camera)
    return d.reshape(camera.height, camera.width, 3)


def hash_unit(ix, iy, iz):
    """Deterministic integer hash of three int32 lattice coordinates -> float32 in [-1, 1)."""
    h = (ix.astype(jnp.uint32) * jnp.uint32(73856093)) ^ (iy.astype(jnp.uint32) * jnp.uint32(19349663)) \
        ^ (iz.astype(jnp.uint32) * jnp.uint32(83492791))
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0x5BD1E995)
    h = h ^ (h >> 15)
    return (h & jnp.uint32(0xFFFF)).astype(jnp.float32) / 32768.0 - 1.0


def _z_slab(zc, dz, height):
    """Ray parameter interval where 0 <= z(t) <= height, z(t) = zc + t dz. Shapes broadcast."""
    safe = jnp.where(jnp.abs(dz) > _EPS, dz, _EPS)
    a = (height - zc) / safe
    b = -zc / safe
    lo = jnp.where(dz < -_EPS, a, jnp.where(dz > _EPS, b, -_BIG))
    hi = jnp.where(dz < -_EPS, b, jnp.where(dz > _EPS, a, _BIG))
    inside = (zc >= 0) & (zc <= height)
    flat = jnp.abs(dz) <= _EPS
    lo = jnp.where(flat & ~inside, _BIG, lo)
    hi = jnp.where(flat & ~inside, -_BIG, hi)
    return lo, hi


def _box_hits(o, zc, d, center, half, yaw, height):
    """Ray / vertical box intersections.

    Args: o (2,) ray origin xy; zc () origin height; d (P, 3) directions (world);
      center (K, 2), half (K, 2), yaw (K,), height (K,).
    Returns: t (K, P) entry parameter along d (BIG where missed), primitive-major: the renderer
      reduces over the K candidates of every ray.
    """
    cs, sn = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]                # (K, 1)
    rel = o[None, :] - center                                            # (K, 2)
    olx = cs * rel[:, 0:1] + sn * rel[:, 1:2]                            # (K, 1)
    oly = -sn * rel[:, 0:1] + cs * rel[:, 1:2]
    dx, dy = d[None, :, 0], d[None, :, 1]                                # (1, P)
    dlx = cs * dx + sn * dy                                              # (K, P)
    dly = -sn * dx + cs * dy

    def slab(ol, dl, h):
        inv = 1.0 / jnp.where(jnp.abs(dl) > _EPS, dl, _EPS)
        t1 = (-h - ol) * inv
        t2 = (h - ol) * inv
        return jnp.minimum(t1, t2), jnp.maximum(t1, t2)

    nx0, fx0 = slab(olx, dlx, half[:, 0:1])
    ny0, fy0 = slab(oly, dly, half[:, 1:2])
    zlo, zhi = _z_slab(zc, d[None, :, 2], height[:, None])
    entry = jnp.maximum(jnp.maximum(nx0, ny0), zlo)
    exit_ = jnp.minimum(jnp.minimum(fx0, fy0), zhi)
    return jnp.where((entry <= exit_) & (entry > 1e-4), entry, _BIG)


def _box_normal(hit, z, center, half, yaw, height):
    """Outward normal (P, 3) of the box face containing the hit point (hit (P, 2), z (P,), box params (P, ...))."""
    cs, sn = jnp.cos(yaw), jnp.sin(yaw)
    rel = hit - center
    lx = cs * rel[:, 0] + sn * rel[:, 1]
    ly = -sn * rel[:, 0] + cs * rel[:, 1]
    # Distance of the hit point to each face plane; the nearest plane is the face hit.
    gap_x = half[:, 0] - jnp.abs(lx)
    gap_y = half[:, 1] - jnp.abs(ly)
    gap_z = jnp.abs(height - z)
    top = (gap_z < gap_x) & (gap_z < gap_y)
    use_x = gap_x <= gap_y
    nlx = jnp.where(use_x, jnp.sign(lx), 0.0)
    nly = jnp.where(use_x, 0.0, jnp.sign(ly))
    nx = jnp.where(top, 0.0, cs * nlx - sn * nly)
    ny = jnp.where(top, 0.0, sn * nlx + cs * nly)
    return jnp.stack([nx, ny, top.astype(jnp.float32)], -1)


def _circle_hits(o, zc, d, center, radius, height):
    """Ray / vertical cylinder intersections; same shapes as `_box_hits` (t is (K, P))."""
    m = o[None, :] - center                                              # (K, 2)
    dx, dy = d[None, :, 0], d[None, :, 1]                                # (1, P)
    a = jnp.maximum(dx * dx + dy * dy, _EPS)                             # (1, P)
    b = dx * m[:, 0:1] + dy * m[:, 1:2]                                  # (K, P) half of the usual b
    c = (m[:, 0] ** 2 + m[:, 1] ** 2 - radius ** 2)[:, None]             # (K, 1)
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / a
    t0 = (-b - sq) * inv_a
    t1 = (-b + sq) * inv_a
    zlo, zhi = _z_slab(zc, d[None, :, 2], height[:, None])
    entry = jnp.maximum(t0, zlo)
    exit_ = jnp.minimum(t1, zhi)
    return jnp.where((disc >= 0) & (entry <= exit_) & (entry > 1e-4), entry, _BIG)


def _circle_normal(hit, z, center, radius, height):
    """Outward normal (P, 3) of the cylinder surface at the hit point."""
    rel = hit - center
    r = jnp.hypot(rel[:, 0], rel[:, 1])
    top = jnp.abs(height - z) < jnp.abs(radius - r)
    inv = 1.0 / jnp.maximum(r, _EPS)
    return jnp.stack([jnp.where(top, 0.0, rel[:, 0] * inv), jnp.where(top, 0.0, rel[:, 1] * inv),
                      top.astype(jnp.float32)], -1)


@functools.lru_cache(maxsize=32)
def _strip_table(camera: CameraConfig, strip_px: int):
    """Pixels grouped in vertical strips: perm (S, Ps) flat pixel indices, inverse (P,) into the
    strip-major order, and each strip's horizontal ray angle range (S, 2) in the robot frame."""
    d, _, _, _ = _ray_table(camera)
    h, w = camera.height, camera.width
    n = -(-w // strip_px)
    cols = np.minimum(np.arange(n * strip_px), w - 1).reshape(n, strip_px)          # pad by repeating
    perm = (np.arange(h)[None, :, None] * w + cols[:, None, :]).reshape(n, -1)     # (S, H * strip)
    inverse = np.empty(h * w, np.int64)
    flat = perm.reshape(-1)
    # First occurrence of each pixel (padding repeats the last column).
    order = np.arange(flat.size)[::-1]
    inverse[flat[order]] = order
    ang = np.arctan2(d[:, 1], np.maximum(d[:, 0], 1e-3))[perm]
    ranges = np.stack([ang.min(1), ang.max(1)], -1).astype(np.float32)
    return perm, inverse, ranges


def _strip_select(rel_world, yaw, bound, valid, ranges, k, max_range):
    """Per strip, the k nearest primitives whose bounding circles overlap the strip's angles.

    Returns sel (S, k) int indices and ok (S, k) bool (False for fillers)."""
    cs, sn = jnp.cos(yaw), jnp.sin(yaw)
    fx = cs * rel_world[:, 0] + sn * rel_world[:, 1]
    fy = -sn * rel_world[:, 0] + cs * rel_world[:, 1]
    dist = jnp.hypot(fx, fy)
    theta = jnp.arctan2(fy, fx)
    half = jnp.arcsin(jnp.clip(bound / jnp.maximum(dist, _EPS), 0.0, 1.0))
    mid = jnp.asarray(0.5 * (ranges[:, 0] + ranges[:, 1]))
    hw = jnp.asarray(0.5 * (ranges[:, 1] - ranges[:, 0]))
    diff = jnp.abs(jnp.mod(theta[None, :] - mid[:, None] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    overlap = (dist <= bound)[None, :] | (diff <= half[None, :] + hw[:, None] + 0.01)
    ok = overlap & valid[None, :] & ((dist - bound) < max_range)[None, :]
    score = jnp.where(ok, dist[None, :], _BIG)
    n = score.shape[1]
    if k >= n:
        sel = jnp.broadcast_to(jnp.arange(n), score.shape)
    else:
        sel = jax.lax.top_k(-score, k)[1]
    return sel, jnp.take_along_axis(ok, sel, axis=1)


def _first_min(ts):
    """For each (S, K, P) array of `ts`, the minimum over axis 1 and the first k that attains it
    (`jnp.argmin` and the value at it, for NaN-free input), all in one variadic reduction.

    Why not `argmin` + `take_along_axis`: XLA:CPU fuses the (costly) computation of t into every
    reduction and gather that reads it; here the opaque and the glass minimum come out of one
    pass with their values, and no gather reads t again (docs/sim.md)."""
    shape = ts[0].shape
    k = jax.lax.broadcasted_iota(jnp.int32, shape, 1)
    operands = [x for t in ts for x in (t, k)]
    inits = [x for _ in ts for x in (jnp.float32(jnp.inf), jnp.int32(shape[1]))]

    def pick(a, b):
        out = []
        for j in range(0, len(a), 2):
            (va, ka), (vb, kb) = a[j:j + 2], b[j:j + 2]
            take_a = (va < vb) | ((va == vb) & (ka < kb))
            out += [jnp.where(take_a, va, vb), jnp.where(take_a, ka, kb)]
        return tuple(out)

    res = jax.lax.reduce(tuple(operands), tuple(inits), pick, (1,))
    return [(res[j], res[j + 1]) for j in range(0, len(res), 2)]


def _scene_hits(world, pose, camera: CameraConfig, config: RenderConfig) -> dict:
    """Every pixel's ray against the scene, in strip-major order (shared by `render` and
    `render_geometry`): ray directions, ground hit and raster cell, and the nearest box, cylinder
    and glass hits with their primitive indices. Arrays are (S * Ps, ...) unless noted."""
    d_all, ground_all, below_all, _ = _ray_table(camera)
    perm, inverse, ranges = _strip_table(camera, config.strip_px)
    x, y, yaw = pose[0], pose[1], pose[2]
    cs, sn = jnp.cos(yaw), jnp.sin(yaw)
    o = jnp.stack([x + camera.x_m * cs, y + camera.x_m * sn])
    zc = jnp.float32(camera.height_m)
    dr = jnp.asarray(d_all[perm])                                       # (S, Ps, 3) strip-major
    d_s = jnp.stack([cs * dr[..., 0] - sn * dr[..., 1], sn * dr[..., 0] + cs * dr[..., 1], dr[..., 2]], -1)
    d = d_s.reshape(-1, 3)                                              # (S * Ps, 3)

    # --- ground by inverse homography, into the raster.
    g = jnp.asarray(ground_all[perm.reshape(-1)])
    gx = x + cs * g[:, 0] - sn * g[:, 1]
    gy = y + sn * g[:, 0] + cs * g[:, 1]
    rows, cols = world.terrain.shape
    j = jnp.clip(jnp.floor((gx - world.origin[0]) / world.cell_m).astype(jnp.int32), 0, cols - 1)
    i = jnp.clip(jnp.floor((gy - world.origin[1]) / world.cell_m).astype(jnp.int32), 0, rows - 1)
    below = jnp.asarray(below_all[perm.reshape(-1)])
    t_ground = jnp.where(below, -zc / jnp.minimum(d[:, 2], -_EPS), _BIG)

    # --- boxes (opaque and glass): per strip, the nearest overlapping it.
    bound_b = jnp.linalg.norm(world.box_half, axis=-1)
    sel_b, ok_b = _strip_select(world.box_center - o, yaw, bound_b, world.box_valid, ranges, config.max_boxes,
                                config.draw_range_m)

    def box_hits():
        tb = jax.vmap(lambda ds, sl: _box_hits(o, zc, ds, world.box_center[sl], world.box_half[sl],
                                               world.box_yaw[sl], world.box_height[sl]))(d_s, sel_b)
        return jnp.where(ok_b[:, :, None], tb, _BIG)                    # (S, K, Ps)

    # No box near enough to any strip: no intersections to compute. The branch also keeps the
    # hits in one buffer that the reductions below read, where XLA would otherwise fuse the
    # intersections into each of them and compute them once per reader (docs/sim.md).
    tb = jax.lax.cond(jnp.any(ok_b), box_hits, lambda: jnp.full(ok_b.shape + (d_s.shape[1],), _BIG, jnp.float32))
    glass = world.box_glass[sel_b][:, :, None]

    # --- cylinders and pedestrians.
    c_center = jnp.concatenate([world.cyl_center, world.ped_pos])
    c_radius = jnp.concatenate([world.cyl_radius, world.ped_radius])
    c_height = jnp.concatenate([world.cyl_height, world.ped_height])
    c_ped = jnp.concatenate([jnp.zeros(world.cyl_radius.shape, bool), jnp.ones(world.ped_radius.shape, bool)])
    c_valid = jnp.concatenate([world.cyl_valid, world.ped_valid])
    sel_c, ok_c = _strip_select(c_center - o, yaw, c_radius, c_valid, ranges, config.max_circles, config.draw_range_m)
    tc = jax.vmap(lambda ds, sl: _circle_hits(o, zc, ds, c_center[sl], c_radius[sl], c_height[sl]))(d_s, sel_c)
    tc = jnp.where(ok_c[:, :, None], tc, _BIG)

    def nearest(sel, *ts):
        """Per (strip, pixel) the smallest of each t over the K candidates and its primitive."""
        out = _first_min(ts)
        return [(t.reshape(-1), jnp.take_along_axis(sel, k, axis=1).reshape(-1)) for t, k in out]

    # --- nearest opaque surface, and the glass panes (one pass over the box hits for both).
    tg = jnp.where(glass, tb, _BIG)                                     # (S, K, Ps)
    (t_b, bi), (t_g, gi) = nearest(sel_b, jnp.where(glass, _BIG, tb), tg)
    (t_c, ci), = nearest(sel_c, tc)
    return dict(o=o, zc=zc, d=d, gx=gx, gy=gy, i=i, j=j, below=below, t_ground=t_ground, c_center=c_center,
                c_radius=c_radius, c_height=c_height, c_ped=c_ped, t_b=t_b, bi=bi, t_c=t_c, ci=ci, tg=tg, t_g=t_g,
                gi=gi, inverse=inverse)


def _map_when_batched(fn):
    """`fn` with a batching rule that runs it once per batch element (`lax.map`) instead of as one
    wide vectorised program.

    Why: a frame's per-pixel intermediates (strip x pixel x primitive) are a few hundred kB and
    stay in cache; vmapped over 30 trials they are tens of MB each and the renderer becomes
    memory-bound (measured in docs/sim.md). Each element computes exactly what the unbatched
    call computes, so the images are the same bit for bit. Unbatched arguments (e.g. a world
    shared by a drive's poses) are closed over, not copied per element. Called outside a trace,
    `fn` runs compiled (`jax.jit`, kept per argument shapes)."""
    f = jax.custom_batching.custom_vmap(fn)

    @f.def_vmap
    def _rule(axis_size, in_batched, *args):
        del axis_size
        flat, tree = jax.tree.flatten(args)
        flags = jax.tree.leaves(in_batched)
        assert len(flags) == len(flat)

        def one(xs):
            it = iter(xs)
            return f(*jax.tree.unflatten(tree, [next(it) if b else x for x, b in zip(flat, flags)]))

        out = jax.lax.map(one, [x for x, b in zip(flat, flags) if b])
        return out, jax.tree.map(lambda _: True, out)

    compiled = jax.jit(f)

    def call(*args):
        # Inside a trace: traced as it is (the enclosing program's own). Outside one: the
        # compiled frame, kept per argument shapes (run op by op, a `lax.cond` in `fn` would be
        # compiled anew on every call: its branch closures are new objects each time).
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args)):
            return f(*args)
        return compiled(*args)

    return call


@functools.lru_cache(maxsize=64)
def _render_fn(camera: CameraConfig, config: RenderConfig, noisy: bool):
    def one(world, pose, key, skip):
        # A skipped frame (a finished trial in the closed loop) costs nothing: a real branch,
        # since the batching rule runs this per element.
        return jax.lax.cond(skip, lambda: jnp.zeros((camera.height, camera.width, 3), jnp.uint8),
                            lambda: _render(world, pose, camera, key if noisy else None, config))

    return _map_when_batched(one)


def render(world, pose, camera: CameraConfig, key=None, config: RenderConfig = RenderConfig(), *, skip=None):
    """Render the robot camera's view of `world` from robot pose `pose`.

    Under `vmap` the frames are rendered one after another (`lax.map`), which on a CPU is faster
    than one wide program and gives the same pixels. Called outside a trace it runs one compiled
    program per camera, config, noise and world shapes, kept for the next call.

    Args:
      world: a `World` (pedestrians where they are now).
      pose: (3,) robot pose (x, y, yaw) in the world frame.
      camera: the camera (static); `default_camera()` is 224 x 224.
      key: optional PRNG key for the sensor noise (None: no noise).
      config: renderer settings (static).
      skip: optional bool (traced): True returns a black frame without rendering (the closed
        loop's finished trials).
    Returns:
      (H, W, 3) uint8 RGB.
    """
    pose = jnp.asarray(pose, jnp.float32)
    skip = jnp.bool_(False) if skip is None else jnp.asarray(skip, bool)
    noisy = key is not None
    return _render_fn(camera, config, noisy)(world, pose, key if noisy else jax.random.key(0), skip)


def _render(world, pose, camera: CameraConfig, key=None, config: RenderConfig = RenderConfig()):
    """`render` of one frame (no batching rule).

    Args:
      world: a `World` (pedestrians where they are now).
      pose: (3,) robot pose (x, y, yaw) in the world frame.
      camera: the camera (static); `default_camera()` is 224 x 224.
      key: optional PRNG key for the sensor noise (None: no noise).
      config: renderer settings (static).
    Returns:
      (H, W, 3) uint8 RGB.
    """
    h = _scene_hits(world, pose, camera, config)
    o, zc, d, below, t_ground = h["o"], h["zc"], h["d"], h["below"], h["t_ground"]
    c_center, c_radius, c_height, c_ped = h["c_center"], h["c_radius"], h["c_height"], h["c_ped"]
    t_b, bi, t_c, ci, tg, t_g, gi = h["t_b"], h["bi"], h["t_c"], h["ci"], h["tg"], h["t_g"], h["gi"]
    sun = np.asarray(config.sun, np.float32)
    sun = jnp.asarray(sun / np.linalg.norm(sun))

    # --- ground colour: the raster cell with a fine procedural grain on top.
    gx, gy, i, j = h["gx"], h["gy"], h["i"], h["j"]
    ground_rgb = world.terrain_rgb[i, j].astype(jnp.float32) / 255.0
    grain = hash_unit(jnp.floor(gx / config.grain_m).astype(jnp.int32), jnp.floor(gy / config.grain_m).astype(jnp.int32),
                      jnp.zeros_like(i))
    ground_rgb = ground_rgb * (1.0 + config.grain * grain)[:, None] * (config.ambient + (1 - config.ambient) * sun[2])

    # --- sky / ceiling.
    elev = jnp.clip(d[:, 2] / jnp.linalg.norm(d, axis=-1), 0.0, 1.0)
    s = jnp.sqrt(elev)[:, None]
    sky = world.sky_rgb[1] * (1 - s) + world.sky_rgb[0] * s

    c_rgb = jnp.concatenate([world.cyl_rgb, world.ped_rgb])
    c_tex = jnp.concatenate([world.cyl_texture, jnp.zeros_like(world.ped_radius)])
    hit_b = o[None, :] + t_b[:, None] * d[:, :2]
    n_b = _box_normal(hit_b, zc + t_b * d[:, 2], world.box_center[bi], world.box_half[bi], world.box_yaw[bi],
                      world.box_height[bi])
    hit_c = o[None, :] + t_c[:, None] * d[:, :2]
    z_c = zc + t_c * d[:, 2]
    n_c = _circle_normal(hit_c, z_c, c_center[ci], c_radius[ci], c_height[ci])
    shade = lambda n: config.ambient + (1 - config.ambient) * jnp.maximum(n @ sun, 0.0)  # noqa: E731

    rgb_b = world.box_rgb[bi] * shade(n_b)[:, None]
    # Cylinders: bushes get a coarse leafy texture; pedestrians trousers / shirt / head bands.
    tex = hash_unit(jnp.floor(hit_c[:, 0] / 0.08).astype(jnp.int32), jnp.floor(hit_c[:, 1] / 0.08).astype(jnp.int32),
                    jnp.floor(z_c / 0.08).astype(jnp.int32))
    base_c = c_rgb[ci] * (1.0 + c_tex[ci] * tex)[:, None]
    rel_z = z_c / jnp.maximum(c_height[ci], _EPS)
    ped_rgb = jnp.where((rel_z > 0.86)[:, None], jnp.array([0.80, 0.64, 0.52]),
                        jnp.where((rel_z < 0.47)[:, None], c_rgb[ci] * 0.35 + 0.08, c_rgb[ci]))
    base_c = jnp.where(c_ped[ci][:, None], ped_rgb, base_c)
    rgb_c = base_c * shade(n_c)[:, None]

    t_obj = jnp.minimum(t_b, t_c)
    obj_rgb = jnp.where((t_b <= t_c)[:, None], rgb_b, rgb_c)
    t_near = jnp.minimum(t_obj, t_ground)
    colour = jnp.where((t_obj < t_ground)[:, None], obj_rgb, jnp.where(below[:, None], ground_rgb, sky))

    # --- glass panes in front of the nearest opaque surface.
    n_panes = jnp.sum(tg < t_near.reshape(tg.shape[0], 1, tg.shape[2]), 1).reshape(-1).astype(jnp.float32)
    keep = (1.0 - config.glass_alpha) ** n_panes
    tint = jnp.asarray(config.glass_tint, jnp.float32)
    n_g = _box_normal(o[None, :] + t_g[:, None] * d[:, :2], zc + t_g * d[:, 2], world.box_center[gi],
                      world.box_half[gi], world.box_yaw[gi], world.box_height[gi])
    dn = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    cos_i = jnp.abs(jnp.sum(dn * n_g, -1))
    refl_dir = dn - 2.0 * jnp.sum(dn * n_g, -1, keepdims=True) * n_g
    rs = jnp.sqrt(jnp.clip(refl_dir[:, 2], 0.0, 1.0))[:, None]
    refl_rgb = world.sky_rgb[1] * (1 - rs) + world.sky_rgb[0] * rs
    fresnel = 0.08 + config.reflection * (1.0 - cos_i) ** 2
    glassy = colour * keep[:, None] + tint * (1.0 - keep[:, None])
    glassy = glassy * (1 - fresnel[:, None]) + refl_rgb * fresnel[:, None]
    colour = jnp.where((n_panes > 0)[:, None], glassy, colour)

    # --- back to image order, light level and sensor noise.
    colour = colour[jnp.asarray(h["inverse"])] * world.light
    if key is not None:
        # A noise-free world (every scenario but low light) draws no noise: the same pixels
        # without the normal draws' share of the frame (a real branch per frame, as `render`
        # maps over a batch; docs/sim.md).
        noise = jax.lax.cond(world.noise > 0, lambda: world.noise * jax.random.normal(key, colour.shape),
                             lambda: jnp.zeros(colour.shape, colour.dtype))
        colour = colour + noise
    img = jnp.clip(jnp.round(colour * 255.0), 0, 255).astype(jnp.uint8)
    return img.reshape(camera.height, camera.width, 3)


# Surface classes of `render_geometry`: the terrain ids of `halo_jax.sim.world` (0-4), then these.
OBSTACLE, GLASS, PEDESTRIAN, SKY = 5, 6, 7, 8
SURFACE_NAMES = ("grass", "sidewalk", "road", "crosswalk", "floor", "obstacle", "glass", "pedestrian", "sky")


@functools.lru_cache(maxsize=64)
def _geometry_fn(camera: CameraConfig, config: RenderConfig):
    def one(world, pose, skip):
        blank = lambda: (jnp.full((camera.height, camera.width), jnp.inf, jnp.float32),  # noqa: E731
                         jnp.full((camera.height, camera.width), SKY, jnp.int32))
        return jax.lax.cond(skip, blank, lambda: _render_geometry(world, pose, camera, config))

    return _map_when_batched(one)


def render_geometry(world, pose, camera: CameraConfig, config: RenderConfig = RenderConfig(), *, skip=None):
    """What each pixel of `render` sees, as geometry instead of colour (same camera, rays and culling).

    The first surface along the ray counts, glass included (a pane in front of a wall is glass).
    Classes (`SURFACE_NAMES`): the ground's terrain id (grass, sidewalk, road, crosswalk, floor),
    obstacle (opaque boxes, cylinders), glass, pedestrian, sky (nothing hit; a ceiling is sky too).

    Returns:
      depth (H, W) float32: distance from the optical centre to that surface (m; inf for sky);
      surface (H, W) int32 class ids.
    `skip` (optional traced bool): True returns an all-sky frame without tracing (as `render`).
    Called outside a trace it runs one compiled program per camera, config and world shapes.
    """
    skip = jnp.bool_(False) if skip is None else jnp.asarray(skip, bool)
    return _geometry_fn(camera, config)(world, jnp.asarray(pose, jnp.float32), skip)


def _render_geometry(world, pose, camera: CameraConfig, config: RenderConfig):
    h = _scene_hits(world, pose, camera, config)
    t_b, t_c, t_g, t_ground, below = h["t_b"], h["t_c"], h["t_g"], h["t_ground"], h["below"]
    t_obj = jnp.minimum(t_b, t_c)
    t_near = jnp.minimum(t_obj, t_ground)
    pane = t_g < t_near                         # as `render`: a pane in front of the nearest opaque surface
    obj = t_obj < t_ground
    ped = (t_c < t_b) & h["c_ped"][h["ci"]]     # `render` draws the box when t_b <= t_c
    terrain = world.terrain[h["i"], h["j"]].astype(jnp.int32)
    surface = jnp.where(pane, GLASS, jnp.where(obj, jnp.where(ped, PEDESTRIAN, OBSTACLE),
                                               jnp.where(below, terrain, SKY)))
    t = jnp.where(pane, t_g, t_near)
    depth = jnp.where((surface == SKY) | (t >= _BIG), jnp.inf, t * jnp.linalg.norm(h["d"], axis=-1))
    inv = jnp.asarray(h["inverse"])
    return (depth[inv].astype(jnp.float32).reshape(camera.height, camera.width),
            surface[inv].astype(jnp.int32).reshape(camera.height, camera.width))
