"""A bundle trained on one robot, driven by another: the cameras of a cross-robot evaluation.

The paper trains on SCAND (Jackal, Spot) and deploys on a Clearpath Husky with a RealSense
D435i. A bundle records the camera its features were computed on (the training robot's encoder
view); at test time the frames come from the deployment robot's camera. Three cameras follow:

* the encoder's input resolution is the bundle's (`image_size` x `image_size`, short side
  `resize_short` before the crop): the frozen encoder and the trained heads expect that grid;
* the rendering camera is the deployment camera's encoder view at that resolution
  (`CameraConfig.encoder_view(image_size, resize_short)` of the D435i): the frames the robot
  really sees, after the same resize and crop the training frames had;
* the trajectory masks use the rendering camera, not the bundle's. The masks gate the patch
  features of the frame being scored (Section 4.5: the mask CNN's map multiplies the patch
  embeddings), so a mask must cover the pixels where the candidate's path lies in *that*
  frame; masks drawn with the training camera would point at the ground a Jackal's camera would
  see there, i.e. at the wrong patches. Only the masks change: the weights are the bundle's.

Actions need nothing: a policy's outputs are denormalised with its bundle's action scale (the
training robot's limits) and the simulator and the drive node clamp every command to the
deployment robot's limits (`RobotConfig`). Nothing here imports JAX until a bundle is loaded.
"""

from __future__ import annotations

import dataclasses

from halo_jax.errors import InputError
from halo_jax.geometry import CameraConfig
from halo_jax.robots import RobotConfig

__all__ = ["DeploymentView", "deployment_view", "load_reward_on"]


@dataclasses.dataclass(frozen=True)
class DeploymentView:
    """The cameras of one (bundle, deployment robot) pair.

    Attributes:
      robot: the deployment robot (its limits clamp every command).
      train_camera: the bundle's feature camera (the training robot's encoder view).
      render_camera: the deployment camera's encoder view at the bundle's crop size: what the
        closed loop renders and the encoder reads.
      mask_camera: the camera of the trajectory masks at test time (the render camera; module
        docstring).
    """

    robot: RobotConfig
    train_camera: CameraConfig
    render_camera: CameraConfig
    mask_camera: CameraConfig

    @property
    def same_camera(self) -> bool:
        """True when deployment changes nothing the model sees (same-robot evaluation)."""
        return self.train_camera == self.render_camera


def deployment_view(robot: str | RobotConfig, train_camera: CameraConfig, *,
                    resize_short: int | None = None) -> DeploymentView:
    """The cameras for evaluating a bundle whose feature camera is `train_camera` on `robot`.

    Args:
      robot: a `RobotConfig` or a preset name ('husky', 'jackal', 'spot'); its `camera` preset is
        the deployment camera.
      train_camera: the bundle's feature camera (square crop, `image_size` px).
      resize_short: short side before the crop (px); default 256 / 224 of the crop size, the
        ratio every preset and bundle uses.
    Returns:
      the `DeploymentView`.
    """
    if isinstance(robot, str):
        try:
            robot = RobotConfig.preset(robot)
        except ValueError as err:
            raise InputError(f"robot: {err}") from None
    if train_camera.width != train_camera.height:
        raise InputError(f"camera: the bundle's feature camera is {train_camera.width}x{train_camera.height}, "
                         "not a square encoder crop")
    size = int(train_camera.width)
    # The bundles' configs record DINOv2's resize as resize_short; None: encoder_view's default ratio.
    render = CameraConfig.preset(robot.camera).encoder_view(size, resize_short)
    return DeploymentView(robot=robot, train_camera=train_camera, render_camera=render, mask_camera=render)


def load_reward_on(path, camera: CameraConfig):
    """A reward bundle loaded with its trajectory masks drawn on `camera` (a `RewardScorer`).

    The weights, model config and action grid are the bundle's; only the mask camera changes
    (module docstring). `camera` must have the bundle's crop size: the encoder's input
    resolution is the bundle's, whatever camera took the frame. Raises InputError otherwise.
    """
    import functools

    import jax
    import jax.numpy as jnp

    from halo_jax.export import RewardScorer, read_reward_bundle
    from halo_jax.nn.reward_model import RewardModel

    b = read_reward_bundle(path)
    trained = b["camera"]
    if (camera.width, camera.height) != (trained.width, trained.height):
        raise InputError(f"{path}: camera: the deployment view is {camera.width}x{camera.height}, the bundle's "
                         f"encoder input is {trained.width}x{trained.height}")
    model = RewardModel(b["model"], camera=camera)
    params = jax.tree.map(jnp.asarray, b["params"])

    @jax.jit
    def apply(params, features, actions):
        return model.apply({"params": params}, features, actions, train=False)

    return RewardScorer(score=functools.partial(apply, params), model=b["model"], camera=camera,
                        grid=b["grid"], meta=b["meta"])
