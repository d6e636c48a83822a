"""Frozen benchmark presets: `tiny` (the test suite), `demo` (`make demo`), `standard` and `paper`.

A preset fixes every size and seed of the whole pipeline (`halo_jax.benchmark.pipeline`): how many
training drives are simulated, the encoder and its input size, the reward model and its
training, the offline-RL runs, the planners and the closed-loop evaluation. All presets run the
SAME code paths; they differ only in sizes.

Camera consistency (one camera, three places):

* features are computed on the encoder's view of the preset camera: DINOv2's eval transform
  (short side resized to `resize_px`, centre crop `image_px`; 256 / 224 for the paper), i.e.
  `CameraConfig.encoder_view(image_px, resize_px)`;
* the recorded bag frames are the preset camera scaled to keep its aspect with short side
  `resize_px` (`CameraConfig.resized(...)`), so the feature stage's eval transform is exactly
  a centre crop of them;
* the closed loop renders `encoder_view(image_px, resize_px)` directly (the same pixels as the
  crop), and the reward model's trajectory masks use that same camera.

`demo` uses the built-in `patchproj_smooth` encoder at 112 px (64 patches), a one-layer reward
model, pooled critics and three training seeds; `standard` the same networks with more drives,
updates and trials, five seeds and the whole diagnostic ladder (docs/benchmark.md gives their
stage times and budgets). `paper` uses DINOv2 ViT-S/14 at 224 px and the paper's model and
training sizes; it needs the weights file (`--weights`).
"""

from __future__ import annotations

import dataclasses
import math

from halo_jax.data.extract import ExtractConfig
from halo_jax.errors import InputError
from halo_jax.geometry import CameraConfig, encoder_resize
from halo_jax.nn.geomnet import GeomNetConfig
from halo_jax.nn.policy import ActionScale, NetworkConfig
from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.planning.dwa import DWAConfig
from halo_jax.reward.dataset import DatasetConfig
from halo_jax.reward.train import RewardTrainConfig
from halo_jax.rl.rewards import RewardConfig
from halo_jax.rl.transitions import TransitionConfig
from halo_jax.rl.train import PolicyTrainConfig
from halo_jax.robots import RobotConfig

__all__ = ["DriveConfig", "EvalConfig", "RewardRestart", "BenchmarkPreset", "PRESETS", "get_preset", "preset_names"]

METHODS = ("dwa", "vanp", "her_td3bc", "her_iql", "halo_td3bc", "halo_iql", "halo_dwa")
# The diagnostic ladder (`halo_jax.benchmark.table.LADDER`): rows beneath the paper's methods.
LADDER = ("bc", "oracle_iql", "oracle_td3bc", "oracle_dwa", "privileged_iql")
# The encoder of the `privileged_iql` rung (`BenchmarkPreset.privileged_view`).
PRIVILEGED_ENCODER = "privileged"


