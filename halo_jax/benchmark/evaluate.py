"""The closed-loop evaluation of the paper's Table 1 in the shipped simulator.

Scenarios: the simulator's three evaluation families (outdoor crosswalk, low-light pavement,
glass hallway), never driven in training. Each scenario is laid out several times
(`EvalConfig.world_seeds`); its trials cycle over those layouts and each trial also randomises
the start pose and the pedestrians (`trial_worlds`). Every method runs in the very same trial
worlds. The expert (privileged planner) drives each trial
too: its trajectory is the reference of the trial's normalised length and Frechet distance.

Methods (keys of `halo_jax.benchmark.table`):

  dwa         DWA on the LiDAR scan (the paper's dagger);
  her_*       offline policies trained on the hand-engineered reward (its obstacle term read the
              LiDAR scans at training time: dagger); at test time they see the camera + goal;
  halo_*      offline policies trained on the HALO reward: camera + goal;
  halo_dwa    DWA without its obstacle term, minus lambda_halo x the HALO reward of each
              candidate: camera + goal, no LiDAR.

Learned methods see only the camera image, encoded in the loop by the same encoder as the
training features (rendered directly in the encoder's view: `BenchmarkPreset.encoder_camera` on
the training robot, the driving robot's camera at that crop on another, `robot_cameras`),
and the goal in the robot frame (distance, bearing). No policy but the expert reads the
`privileged` world (and the diagnostic `oracle_dwa`, which says so). All trials of all scenarios
of one method are one jitted, vmapped program (`halo_jax.sim.loop.run_trials`); a method trained
for several seeds runs every seed x every trial in one program too (`run_seeds`): the seeds'
parameters are a vmapped ARGUMENT of a policy factory, so one compilation serves every seed, and
every learned policy of the same network shares it.

Evaluation robots (`EvalConfig.robots`): every bundle is trained on the Jackal's drives; the
headline evaluation drives them on the Husky (the paper's deployment robot) and a second one on
the Jackal (the same robot as training), in the very same trial worlds. On a robot other than
the training one (`halo_jax.robot.transfer.deployment_view`), the closed loop renders that
robot's camera in the bundles' encoder view, HALO + DWA's trajectory masks are drawn on that
rendering camera, and DWA, the expert and the simulator use that robot's limits and footprint.

Metrics per trial: success (goal reached without collision within the time limit),
normalised trajectory length L / L_expert, the discrete Frechet distance to the expert's path
and the continuous one (the paper's definition, to within a proven bound:
`halo_jax.metrics.continuous_frechet_bounded`); the table reports the success rate and the
means over all trials. How each trial ends (`OUTCOMES`: the goal, what it hit, or the time
limit; `trial_outcomes`, `outcome_shares`) says where a method that fails loses its trials.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.robots import RobotConfig

__all__ = ["trial_worlds", "evaluation_worlds", "probe_views", "robot_cameras", "simplified_paths", "sim_config",
           "make_policy", "run_method", "trial_record", "trial_metrics", "learned_policy_factory", "halo_dwa_factory",
           "oracle_dwa_policy", "oracle_dwa_carries", "run_seeds", "seed_records", "summarise", "polar_goal", "EvalResult",
           "final_hits", "OUTCOMES", "trial_outcomes", "outcome_shares", "jittered_start"]


def _robots(robot) -> tuple[RobotConfig, ...]:
    return (robot,) if isinstance(robot, RobotConfig) else tuple(robot)


@functools.partial(jax.jit, static_argnums=2)
def _start_blocked(pose, world, robot):
    from halo_jax.sim.dynamics import in_collision

    return in_collision(pose, world, robot, margin_m=0.1)


def jittered_start(world, rng: np.random.Generator, jitter_m: float, jitter_rad: float,
                   robot: RobotConfig | tuple = RobotConfig.jackal()) -> np.ndarray:
    """(3,) float64 start pose: `world.start` plus a uniform jitter of up to +-jitter_m in x and y
    and +-jitter_rad in yaw, drawn from `rng`; a jittered pose that would collide (within 0.1 m)
    for any of the robots is drawn again at half, a quarter, then none of the jitter."""
    start0 = np.asarray(world.start, np.float64)
    for scale in (1.0, 0.5, 0.25):
        cand = start0 + rng.uniform(-1.0, 1.0, size=3) * np.array([jitter_m, jitter_m, jitter_rad]) * scale
        if not any(bool(_start_blocked(jnp.asarray(cand, jnp.float32), world, r)) for r in _robots(robot)):
            return cand
    rng.uniform(-1.0, 1.0, size=3)  # the draw of the unjittered attempt, so what follows is drawn alike
    return start0


def trial_worlds(scenario: str, config, *, robot: RobotConfig | tuple = RobotConfig.jackal()):
    """The `config.trials` trial worlds of one scenario, stacked (leading axis = trials).

    Trial i is laid out as `make_world(scenario, config.world_seeds[i % len(config.world_seeds)])`
    and draws (seeded NumPy, host) a start-pose jitter and a jitter of every pedestrian's start position and preferred speed. A
    start that would collide is jittered less (down to none); pedestrians placed within 2 m of
    the start are moved 3 m on along their way. `robot` may be several robots: a start is then
    kept only if it is free for every one of them, so all of them drive the same trial worlds.
    """
    from halo_jax.sim.families import make_world
    from halo_jax.sim.world import EVAL_SCENARIOS, FAMILIES, stack_worlds

    layouts = {ws: make_world(scenario, int(ws)) for ws in config.world_seeds}
    out = []
    for i in range(config.trials):
        base = layouts[config.world_seeds[i % len(config.world_seeds)]]
        rng = np.random.default_rng([int(config.seed), FAMILIES.index(scenario), i])
        start = jittered_start(base, rng, config.start_jitter_m, config.start_jitter_rad, robot)
        pos = np.asarray(base.ped_pos, np.float64).copy()
        pref = np.asarray(base.ped_pref_vel, np.float64).copy()
        valid = np.asarray(base.ped_valid)
        jit = rng.uniform(-1.0, 1.0, size=pos.shape) * config.ped_jitter_m
        fac = 1.0 + rng.uniform(-1.0, 1.0, size=(pos.shape[0], 1)) * config.ped_speed_jitter
        pos = np.where(valid[:, None], pos + jit, pos)
        pref = np.where(valid[:, None], pref * fac, pref)
        for k in np.flatnonzero(valid):
            if np.hypot(*(pos[k] - start[:2])) < 2.0:
                sp = np.hypot(*pref[k])
                u = pref[k] / sp if sp > 1e-6 else np.array([1.0, 0.0])
                pos[k] = pos[k] + 3.0 * u
        out.append(base.replace(start=jnp.asarray(start, jnp.float32), ped_pos=jnp.asarray(pos, jnp.float32),
                                ped_vel=jnp.asarray(pref, jnp.float32), ped_pref_vel=jnp.asarray(pref, jnp.float32)))
    assert scenario in EVAL_SCENARIOS, scenario
    return stack_worlds(out)


def evaluation_worlds(config, robot: RobotConfig | tuple = RobotConfig.jackal()):
    """All scenarios' trial worlds stacked in scenario-major order: (S * trials, ...); `robot`
    one robot or all the evaluation's robots (`trial_worlds`)."""
    per = [trial_worlds(s, config, robot=robot) for s in config.scenarios]
    return jax.tree.map(lambda *xs: jnp.asarray(np.concatenate([np.asarray(x) for x in xs])), *per)


