"""Shared test setup: small, deterministic, CPU-only; the fixtures every test module may use.

Compilation dominates this suite on a 2-core CPU. It runs on two xdist workers (pyproject's
addopts: `--dist loadgroup`, ordered and grouped by `pytest_collection_modifyitems` below) and
shares one persistent XLA compilation cache between the workers and the subprocesses some tests
start: a temporary directory made for the session and removed at its end, so a program that two
processes build compiles once, while every session still pays the full compile cost of a fresh
clone (nothing is kept from one session to the next).
"""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Most of this suite's time is XLA compiling small programs; with its optimisation passes off
# they compile several times faster and still run in float32 (set in the environment, so the
# subprocesses some tests start inherit it).
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# XLA:CPU's MLIR fusion emitters spend most of a small program's compile time; its older
# LLVM emitters compile the same programs with the same float32 semantics in about a third less
# CPU time. Each program's LLVM module is also generated in one piece rather than split for
# codegen threads: the two workers keep both cores busy, and the split costs CPU of its own.
# The few programs compiled with XLA's optimisations on (`xla_optimized`: closed loops that run
# far longer than they compile) get LLVM's level 1 instead of 2 (the others' level is 0 whatever
# this says). tests/README.md gives the figures. Added to, never replacing, the user's flags.
for _flag, _value in (("xla_cpu_use_fusion_emitters", "false"), ("xla_cpu_parallel_codegen_split_count", "1"),
                      ("xla_backend_optimization_level", "1")):
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_flag}={_value}").strip()
os.environ.setdefault("MPLBACKEND", "Agg")
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    # Made by the first process of the session (the xdist controller, or the only process with
    # -n 0); the workers and subprocesses inherit the variable and share the directory.
    _CACHE = tempfile.mkdtemp(prefix="halo-jax-tests-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")

import jax  # noqa: E402
from hypothesis import settings  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True, database=None)
settings.load_profile("ci")


# --- bad input: one line, exit 2, no traceback, nothing written, inputs unchanged -------------

import hashlib  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402


def tree_digest(path) -> str:
    """A digest of a file or a whole directory tree (names, modes and bytes); 'absent' if missing."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return "absent"
    h = hashlib.sha256()
    items = [path] if path.is_file() else sorted(p for p in path.rglob("*"))
    for p in items:
        h.update(str(p.relative_to(path) if p != path else ".").encode())
        h.update(str(p.stat().st_mode).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


class BadInputChecker:
    """Run one `halo-jax` command that must refuse its input, and check how it refused.

    `check(argv, inputs=[...], outputs=[...], match=REGEX)`: exit code 2; stderr is exactly one
    line, it matches `match` (the file or field it names) and holds no traceback; every path in
    `inputs` is byte-for-byte unchanged; every path in `outputs` is as it was before (absent if
    it was absent). In-process by default (fast); `subprocess=True` for crashes that would take
    the test process down (segfaults) or need a fresh interpreter. `script="experiments/x.py"`
    runs that script's `main(argv)` in process instead of `halo-jax` (that each script also runs
    from the command line: test_experiments.py's `--help` check of every script).
    """

    def __init__(self, capsys):
        self.capsys = capsys

    def check(self, argv, *, inputs=(), outputs=(), match=None, subprocess_run=False, cwd=None,
              timeout=120, script: str | None = None) -> str:
        argv = [str(a) for a in argv]
        before = {str(p): tree_digest(p) for p in (*inputs, *outputs)}
        if subprocess_run:
            r = subprocess.run([sys.executable, "-m", "halo_jax.cli", *argv], capture_output=True,
                               text=True, cwd=cwd, timeout=timeout)
            code, err = r.returncode, r.stderr
        else:
            if script is not None:
                main = load_repo_script(script).main
            else:
                from halo_jax.cli import main
            self.capsys.readouterr()
            try:
                code = main(argv)
            except SystemExit as e:  # argparse errors
                code = e.code
            err = self.capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2, f"exit {code}, stderr:\n{err}"
        assert "Traceback" not in err, err
        assert len(lines) == 1, f"expected one stderr line, got {len(lines)}:\n{err}"
        if match is not None:
            assert re.search(match, lines[0]), f"{lines[0]!r} does not match {match!r}"
        for p, d in before.items():
            assert tree_digest(p) == d, f"{p} changed"
        return lines[0]


@pytest.fixture(scope="session")
def path_digest():
    """`path_digest(path)`: `tree_digest`, for a test that checks a path is left unchanged by a
    command that succeeds (`bad_input` checks the refused ones)."""
    return tree_digest


@pytest.fixture
def bad_input(capsys) -> BadInputChecker:
    """`bad_input.check(argv, inputs=..., outputs=..., match=...)`: see BadInputChecker."""
    return BadInputChecker(capsys)


# --- training fixtures: synthetic episodes for the reward and policy tests -------------------
# (the reward tests' episodes on disk, the policy tests' straight drive; tests take them as
# fixtures instead of importing them from each other)

import json  # noqa: E402

import numpy as np  # noqa: E402


def write_features_file(episode_dir, features, encoder="dinov2_vits14") -> None:
    """features.npy + features.json in `halo_jax.data.features`' documented format."""
    d = Path(episode_dir)
    feats = np.asarray(features, np.float16)
    np.save(d / "features.npy", feats)
    (d / "features.json").write_text(json.dumps({
        "encoder": encoder, "pos_interp": "official", "shape": list(feats.shape), "dtype": "float16",
        "complete": True, "num_frames": int(feats.shape[0])}))


