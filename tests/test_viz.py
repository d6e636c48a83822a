"""The figure package: arcs land where the geometry puts them, and every figure writer produces
a readable image file atomically."""

from __future__ import annotations

import cv2
import numpy as np

from halo_jax.geometry import CameraConfig
from halo_jax.viz.curves import plot_policy_curves
from halo_jax.viz.report import save_reward_heatmap, save_trajectory_plots
from halo_jax.viz.reward_frames import reward_frames_figure
from halo_jax.viz.trajectories import draw_trajectories, pixel_paths, save_png

# Level camera 1 m up, f = 100 px, principal point (50, 40): the ground point (x, 0) is at
# u = 50, v = 40 + 100 / x (hand-computed pinhole).
LEVEL = CameraConfig(100.0, 100.0, 50.0, 40.0, 100, 80, 1.0, 0.0)


def test_pixel_paths_follow_the_pinhole():
    uv, valid = pixel_paths(np.array([[1.0, 0.0]]), LEVEL, horizon_s=2.0)
    assert not valid[0, 0] and valid[0, 1:].all()  # the robot's own position is at depth 0
    np.testing.assert_allclose(uv[0, -1], [50.0, 90.0], atol=1e-3)
    np.testing.assert_allclose(uv[0, 10], [50.0, 140.0], atol=1e-3)  # x = 1 m: v = 40 + 100


def test_draw_trajectories_draws_on_the_projected_pixels():
    img = np.zeros((80, 100, 3), np.uint8)
    out = draw_trajectories(img, np.array([[1.0, 0.0]]), LEVEL, highlight=0, horizon_s=3.0)
    assert img.max() == 0  # the input is not drawn on
    # Straight ahead from x = 1.25 m (v = 120, off the image) to 3 m (v = 73.3): column 50.
    assert out[75, 50].max() == 255 and out[75, 50].min() == 255  # the highlight is white
    assert out[60, 10:40].max() == 0 and out[20:40].max() == 0  # nothing off the line or above it


def test_save_png_round_trip(tmp_path):
    rgb = np.zeros((6, 7, 3), np.uint8)
    rgb[..., 0] = 200  # red in RGB
    save_png(tmp_path / "x.png", rgb)
    back = cv2.imread(str(tmp_path / "x.png"))
    assert back.shape == (6, 7, 3) and (back[..., 2] == 200).all() and (back[..., :2] == 0).all()
    assert not list(tmp_path.glob(".*"))


def test_report_figures_are_written(tmp_path):
    from halo_jax.sim import families as F
    from halo_jax.sim import world as W

    worlds = W.stack_worlds([F.make_world(W.EVAL_SCENARIOS[0], s) for s in range(2)])
    path = np.stack([np.linspace(0, 5, 8), np.zeros(8)], -1)[None].repeat(2, 0)
    arr = {"dwa/path": path, "dwa/metric/success": np.array([True, False]), "expert/path": path + 0.2}
    written = save_trajectory_plots(tmp_path, worlds, arr, ["crosswalk"], 2, ["dwa"], 0.5, labels={"dwa": "DWA"})
    assert [p.name for p in written] == ["trajectories_crosswalk.png", "trials_crosswalk.png"]
    actions = np.stack(np.meshgrid(np.linspace(0.5, 1.5, 5), np.linspace(-0.5, 0.5, 5), indexing="ij"), -1)
    actions = actions.reshape(25, 2)
    save_reward_heatmap(tmp_path / "h.png", np.full((80, 100, 3), 90, np.uint8), actions, LEVEL,
                        np.arange(25.0), (5, 5), title="t")
    for p in [*written, tmp_path / "h.png"]:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 100 and np.std(img) > 5


def test_reward_frames_figure_has_two_panels_per_frame():
    actions = np.tile(np.array([[1.0, 0.0]] * 12 + [[1.0, 0.1]] + [[1.0, -0.1]] * 12), (2, 1, 1))
    rewards = np.tile(np.arange(25.0), (2, 1))
    rankings = np.tile(np.arange(25)[::-1], (2, 1))
    fig = reward_frames_figure([np.zeros((80, 100, 3), np.uint8)] * 2, actions, rewards, rankings, LEVEL,
                               horizon_s=3.0, frames=[0, 4], answered=[True, False])
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["frame 0: predicted reward (best #24)", "frame 0: target ranking",
                      "frame 4: predicted reward (best #24)", "frame 4: target ranking (not answered)"]
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_policy_curves_draw_only_what_the_run_logs(tmp_path):
    """BC logs no critic or value loss, TD3-BC no value loss: no empty panels for them."""
    def history(keys):
        return [{"seed": s, "step": t, **{k: 1.0 / t for k in keys}} for s in (0, 1) for t in (2, 4, 6)]

    val = ["val/action_error", "val/frechet"]
    iql = plot_policy_curves(history(["critic/loss", "value/loss", "actor/loss", *val]), tmp_path / "i.png", "iql")
    assert iql == ["IQL train critic/loss", "IQL train value/loss", "IQL train actor/loss",
                   "IQL validation val/action_error", "IQL validation val/frechet"]
    td3 = plot_policy_curves(history(["critic/loss", "actor/loss", *val]), tmp_path / "t.png", "td3bc")
    assert td3 == ["TD3BC train critic/loss", "TD3BC train actor/loss", "TD3BC validation val/action_error",
                   "TD3BC validation val/frechet"]
    bc = plot_policy_curves(history(["actor/loss", "val/action_error"]), tmp_path / "b.png", "bc")
    assert bc == ["BC train actor/loss", "BC validation val/action_error"]
    for name in ("i.png", "t.png", "b.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_policy_curves([], tmp_path / "none.png", "bc") == [] and not (tmp_path / "none.png").exists()