@dataclasses.dataclass(frozen=True)
class DriveConfig:
    """The simulated training drives (the "SCAND-style" recordings).

    Attributes:
      families: training world families, cycled over the drives (ours: all four of the
        simulator's training families; the evaluation scenarios are never driven in training).
      expert_drives: expert ("teleoperator") drives (count).
      danger_drives: careless drives heading at an obstacle, cut before the collision (count).
      seed: first world seed; drive i uses seed + i (ours).
      dt: simulation and recording step (s; ours: 0.2, the appendix's 5 Hz control rate, so
        every recorded frame survives extraction at 5 Hz).
      max_steps: drive length cap (steps).
      danger_keep_s: a danger run keeps frames until its held action would collide within this
        (s; ours: 1.0, see `halo_jax.sim.expert.cut_danger_trace`).
      frame_noise: render the recorded frames with the world's sensor noise (ours: True).
      lighting: 'day' (every outdoor drive under its family's day light and sky) or 'varied'
        (each outdoor drive at its own time of day from day to night, drawn from its world seed:
        `halo_jax.sim.families.time_of_day`, `relight`; the layouts and the drives stay the same,
        only their frames change). Ours: 'varied' (every preset; docs/benchmark.md, "Training
        drives at every hour").
      start_jitter_m, start_jitter_rad: each drive starts this far (uniform, up to +- in x and y,
        m; in yaw, rad) from its world's start pose, drawn from its world seed and shrunk until
        the start is free (`halo_jax.benchmark.evaluate.jittered_start`). Ours: 0 (every drive
        starts on its path's centre line, aligned with it; 0.4 m / 0.25 rad, the evaluation's
        jitter, measured and not kept: docs/benchmark.md, "Training drives from jittered starts").
      oncoming_walkers: pedestrians added to each expert drive's world, walking towards the robot
        along the path the expert drove there first; the expert then drives that world again and
        the second drive is the one recorded (`halo_jax.sim.families.add_oncoming_walkers`, up to
        the world's free pedestrian slots; drawn from the drive's world seed). Ours: 0 (the
        families' own walkers only; docs/benchmark.md, "Training drives towards pedestrians").
      steer_noise: the expert drives as an unsteady teleoperator whose yaw-rate commands wander
        by this much (rad/s, the stationary std of a perturbation with a 1 s correlation time:
        `halo_jax.sim.expert.ExpertConfig.steer_noise`); the commands it then gives, drifting
        and steering back, are the ones recorded. Ours: 0 (a steady driver; docs/benchmark.md,
        "Unsteady training drives").
    """

    families: tuple[str, ...] = ("sidewalk", "plaza", "corridor", "street")
    expert_drives: int = 16
    danger_drives: int = 8
    seed: int = 1000
    dt: float = 0.2
    max_steps: int = 200
    danger_keep_s: float = 1.0
    frame_noise: bool = True
    lighting: str = "varied"
    start_jitter_m: float = 0.0
    start_jitter_rad: float = 0.0
    oncoming_walkers: int = 0
    steer_noise: float = 0.0

    def __post_init__(self):
        if not (isinstance(self.oncoming_walkers, int) and not isinstance(self.oncoming_walkers, bool)
                and self.oncoming_walkers >= 0):
            raise InputError(f"drives.oncoming_walkers: an integer >= 0, got {self.oncoming_walkers!r}")
        if self.lighting not in ("day", "varied"):
            raise InputError(f"drives.lighting: 'day' or 'varied', got {self.lighting!r}")
        for name in ("start_jitter_m", "start_jitter_rad", "steer_noise", "danger_keep_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"drives.{name}: a finite number >= 0, got {v!r}")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The closed-loop evaluation (the paper's Table 1 protocol in the simulator).

    Attributes:
      scenarios: evaluation world families, in Table 1's order (never seen in training).
      trials: trials per (method, scenario) (paper: 10).
      world_seeds: seeds of each scenario's layouts (ours: five). Trial i of a scenario is
        driven in layout `world_seeds[i % len(world_seeds)]`, so the trials of a cell span
        several layouts of the same scenario and a result cannot hinge on one lucky layout.
      seed: seed of the per-trial randomisation (start pose, pedestrians) and sensor noise.
      dt: control and simulation step (s; ours: 0.2, the appendix's 5 Hz).
      time_limit_s: a trial fails if the goal is not reached by then (s; ours).
      start_jitter_m: start position jitter, uniform in +- this per axis (m; ours).
      start_jitter_rad: start heading jitter (rad; ours).
      ped_jitter_m: pedestrian start position jitter, per axis (m; ours).
      ped_speed_jitter: pedestrian preferred-speed factor in 1 +- this (ours).
      goal_radius_m: arrival radius (m; ours: 0.5).
      methods: methods evaluated (keys of `halo_jax.benchmark.table.METHODS`).
      robots: the robots that drive every method (`halo_jax.robots.RobotConfig` preset names),
        the headline table's first. Default: the Husky with its D435i (the paper's deployment
        robot, never in the training data), then the training robot (the Jackal) for the
        same-robot table. All of them drive the same trial worlds (`evaluate.trial_worlds`).
      other_robot_seeds: training seeds driven by every robot after the headline one (the first
        k of `BenchmarkPreset.seed_list`; None: all of them; ours). The headline robot always
        drives every seed.
      frechet_tol_m: each path is simplified to within this continuous Frechet distance before
        the exact continuous distance is computed, so every trial's value is within
        2 x frechet_tol_m of the exact one (m; ours: 0.05, `metrics.continuous_frechet_bounded`).
    """

    scenarios: tuple[str, ...] = ("eval_crosswalk", "eval_lowlight", "eval_glass_hallway")
    trials: int = 10
    world_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    seed: int = 7
    dt: float = 0.2
    time_limit_s: float = 50.0
    start_jitter_m: float = 0.4
    start_jitter_rad: float = 0.25
    ped_jitter_m: float = 1.0
    ped_speed_jitter: float = 0.25
    goal_radius_m: float = 0.5
    methods: tuple[str, ...] = METHODS
    robots: tuple[str, ...] = ("husky", "jackal")
    other_robot_seeds: int | None = None
    frechet_tol_m: float = 0.05

    def __post_init__(self):
        object.__setattr__(self, "robots", tuple(self.robots))
        if not self.robots:
            raise InputError("eval.robots: at least one evaluation robot is needed")
        for r in self.robots:
            if r not in ("jackal", "spot", "husky"):
                raise InputError(f"eval.robots: unknown robot {r!r}; expected some of jackal, spot, husky")
        if self.other_robot_seeds is not None and self.other_robot_seeds < 1:
            raise InputError(f"eval.other_robot_seeds: must be >= 1 or None, got {self.other_robot_seeds}")
        if not self.frechet_tol_m > 0:
            raise InputError(f"eval.frechet_tol_m: must be > 0, got {self.frechet_tol_m}")
        if not self.world_seeds:
            raise InputError("eval.world_seeds: at least one layout is needed")
        if self.trials < 1:
            raise InputError(f"eval.trials: must be >= 1, got {self.trials}")

    @property
    def max_steps(self) -> int:
        return int(math.ceil(self.time_limit_s / self.dt - 1e-9))


@dataclasses.dataclass(frozen=True)
class RewardRestart:
    """The second stage of the appendix's two-stage reward training: a restart from the first
    stage's best parameters at a lower rate, early-stopped (`halo_jax.reward.train.restart_config`).

    The paper gives the two stages (a warm-up phase at a higher rate, then a restart at a lower
    rate, stopped once it overfits); the figures are ours.

    Attributes:
      lr_scale: the restart's peak rate / the first stage's (ours: 0.1).
      epochs: the restart's epochs at most (ours).
      patience_epochs: early stopping: epochs without a better validation loss (ours).
    """

    lr_scale: float = 0.1
    epochs: int = 50
    patience_epochs: int = 10

    def __post_init__(self):
        if not self.lr_scale > 0:
            raise InputError(f"reward_restart.lr_scale: must be > 0, got {self.lr_scale}")
        if self.epochs < 1 or self.patience_epochs < 1:
            raise InputError("reward_restart: epochs and patience_epochs must be >= 1")


# lambda_halo of the relabelled rewards (paper: 1/5, appendix, Goal Conditioning).
PAPER_HALO_WEIGHT = RewardConfig().halo_weight
# IQL's beta (CORL's 3), left out of the configs at that value as lambda_halo is.
IQL_BETA = PolicyTrainConfig().beta


@dataclasses.dataclass(frozen=True)
class BenchmarkPreset:
    """Every setting of one benchmark run.

    Attributes:
      name: preset name.
      seed: master seed (reward-model and policy initialisation; ours: 0).
      robot: robot preset name (SCAND's Jackal).
      encoder: 'patchproj' (built-in, no weights) or a DINOv2 name ('dinov2_vits14': paper), or
        'geomnet' (ours, `halo_jax.nn.geomnet`: trained in the run's `encoder` stage on the
        training drives' frames and their privileged features).
      image_px: side of the encoder's input crop (px; paper: 224).
      resize_px: short side before the crop (px; paper: 256, DINOv2's eval transform).
      drives, extract: training data (`DriveConfig`, `ExtractConfig`).
      reward: reward-model training (`halo_jax.reward.train.RewardTrainConfig`, model included).
      transitions: hindsight goals and relabelling (`TransitionConfig`).
      networks: policy / V / Q shapes (`NetworkConfig`).
      iql, td3bc: offline-RL loop settings (`halo_jax.rl.train.PolicyTrainConfig`), one per algorithm.
      dwa: the DWA and HALO+DWA planners (`DWAConfig`).
      eval: the closed-loop evaluation (`EvalConfig`).
      feature_batch: frames per encoder call in the feature stage.
      heatmap_frames: frames drawn with reward heat-maps in the report.
      seeds: S, training seeds (ours): seed i = `seed + i` initialises reward model i (and orders
        its batches; the split stays the same) and every policy of seed i; HALO policies of seed i
        learn from reward model i's relabelling. Every seed is evaluated in every trial.
      ladder: the diagnostic rows run besides the paper's methods (keys of `LADDER`; ours).
      bc: behaviour cloning's loop (`PolicyTrainConfig` with algo 'bc'; None: IQL's loop).
      reward_restart: two-stage reward training (paper: the appendix's warm-up, then a restart at
        a lower rate; `RewardRestart`), or None for the first stage alone.
      vanp: the VANP baseline's sizes, a `halo_jax.vanp.presets.vanp_preset` name ('tiny', 'demo',
        'paper'; ours, docs/vanp.md lists each against VANP's own).
      geomnet: GeomNet's sizes and training with `encoder = 'geomnet'` (None: `GeomNetConfig`'s
        defaults at `image_px`); left out of `to_dict` when None, so the manifests of runs
        written before the field still match.
      halo_weight: lambda_halo of the offline policies' relabelled rewards, HALO's and the oracle
        rung's (paper: 1/5; HALO + DWA's is `dwa.lambda_halo`); left out of `to_dict` at the
        paper's value, so the manifests of runs written before the field still match (so are
        the loops' IQL `beta` at CORL's 3 and `grid_actor` off).
    """

    name: str
    seed: int
    robot: str
    encoder: str
    image_px: int
    resize_px: int
    drives: DriveConfig
    extract: ExtractConfig
    reward: RewardTrainConfig
    transitions: TransitionConfig
    networks: NetworkConfig
    iql: PolicyTrainConfig
    td3bc: PolicyTrainConfig
    dwa: DWAConfig
    eval: EvalConfig
    feature_batch: int = 16
    heatmap_frames: int = 4
    seeds: int = 1
    ladder: tuple[str, ...] = ()
    bc: PolicyTrainConfig | None = None
    reward_restart: RewardRestart | None = None
    vanp: str = "demo"
    geomnet: GeomNetConfig | None = None
    halo_weight: float = PAPER_HALO_WEIGHT

    def __post_init__(self):
        from halo_jax.vanp.presets import VANP_PRESET_NAMES

        if not (math.isfinite(self.halo_weight) and self.halo_weight >= 0):
            raise InputError(f"halo_weight: expected a finite weight >= 0, got {self.halo_weight}")

        object.__setattr__(self, "ladder", tuple(self.ladder))
        if self.vanp not in VANP_PRESET_NAMES:
            raise InputError(f"vanp: unknown VANP preset {self.vanp!r}; expected one of {', '.join(VANP_PRESET_NAMES)}")
        if self.seeds < 1:
            raise InputError(f"seeds: must be >= 1, got {self.seeds}")
        for rung in self.ladder:
            if rung not in LADDER:
                raise InputError(f"ladder: unknown rung {rung!r}; expected some of {', '.join(LADDER)}")
        if len(set(self.ladder)) != len(self.ladder):  # each rung is one row and one set of stages
            raise InputError(f"ladder: a rung given twice in {', '.join(self.ladder)}")

    @property
    def seed_list(self) -> tuple[int, ...]:
        """The S training seeds: seed, seed + 1, ..."""
        return tuple(self.seed + i for i in range(self.seeds))

    def policy_config(self, algo: str) -> PolicyTrainConfig:
        """The loop of `algo` ('iql', 'td3bc', 'bc') with this preset's seeds (one vmap)."""
        base = {"iql": self.iql, "td3bc": self.td3bc}.get(algo)
        if algo == "bc":
            base = self.bc or dataclasses.replace(self.iql, algo="bc")
        return dataclasses.replace(base, seeds=self.seed_list)

    # --- the one camera, three views (module docstring)
    @property
    def base_camera(self) -> CameraConfig:
        return CameraConfig.preset(RobotConfig.preset(self.robot).camera)

    @property
    def record_camera(self) -> CameraConfig:
        """The bag frames: the preset camera scaled (aspect kept) to short side `resize_px`."""
        cam = self.base_camera
        if cam.height <= cam.width:
            w, h = int(self.resize_px * cam.width / cam.height), self.resize_px
        else:
            w, h = self.resize_px, int(self.resize_px * cam.height / cam.width)
        return cam.resized(w, h)

    @property
    def encoder_camera(self) -> CameraConfig:
        """The encoder's input view (features, closed-loop renders, trajectory masks)."""
        return self.base_camera.encoder_view(self.image_px, self.resize_px)

    @property
    def robot_config(self) -> RobotConfig:
        return RobotConfig.preset(self.robot)

    def privileged_view(self) -> "BenchmarkPreset":
        """This preset as the `privileged_iql` rung runs it: the encoder is `privileged`, the
        renderer's per-patch depth and surface class (`halo_jax.sim.privileged`, FEATURE_DIM
        values per patch on the same /14 patch grid of the same `encoder_camera`), and the reward
        model and the critics' trunk read those features. Everything else (the split, the answers,
        the epochs, the transitions, the loops) is this preset's own."""
        from halo_jax.sim.privileged import FEATURE_DIM

        def reads(model: RewardModelConfig) -> RewardModelConfig:
            return dataclasses.replace(model, feature_dim=FEATURE_DIM, encoder=PRIVILEGED_ENCODER)

        return dataclasses.replace(self, encoder=PRIVILEGED_ENCODER,
                                   reward=dataclasses.replace(self.reward, model=reads(self.reward.model)),
                                   networks=dataclasses.replace(self.networks, trunk=reads(self.networks.trunk)))

    @property
    def geomnet_config(self):
        """The `GeomNetConfig` the `encoder` stage trains with (`geomnet`, or the defaults at `image_px`)."""
        return self.geomnet if self.geomnet is not None else GeomNetConfig(image_size=self.image_px)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if self.geomnet is None:
            del d["geomnet"]
        if self.halo_weight == PAPER_HALO_WEIGHT:
            del d["halo_weight"]
        d["reward"] = self.reward.to_dict()  # its dataset's options of ours only where set
        for loop in (d[k] for k in ("iql", "td3bc", "bc") if d[k] is not None):
            # IQL's beta and grid actor, in the configs of runs that set them
            if loop["beta"] == IQL_BETA:
                del loop["beta"]
            if not loop["grid_actor"]:
                del loop["grid_actor"]
        return d

    def reward_config(self, kind: str) -> RewardConfig:
        """The `RewardConfig` the relabel stage uses for `kind` ('halo' or 'her'), at `halo_weight`."""
        return RewardConfig(kind=kind, halo_weight=self.halo_weight)


