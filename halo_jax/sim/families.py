"""World families: seeded generators of the training families and the evaluation scenarios.

Generators are seeded NumPy code on the host (`make_world(family, seed)`); worlds are made once
per trial, outside jitted code. Training families: 'sidewalk', 'plaza', 'corridor', 'street'
(`training_worlds` mirrors every second bent sidewalk and corridor, so their bends turn both ways).
Evaluation scenarios mirroring the paper's Table 1: 'eval_crosswalk' (outdoor crosswalk with
pedestrians), 'eval_lowlight' (low-light pavement with pedestrians), 'eval_glass_hallway'
(indoor hallway with glass walls and pedestrians). A family is written on a `WorldBuilder`,
which pads the scene into a `halo_jax.sim.world.World`.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.sim.world import (CROSSWALK, EVAL_SCENARIOS, FAMILIES, FLOOR, GRASS, ROAD, SIDEWALK,
                                TRAIN_FAMILIES, World, WorldShape)

__all__ = ["WorldBuilder", "make_world", "training_worlds", "bend_side", "HANDED_FAMILIES", "relight", "time_of_day",
           "add_oncoming_walkers", "FAMILIES", "TRAIN_FAMILIES", "EVAL_SCENARIOS"]

# Base colours (RGB 0..255, ours).
_PALETTE = np.array([[74, 122, 52], [168, 166, 158], [58, 58, 64], [58, 58, 64], [186, 168, 140]], np.float32)
_FAR = 1.0e4  # where padding entries live (m)


# ----------------------------------------------------------------------------- builder


# The sky (zenith, horizon; RGB 0-255) of every family that names none: the training families' day sky.
DAY_SKY = ((110, 150, 210), (200, 215, 230))
# The far end of the training drives' time of day (`relight`, t = 1; ours): a night sky, light
# 0.25 and sensor noise 0.06. The low-light scenario's values (light 0.3, noise 0.05, its own
# night sky) lie inside the range t in [0, 1] spans.
NIGHT_SKY = ((10, 12, 28), (36, 36, 54))
NIGHT_LIGHT = 0.25
NIGHT_NOISE = 0.06


class WorldBuilder:
    """Host-side scene under construction (NumPy); `build` pads it into a `World`."""

    def __init__(self, shape: WorldShape, rng: np.random.Generator, background: int = GRASS):
        self.shape, self.rng = shape, rng
        rows, cols = shape.raster_hw
        self.terrain = np.full((rows, cols), background, np.int32)
        self.stripes = np.zeros((rows, cols), bool)
        self.boxes: list[tuple] = []
        self.cyls: list[tuple] = []
        self.peds: list[tuple] = []
        c = (np.arange(cols) + 0.5) * shape.cell_m
        r = (np.arange(rows) + 0.5) * shape.cell_m
        self.xx, self.yy = np.meshgrid(c, r)

    def paint(self, kind: int, x0, y0, x1, y1):
        m = (self.xx >= min(x0, x1)) & (self.xx < max(x0, x1)) & (self.yy >= min(y0, y1)) & (self.yy < max(y0, y1))
        self.terrain[m] = kind
        return m

    def crosswalk(self, x0, y0, x1, y1, stripe_axis: str):
        """Zebra crossing over the rectangle; stripes run along `stripe_axis` ('x' or 'y')."""
        m = self.paint(CROSSWALK, x0, y0, x1, y1)
        coord = self.xx if stripe_axis == "y" else self.yy
        self.stripes |= m & (np.mod(coord, 1.0) < 0.5)

    def box(self, cx, cy, hx, hy, height, rgb, yaw=0.0, glass=False):
        self.boxes.append((cx, cy, hx, hy, yaw, height, *np.asarray(rgb, np.float32) / 255.0, glass))

    def wall(self, x0, y0, x1, y1, height=2.6, rgb=(214, 210, 200), thickness=0.2, glass=False):
        """A straight wall segment from (x0, y0) to (x1, y1)."""
        length = math.hypot(x1 - x0, y1 - y0)
        yaw = math.atan2(y1 - y0, x1 - x0)
        self.box(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * length, 0.5 * thickness, height, rgb, yaw, glass)

    def cyl(self, cx, cy, radius, height, rgb, texture=0.0):
        self.cyls.append((cx, cy, radius, height, *np.asarray(rgb, np.float32) / 255.0, texture))

    def bush(self, cx, cy):
        r = self.rng.uniform(0.35, 0.7)
        g = self.rng.uniform(70, 120)
        self.cyl(cx, cy, r, self.rng.uniform(0.6, 1.2), (g * 0.45, g, g * 0.35), texture=0.35)

    def pole(self, cx, cy):
        self.cyl(cx, cy, self.rng.uniform(0.06, 0.1), self.rng.uniform(2.5, 3.5), (90, 92, 98))

    def ped(self, x, y, vx, vy):
        rgb = self.rng.uniform(30, 220, size=3)
        self.peds.append((x, y, vx, vy, self.rng.uniform(0.22, 0.28), self.rng.uniform(1.55, 1.85), *rgb / 255.0))

    def _mirror(self, terrain, terrain_rgb, start, goal):
        # Row r's cells lie at y = (r + 1/2) cell_m, so reversing the rows maps y to H - y exactly.
        h = self.shape.size_m[1]
        self.boxes = [(cx, h - cy, hx, hy, -yaw, *rest) for cx, cy, hx, hy, yaw, *rest in self.boxes]
        self.cyls = [(cx, h - cy, *rest) for cx, cy, *rest in self.cyls]
        self.peds = [(x, h - y, vx, -vy, *rest) for x, y, vx, vy, *rest in self.peds]
        (sx, sy, syaw), (gx, gy) = start, goal
        return terrain[::-1].copy(), terrain_rgb[::-1].copy(), (sx, h - sy, -syaw), (gx, h - gy)

    def build(self, *, start, goal, family: str, light=1.0, noise=0.0, sky=None, mirror=False) -> World:
        """Pad the scene into a `World`; `mirror` reflects the finished scene (terrain, its colours,
        every obstacle and walker, start and goal) across the map's middle line y = H / 2, which
        turns a left bend into a right bend and leaves everything else as it was."""
        s = self.shape
        # Nobody starts on top of the robot: walkers near the start move on along their way.
        peds = []
        for p in self.peds:
            x, y, vx, vy = p[:4]
            if math.hypot(x - start[0], y - start[1]) < 2.5:
                sp = math.hypot(vx, vy)
                ux, uy = (vx / sp, vy / sp) if sp > 1e-6 else (1.0, 0.0)
                x, y = x + 4.0 * ux, y + 4.0 * uy
            peds.append((x, y, *p[2:]))
        self.peds = peds
        nb, nc, npd = len(self.boxes), len(self.cyls), len(self.peds)
        if nb > s.max_boxes or nc > s.max_cylinders or npd > s.max_pedestrians:
            raise ValueError(f"world {family}: {nb} boxes / {nc} cylinders / {npd} pedestrians exceed {s}")
        rgb = _PALETTE[self.terrain].copy()
        # Low-frequency brightness variation (patches of ~1.5 m) and per-cell grain.
        rows, cols = s.raster_hw
        coarse = self.rng.normal(0.0, 1.0, size=(rows // 12 + 2, cols // 12 + 2))
        ci = np.clip(np.arange(rows) / 12.0, 0, coarse.shape[0] - 1.001)
        cj = np.clip(np.arange(cols) / 12.0, 0, coarse.shape[1] - 1.001)
        i0, j0 = np.floor(ci).astype(int), np.floor(cj).astype(int)
        fi, fj = (ci - i0)[:, None], (cj - j0)[None, :]
        patch = ((1 - fi) * (1 - fj) * coarse[i0][:, j0] + fi * (1 - fj) * coarse[i0 + 1][:, j0]
                 + (1 - fi) * fj * coarse[i0][:, j0 + 1] + fi * fj * coarse[i0 + 1][:, j0 + 1])
        amp = np.array([0.12, 0.05, 0.04, 0.04, 0.04], np.float32)[self.terrain]
        grain = self.rng.normal(0.0, 1.0, size=(rows, cols)) * np.array([0.10, 0.04, 0.05, 0.05, 0.02])[self.terrain]
        rgb *= (1.0 + amp * patch + grain)[..., None]
        # Slab joints on sidewalks (every 1.5 m), tile joints indoors (every 0.75 m).
        jx = np.mod(self.xx, 1.5) < s.cell_m
        jy = np.mod(self.yy, 1.5) < s.cell_m
        rgb[(self.terrain == SIDEWALK) & (jx | jy)] *= 0.8
        tx, ty = np.mod(self.xx, 0.75) < s.cell_m, np.mod(self.yy, 0.75) < s.cell_m
        rgb[(self.terrain == FLOOR) & (tx | ty)] *= 0.85
        rgb[self.stripes] = [232, 232, 226]
        terrain_rgb = np.clip(rgb, 0, 255).astype(np.uint8)
        terrain = self.terrain
        if mirror:
            terrain, terrain_rgb, start, goal = self._mirror(terrain, terrain_rgb, start, goal)

        def pad(rows_, width, count, fill):
            out = np.tile(np.asarray(fill, np.float32), (count, 1))
            if rows_:
                out[: len(rows_)] = np.asarray(rows_, np.float32)[:, :width]
            return out

        b = pad(self.boxes, 10, s.max_boxes, [_FAR, _FAR, 0.1, 0.1, 0, 0.1, 0, 0, 0, 0])
        c = pad(self.cyls, 8, s.max_cylinders, [_FAR, _FAR, 0.1, 0.1, 0, 0, 0, 0])
        p = pad(self.peds, 9, s.max_pedestrians, [_FAR, _FAR, 0, 0, 0.25, 1.7, 0, 0, 0])
        if sky is None:
            sky = DAY_SKY
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return World(
            terrain=jnp.asarray(terrain, jnp.int32), terrain_rgb=jnp.asarray(terrain_rgb),
            origin=f32([0.0, 0.0]), cell_m=f32(s.cell_m),
            box_center=f32(b[:, 0:2]), box_half=f32(b[:, 2:4]), box_yaw=f32(b[:, 4]), box_height=f32(b[:, 5]),
            box_rgb=f32(b[:, 6:9]), box_valid=jnp.arange(s.max_boxes) < nb,
            box_glass=jnp.asarray(b[:, 9] > 0.5) & (jnp.arange(s.max_boxes) < nb),
            cyl_center=f32(c[:, 0:2]), cyl_radius=f32(c[:, 2]), cyl_height=f32(c[:, 3]), cyl_rgb=f32(c[:, 4:7]),
            cyl_texture=f32(c[:, 7]), cyl_valid=jnp.arange(s.max_cylinders) < nc,
            ped_pos=f32(p[:, 0:2]), ped_vel=f32(p[:, 2:4]), ped_pref_vel=f32(p[:, 2:4]), ped_radius=f32(p[:, 4]),
            ped_height=f32(p[:, 5]), ped_rgb=f32(p[:, 6:9]), ped_valid=jnp.arange(s.max_pedestrians) < npd,
            light=f32(light), noise=f32(noise), sky_rgb=f32(np.asarray(sky, np.float32) / 255.0),
            start=f32(start), goal=f32(goal), family=jnp.asarray(FAMILIES.index(family), jnp.int32),
        )


def _walker(b: WorldBuilder, lane_y, x_range, speed_range=(0.5, 1.3), direction=None, axis="x"):
    """A pedestrian walking along a lane (constant preferred velocity)."""
    rng = b.rng
    d = direction if direction is not None else rng.choice([-1.0, 1.0])
    speed = rng.uniform(*speed_range)
    s = rng.uniform(*x_range)
    if axis == "x":
        b.ped(s, lane_y, d * speed, 0.0)
    else:
        b.ped(lane_y, s, 0.0, d * speed)


# ----------------------------------------------------------------------------- training families


def _sidewalk(b: WorldBuilder):
    """Sidewalk through grass, straight or with one right-angle bend (drawn to the left;
    `training_worlds` mirrors every second bent one); bushes and poles at its edges."""
    rng = b.rng
    w = rng.uniform(2.6, 3.4)
    y0 = rng.uniform(5.0, 7.0)
    bend = rng.random() < 0.5
    xb = rng.uniform(14.0, 18.0)  # x of the bend's north-going leg
    if bend:
        b.paint(SIDEWALK, 0.0, y0 - w / 2, xb + w / 2, y0 + w / 2)
        b.paint(SIDEWALK, xb - w / 2, y0 - w / 2, xb + w / 2, 24.0)
        start, goal = (1.5, y0, 0.0), (xb, 22.0)
        legs = [("x", y0, (0.5, xb - w / 2 - 0.5)), ("y", xb, (y0 + w / 2 + 0.5, 23.5))]
    else:
        y0 = rng.uniform(9.0, 15.0)
        b.paint(SIDEWALK, 0.0, y0 - w / 2, 24.0, y0 + w / 2)
        start, goal = (1.5, y0, 0.0), (22.5, y0)
        legs = [("x", y0, (0.5, 23.5))]
    for axis, c, (lo, hi) in legs:
        n = int((hi - lo) / 2.2)
        for k in range(n):
            s = lo + (k + rng.uniform(0.2, 0.8)) * (hi - lo) / max(n, 1)
            side = rng.choice([-1.0, 1.0])
            kind = rng.random()
            # Bushes stand on the grass and may overhang the sidewalk's edge by up to 0.3 m;
            # poles stand on the sidewalk's edge. The middle 1.6 m always stays clear.
            off = side * (w / 2 + rng.uniform(0.2, 1.0))
            if kind < 0.55:
                p = (s, c + off) if axis == "x" else (c + off, s)
                b.bush(*p)
            elif kind < 0.8:
                off = side * rng.uniform(0.85, w / 2 - 0.1)
                p = (s, c + off) if axis == "x" else (c + off, s)
                b.pole(*p)
    # Bushes scattered on the grass further away (scenery).
    for _ in range(rng.integers(2, 6)):
        x, y = rng.uniform(1, 23), rng.uniform(1, 23)
        if b.terrain[int(y / b.shape.cell_m), int(x / b.shape.cell_m)] == GRASS and abs(y - y0) > w / 2 + 1.5:
            if not bend or abs(x - xb) > w / 2 + 1.5:
                b.bush(x, y)
    for _ in range(rng.integers(1, 4)):
        axis, c, rng_s = legs[rng.integers(len(legs))]
        _walker(b, c + rng.uniform(-0.6, 0.6), rng_s, axis=axis)
    return start, goal


def _plaza(b: WorldBuilder):
    """Campus plaza: paved square with grass beds, planter boxes, benches, lamp posts, crossing walkers."""
    rng = b.rng
    b.paint(SIDEWALK, 2.0, 2.0, 22.0, 22.0)
    # Grass beds and planters on a 3 x 3 lattice, leaving walkways between them.
    for i in range(3):
        for j in range(3):
            if rng.random() < 0.35 or (i == 1 and j == 1 and rng.random() < 0.5):
                continue
            cx, cy = 5.5 + 6.5 * j + rng.uniform(-0.5, 0.5), 5.5 + 6.5 * i + rng.uniform(-0.5, 0.5)
            hx, hy = rng.uniform(1.0, 1.8), rng.uniform(1.0, 1.8)
            if rng.random() < 0.5:
                b.paint(GRASS, cx - hx, cy - hy, cx + hx, cy + hy)
                if rng.random() < 0.6:
                    b.bush(cx, cy)
            else:
                b.box(cx, cy, hx, hy, rng.uniform(0.45, 0.8), rng.uniform(110, 160, size=3))
    for _ in range(rng.integers(2, 5)):  # lamp posts and benches near walkway edges
        cx, cy = 5.5 + 6.5 * rng.integers(0, 3) + rng.choice([-2.5, 2.5]), 5.5 + 6.5 * rng.integers(0, 3)
        if rng.random() < 0.5:
            b.pole(cx, cy)
        else:
            b.box(cx, cy, 0.25, 0.8, 0.45, (120, 80, 50))
    corner = rng.integers(4)
    starts = [(2.6, 2.6, math.pi / 4), (21.4, 2.6, 3 * math.pi / 4), (21.4, 21.4, -3 * math.pi / 4), (2.6, 21.4, -math.pi / 4)]
    start = starts[corner]
    gx, gy, _ = starts[(corner + 2) % 4]
    for _ in range(rng.integers(2, 6)):
        lane = 2.25 + 6.5 * rng.integers(0, 4)
        _walker(b, lane + rng.uniform(-0.3, 0.3), (2.5, 21.5), axis=rng.choice(["x", "y"]))
    return start, (gx, gy)


def _corridor(b: WorldBuilder, glass_prob=0.3):
    """Indoor hallway with one bend (drawn to the left; `training_worlds` mirrors every second one):
    walls, furniture along the walls, pillars, sometimes glass panes."""
    rng = b.rng
    b.terrain[:] = FLOOR
    w = rng.uniform(2.6, 3.6)
    y0 = rng.uniform(4.0, 6.0)
    xb = rng.uniform(14.0, 19.0)
    # Leg A along x at y0 (from x=0 to the bend), leg B along y at xb (to y=24).
    south, north = y0 - w / 2, y0 + w / 2
    west, east = xb - w / 2, xb + w / 2

    def wall(x0, y0_, x1, y1):
        # Split long walls into segments, some of them glass.
        n = max(1, int(math.hypot(x1 - x0, y1 - y0_) / 3.0))
        for k in range(n):
            a, c = k / n, (k + 1) / n
            glass = rng.random() < glass_prob
            b.wall(x0 + a * (x1 - x0), y0_ + a * (y1 - y0_), x0 + c * (x1 - x0), y0_ + c * (y1 - y0_),
                   rgb=(170, 200, 210) if glass else (214, 210, 200), glass=glass)

    wall(0.0, south, east + 0.1, south)       # outer wall of leg A
    wall(east, south, east, 24.0)             # outer wall of leg B
    wall(0.0, north, west, north)             # inner wall of leg A
    wall(west, north, west, 24.0)             # inner wall of leg B
    b.wall(0.0, south, 0.0, north)            # dead end behind the start
    # Furniture and pillars along walls, leaving >= 1.6 m clear.
    for _ in range(rng.integers(2, 5)):
        depth = rng.uniform(0.25, min(0.5, w - 1.6 - 0.2))
        length = rng.uniform(0.4, 1.0)
        if rng.random() < 0.5:
            x = rng.uniform(3.0, west - 1.0)
            y = south + 0.1 + depth / 2 if rng.random() < 0.5 else north - 0.1 - depth / 2
            b.box(x, y, length / 2, depth / 2, rng.uniform(0.7, 1.2), rng.uniform(60, 160, size=3))
        else:
            y = rng.uniform(north + 1.0, 22.0)
            x = west + 0.1 + depth / 2 if rng.random() < 0.5 else east - 0.1 - depth / 2
            b.box(x, y, depth / 2, length / 2, rng.uniform(0.7, 1.2), rng.uniform(60, 160, size=3))
    if rng.random() < 0.5:
        b.cyl(rng.uniform(4.0, west - 2.0), south + 0.35, 0.25, 2.6, (200, 196, 188))
    for _ in range(rng.integers(1, 3)):
        if rng.random() < 0.5:
            _walker(b, y0 + rng.uniform(-0.5, 0.5), (2.0, west - 0.5), axis="x")
        else:
            _walker(b, xb + rng.uniform(-0.5, 0.5), (north + 0.5, 23.0), axis="y")
    return (1.2, y0, 0.0), (xb, 22.5)


def _street(b: WorldBuilder, peds_on_crossing: int = 0, bushes: bool = False):
    """Road with sidewalks on both sides and a zebra crossing; parked cars; start and goal across."""
    rng = b.rng
    road_w = rng.uniform(6.0, 7.5)
    walk_w = rng.uniform(2.4, 3.2)
    yr0 = 12.0 - road_w / 2
    yr1 = 12.0 + road_w / 2
    b.paint(ROAD, 0.0, yr0, 24.0, yr1)
    b.paint(SIDEWALK, 0.0, yr0 - walk_w, 24.0, yr0)
    b.paint(SIDEWALK, 0.0, yr1, 24.0, yr1 + walk_w)
    xc = rng.uniform(9.0, 15.0)
    cw = rng.uniform(3.0, 4.0)
    b.crosswalk(xc - cw / 2, yr0, xc + cw / 2, yr1, stripe_axis="y")
    # Parked cars along the curbs, away from the crossing.
    for side in (0, 1):
        x = rng.uniform(0.5, 3.0)
        while x < 23.0:
            if abs(x - xc) > cw / 2 + 3.0 and rng.random() < 0.6:
                y = yr0 + 1.1 if side == 0 else yr1 - 1.1
                b.box(x, y, 2.2, 0.9, 1.45, rng.uniform(40, 220, size=3))
            x += rng.uniform(5.0, 7.0)
    # Poles and (optionally) bushes on the far edges of the sidewalks.
    for yy, sgn in ((yr0 - walk_w, 1.0), (yr1 + walk_w, -1.0)):
        for x in np.arange(rng.uniform(1.0, 4.0), 23.0, rng.uniform(4.0, 6.0)):
            if abs(x - xc) > cw / 2 + 0.8:
                b.pole(x, yy + sgn * 0.25)
        if bushes:
            for x in np.arange(rng.uniform(0.5, 2.0), 23.5, rng.uniform(2.0, 3.0)):
                b.bush(x, yy - sgn * rng.uniform(0.45, 0.8))
    sx = rng.choice([rng.uniform(1.5, xc - 4.0), rng.uniform(xc + 4.0, 22.5)])
    gx = rng.choice([rng.uniform(1.5, xc - 4.0), rng.uniform(xc + 4.0, 22.5)])
    ys, yg = yr0 - walk_w / 2, yr1 + walk_w / 2
    start = (sx, ys, 0.0 if sx < xc else math.pi)
    for _ in range(rng.integers(1, 3)):
        _walker(b, rng.choice([ys, yg]) + rng.uniform(-0.4, 0.4), (1.0, 23.0), axis="x")
    for k in range(peds_on_crossing):
        d = 1.0 if k % 2 == 0 else -1.0
        y = rng.uniform(yr0 - 1.0, yr1 + 1.0)
        b.ped(xc + rng.uniform(-cw / 2 + 0.4, cw / 2 - 0.4), y, 0.0, d * rng.uniform(0.6, 1.1))
    return start, (gx, yg)


# ----------------------------------------------------------------------------- evaluation scenarios


def _eval_crosswalk(b: WorldBuilder):
    """Scenario 1: outdoor crosswalk with pedestrians on it and bushes along the sidewalks."""
    return _street(b, peds_on_crossing=2, bushes=True)


def _eval_lowlight(b: WorldBuilder):
    """Scenario 2: pavement with pedestrians at night; low curbs (below the LiDAR plane) at its edges."""
    rng = b.rng
    w = rng.uniform(3.5, 4.5)
    y0 = rng.uniform(10.0, 14.0)
    b.paint(SIDEWALK, 0.0, y0 - w / 2, 24.0, y0 + w / 2)
    b.paint(ROAD, 0.0, y0 + w / 2 + 0.2, 24.0, 24.0)
    # A 0.15 m curb separates the pavement from the road: a low box all along the edge.
    for x in np.arange(0.0, 24.0, 6.0):
        b.box(x + 3.0, y0 + w / 2 + 0.1, 3.0, 0.1, 0.15, (150, 150, 140))
    for x in np.arange(rng.uniform(1.0, 3.0), 23.0, rng.uniform(3.0, 5.0)):
        b.bush(x, y0 - w / 2 - rng.uniform(0.4, 0.9))
    for x in np.arange(rng.uniform(2.0, 5.0), 23.0, 8.0):
        b.pole(x, y0 + w / 2 - 0.2)
    # Pedestrians walking towards the robot and one standing group.
    for _ in range(3):
        b.ped(rng.uniform(8.0, 22.0), y0 + rng.uniform(-1.0, 1.0), -rng.uniform(0.5, 1.0), 0.0)
    x = rng.uniform(9.0, 15.0)
    b.ped(x, y0 + rng.uniform(-0.6, 0.6), 0.0, 0.0)
    return (1.5, y0, 0.0), (22.5, y0)


def _eval_glass_hallway(b: WorldBuilder):
    """Scenario 3: indoor hallway lined with glass walls, pedestrians walking towards the robot."""
    rng = b.rng
    b.terrain[:] = FLOOR
    w = rng.uniform(2.8, 3.4)
    y0 = rng.uniform(10.0, 14.0)
    south, north = y0 - w / 2, y0 + w / 2
    for x in np.arange(0.0, 24.0, 3.0):
        glass_s, glass_n = rng.random() < 0.7, rng.random() < 0.7
        b.wall(x, south, x + 3.0, south, glass=glass_s, rgb=(170, 200, 210) if glass_s else (214, 210, 200))
        b.wall(x, north, x + 3.0, north, glass=glass_n, rgb=(170, 200, 210) if glass_n else (214, 210, 200))
        if x > 0:  # mullions between panes
            b.box(x, south, 0.08, 0.12, 2.6, (80, 80, 84))
            b.box(x, north, 0.08, 0.12, 2.6, (80, 80, 84))
    # Glass partition sticking out into the hallway (the robot must go around it).
    xg = rng.uniform(9.0, 14.0)
    side = rng.choice([-1.0, 1.0])
    depth = w - rng.uniform(2.0, 2.3)
    yy = south + depth / 2 if side < 0 else north - depth / 2
    b.box(xg, yy, 0.05, depth / 2, 2.2, (170, 200, 210), glass=True)
    b.wall(0.0, south, 0.0, north)
    # Offices behind the glass: furniture the camera sees through the panes.
    for _ in range(4):
        b.box(rng.uniform(1.0, 23.0), rng.choice([south - 1.5, north + 1.5]), 0.6, 0.4, 0.9, rng.uniform(60, 160, size=3))
    for _ in range(2):
        b.ped(rng.uniform(12.0, 22.0), y0 + rng.uniform(-0.6, 0.6), -rng.uniform(0.5, 1.0), 0.0)
    return (1.2, y0, 0.0), (22.5, y0)


_GENERATORS = {
    "sidewalk": (_sidewalk, {}),
    "plaza": (_plaza, {}),
    "corridor": (_corridor, dict(light=0.85, sky=[[200, 198, 192], [225, 222, 215]])),
    "street": (_street, {}),
    "eval_crosswalk": (_eval_crosswalk, {}),
    "eval_lowlight": (_eval_lowlight, dict(light=0.3, noise=0.05, sky=[[12, 14, 30], [40, 40, 60]])),
    "eval_glass_hallway": (_eval_glass_hallway, dict(light=0.85, sky=[[200, 198, 192], [225, 222, 215]])),
}
# The training families whose generators draw a bend to one side (the left, seen from the start):
# `training_worlds` mirrors every second bent world of each, so a policy's data turn both ways, as
# a campus's do. The street is handed neither way (its start and goal sides are drawn), the plaza
# is symmetric, and no evaluation scenario is ever mirrored.
HANDED_FAMILIES = ("sidewalk", "corridor")
# The generators cover exactly the families the `World` type names, in its index order.
assert tuple(_GENERATORS) == FAMILIES, (tuple(_GENERATORS), FAMILIES)


def time_of_day(seed: int) -> float:
    """A training drive's time of day in [0, 1) (0: day, 1: night), drawn uniformly from its world
    seed (seeded NumPy: the same seed gives the same draw; independent of the world's layout)."""
    return float(np.random.default_rng([int(seed), 0x11647]).uniform())


def relight(world: World, t: float) -> World:
    """`world` at time of day `t` in [0, 1]: the light level, the sensor noise and the sky move
    linearly from the world's own (t = 0) to night (`NIGHT_LIGHT`, `NIGHT_NOISE`, `NIGHT_SKY`;
    ours). Only the lighting changes: the layout, the walkers and the ground's colours stay, so a
    drive in a relit world is the same drive. A family that names its own sky (indoors: a ceiling)
    is lit the same at every hour and comes back as it is."""
    if not 0.0 <= t <= 1.0:
        raise InputError(f"time of day: must be in [0, 1], got {t}")
    if "sky" in _GENERATORS[FAMILIES[int(world.family)]][1]:
        return world
    lerp = lambda a, b: (1 - t) * np.asarray(a, np.float32) + t * np.asarray(b, np.float32)  # noqa: E731
    return world.replace(light=jnp.asarray(lerp(world.light, NIGHT_LIGHT), jnp.float32),
                         noise=jnp.asarray(lerp(world.noise, NIGHT_NOISE), jnp.float32),
                         sky_rgb=jnp.asarray(lerp(world.sky_rgb, np.asarray(NIGHT_SKY) / 255.0), jnp.float32))


def make_world(family: str, seed: int, shape: WorldShape = WorldShape(), *, mirror: bool = False) -> World:
    """A seeded world of the given family (host NumPy; the same seed gives the same world).

    Args:
      family: one of FAMILIES (TRAIN_FAMILIES or EVAL_SCENARIOS).
      seed: integer seed.
      shape: array sizes (static; the default fits every family).
      mirror: reflect the world across the map's middle line y = H / 2 (a training family's left
        bend becomes a right bend; `training_worlds` decides which); never an evaluation scenario.
    Returns:
      World with arrays of the sizes in `shape`.
    """
    if mirror and family in EVAL_SCENARIOS:
        raise InputError(f"mirror: the evaluation scenario {family!r} is never mirrored")
    return _Drawn(family, seed, shape).build(mirror=mirror)


class _Drawn:
    """A family's scene drawn on its builder, not yet built: `build(mirror=...)` makes the World."""

    def __init__(self, family: str, seed: int, shape: WorldShape):
        if family not in _GENERATORS:
            raise InputError(f"family: unknown world family {family!r}; expected one of {', '.join(FAMILIES)}")
        gen, self.extra = _GENERATORS[family]
        self.family = family
        self.builder = WorldBuilder(shape, np.random.default_rng([int(seed), FAMILIES.index(family)]))
        self.start, self.goal = gen(self.builder)

    def build(self, *, mirror: bool = False) -> World:
        return self.builder.build(start=self.start, goal=self.goal, family=self.family, mirror=mirror, **self.extra)


def _side(start, goal) -> int:
    # Read as the World stores them (float32), so a drawn scene and its World agree.
    sx, sy, yaw = np.asarray(start, np.float32).astype(np.float64)
    gx, gy = np.asarray(goal, np.float32).astype(np.float64)
    lateral = math.cos(yaw) * (gy - sy) - math.sin(yaw) * (gx - sx)
    return 0 if abs(lateral) < 1e-3 else (1 if lateral > 0 else -1)


def bend_side(world: World) -> int:
    """Which way a world's drive turns, seen from the start's heading: +1 when the goal lies to the
    left, -1 to the right, 0 dead ahead (within 1 mm)."""
    return _side(world.start, world.goal)


def training_worlds(rows, shape: WorldShape = WorldShape()) -> list[World]:
    """The worlds of a list of training drives `rows` [(family, seed), ...], in order.

    A handed family's generator (`HANDED_FAMILIES`) always bends left; of its bent worlds in
    `rows`, every second one is mirrored (the 2nd, 4th, ... of each family), so the bends of any
    list of drives turn right as often as left, to within one per family (ours). Straight worlds
    and the other families come as `make_world` draws them.
    """
    worlds, bent = [], {}
    for family, seed in rows:
        scene = _Drawn(family, seed, shape)  # drawn once; its bend is known before it is built
        mirror = False
        if family in HANDED_FAMILIES and _side(scene.start, scene.goal) != 0:
            bent[family] = bent.get(family, 0) + 1
            mirror = bent[family] % 2 == 0
        worlds.append(scene.build(mirror=mirror))
    return worlds


def add_oncoming_walkers(world: World, path, count: int, rng: np.random.Generator, dt: float, *,
                         speed_range=(0.6, 1.2), max_chord_dev_m: float = 0.4) -> World:
    """`world` with up to `count` more pedestrians, each walking towards a robot that drives `path`.

    For every walker (while a pedestrian slot is free) a meeting point is drawn at 30-80 % of the
    path's length and a walking speed from `speed_range` (ours); the walker starts on the path
    further on, where it would have to set off to reach the meeting point when the robot does
    (`path[i]` is the robot's position after i steps of `dt` s), and walks straight back along the
    path towards it, 0-0.3 m to one side. The straight line may not leave the path by more than
    `max_chord_dev_m` (past a bend the walker starts nearer, and so meets the robot earlier); a walker
    that would start within 2.5 m of the path's start, or that has no room, is not added. Host NumPy,
    seeded by `rng`; the walkers already there and everything else in `world` stay as they are.

    Args:
      world: one (unstacked) World.
      path: (T, 2) positions of a drive in `world`, one per step.
      count: walkers to add (at most the free pedestrian slots).
      rng: NumPy generator (the walkers' draws).
      dt: the path's step (s).
    """
    path = np.asarray(path, np.float64)
    if path.ndim != 2 or path.shape[1] != 2:
        raise InputError(f"path: (T, 2) positions, got shape {path.shape}")
    valid = np.asarray(world.ped_valid).copy()
    arrays = {k: np.asarray(getattr(world, k)).copy() for k in
              ("ped_pos", "ped_vel", "ped_pref_vel", "ped_radius", "ped_height", "ped_rgb")}
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    for _ in range(int(count)):
        u, speed = rng.uniform(0.3, 0.8), rng.uniform(*speed_range)
        side, radius, height = rng.uniform(-0.3, 0.3), rng.uniform(0.22, 0.28), rng.uniform(1.55, 1.85)
        rgb = rng.uniform(30, 220, size=3) / 255.0
        free = np.flatnonzero(~valid)
        if not free.size or s[-1] <= 0.0:
            break
        i_m = int(np.searchsorted(s, u * s[-1]))
        i_q = min(int(np.searchsorted(s, s[i_m] + speed * i_m * dt)), len(path) - 1)
        while i_q > i_m + 1:  # the straight walk back must follow the path
            a, b = path[i_q], path[i_m]
            ab = b - a
            t = np.clip((path[i_m:i_q] - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
            if np.max(np.hypot(*(path[i_m:i_q] - (a + t[:, None] * ab)).T)) <= max_chord_dev_m:
                break
            i_q -= 1
        ab = path[i_m] - path[i_q]
        dist = float(np.hypot(*ab))
        if i_q <= i_m or dist < 1e-6:
            continue
        heading = ab / dist
        start = path[i_q] + side * np.array([-heading[1], heading[0]])
        if np.hypot(*(start - path[0])) < 2.5:
            continue
        j = int(free[0])
        arrays["ped_pos"][j] = start
        arrays["ped_vel"][j] = arrays["ped_pref_vel"][j] = speed * heading
        arrays["ped_radius"][j], arrays["ped_height"][j], arrays["ped_rgb"][j] = radius, height, rgb
        valid[j] = True
    return world.replace(**{k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()},
                         ped_valid=jnp.asarray(valid))