def make_episode(root, name, t=6, *, seed=0, answered=None, danger=(), corrective=None, features=None,
                 encoder="dinov2_vits14", image_hw=(72, 128)) -> Path:
    """An episode of `t` frames with recorded v/omega, answers and random (or given) features."""
    from halo_jax.data.answers import Answers, write_answers
    from halo_jax.data.episode import write_episode

    rng = np.random.default_rng(seed)
    d = Path(root) / name
    stamps = np.arange(t) * 0.1
    v = rng.uniform(0.4, 1.2, t)
    omega = rng.uniform(-0.5, 0.5, t)
    pose = np.zeros((t, 3))
    images = [np.full(image_hw + (3,), 40 + 10 * i % 200, np.uint8) for i in range(t)]
    write_episode(d, stamps=stamps, pose=pose, v=v, omega=omega, images=images, meta={"source": "test"})
    answered = np.ones(t, bool) if answered is None else np.asarray(answered, bool)
    a = rng.random((t, 5)) < 0.5
    a[:, 4] = False
    for i in danger:
        a[i, 4] = True
    a[~answered] = False
    corr = np.full((t, 2), np.nan, np.float32)
    if corrective is not None:
        for i, c in corrective.items():
            corr[i] = c
    write_answers(d, Answers(answered=answered, answers=a, corrective=corr))
    if features is None:
        features = rng.normal(size=(t, 256, 384)).astype(np.float16)
    write_features_file(d, features, encoder)
    return d