def probe_views(preset, layouts: int, poses: int, step_m: float = 2.0):
    """Views of the evaluation scenarios for probing an encoder (the experiments' scripts): each
    scenario's first `layouts` trial worlds (the preset's protocol, one per layout), each seen
    from `poses` poses, the start and then `step_m` further on along the start heading each.
    Yields (scenario, world, pose (3,) float32, render key), the key fixed per scenario, layout
    and pose."""
    from halo_jax.sim.world import unstack_world

    ev = dataclasses.replace(preset.eval, trials=layouts)
    for s, scenario in enumerate(ev.scenarios):
        worlds = trial_worlds(scenario, ev, robot=preset.robot_config)
        for i in range(layouts):
            w = unstack_world(worlds, i)
            x, y, yaw = (float(v) for v in np.asarray(w.start))
            for k in range(poses):
                d = step_m * k
                pose = jnp.asarray([x + d * np.cos(yaw), y + d * np.sin(yaw), yaw], jnp.float32)
                yield scenario, w, pose, jax.random.key(1000 * s + 10 * i + k)


def robot_cameras(robot: RobotConfig, train_camera, resize_short: int | None = None):
    """(render camera, mask camera) of bundles whose features were computed on `train_camera`,
    driven by `robot` (`halo_jax.robot.transfer.deployment_view`): `robot`'s camera in the
    bundles' encoder view, and the trajectory masks drawn on that same rendering camera. For
    the training robot both are `train_camera` itself."""
    from halo_jax.robot.transfer import deployment_view

    view = deployment_view(robot, train_camera, resize_short=resize_short)
    return view.render_camera, view.mask_camera