def _model(image_px: int, encoder: str, *, feature_dim: int = 384, **kw) -> RewardModelConfig:
    """A reward-model config whose patch grid and mask grid match an `image_px` input of /14 patches.

    Every preset pools the patches with the 'modulated_mean' aggregation (ours): on the demo's
    data it raised validation top-1 on each of three seeds (0.51 -> 0.55 mean, docs/reward.md)."""
    grid = image_px // 14
    kw.setdefault("aggregation", "modulated_mean")
    # resize_short: DINOv2's 256 / 224 ratio, the preset's resize_px (the camera-consistency test checks it).
    return RewardModelConfig(num_patches=grid * grid, feature_dim=feature_dim, mask_hw=(2 * grid, 2 * grid),
                             image_size=image_px, resize_short=encoder_resize(image_px), encoder=encoder,
                             **kw)


# TD3-BC's alpha in the demo and standard presets (ours; the paper preset keeps CORL's 2.5). At 2.5
# and our small returns lambda = alpha / mean|Q| outweighs the BC term and the actor leaves the data
# (0 % in every scenario, every reward); at 0.1 it drives (docs/benchmark.md, "Why TD3-BC did not drive").
TD3BC_ALPHA = 0.1


def _jackal_scale() -> ActionScale:
    return ActionScale.from_robot(RobotConfig.jackal())


