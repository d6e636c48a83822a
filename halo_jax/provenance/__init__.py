"""Where every value of the `paper` benchmark preset and of `RewardModelConfig` comes from.

Each value is labelled `paper` (with the place in the paper: section, equation, table or the
appendix's heading; the appendix has no letter in the paper's source, so it is cited by its
headings) or `ours` (with a one-line reason). Citations use the paper's numbering: Eq. 1 the
Plackett-Luce model, Eqs. 2-3 the separable Boltzmann scores, Eq. 4 lambda, Eq. 5 the
preference score, Eq. 6 the Plackett-Luce loss; Sec. 4.3 the five questions, Sec. 4.5 the
architecture; Table 1 the results, Tables 2-4 the appendix's metrics, model parameters and
reward-model hyper-parameters.

Labels are looked up by the value's path in the preset (`reward.model.num_layers`) first, then
by its dataclass and field (`RewardModelConfig.num_layers`); a class-level label describes the
field's default, so a preset value that differs from the default needs a path label
(`tests/test_provenance.py` checks both, so a new field cannot go unlabelled).
`halo-jax presets paper` prints the table.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

__all__ = ["Label", "CLASS_LABELS", "PATH_LABELS", "label_for", "walk_fields", "format_rows", "preset_rows",
           "reward_model_rows"]


class Label(NamedTuple):
    source: str  # 'paper' or 'ours'
    note: str    # paper: where it is given; ours: why this value


def _paper(note: str) -> Label:
    return Label("paper", note)


def _ours(note: str) -> Label:
    return Label("ours", note)


T3 = "appendix Table 3 (model parameters)"
T4 = "appendix Table 4 (reward-model hyper-parameters)"
DWA = "appendix, DWA Planner Configuration"
HER = "appendix, Hand-Engineered Reward"
POL = "appendix, Policy Training: CORL's implementation kept as is"

#: Labels of a dataclass field's default, keyed "ClassName.field".
CLASS_LABELS: dict[str, Label] = {
    # --- the reward model (Sec. 4.5, appendix Implementation Details and Table 3)
    "RewardModelConfig.num_patches": _paper(f"N_p = 256, {T3}"),
    "RewardModelConfig.feature_dim": _paper(f"d_e = 384 (DINOv2 ViT-S/14), {T3}"),
    "RewardModelConfig.d_model": _paper("Sec. 4.5: F_sa keeps d_e = 384; no projection"),
    "RewardModelConfig.num_layers": _ours("Sec. 4.5 names N_sa without a value; 2 layers"),
    "RewardModelConfig.num_heads": _ours("Sec. 4.5 names h without a value; 6 heads = 384 / 64, ViT-S's head width"),
    "RewardModelConfig.mlp_dim": _ours("not given; 4 x 384, the ViT-S ratio"),
    "RewardModelConfig.transformer_dropout": _ours("not given; 0.1, PyTorch's TransformerEncoderLayer default"),
    "RewardModelConfig.head_hidden": _ours("Sec. 4.5 says 'a simple MLP head'; 256-256, the width we use everywhere"),
    "RewardModelConfig.head_dropout": _paper(f"'dropout rate for MLPs 0.1', {T3}"),
    "RewardModelConfig.mask_hw": _paper(f"H_m x W_m = 32 x 32, {T3}"),
    "RewardModelConfig.cnn_channels": _paper("appendix, Trajectory Mask CNN: Conv 1-4-8-4-1"),
    "RewardModelConfig.agg_eps": _ours("not given; guards the weighted mean against an all-zero mask"),
    "RewardModelConfig.camera": _ours("SCAND's Jackal camera, uncalibrated in the paper"),
    "RewardModelConfig.image_size": _paper(f"H x W = 224 x 224, {T3}"),
    "RewardModelConfig.resize_short": _ours("not given; 256, DINOv2's eval transform before the 224 crop"),
    "RewardModelConfig.horizon_s": _ours("Sec. 4.5's mask horizon has no value; 3 s, the appendix figure's "
                                     "three-second trajectories"),
    "RewardModelConfig.robot_width_m": _ours("not given; 0.6 m, about a Jackal's / Spot's body"),
    "RewardModelConfig.encoder": _paper("Sec. 4.5: frozen DINOv2; ViT-S/14 from d_e = 384"),
    "RewardModelConfig.aggregation": _ours("'weighted_mean': the paper modulates the patches by W element-wise and "
                                           "does not say how they are pooled"),
    "RewardModelConfig.head_action_input": _ours("off: the paper's head reads only the aggregated features; "
                                                 "an option for diagnostics"),
    # --- the preset itself
    "BenchmarkPreset.feature_batch": _ours("encoder batch size, a memory / speed choice"),
    "BenchmarkPreset.heatmap_frames": _ours("frames in the report's heat-map figure"),
    "BenchmarkPreset.vanp": _ours("the VANP baseline's sizes, scaled from VANP's own (docs/vanp.md)"),
    "BenchmarkPreset.halo_weight": _paper("lambda_halo = 1/5, appendix, Goal Conditioning with HALO"),
    "BenchmarkPreset.geomnet": _ours("GeomNet's training, read only with the 'geomnet' encoder (docs/encoder.md)"),
    # --- simulated drives (the paper records SCAND; the simulator is ours)
    "DriveConfig.families": _ours("the simulator's four training families; evaluation worlds stay unseen"),
    "DriveConfig.expert_drives": _ours("simulated stand-in for SCAND's teleoperated drives"),
    "DriveConfig.danger_drives": _ours("stand-in for Sec. 4.1's truncated unsafe drives"),
    "DriveConfig.seed": _ours("fixed seed"),
    "DriveConfig.dt": _paper(f"5 Hz control, {DWA}"),
    "DriveConfig.max_steps": _ours("drive length cap"),
    "DriveConfig.danger_keep_s": _ours("how long before the collision a danger drive is cut"),
    "DriveConfig.frame_noise": _ours("sensor noise on recorded frames"),
    "DriveConfig.lighting": _ours("'varied': each outdoor drive at its own hour, day to night (the night end ours)"),
    "DriveConfig.start_jitter_m": _ours("0: every drive starts on its path's centre line"),
    "DriveConfig.start_jitter_rad": _ours("0: every drive starts aligned with its path"),
    "DriveConfig.oncoming_walkers": _ours("0: the families' own walkers only (measured and not kept)"),
    "DriveConfig.steer_noise": _ours("0: a steady expert (measured and not kept)"),
    # --- extraction
    "ExtractConfig.rate_hz": _ours("5 Hz frames, the control rate; a higher rate repeats frames"),
    "ExtractConfig.gap_s": _ours("a longer gap splits a segment"),
    "ExtractConfig.scan_tolerance_s": _ours("one period of a 10 Hz LiDAR"),
    "ExtractConfig.joy_tolerance_s": _ours("nearest joystick message tolerance"),
    "ExtractConfig.scan_beams": _ours("a 1-degree scan ring"),
    "ExtractConfig.cloud_range_min_m": _ours("closer cloud points are self-hits"),
    "ExtractConfig.min_frames": _ours("shorter segments are dropped"),
    "ExtractConfig.clock_tolerance_s": _ours("detects bags whose stamps are on another clock"),
    "ExtractConfig.max_undecodable_fraction": _ours("a bag with more bad frames fails"),
    # --- reward-model training (appendix, Reward Model Training; Table 4)
    "RewardTrainConfig.learning_rate": _paper(f"2e-4, {T4}"),
    "RewardTrainConfig.weight_decay": _paper(f"1e-3 (AdamW), {T4}"),
    "RewardTrainConfig.batch_size": _paper(f"256, {T4}"),
    "RewardTrainConfig.epochs": _paper(f"200, {T4}"),
    "RewardTrainConfig.warmup_epochs": _paper(f"3 warm-up epochs, {T4}"),
    "RewardTrainConfig.warmup_start": _ours("not given; the warm-up starts at 1 % of the rate"),
    "RewardTrainConfig.t0_epochs": _paper(f"cosine T_0 = 25, {T4}"),
    "RewardTrainConfig.t_mult": _paper(f"T_mult = 2, {T4}"),
    "RewardTrainConfig.lr_min_fraction": _ours("not given; 0, PyTorch's eta_min default"),
    "RewardTrainConfig.patience_epochs": _ours("early stopping is the paper's, its patience is not given; "
                                               "one first cycle"),
    "RewardTrainConfig.min_delta": _ours("any improvement counts"),
    "RewardTrainConfig.eval_batch_size": _ours("validation chunk size, memory only"),
    "RewardTrainConfig.checkpoint_every": _ours("checkpoint spacing"),
    "RewardTrainConfig.keep_checkpoints": _ours("checkpoints kept"),
    "RewardTrainConfig.dropout_rng": _ours("PRNG of the dropout keys, speed only"),
    "RewardTrainConfig.micro_batch": _ours("gradient chunking, memory only (same gradient)"),
    "RewardTrainConfig.prefetch": _ours("host prefetch depth"),
    "RewardTrainConfig.plot_every": _ours("curve redraw interval"),
    "RewardTrainConfig.init_from": _ours("the first stage starts fresh; the restart (reward_restart) starts "
                                         "from its best, as train-reward --init-from does"),
    "DatasetConfig.val_fraction": _paper("20 % validation split, appendix Reward Model Training and Table 4"),
    "DatasetConfig.seed": _ours("fixed split seed"),
    "DatasetConfig.nan_check_chunk": _ours("frames read at a time by the NaN scan"),
    "DatasetConfig.danger_recorded_last": _ours("off: the paper's grid around the corrective action only; "
                                                "on, measured no better (docs/benchmark.md)"),
    "ActionGridConfig.n_v": _paper(f"n_v = 5, {T3}"),
    "ActionGridConfig.n_w": _paper(f"n_omega = 5, {T3}"),
    "ActionGridConfig.v_res": _ours("Sec. 4.3 gives no grid spacing; 0.3 m/s"),
    "ActionGridConfig.w_res": _ours("Sec. 4.3 gives no grid spacing; 0.24 rad/s"),
    "ActionGridConfig.v_lim": _ours("the Jackal's forward range, 0-2 m/s"),
    "ActionGridConfig.w_lim": _ours("+-1.5 rad/s, inside the Jackal's turn rate"),
    "LossWeights.diversity": _paper(f"lambda_1 = 2.0, {T4}"),
    "LossWeights.l2": _paper(f"lambda_2 = 0.01, {T4}"),
    "LossWeights.focal": _paper(f"lambda_3 = 0.05, {T4}"),
    "LossWeights.diversity_c": _ours("c of the diversity hinge is not given; 0.5"),
    "LossWeights.focal_gamma": _ours("gamma of the focal term is not given; 2, as in focal losses"),
    "LossWeights.pl_ties": _ours("on: equally preferred actions are one tied group in Eq. 6 (Breslow), not ordered by grid index"),
    # --- offline RL
    "TransitionConfig.robot": _ours("SCAND's wheeled robot normalises the actions"),
    "TransitionConfig.goal_distance_mean_m": _ours("hindsight goals are not described; 10 m"),
    "TransitionConfig.goal_distance_std_m": _ours("hindsight goal spread, 5 m"),
    "TransitionConfig.goal_distance_min_m": _ours("no goal closer than 1 m"),
    "TransitionConfig.final_goal_share": _ours("0: no stretch aims at the drive's own destination"),
    "TransitionConfig.hold_frames": _ours("a goal is held 2-10 s"),
    "TransitionConfig.goal_tolerance_m": _ours("goal reached within 0.5 m, as the evaluation"),
    "TransitionConfig.grid_augmentation": _ours("off: measured no better"),
    "TransitionConfig.val_fraction": _ours("the reward model's 20 % split, reused"),
    "TransitionConfig.seed": _ours("fixed seed"),
    "TransitionConfig.future_horizon_s": _ours("3 s, as the appendix figure's three-second trajectories"),
    "TransitionConfig.future_dt_s": _ours("0.1 s samples, as the rollouts"),
    "NetworkConfig.hidden": _ours("the policy's MLP is 'the same MLP structure as the reward model' "
                              "(appendix, Policy Network), whose widths are ours: 256-256"),
    "NetworkConfig.action_dim": _paper("(v, omega), Sec. 4.2"),
    "NetworkConfig.log_std_min": _paper(f"-20, CORL's IQL; {POL}"),
    "NetworkConfig.log_std_max": _paper(f"2, CORL's IQL; {POL}"),
    "NetworkConfig.goal_scale_m": _ours("goal embedding scale, the mean hindsight goal distance"),
    "NetworkConfig.goal_clip_m": _ours("the goal's distance clipped at 10 m, the mean hindsight goal distance, "
                                   "so far evaluation goals stay within the training goals' range"),
    "NetworkConfig.q_action_input": _ours("the action also enters Q's head, besides its mask"),
    "NetworkConfig.critic": _paper(f"'trunk': the critics follow the reward model's structure; {POL}"),
    "NetworkConfig.pooling": _paper("'mean': 'patch embeddings F_t are averaged' (appendix, Policy Network)"),
    "NetworkConfig.grid_side": _ours("4 x 4 cells, read only with pooling 'grid' or 'mean_grid' "
                                     "(measured and not kept)"),
    "NetworkConfig.grid_dim": _ours("8 channels per cell, read only with pooling 'grid' or 'mean_grid'"),
    "ActionScale.low": _ours("the Jackal preset's limits (v_min, -w_max)"),
    "ActionScale.high": _ours("the Jackal preset's limits (v_max, w_max)"),
    "PolicyTrainConfig.algo": _paper("IQL and TD3-BC, Sec. 5.1 and appendix Policy Training"),
    "PolicyTrainConfig.steps": _ours("CORL runs 1e6 updates; our data sets are far smaller: 1e5"),
    "PolicyTrainConfig.batch_size": _paper(f"256, CORL's default; {POL}"),
    "PolicyTrainConfig.updates_per_call": _ours("updates per jitted call, speed only"),
    "PolicyTrainConfig.seeds": _ours("one seed per run"),
    "PolicyTrainConfig.eval_every": _ours("validation interval"),
    "PolicyTrainConfig.checkpoint_every": _ours("checkpoint spacing"),
    "PolicyTrainConfig.keep_checkpoints": _ours("checkpoints kept"),
    "PolicyTrainConfig.val_max": _ours("validation transitions evaluated"),
    "PolicyTrainConfig.micro_batch": _ours("gradient chunking, memory only"),
    "PolicyTrainConfig.actor_schedule": _ours("cosine decay, CORL's IQL (the paper preset sets the appendix's "
                                              "warm restarts for IQL)"),
    "PolicyTrainConfig.beta": _paper(f"IQL's beta = 3, CORL's default, unused by TD3-BC and BC; {POL}"),
    "PolicyTrainConfig.grid_actor": _ours("off: CORL's IQL, whose actor reads the recorded action only; "
                                          "on, measured no better"),
    "PolicyTrainConfig.alpha": _paper(f"TD3-BC's alpha = 2.5, CORL's default, unused by IQL and BC; {POL}"),
    # --- planners (appendix, Baselines and Classical Control Details)
    "DWAConfig.n_v": _paper(f"25 = 5 x 5 samples, {DWA}"),
    "DWAConfig.n_w": _paper(f"25 = 5 x 5 samples, {DWA}"),
    "DWAConfig.control_hz": _paper(f"5 Hz, {DWA}"),
    "DWAConfig.lambda_halo": _paper(f"lambda_halo = 1/5, {DWA} and Goal Conditioning"),
    "DWAConfig.velocity": _ours("the classic DWA velocity term; without it a robot at rest never starts"),
    "DWAConfig.goal_tolerance_m": _ours("the planner stops within 0.3 m"),
    "RewardWeights.goal": _paper(f"lambda_goal = 1/5, {HER}"),
    "RewardWeights.head": _paper(f"lambda_head = 1.0, {HER}"),
    "RewardWeights.obs": _paper(f"lambda_obs = 1/8, {HER}"),
    "RewardWeights.smooth": _paper(f"lambda_smooth = 1.0, {HER}"),
    "CostConfig.horizon_s": _paper(f"1.0 s planning horizon, {DWA}"),
    "CostConfig.rollout_dt": _ours("pose spacing of the rollouts"),
    "CostConfig.obstacle_scale_m": _ours("shape of the 'exponential penalty' the paper does not give"),
    "CostConfig.collision_cost": _ours("a colliding candidate costs +inf"),
    # --- evaluation (Table 1 protocol, appendix Metrics)
    "EvalConfig.scenarios": _paper("Table 1's three scenarios (crosswalk, low light, glass hallway), simulated"),
    "EvalConfig.trials": _paper("N_total = 10, appendix Table 2 (metrics)"),
    "EvalConfig.world_seeds": _ours("five layouts per scenario"),
    "EvalConfig.seed": _ours("fixed seed"),
    "EvalConfig.dt": _paper(f"5 Hz control, {DWA}"),
    "EvalConfig.time_limit_s": _ours("a trial fails after this"),
    "EvalConfig.start_jitter_m": _ours("start position jitter"),
    "EvalConfig.start_jitter_rad": _ours("start heading jitter"),
    "EvalConfig.ped_jitter_m": _ours("pedestrian start jitter"),
    "EvalConfig.ped_speed_jitter": _ours("pedestrian speed jitter"),
    "EvalConfig.goal_radius_m": _ours("arrival radius 0.5 m"),
    "EvalConfig.methods": _paper("Table 1's methods"),
    "EvalConfig.robots": _paper("Sec. 5: deployed on a Clearpath Husky with a RealSense D435i, a robot not in "
                                "the training data; the same-robot (Jackal) table beside it is ours"),
    "EvalConfig.other_robot_seeds": _ours("training seeds the same-robot table drives (None: all)"),
    "EvalConfig.frechet_tol_m": _ours("path simplification before the exact continuous Frechet distance"),
    # --- two-stage reward training: the stages are the appendix's ("an initial warm-up phase with a
    # higher learning rate, followed by a restarted training phase with a lower learning rate"), the figures ours
    "RewardRestart.lr_scale": _ours("the restart's rate over the first stage's; the paper says 'a lower "
                                    "learning rate'"),
    "RewardRestart.epochs": _ours("the restart's epochs at most"),
    "RewardRestart.patience_epochs": _ours("early stopping of the restart ('terminated early once signs "
                                           "of overfitting appeared'); the patience is ours"),
}

#: Labels of one value of the paper preset, keyed by its path; they win over CLASS_LABELS.
PATH_LABELS: dict[str, Label] = {
    "name": _ours("the preset's name"),
    "seed": _ours("fixed master seed"),
    "robot": _paper("Sec. 4.1: SCAND's Jackal is the training robot"),
    "encoder": _paper("Sec. 4.5: DINOv2, ViT-S/14 from d_e = 384"),
    "image_px": _paper(f"224, {T3}"),
    "resize_px": _ours("256, DINOv2's eval transform before the 224 crop"),
    "drives.expert_drives": _ours("enough simulated drives for the paper-sized models"),
    "drives.danger_drives": _ours("stand-ins for Sec. 4.1's truncated unsafe drives; the count is ours"),
    "drives.max_steps": _ours("60 s drives at 5 Hz"),
    "reward.model.aggregation": _ours("'modulated_mean': the patches modulated element-wise by W, then averaged "
                                      "uniformly; the paper does not say how they are pooled"),
    "networks.trunk.aggregation": _ours("the critics pool the patches as the preset's reward model does"),
    "networks.trunk.transformer_dropout": _ours("the critics run deterministic, as CORL's (no dropout)"),
    "networks.trunk.head_dropout": _ours("the critics run deterministic, as CORL's (no dropout)"),
    "td3bc.algo": _paper("TD3-BC, Sec. 5.1 and appendix Policy Training"),
    "eval.time_limit_s": _ours("60 s for the paper preset's longer worlds"),
    "heatmap_frames": _ours("frames in the report's heat-map figure"),
    "networks.log_std": _paper(f"the MLP predicts the Gaussian's parameters (state-dependent std); {POL}"),
    "iql.actor_schedule": _paper(f"CosineAnnealingWarmRestarts 'for training the policy as well'; {POL}"),
    "td3bc.actor_schedule": _ours("unused by TD3-BC, which keeps its constant 1e-4 (appendix)"),
    "seeds": _ours("five training seeds, each evaluated; the paper reports one run"),
    "ladder": _ours("the diagnostic rows, not the paper's methods"),
    "bc": _ours("behaviour cloning (a diagnostic) runs IQL's loop"),
    "vanp": _ours("VANP's own history, horizon and widths with a small CNN from scratch (docs/vanp.md)"),
}


def walk_fields(obj, prefix: str = ""):
    """(path, owner dataclass, field name, value) for every non-dataclass leaf of `obj`, recursively."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            yield from walk_fields(value, path + ".")
        else:
            yield path, obj, f.name, value


