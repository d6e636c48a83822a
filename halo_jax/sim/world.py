"""World types and files: terrain rasters, static obstacles, glass, pedestrians and lighting as
fixed-size arrays, and their .npz files. The world families that fill them are
`halo_jax.sim.families`.

A `World` is a pytree (flax.struct) whose arrays have the same shapes for every family, set by
`WorldShape`, so worlds stack along a batch axis (`stack_worlds`) and vmap. Coordinates are
metres in a world frame with x east, y north, yaw counter-clockwise from +x (the robot frame's
convention, lifted to the world). Raster cell (i, j) covers x in origin_x + [j, j+1) * cell_m
and y in origin_y + [i, i+1) * cell_m.

Obstacles are vertical prisms standing on the ground:
  boxes      centre (2,), half-sizes (2,) along the box's own axes, yaw, height, colour, glass flag;
  cylinders  centre (2,), radius, height, colour, texture amplitude (bushes are textured, poles not);
  pedestrians position (2,), velocity (2,), preferred velocity (2,), radius, height, colour.
Padding entries have valid = False and sit far away (never hit by rays or collision tests).
"""

from __future__ import annotations

import dataclasses
import io
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_bytes

__all__ = [
    "GRASS", "SIDEWALK", "ROAD", "CROSSWALK", "FLOOR", "TERRAIN_NAMES",
    "WorldShape", "World", "stack_worlds", "unstack_world",
    "save_world", "load_world", "TRAIN_FAMILIES", "EVAL_SCENARIOS", "FAMILIES",
]

# Terrain type ids of the raster.
GRASS, SIDEWALK, ROAD, CROSSWALK, FLOOR = 0, 1, 2, 3, 4
TERRAIN_NAMES = ("grass", "sidewalk", "road", "crosswalk", "floor")
# World families: `World.family` indexes this tuple; the generators live in `halo_jax.sim.families`.
TRAIN_FAMILIES = ("sidewalk", "plaza", "corridor", "street")
EVAL_SCENARIOS = ("eval_crosswalk", "eval_lowlight", "eval_glass_hallway")
FAMILIES = TRAIN_FAMILIES + EVAL_SCENARIOS


@dataclasses.dataclass(frozen=True)
class WorldShape:
    """Fixed array sizes shared by every world, so worlds of all families stack and vmap.

    Attributes:
      raster_hw: terrain raster rows x columns (cells; default 192 x 192: ours).
      cell_m: raster cell size (m; default 0.125 m: ours, 24 m x 24 m maps).
      max_boxes: box slots (default 40: ours).
      max_cylinders: cylinder slots (default 40: ours).
      max_pedestrians: pedestrian slots (default 8: ours).
    """

    raster_hw: tuple[int, int] = (192, 192)
    cell_m: float = 0.125
    max_boxes: int = 40
    max_cylinders: int = 40
    max_pedestrians: int = 8

    @property
    def size_m(self) -> tuple[float, float]:
        """Map extent (x, y) in metres."""
        return self.raster_hw[1] * self.cell_m, self.raster_hw[0] * self.cell_m


@struct.dataclass
class World:
    """One simulated scene. Shapes: NB boxes, NC cylinders, NP pedestrians, raster (R, C)."""

    terrain: jnp.ndarray          # (R, C) int32 terrain type ids
    terrain_rgb: jnp.ndarray      # (R, C, 3) uint8 colour with low-frequency texture
    origin: jnp.ndarray           # (2,) float32 world (x, y) of the raster's corner (m)
    cell_m: jnp.ndarray           # () float32 raster cell size (m)
    box_center: jnp.ndarray       # (NB, 2) float32 (m)
    box_half: jnp.ndarray         # (NB, 2) float32 half-sizes along the box's axes (m)
    box_yaw: jnp.ndarray          # (NB,) float32 (rad)
    box_height: jnp.ndarray       # (NB,) float32 (m)
    box_rgb: jnp.ndarray          # (NB, 3) float32 in [0, 1]
    box_valid: jnp.ndarray        # (NB,) bool
    box_glass: jnp.ndarray        # (NB,) bool: glass (seen through by the camera, not by LiDAR)
    cyl_center: jnp.ndarray       # (NC, 2) float32 (m)
    cyl_radius: jnp.ndarray       # (NC,) float32 (m)
    cyl_height: jnp.ndarray       # (NC,) float32 (m)
    cyl_rgb: jnp.ndarray          # (NC, 3) float32 in [0, 1]
    cyl_texture: jnp.ndarray      # (NC,) float32 texture amplitude (0 = plain)
    cyl_valid: jnp.ndarray        # (NC,) bool
    ped_pos: jnp.ndarray          # (NP, 2) float32 current position (m)
    ped_vel: jnp.ndarray          # (NP, 2) float32 current velocity (m/s)
    ped_pref_vel: jnp.ndarray     # (NP, 2) float32 preferred (constant) velocity (m/s)
    ped_radius: jnp.ndarray       # (NP,) float32 (m)
    ped_height: jnp.ndarray       # (NP,) float32 (m)
    ped_rgb: jnp.ndarray          # (NP, 3) float32 in [0, 1] clothing colour
    ped_valid: jnp.ndarray        # (NP,) bool
    light: jnp.ndarray            # () float32 illumination (1 = day, ~0.3 = low light)
    noise: jnp.ndarray            # () float32 sensor noise std in [0, 1] units of intensity
    sky_rgb: jnp.ndarray          # (2, 3) float32 sky colour at the zenith and at the horizon
    start: jnp.ndarray            # (3,) float32 start pose (x, y, yaw)
    goal: jnp.ndarray             # (2,) float32 goal position (m)
    family: jnp.ndarray           # () int32 index into FAMILIES


def stack_worlds(worlds) -> World:
    """Stack worlds of equal shapes along a new leading axis."""
    # Stacked on the host: `jnp.stack` would dispatch one program per field and world count.
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *worlds)


def unstack_world(worlds: World, i: int) -> World:
    """The i-th world of a stacked batch."""
    return jax.tree.map(lambda x: x[i], worlds)


def save_world(path, world: World) -> None:
    """Write a world (or a stacked batch) to an .npz file, atomically."""
    arrays = {f.name: np.asarray(getattr(world, f.name)) for f in dataclasses.fields(world)}
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_world(path) -> World:
    """Read a world written by `save_world`."""
    try:
        with np.load(os.fspath(path)) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read world file ({e})") from None
    names = [f.name for f in dataclasses.fields(World)]
    missing = [n for n in names if n not in arrays]
    if missing:
        raise InputError(f"{path}: world file lacks fields {', '.join(missing)}")
    return World(**{n: jnp.asarray(arrays[n]) for n in names})