def sim_config(config, robot: RobotConfig, camera):
    """The closed loop's settings: `camera` None for the LiDAR-only methods."""
    from halo_jax.sim.loop import SimConfig

    return SimConfig(robot=robot, camera=camera, dt=config.dt, max_steps=config.max_steps,
                     goal_radius_m=config.goal_radius_m)


def polar_goal(goal_xy):
    """(..., 2) goal in the robot frame (x, y) -> (..., 2) (distance m, bearing rad), the networks' goal."""
    return jnp.stack([jnp.hypot(goal_xy[..., 0], goal_xy[..., 1]), jnp.arctan2(goal_xy[..., 1], goal_xy[..., 0])], -1)


def make_policy(method: str, *, robot: RobotConfig, dwa_config=None, dt: float = 0.2, encoder: Callable | None = None,
                act: Callable | None = None, score: Callable | None = None):
    """A closed-loop policy `(obs, carry) -> (action, carry)` and whether it needs the camera.

    Args:
      method: 'expert', 'dwa', 'halo_dwa', or a learned policy key ('her_iql', 'halo_td3bc', ...).
      robot: the robot preset.
      dwa_config: `DWAConfig` of the planners.
      dt: control step (s), for the expert's safety layer.
      encoder: images uint8 (B, S, S, 3) -> features (B, P, D) (learned methods and HALO+DWA).
      act: features (B, P, D), goal (B, 2) polar -> physical actions (B, 2) (learned policies).
      score: features (B, P, D), actions (B, A, 2) physical -> HALO rewards (B, A) (HALO+DWA).
    Returns:
      (policy, uses_camera).
    """
    from halo_jax.planning.dwa import DWAConfig, make_dwa, make_halo_dwa
    from halo_jax.sim.lidar import LidarConfig, scan_angles

    dwa_config = dwa_config or DWAConfig()
    if method == "expert":
        from halo_jax.sim.expert import make_expert_policy

        return make_expert_policy(robot, dt=dt), False

    if method == "dwa":
        step = make_dwa(dwa_config, robot, scan_angles(LidarConfig()))

        def dwa_policy(obs, carry):
            action, _ = step(_planner_state(obs), obs.scan, obs.goal)
            return action, carry

        return dwa_policy, False
    if encoder is None:
        raise ValueError(f"method {method}: needs the encoder")
    if method == "halo_dwa":
        if score is None:
            raise ValueError("method halo_dwa: needs the reward scorer")

        def reward_fn(image, actions):
            feats = encoder(image[None])
            return score(feats, actions[None])[0]

        step = make_halo_dwa(dwa_config, robot, reward_fn)

        def halo_dwa_policy(obs, carry):
            action, _ = step(_planner_state(obs), obs.image, obs.goal)
            return action, carry

        return halo_dwa_policy, True
    if act is None:
        raise ValueError(f"method {method}: needs the policy")

    def learned_policy(obs, carry):
        feats = encoder(obs.image[None])
        action = act(feats, polar_goal(obs.goal)[None])[0]
        return action, carry

    return learned_policy, True