def _default(owner, name):
    f = next(f for f in dataclasses.fields(owner) if f.name == name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def label_for(path: str, owner, name: str, value) -> Label | None:
    """The label of one value: its path label, else its class label if `value` is the default."""
    if path in PATH_LABELS:
        return PATH_LABELS[path]
    key = f"{type(owner).__name__}.{name}"
    if key in CLASS_LABELS and _default(owner, name) == value:
        return CLASS_LABELS[key]
    return None


def preset_rows(preset) -> list[tuple[str, object, Label | None]]:
    """(path, value, label) for every value of a benchmark preset (None: unlabelled)."""
    return [(path, value, label_for(path, owner, name, value)) for path, owner, name, value in walk_fields(preset)]


def reward_model_rows() -> list[tuple[str, object, Label | None]]:
    """(field, default, label) for every field of `RewardModelConfig`."""
    from halo_jax.nn.reward_model import RewardModelConfig

    return [(name, value, CLASS_LABELS.get(f"RewardModelConfig.{name}"))
            for _, _, name, value in walk_fields(RewardModelConfig())]


def format_rows(rows, title: str) -> str:
    """A plain-text table: path, value, paper/ours, where from or why."""
    lines = [title]
    width = max(len(r[0]) for r in rows)
    for path, value, label in rows:
        src, note = (label.source, label.note) if label else ("UNLABELLED", "")
        lines.append(f"  {path:<{width}}  {value!r:<24}  {src:<5}  {note}")
    n_paper = sum(1 for r in rows if r[2] and r[2].source == "paper")
    n_ours = sum(1 for r in rows if r[2] and r[2].source == "ours")
    lines.append(f"  {len(rows)} values: {n_paper} paper, {n_ours} ours, {len(rows) - n_paper - n_ours} unlabelled")
    return "\n".join(lines)