def free_side_frames(n, seed, model, *, speeds=(0.45,), yaw_rate=0.15, noise=0.6):
    """Synthetic frames whose patch features say which side is free, as arrays for a dataset.

    Each frame's reference turns right / goes straight / turns left (omega = -yaw_rate, 0,
    +yaw_rate rad/s, chosen at random) at a speed from `speeds`. The patches its trajectory mask
    covers (the 32 x 32 mask max-pooled 2 x 2 onto the 16 x 16 patch grid, row-major, as the mask
    CNN pools it) carry a 'free' code plus a 'far' code growing with distance up the image; every
    other patch carries a 'blocked' code; then Gaussian noise. The defaults keep every other
    candidate's pooled mask >= 12 patches away from the reference's (sharper turns leave the view
    and make several candidates' masks identical, which no model could tell apart).

    Returns (references (n, 2) float32, features (n, 256, feature_dim) float16).
    """
    import jax.numpy as jnp

    from halo_jax.geometry import trajectory_masks
    from halo_jax.nn.reward_model import model_camera

    rng = np.random.default_rng(seed)
    side = rng.integers(0, 3, n)
    v = rng.choice(np.asarray(speeds, np.float64), n)
    refs = np.stack([v, (side - 1) * yaw_rate], -1).astype(np.float32)
    m = np.asarray(trajectory_masks(jnp.asarray(refs), model_camera(model)))
    gh, gw = m.shape[1] // 2, m.shape[2] // 2
    free = m.reshape(n, gh, 2, gw, 2).max(axis=(2, 4)).reshape(n, gh * gw)
    far = free * (1.0 - np.repeat(np.arange(gh), gw)[None] / gh)
    basis = np.random.default_rng(7).normal(size=(3, model.feature_dim))
    basis /= np.linalg.norm(basis, axis=1, keepdims=True)
    feats = 3 * (free[..., None] * basis[0] + 3 * far[..., None] * basis[1] + 3 * (1 - free)[..., None] * basis[2])
    feats += noise * rng.normal(size=feats.shape) / np.sqrt(model.feature_dim)
    return refs, feats.astype(np.float16)


def write_free_side_episode(root, name, n, seed, model, **kw) -> Path:
    """An episode of `free_side_frames`: recorded v/omega = the references, no answers given."""
    from halo_jax.data.answers import Answers, write_answers
    from halo_jax.data.episode import write_episode

    refs, feats = free_side_frames(n, seed, model, **kw)
    d = Path(root) / name
    write_episode(d, stamps=np.arange(n) * 0.1, pose=np.zeros((n, 3)), v=refs[:, 0], omega=refs[:, 1],
                  images=[np.zeros((36, 64, 3), np.uint8)] * n, meta={"source": "test"})
    write_answers(d, Answers(np.ones(n, bool), np.zeros((n, 5), bool), np.full((n, 2), np.nan, np.float32)))
    write_features_file(d, feats)
    return d


def straight_episode(root, name, n=40, speed=1.0, dt=0.2, scan=True):
    """A straight drive at `speed` m/s with an obstacle 3 m ahead in every LiDAR scan: the read `Episode`."""
    from halo_jax.data.episode import read_episode, write_episode

    t = np.arange(n) * dt
    pose = np.stack([speed * t, np.zeros(n), np.zeros(n)], -1)
    angles = np.linspace(-np.pi / 2, np.pi / 2, 9).astype(np.float32)
    ranges = np.full((n, 9), np.inf, np.float32)
    ranges[:, 4] = 3.0  # an obstacle 3 m straight ahead in every frame
    write_episode(Path(root) / name, stamps=t, pose=pose, v=np.full(n, speed), omega=np.zeros(n),
                  images=[np.zeros((8, 8, 3), np.uint8)] * n, scan=ranges if scan else None,
                  scan_angles=angles if scan else None, meta={})
    return read_episode(Path(root) / name)


def kill_mid_run(script: str, out, total: int, env) -> None:
    """Run `python -c script`, SIGKILL it once it has committed a checkpoint in `out`/checkpoints
    of a step in (0, total), and check that it died of the signal before writing out/final.npz."""
    import signal
    import time

    out = Path(out)
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 300
    while time.time() < deadline:
        ck = out / "checkpoints"
        done = [int(p.name) for p in ck.glob("[0-9]*") if p.name.isdigit()] if ck.is_dir() else []
        if any(0 < s < total for s in done):
            break
        if proc.poll() is not None:
            pytest.fail("training process exited before it could be killed:\n" + proc.stdout.read().decode())
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "final.npz").exists()