def learned_policy_factory(network, encoder: Callable) -> Callable:
    """`factory(actor_params) -> policy(obs, carry)`: the exported policy's mean action (exactly
    `halo_jax.export.load_policy(...).act`) with its parameters passed in, not closed over."""
    from halo_jax.nn.policy import GaussianPolicy

    module = GaussianPolicy(network)

    def factory(params):
        def learned_policy(obs, carry):
            feats = encoder(obs.image[None])
            mean, _ = module.apply(params, feats, polar_goal(obs.goal)[None])
            return network.action_scale.denormalize(mean)[0], carry

        return learned_policy

    return factory


def _planner_state(obs):
    # The planner works in the robot frame: pose at the origin, goal as observed.
    return jnp.concatenate([jnp.zeros(3, jnp.float32), obs.velocity.astype(jnp.float32)])


def halo_dwa_factory(model_config, camera, *, robot: RobotConfig, dwa_config, encoder: Callable) -> Callable:
    """`factory(reward_params) -> policy`: HALO + DWA on a reward bundle's model (`load_reward`'s
    scores, parameters passed in)."""
    from halo_jax.nn.reward_model import RewardModel
    from halo_jax.planning.dwa import make_halo_dwa

    model = RewardModel(model_config, camera=camera)

    def factory(params):
        def reward_fn(image, actions):
            return model.apply({"params": params}, encoder(image[None]), actions[None], train=False)[0]

        step = make_halo_dwa(dwa_config, robot, reward_fn)

        def halo_dwa_policy(obs, carry):
            action, _ = step(_planner_state(obs), obs.image, obs.goal)
            return action, carry

        return halo_dwa_policy

    return factory


def oracle_dwa_policy(*, robot: RobotConfig, dwa_config, grid=None, dt: float = 0.2) -> Callable:
    """HALO + DWA scored by the oracle from the privileged world (diagnostic; see
    `halo_jax.benchmark.oracle.oracle_reward_fn`). Reads no camera. Its carry is the expert's
    plan of the trial's world (`oracle_dwa_carries`), which the oracle's reference reads."""
    from halo_jax.benchmark.oracle import oracle_reward_fn
    from halo_jax.nn.reward_model import ActionGridConfig
    from halo_jax.planning.dwa import make_halo_dwa

    step = make_halo_dwa(dwa_config, robot, oracle_reward_fn(robot, grid or ActionGridConfig(), dt=dt))

    def oracle_dwa(obs, carry):
        action, _ = step(_planner_state(obs), (obs, carry), obs.goal)
        return action, carry

    return oracle_dwa


@functools.partial(jax.jit, static_argnums=1)
def oracle_dwa_carries(worlds, robot: RobotConfig):
    """The `oracle_dwa_policy` carries of stacked worlds: the expert's plan of each."""
    from halo_jax.sim.expert import expert_init

    return jax.vmap(lambda w: expert_init(w, robot))(worlds)


@functools.lru_cache(maxsize=16)
def _seed_runner(factory, config):
    """seeds x trials in one program (`halo_jax.sim.loop.batched_episodes`, seeded): every seed
    drives the very same trials with the same noise."""
    from halo_jax.sim.loop import batched_episodes

    run = jax.jit(batched_episodes(factory, config, seeded=True))
    return lambda worlds, carries, params, keys: run(worlds, carries, params, keys)[:2]


