import math

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.sim import families as F
from halo_jax.sim import world as W
from halo_jax.sim.lidar import LidarConfig, lidar_scan, scan_angles


def _scene():
    b = F.WorldBuilder(W.WorldShape(raster_hw=(16, 16), cell_m=1.0, max_boxes=4, max_cylinders=3, max_pedestrians=2),
                   np.random.default_rng(0))
    b.box(5.0, 0.0, 0.1, 2.0, 2.0, (200, 0, 0))                      # wall: face at x = 4.9
    b.box(0.0, 3.0, 2.0, 0.05, 2.0, (170, 200, 210), glass=True)     # glass pane left of the robot
    b.box(0.0, 6.0, 2.0, 0.1, 2.0, (200, 200, 200))                  # wall behind the glass: face at y = 5.9
    b.box(-3.0, 0.0, 0.1, 1.0, 0.15, (150, 150, 140))                # curb behind, below the scan plane
    b.cyl(0.0, -2.0, 0.5, 1.0, (0, 100, 0))                          # bush to the right: 1.5 m
    b.ped(-6.0, 0.0, 0.0, 0.0)                                       # pedestrian behind, r ~ 0.25
    return b.build(start=(0.0, 0.0, 0.0), goal=(1.0, 0.0), family="sidewalk")


def test_scan_matches_analytic_distances_and_skips_glass():
    w = _scene()
    cfg = LidarConfig(beams=360)
    fn = jax.jit(lambda w, p: lidar_scan(w, p, cfg))
    r = np.asarray(fn(w, jnp.zeros(3)))
    a = scan_angles(cfg)
    idx = lambda deg: int(np.argmin(np.abs(a - math.radians(deg))))  # noqa: E731
    assert r.shape == (360,) and r.dtype == np.float32
    assert abs(r[idx(0)] - 4.9) < 1e-4
    for deg in (10, 20):  # still the wall: x = 4.9 / cos
        assert abs(r[idx(deg)] - 4.9 / math.cos(math.radians(deg))) < 1e-3
    assert abs(r[idx(90)] - 5.9) < 1e-4          # through the glass to the wall behind it
    assert abs(r[idx(-90)] - 1.5) < 1e-4         # bush
    ped_r = float(w.ped_radius[0])
    assert abs(r[idx(-180)] - (6.0 - ped_r)) < 1e-4  # the curb (0.15 m) is below the plane
    assert np.isinf(r[idx(135)])                 # nothing there
    # Same scan seen from a rotated pose: beam angles are robot-relative.
    r2 = np.asarray(fn(w, jnp.asarray([0.0, 0.0, math.pi / 2])))
    assert abs(r2[idx(0)] - 5.9) < 1e-4 and abs(r2[idx(-90)] - 4.9) < 1e-4


def test_scan_against_brute_force_circle_distances():
    w = _scene()
    pose = np.array([1.0, -0.5, 0.3])
    cfg = LidarConfig(beams=90, range_max_m=100.0)
    r = np.asarray(jax.jit(lambda w, p: lidar_scan(w, p, cfg))(w, jnp.asarray(pose, jnp.float32)))
    # Beam by beam: march along the ray in fine steps and find the first point inside an obstacle.
    wn = {k: np.asarray(v) for k, v in vars(w).items()}
    for k, ang in enumerate(scan_angles(cfg)):
        d = np.array([math.cos(ang + pose[2]), math.sin(ang + pose[2])])
        s = np.arange(0.0, 12.0, 0.002)
        pts = pose[:2] + s[:, None] * d
        inside = np.zeros(len(s), bool)
        for i in np.flatnonzero(wn["box_valid"] & ~wn["box_glass"]):
            if wn["box_height"][i] < cfg.height_m:
                continue
            rel = pts - wn["box_center"][i]
            inside |= np.all(np.abs(rel) <= wn["box_half"][i], axis=1)  # boxes here are axis-aligned
        for c, rad in [(wn["cyl_center"][0], wn["cyl_radius"][0]), (wn["ped_pos"][0], wn["ped_radius"][0])]:
            inside |= np.hypot(*(pts - c).T) <= rad
        expect = s[np.argmax(inside)] if inside.any() else np.inf
        if np.isinf(expect):
            assert np.isinf(r[k]) or r[k] > 12.0
        else:
            assert abs(r[k] - expect) < 0.005, (k, r[k], expect)


def test_scan_vmaps():
    ws = W.stack_worlds([F.make_world("corridor", s) for s in range(2)])
    r = jax.jit(jax.vmap(lambda w, p: lidar_scan(w, p)))(ws, ws.start)
    assert r.shape == (2, 360)
    assert np.all(np.asarray(r)[np.isfinite(np.asarray(r))] > 0.1)
