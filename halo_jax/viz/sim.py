"""Visuals: top-down maps of a world with trajectories, and an episode GIF (camera beside map).

Host code (matplotlib, Agg backend; Pillow for the GIF). Writes are atomic (temp file, then
`os.replace`).
"""

from __future__ import annotations

import io

import numpy as np

from halo_jax.io import atomic_write_bytes, save_figure

__all__ = ["draw_map", "save_map_png", "save_episode_gif"]

# Twelve distinct colours (ours): one per method of the largest table (its paper rows and every
# diagnostic rung), so no two rows of one figure share a colour; black is the expert's.
TRAJECTORY_COLOURS = ["#e41a1c", "#377eb8", "#ff7f00", "#984ea3", "#00b3b3", "#a65628", "#f781bf", "#4daf4a",
                      "#7f7f7f", "#bcbd22", "#000080", "#e7298a"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_map(ax, world, *, ped_tracks=None, trajectories=None, robot_width_m=None, time_index=None):
    """Draw a world top-down on a matplotlib axis.

    Args:
      ax: matplotlib axis.
      world: one `World` (not a batch).
      ped_tracks: optional (T, NP, 2) pedestrian positions over time, drawn as fading dots.
      trajectories: optional {label: (T, >=2) array of x, y (, yaw)} robot paths.
      robot_width_m: if given, the robot's disc at the last pose of each trajectory.
      time_index: if given, draw pedestrians (and trajectory heads) at this step only.
    """
    from matplotlib.patches import Circle, Polygon

    w = {k: np.asarray(v) for k, v in vars(world).items()}
    rows, cols = w["terrain"].shape
    cell = float(w["cell_m"])
    ox, oy = w["origin"]
    ax.imshow(w["terrain_rgb"], origin="lower", extent=(ox, ox + cols * cell, oy, oy + rows * cell),
              interpolation="nearest")
    for i in np.flatnonzero(w["box_valid"]):
        c, h, yaw = w["box_center"][i], w["box_half"][i], w["box_yaw"][i]
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        corners = c + (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * h) @ rot.T
        if w["box_glass"][i]:
            ax.add_patch(Polygon(corners, closed=True, fc=(0.55, 0.8, 1.0, 0.45), ec="#2a6db0", lw=1.2))
        else:
            ax.add_patch(Polygon(corners, closed=True, fc=w["box_rgb"][i], ec="k", lw=0.5))
    for i in np.flatnonzero(w["cyl_valid"]):
        ax.add_patch(Circle(w["cyl_center"][i], max(w["cyl_radius"][i], 0.08), fc=w["cyl_rgb"][i], ec="k", lw=0.4))
    valid = w["ped_valid"]
    if ped_tracks is not None:
        tracks = np.asarray(ped_tracks)
        if time_index is not None:
            pts = tracks[time_index]
            for i in np.flatnonzero(valid):
                ax.add_patch(Circle(pts[i], w["ped_radius"][i], fc=w["ped_rgb"][i], ec="k", lw=0.8))
        else:
            T = tracks.shape[0]
            for t in range(0, T, max(1, T // 25)):
                alpha = 0.15 + 0.85 * t / max(T - 1, 1)
                for i in np.flatnonzero(valid):
                    ax.add_patch(Circle(tracks[t, i], w["ped_radius"][i], fc=(*w["ped_rgb"][i], alpha), ec="none"))
    else:
        for i in np.flatnonzero(valid):
            ax.add_patch(Circle(w["ped_pos"][i], w["ped_radius"][i], fc=w["ped_rgb"][i], ec="k", lw=0.8))
            ax.arrow(*w["ped_pos"][i], *w["ped_pref_vel"][i], head_width=0.2, color="k", lw=0.6)
    sx, sy, syaw = w["start"]
    ax.plot([sx], [sy], marker="o", ms=8, mfc="white", mec="k", ls="none", label="start")
    ax.arrow(sx, sy, 0.8 * np.cos(syaw), 0.8 * np.sin(syaw), head_width=0.25, color="k")
    ax.plot([w["goal"][0]], [w["goal"][1]], marker="*", ms=16, mfc="gold", mec="k", ls="none", label="goal")
    for k, (label, traj) in enumerate((trajectories or {}).items()):
        traj = np.asarray(traj)
        if time_index is not None:
            traj = traj[: time_index + 1]
        colour = TRAJECTORY_COLOURS[k % len(TRAJECTORY_COLOURS)]
        ax.plot(traj[:, 0], traj[:, 1], "-", color=colour, lw=2.0, label=label)
        if robot_width_m is not None and len(traj):
            ax.add_patch(Circle(traj[-1, :2], robot_width_m / 2, fc="none", ec=colour, lw=1.5))
    ax.set_xlim(ox, ox + cols * cell)
    ax.set_ylim(oy, oy + rows * cell)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def save_map_png(path, world, *, ped_tracks=None, trajectories=None, robot_width_m=None, title=None, dpi=110):
    """Write a top-down map PNG of `world` (see `draw_map` for the arguments)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    draw_map(ax, world, ped_tracks=ped_tracks, trajectories=trajectories, robot_width_m=robot_width_m)
    if title:
        ax.set_title(title)
    if trajectories:
        ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    save_figure(fig, path, dpi=dpi, bbox_inches="tight")


def save_episode_gif(path, world, frames, poses, *, ped_tracks=None, every: int = 2, fps: float = 5.0,
                     title=None):
    """Write an animated GIF: the camera view beside the top-down map, one panel pair per frame.

    Args:
      frames: (T, H, W, 3) uint8 camera images.
      poses: (T, 3) robot poses.
      ped_tracks: optional (T, NP, 2) pedestrian positions.
      every: keep one frame in `every` (GIFs get big).
      fps: playback rate.
    """
    from PIL import Image

    plt = _plt()
    frames = np.asarray(frames)
    poses = np.asarray(poses)
    images = []
    for t in range(0, len(frames), every):
        fig, (a0, a1) = plt.subplots(1, 2, figsize=(8.0, 4.0))
        a0.imshow(frames[t])
        a0.set_axis_off()
        a0.set_title(f"camera  t={t}")
        draw_map(a1, world, ped_tracks=ped_tracks, trajectories={"robot": poses}, time_index=t, robot_width_m=0.5)
        if title:
            a1.set_title(title)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=60)
        plt.close(fig)
        buf.seek(0)
        images.append(Image.open(buf).convert("P", palette=Image.ADAPTIVE))
    out = io.BytesIO()
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    atomic_write_bytes(path, out.getvalue())