def run_seeds(factory: Callable, params, worlds, key, config, carries=None):
    """Every seed's policy in every trial, one jitted program: -> (final, trace) with leading (S, N).

    factory: `params -> policy` (`learned_policy_factory`, `halo_dwa_factory`,
    `halo_jax.vanp.bundle.vanp_policy_factory`); params: the seed-stacked parameter pytree
    (leading axis S); carries: each trial's initial carry (leading axis N; default a float32 zero
    per trial, what the stateless policies take). Trial i's key is the one `run_trials` gives it
    (`jax.random.split(key, N)[i]`), so seed s's run equals `run_method(factory(params[s]), ...)`.
    """
    n = worlds.start.shape[0]
    carries = jnp.zeros((n,), jnp.float32) if carries is None else carries
    return _seed_runner(factory, config)(worlds, carries, params, jax.random.split(key, n))


def seed_records(final, trace, config) -> list[dict]:
    """Per-seed host records (`trial_record`) of `run_seeds`' output."""
    # Only what a record reads, to the host once, then sliced in NumPy: slicing device arrays
    # dispatches one small program per array per seed.
    pose, last, steps, reached, collided, hit = jax.device_get(
        (trace.pose, final.robot.pose, final.step, final.reached, final.collided, final_hits(final, config.robot)))
    return [_record(pose[i], last[i], steps[i], reached[i], collided[i], hit[i], config.dt)
            for i in range(steps.shape[0])]


def run_method(policy: Callable, worlds, carries, key, config):
    """All trials of one method in one jitted, vmapped closed loop.

    Returns host arrays: path (N, T+1, 2) robot positions (frozen after the end), reached (N,),
    collided (N,), steps (N,) and time_s (N,) (time at the end, or the limit).
    """
    from halo_jax.sim.loop import run_trials

    final, trace, _ = run_trials(policy, worlds, carries, key, config)
    return trial_record(final, trace, config)


def trial_record(final, trace, config) -> dict:
    """Host arrays of a batch of finished trials (see `run_method`)."""
    return _record(np.asarray(trace.pose), np.asarray(final.robot.pose), np.asarray(final.step),
                   np.asarray(final.reached), np.asarray(final.collided), np.asarray(final_hits(final, config.robot)),
                   config.dt)


@functools.partial(jax.jit, static_argnums=1)
def final_hits(final, robot) -> jnp.ndarray:
    """What each finished trial hit (`halo_jax.sim.dynamics.HIT_KINDS` codes, 0 where it did not
    collide), from its final state: a trial's state freezes at the step that ends it, so the
    final pose and pedestrian positions are the collision's. Any leading shape ((N,) or (S, N))."""
    from halo_jax.sim.dynamics import collision_kind

    lead = final.step.shape
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[len(lead):]), (final.robot.pose, final.world))
    kind = jax.vmap(lambda pose, world: collision_kind(pose, world, robot))(*flat)
    return jnp.where(final.collided.reshape(-1), kind, 0).reshape(lead)


#: How a trial ends: the goal reached without a collision, a collision with an opaque obstacle,
#: a glass pane or a pedestrian (`halo_jax.sim.dynamics.HIT_KINDS`), or the time limit.
OUTCOMES = ("reached", "obstacle", "glass", "pedestrian", "time_limit")


def trial_outcomes(record: dict) -> np.ndarray:
    """Index into `OUTCOMES` of each trial of a record (`trial_record`; any leading shape)."""
    reached, collided = np.asarray(record["reached"], bool), np.asarray(record["collided"], bool)
    hit = np.asarray(record["hit"], np.int64)
    if np.any(collided & (hit == 0)) or np.any(~collided & (hit != 0)):
        raise ValueError("record: 'hit' disagrees with 'collided'")
    return np.where(reached, 0, np.where(collided, hit, len(OUTCOMES) - 1))


def outcome_shares(records: list[dict], scenarios, trials: int) -> dict:
    """{scenario: {outcome: % of the scenario's trials}} pooled over the records (one per seed);
    the trials are scenario-major, `trials` per scenario, as the evaluation lays them out."""
    codes = np.stack([trial_outcomes(r) for r in records])  # (seeds, scenarios * trials)
    out = {}
    for i, scen in enumerate(scenarios):
        c = codes[:, i * trials:(i + 1) * trials].ravel()
        out[scen] = {name: float(100.0 * np.mean(c == k)) for k, name in enumerate(OUTCOMES)}
    return out