def _tiny() -> BenchmarkPreset:
    image = 56
    model = _model(image, "patchproj", d_model=32, num_layers=1, num_heads=2, mlp_dim=64, head_hidden=(32, 32))
    trunk = _model(image, "patchproj", d_model=32, num_layers=1, num_heads=2, mlp_dim=64, head_hidden=(32, 32),
                   transformer_dropout=0.0, head_dropout=0.0)
    return BenchmarkPreset(
        name="tiny", seed=0, robot="jackal", encoder="patchproj", image_px=image, resize_px=64,
        drives=DriveConfig(expert_drives=4, danger_drives=2, max_steps=40),
        extract=ExtractConfig(rate_hz=5.0, gap_s=0.5),
        reward=RewardTrainConfig(model=model, data=DatasetConfig(val_fraction=0.2, seed=0), batch_size=64, epochs=2,
                                 warmup_epochs=1, t0_epochs=2, patience_epochs=2, eval_batch_size=64,
                                 checkpoint_every=10_000, plot_every=2, learning_rate=1e-3),
        transitions=TransitionConfig(robot="jackal", hold_frames=(5, 20), seed=0),
        # Pooled critics, as in demo and standard (ours; the paper preset's trunk critics are
        # trained in tests/test_rl_train.py): the policy stages then compile in well under half the
        # time (tests/README.md has the figures).
        networks=NetworkConfig(trunk=trunk, hidden=(32, 32), action_scale=_jackal_scale(), critic="pooled"),
        iql=PolicyTrainConfig(algo="iql", steps=20, batch_size=32, updates_per_call=10, eval_every=20,
                                 checkpoint_every=20),
        td3bc=PolicyTrainConfig(algo="td3bc", steps=20, batch_size=32, updates_per_call=10, eval_every=20,
                                 checkpoint_every=20),
        dwa=DWAConfig(),
        # The same-robot (Jackal) table drives the first seed only, as the demo's does.
        eval=EvalConfig(trials=2, time_limit_s=6.0, other_robot_seeds=1),
        feature_batch=16, heatmap_frames=2,
        seeds=2, ladder=LADDER, vanp="tiny",
    )