# Compilation dominates the training tests; XLA's optimisation passes buy nothing at their sizes.
# Subprocesses given this environment reuse the compilations the in-process runs cached.
FAST_COMPILE_ENV = {"JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}


@pytest.fixture(scope="module")
def fast_compile():
    """Compile with most XLA optimisations off for the module (`pytestmark =
    pytest.mark.usefixtures("fast_compile")`); restored afterwards."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


def _optimised_xla():
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


@pytest.fixture(scope="module")
def xla_optimized():
    """Compile with XLA's optimisation passes ON for the module (`pytestmark =
    pytest.mark.usefixtures("xla_optimized")`); restored afterwards. For the few modules whose
    programs run far longer than they compile (closed-loop simulations of hundreds of steps):
    there the unoptimised code costs more running than the passes cost compiling."""
    yield from _optimised_xla()


@pytest.fixture
def xla_optimized_test():
    """`xla_optimized` for one test (`@pytest.mark.usefixtures("xla_optimized_test")`), where
    the rest of its module compiles faster without the passes."""
    yield from _optimised_xla()


class TrainingData:
    """The training fixtures' factories, as one object: `train_data.make_episode(...)` etc."""

    write_features_file = staticmethod(write_features_file)
    make_episode = staticmethod(make_episode)
    free_side_frames = staticmethod(free_side_frames)
    write_free_side_episode = staticmethod(write_free_side_episode)
    straight_episode = staticmethod(straight_episode)
    kill_mid_run = staticmethod(kill_mid_run)
    fast_compile_env = FAST_COMPILE_ENV


@pytest.fixture(scope="session")
def train_data() -> TrainingData:
    """Factories of synthetic episodes for the reward and policy tests (see TrainingData)."""
    return TrainingData()


# --- drive-node fixtures: hand-made bundles for test_robot_core.py and test_robot_ros.py -----


class DriveBundles:
    """Bundles made by hand for the drive node's tests, on the tiny preset's encoder input
    (`image` px: 4 x 4 patches of 14 px), for the Jackal. `policy(path)`: a policy bundle that
    drives at 0.8 m/s and turns toward the goal whatever the image (`goal_seeking_params`);
    `reward(path)`: a reward bundle of `model` with random N(0, 0.1^2) weights."""

    image = 56

    @property
    def model(self):
        from halo_jax.nn.reward_model import RewardModelConfig

        return RewardModelConfig(num_patches=16, feature_dim=384, mask_hw=(8, 8), image_size=self.image,
                                 encoder="patchproj", d_model=16, num_heads=2, num_layers=1, mlp_dim=32,
                                 head_hidden=(16, 16), camera="jackal", transformer_dropout=0.0, head_dropout=0.0)

    @staticmethod
    def goal_seeking_params(net, v: float = 0.8, gain: float = 1.5):
        """GaussianPolicy parameters, set by hand, that drive at `v` m/s and turn toward the goal:
        omega = w_max * tanh(gain * sin(bearing)), whatever the image (features are ignored)."""
        import math

        import jax.numpy as jnp

        from halo_jax.nn.policy import GaussianPolicy

        d = net.trunk.feature_dim
        shapes = jax.eval_shape(GaussianPolicy(net).init, jax.random.key(0), jnp.zeros((1, 16, d)), jnp.zeros((1, 2)))
        params = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes["params"])
        h0, h1 = net.hidden
        k0 = np.zeros((d + 3, h0), np.float32)
        k0[d + 2, 0], k0[d + 2, 1] = 1.0, -1.0         # relu(sin b), relu(-sin b)
        k1 = np.zeros((h0, h1), np.float32)
        k1[0, 0], k1[1, 1] = 1.0, 1.0
        km = np.zeros((h1, 2), np.float32)
        km[0, 1], km[1, 1] = gain, -gain                # omega ~ tanh(gain sin b)
        lo, hi = net.action_scale.low[0], net.action_scale.high[0]
        bm = np.array([math.atanh(2 * (v - lo) / (hi - lo) - 1), 0.0], np.float32)
        params = dict(params)
        params["hidden_0"] = {"kernel": k0, "bias": np.zeros(h0, np.float32)}
        params["hidden_1"] = {"kernel": k1, "bias": np.zeros(h1, np.float32)}
        params["mean"] = {"kernel": km, "bias": bm}
        return params

    def policy(self, path):
        from halo_jax.export import export_policy
        from halo_jax.nn.policy import ActionScale, NetworkConfig
        from halo_jax.robots import RobotConfig

        scale = ActionScale.from_robot(RobotConfig.jackal())
        net = NetworkConfig(trunk=self.model, hidden=(16, 16), action_scale=scale)
        return export_policy(path, {"params": self.goal_seeking_params(net)}, net, meta={"algo": "hand-made"})

    def reward(self, path):
        import jax.numpy as jnp

        from halo_jax.export import export_reward
        from halo_jax.nn.reward_model import RewardModel, model_camera

        model = self.model
        f = jnp.zeros((1, model.num_patches, model.feature_dim), jnp.float16)
        a = jnp.zeros((1, 25, 2))
        # Random leaves of the model's tree (shapes traced, never compiled: initialising the mask
        # CNN costs 20-50 s on a loaded 2-core CPU, jitted or not).
        shapes = jax.eval_shape(RewardModel(model).init, jax.random.key(3), f, a)["params"]
        rng = np.random.default_rng(3)
        params = jax.tree.map(lambda x: (0.1 * rng.standard_normal(x.shape)).astype(x.dtype), shapes)
        return export_reward(path, params, model, camera=model_camera(model))


@pytest.fixture(scope="session")
def drive_bundles() -> DriveBundles:
    """Hand-made policy and reward bundles for the drive node's tests (see DriveBundles)."""
    return DriveBundles()


def load_repo_script(relpath: str):
    """A script of the repository (experiments/, data_tools/) loaded as a module."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / relpath
    spec = importlib.util.spec_from_file_location(f"script_{path.parent.name}_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def load_script():
    """`load_script("experiments/name.py")`: a script of the repository (experiments/, data_tools/)
    loaded as a module, so a test calls its functions and `main(argv)` in process."""
    return load_repo_script


# --- scheduling on the two xdist workers ----------------------------------------------------
# `--dist loadgroup` hands out one group at a time, in collection order, to whichever worker is
# free. Every module is one group, as with loadfile: its module fixtures are built once, and its
# tests reuse the programs compiled by the tests before them in the same process. Modules run
# longest first (the modules' seconds in a full two-worker run on a fresh compilation cache,
# ours), so the last group a worker starts is a short one: the longest start first instead of
# being left to run alone at the end. The SPLIT modules' tests are groups of their own (they
# share no compiled program worth keeping in one process), so both workers can take them. A module
# missing from the list runs after the listed ones, in file order.
HEAVIEST_FIRST = (
    "test_benchmark_pipeline.py", "test_benchmark_seeds.py", "test_reward_train.py", "test_vanp.py",
    "test_readme.py", "test_robot_ros.py", "test_reward_two_stage.py", "test_rl_losses.py", "test_rl_train.py",
    "test_sim_expert.py", "test_reward_learning.py", "test_reward_sweep.py", "test_benchmark_privileged.py",
    "test_export.py", "test_sim_speed.py", "test_cli.py", "test_annotate_browser.py", "test_sim_loop.py",
    "test_reward_diagnostics.py", "test_rl_options.py", "test_sim_privileged.py", "test_data_concurrency.py",
    "test_cpu_kernels.py", "test_annotate_signals.py", "test_reward_model.py", "test_experiments_learned_path.py",
    "test_sim_record.py", "test_robot_vanp.py", "test_dinov2_weights.py", "test_bad_inputs_train.py",
    "test_robots.py", "test_planning_costs.py", "test_preferences.py", "test_reward_dataset.py",
    "test_sim_render.py", "test_dwa.py", "test_viz_actions.py", "test_losses.py",
)
SPLIT = frozenset({"test_readme.py", "test_rl_losses.py", "test_reward_sweep.py", "test_benchmark_seeds.py"})


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: modules stay in order
    for item in items:
        if not any(m.name == "xdist_group" for m in item.iter_markers()):
            group = item.nodeid if item.path.name in SPLIT else item.path.name
            item.add_marker(pytest.mark.xdist_group(group))