def _record(poses, last_pose, steps, reached, collided, hit, dt: float) -> dict:
    path = np.concatenate([poses[:, :, :2], last_pose[:, None, :2]], axis=1)
    return {"path": np.asarray(path, np.float32), "reached": reached, "collided": collided, "steps": steps,
            "hit": np.asarray(hit, np.int8), "time_s": steps.astype(np.float64) * dt}


@jax.jit
def _pair_metrics(path, expert_path):
    from halo_jax.metrics import discrete_frechet, normalized_trajectory_length

    return (jax.vmap(normalized_trajectory_length)(path, expert_path),
            jax.vmap(discrete_frechet)(path, expert_path))


def simplified_paths(paths, tol: float) -> list:
    """`halo_jax.metrics.simplify_polyline` of each (T, 2) path of `paths` (N, T, 2): [(q, bound)]."""
    from halo_jax.metrics import simplify_polyline

    return [simplify_polyline(p, tol) for p in np.asarray(paths, np.float64)]


def trial_metrics(run: dict, expert: dict, *, frechet_tol: float | None = None, expert_simple=None) -> dict:
    """Per-trial success, normalised length and Frechet distances vs the expert of the same trial.

    With `frechet_tol` (m) also "frechet_cont", the continuous Frechet distance of each trial,
    and "frechet_cont_err", its proven error bound (<= 2 frechet_tol): both paths are
    simplified within `frechet_tol` (`halo_jax.metrics.continuous_frechet_bounded`).
    `expert_simple`: `simplified_paths(expert["path"], frechet_tol)`, passed to simplify the
    reference once for every method.
    """
    from halo_jax.metrics import continuous_frechet

    norm, fr = _pair_metrics(jnp.asarray(run["path"]), jnp.asarray(expert["path"]))
    success = np.asarray(run["reached"]) & ~np.asarray(run["collided"])
    out = {"success": success, "norm_length": np.asarray(norm, np.float64), "frechet": np.asarray(fr, np.float64)}
    if frechet_tol is not None:
        ref = expert_simple if expert_simple is not None else simplified_paths(expert["path"], frechet_tol)
        mine = simplified_paths(run["path"], frechet_tol)
        out["frechet_cont"] = np.array([continuous_frechet(a, b) for (a, _), (b, _) in zip(mine, ref)], np.float64)
        out["frechet_cont_err"] = np.array([ea + eb for (_, ea), (_, eb) in zip(mine, ref)], np.float64)
    return out


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Per-trial metrics of every (scenario, method); `table()` gives Table 1's cells."""

    scenarios: tuple[str, ...]
    trials: int
    metrics: dict  # method -> {"success", "norm_length", "frechet"[, "frechet_cont"]} arrays (S * trials,)

    def table(self) -> dict:
        from halo_jax.benchmark.table import SCENARIOS

        return summarise(self.metrics, self.scenarios, self.trials, SCENARIOS)


def summarise(metrics: dict, scenarios, trials: int, table_keys) -> dict:
    """{table scenario key: {method: MethodResult}} from per-trial metrics.

    Each metric array is (seeds, scenarios * trials) or, for one seed, (scenarios * trials,),
    scenario-major along the last axis.
    """
    from halo_jax.benchmark.table import cell_from_trials

    out: dict = {}
    for s, key in enumerate(table_keys[: len(scenarios)]):
        sl = slice(s * trials, (s + 1) * trials)
        cells = {}
        for method, m in metrics.items():
            if method == "expert":
                continue
            cont = m.get("frechet_cont")
            cells[method] = cell_from_trials(*(np.atleast_2d(np.asarray(m[k]))[:, sl]
                                               for k in ("success", "norm_length", "frechet")),
                                             None if cont is None else np.atleast_2d(np.asarray(cont))[:, sl])
        out[key] = cells
    return out