def _demo() -> BenchmarkPreset:
    image = 112
    kw = dict(d_model=128, num_layers=1, num_heads=4, mlp_dim=256, head_hidden=(128, 128))
    # patchproj_smooth: each frame standardised by its own statistics before the projection
    # (with ImageNet's fixed normalisation the dark low-light frames' features lay at an RMS
    # z-score of 6.6 from every training frame and no learned policy drove there), through
    # filters blurred 1.5 px, whose tokens the low-light sensor noise hardly moves (docs/encoder.md).
    # With the training drives at every hour it lifted the camera policy networks in low light
    # (docs/benchmark.md, "Training drives at every hour").
    encoder = "patchproj_smooth"
    model = _model(image, encoder, **kw)
    # The Q networks read the pooled features (`NetworkConfig.critic = 'pooled'`, ours): the
    # reward model's structure as critics made one IQL run of 1000 updates of 64 cost 42-70 s,
    # and that budget left every policy under-trained. The trunk config still names the features.
    trunk = _model(image, encoder, d_model=32, num_layers=1, num_heads=2, mlp_dim=64, head_hidden=(64, 64),
                   transformer_dropout=0.0, head_dropout=0.0)
    loop = dict(steps=1500, batch_size=256, updates_per_call=100, eval_every=500, checkpoint_every=1500)
    return BenchmarkPreset(
        name="demo", seed=0, robot="jackal", encoder=encoder, image_px=image, resize_px=128,
        drives=DriveConfig(expert_drives=16, danger_drives=8, max_steps=200),
        extract=ExtractConfig(rate_hz=5.0, gap_s=0.5),
        # 12 epochs: the warm-up and one cosine cycle, so the S = 3 reward models fit the budget;
        # one stage only (no `reward_restart`): a restart would add a second run per seed.
        # Batches of 16 frames: 12 epochs of the demo's ~2200 training frames are then ~1600
        # updates for the same compute as 200 at 128, and 128 left the models under-trained
        # (validation top-1 0.10 against 0.51 over three seeds, docs/reward.md).
        reward=RewardTrainConfig(model=model, data=DatasetConfig(val_fraction=0.2, seed=0), batch_size=16,
                                 epochs=12, warmup_epochs=2, t0_epochs=10, patience_epochs=12, eval_batch_size=256,
                                 checkpoint_every=100_000, plot_every=12, learning_rate=1e-3),
        transitions=TransitionConfig(robot="jackal", seed=0),
        networks=NetworkConfig(trunk=trunk, hidden=(256, 256), action_scale=_jackal_scale(), critic="pooled"),
        iql=PolicyTrainConfig(algo="iql", **loop),
        td3bc=PolicyTrainConfig(algo="td3bc", alpha=TD3BC_ALPHA, **loop),
        dwa=DWAConfig(),
        # Five trials per seed and scenario, one in each layout: S = 3 gives 15 trials per cell
        # on the Husky (headline), the only robot the demo drives, for its time budget; the
        # standard preset adds the same-robot (Jackal) table (docs/benchmark.md).
        eval=EvalConfig(trials=5, time_limit_s=40.0, robots=("husky",)),
        feature_batch=32, heatmap_frames=4,
        # BC (is it the data, the features or the network?): one short policy run and one closed
        # loop. The oracle-reward rung (is it the reward model?) took the demo over its budget
        # (docs/benchmark.md); it and every other rung run in standard.
        seeds=3, ladder=("bc",),
    )


