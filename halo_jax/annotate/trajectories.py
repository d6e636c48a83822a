"""The 25-action grid's 3-second trajectories projected into a frame, for the annotation page.

Computed in Python (one jitted function, compiled once per server) so the page draws exactly the
actions and the camera model the reward model is trained with.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.geometry import CameraConfig, project_trajectories
from halo_jax.preferences import action_grid

__all__ = ["ProjectionConfig", "camera_for_episode", "make_projector", "polylines"]


@dataclasses.dataclass(frozen=True)
class ProjectionConfig:
    """How trajectories are drawn.

    Attributes:
      horizon_s: how long each action is held (s; default 3.0: the paper's 3-second trajectories).
      dt: spacing of the drawn points (s; default 0.1: ours, smooth enough at any image size).
      min_depth_m: points closer to the camera than this along its optical axis are not drawn
        (m; default 0.05: ours, they project far outside the image or behind it).
    """

    horizon_s: float = 3.0
    dt: float = 0.1
    min_depth_m: float = 0.05


def camera_for_episode(meta: dict, image_hw: tuple[int, int], override: str | None = None):
    """The camera preset named in meta["camera"] (or `override`), resized to the frames' size.

    Returns (camera, name, note): note says when the preset was not taken from the episode.
    """
    name = override or meta.get("camera")
    note = ""
    if override:
        note = f"camera {override!r} from the command line"
    elif name is None:
        name, note = "jackal", "meta.json has no 'camera': using the 'jackal' preset"
    try:
        camera = CameraConfig.preset(str(name))
    except ValueError as err:
        from halo_jax.errors import InputError
        raise InputError(f"meta.json: camera: {err}") from None
    h, w = image_hw
    return camera.resized(int(w), int(h)), str(name), note


def _project(reference, *, camera, horizon_s, dt):
    """reference (2,) -> grid (25,2), uv (25,P,2) pixels, depth (25,P) m."""
    grid = action_grid(reference)
    return (grid,) + project_trajectories(grid, camera, horizon_s=horizon_s, dt=dt)


def make_projector(camera: CameraConfig, config: ProjectionConfig = ProjectionConfig()):
    """Build `project(reference (2,)) -> dict` and `project_actions(actions (N,2)) -> list`.

    `project` returns {"grid": (25,2) list, "reference_index": 12, "trajectories": 25 lists of
    polylines}; each polyline is a list of [u, v] pixels (rounded to 0.1 px) of consecutive points
    in front of the camera. Both functions are jitted once here.
    """
    grid_fn = jax.jit(partial(_project, camera=camera, horizon_s=config.horizon_s, dt=config.dt))
    act_fn = jax.jit(partial(project_trajectories, camera=camera, horizon_s=config.horizon_s, dt=config.dt))
    limit = 4.0 * max(camera.width, camera.height)

    def project(reference):
        grid, uv, depth = grid_fn(jnp.asarray(reference, jnp.float32))
        grid, uv, depth = np.asarray(grid), np.asarray(uv), np.asarray(depth)
        return {
            "grid": [[round(float(a), 4), round(float(b), 4)] for a, b in grid],
            "reference_index": int(grid.shape[0] // 2),
            "trajectories": [polylines(uv[k], depth[k], config.min_depth_m, limit) for k in range(grid.shape[0])],
        }

    def project_actions(actions):
        actions = np.asarray(actions, np.float32).reshape(-1, 2)
        uv, depth = act_fn(jnp.asarray(actions))
        uv, depth = np.asarray(uv), np.asarray(depth)
        return [polylines(uv[k], depth[k], config.min_depth_m, limit) for k in range(actions.shape[0])]

    return project, project_actions


def polylines(uv: np.ndarray, depth: np.ndarray, min_depth: float, limit: float) -> list:
    """Split a projected path into runs of drawable points.

    Args:
      uv: (P,2) pixels; depth: (P,) camera depth (m).
      min_depth: points at smaller depth are dropped (behind or too close to the camera).
      limit: points further than this from the origin in pixels are dropped (far off-image).
    Returns:
      list of polylines, each a list of [u, v] (2+ points).
    """
    ok = (depth > min_depth) & np.all(np.isfinite(uv), axis=-1) & np.all(np.abs(uv) < limit, axis=-1)
    runs, cur = [], []
    for good, (u, v) in zip(ok, uv):
        if good:
            cur.append([round(float(u), 1), round(float(v), 1)])
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    return [r for r in runs if len(r) >= 2]