def _standard() -> BenchmarkPreset:
    """The demo's encoder and networks with 4x its drives, 5 reward epochs of them (the updates
    12 epochs of 24 + 12 drives made), twice the policy updates, 10 trials per seed and
    scenario, S = 5 on both robots and the whole ladder (all ours)."""
    demo = _demo()
    loop = dict(steps=3000, batch_size=256, updates_per_call=100, eval_every=500, checkpoint_every=1500)
    return dataclasses.replace(
        demo, name="standard", seeds=5, ladder=LADDER,
        # 4x the demo's drives: more drives were the one change that lowered every network's
        # held-out action error (24 + 12 -> 64 + 32 drives: 0.135-0.164 -> 0.119-0.141), and they
        # lifted every IQL and TD3-BC row in low light on the Husky (docs/benchmark.md).
        drives=dataclasses.replace(demo.drives, expert_drives=64, danger_drives=32),
        # 5 epochs of the ~8,300 training frames in batches of 16 are ~2,600 updates, as 12 epochs
        # of 24 + 12 drives' ~3,400 frames were: the warm-up (1 epoch) and one cosine cycle (4), so
        # the two reward stages cost what they did on fewer drives (docs/benchmark.md).
        reward=dataclasses.replace(demo.reward, epochs=5, warmup_epochs=1, t0_epochs=4, patience_epochs=5,
                                   plot_every=5),
        iql=PolicyTrainConfig(algo="iql", **loop),
        td3bc=PolicyTrainConfig(algo="td3bc", alpha=TD3BC_ALPHA, **loop),
        eval=dataclasses.replace(demo.eval, trials=10, robots=("husky", "jackal"), other_robot_seeds=None),
    )


def _paper() -> BenchmarkPreset:
    image = 224
    model = _model(image, "dinov2_vits14")  # d 384 is ViT-S/14's (paper); layers, heads, head widths ours
    trunk = dataclasses.replace(model, transformer_dropout=0.0, head_dropout=0.0)
    return BenchmarkPreset(
        name="paper", seed=0, robot="jackal", encoder="dinov2_vits14", image_px=image, resize_px=256,
        drives=DriveConfig(expert_drives=200, danger_drives=60, max_steps=300),
        extract=ExtractConfig(rate_hz=5.0, gap_s=0.5),
        reward=RewardTrainConfig(model=model, data=DatasetConfig(val_fraction=0.2, seed=0)),  # paper: 200 epochs, bs 256
        transitions=TransitionConfig(robot="jackal", seed=0),
        # The paper's policy MLP predicts the Gaussian's parameters (log_std 'state').
        networks=NetworkConfig(trunk=trunk, action_scale=_jackal_scale(), log_std="state"),
        # The appendix: CosineAnnealingWarmRestarts for the policy too (TD3-BC keeps 1e-4 constant).
        iql=PolicyTrainConfig(algo="iql", steps=100_000, actor_schedule="warm_restarts"),
        td3bc=PolicyTrainConfig(algo="td3bc", steps=100_000),
        dwa=DWAConfig(),
        eval=EvalConfig(trials=10, time_limit_s=60.0),
        feature_batch=16, heatmap_frames=6,
        seeds=5, ladder=LADDER, vanp="paper",
        # The appendix's two stages: the 200 epochs above (warm-up at the higher rate), then a
        # restart at a tenth of it, early-stopped (figures ours).
        reward_restart=RewardRestart(lr_scale=0.1, epochs=50, patience_epochs=10),
    )


PRESETS = {"tiny": _tiny, "demo": _demo, "standard": _standard, "paper": _paper}


def preset_names() -> tuple[str, ...]:
    return tuple(PRESETS)


def get_preset(name: str) -> BenchmarkPreset:
    """The frozen preset called `name` ('tiny', 'demo', 'standard' or 'paper')."""
    if name not in PRESETS:
        raise InputError(f"--preset: unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[name]()
