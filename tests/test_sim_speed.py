"""The simulator's fast paths compute what the plain ones compute (images, scans, trajectories)."""

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.sim import families as F
from halo_jax.sim import loop as L
from halo_jax.sim import render as R
from halo_jax.sim import world as W

CAM = R.default_camera(size=32)


def _worlds():
    return W.stack_worlds([F.make_world(f, 1) for f in W.EVAL_SCENARIOS])


def _plain_render(world, pose, camera, key=None, config=R.RenderConfig(), skip=None):
    """The renderer without its batching rule (under vmap one wide vectorised program) that
    renders every frame, finished trials' too: the loop as it was."""
    return R._render(world, pose, camera, key, config)


def test_batched_render_is_the_vectorised_render_bit_for_bit():
    ws = _worlds()
    poses = ws.start + jnp.array([[0.0, 0.0, 0.0], [0.4, -0.2, 0.3], [1.0, 0.1, -0.5]])
    keys = jax.random.split(jax.random.key(2), 3)
    fast = jax.jit(jax.vmap(lambda w, p, k: R.render(w, p, CAM, k)))(ws, poses, keys)
    slow = jax.jit(jax.vmap(lambda w, p, k: _plain_render(w, p, CAM, k)))(ws, poses, keys)
    assert fast.shape == (3, 32, 32, 3) and fast.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(fast), np.asarray(slow))
    # A world shared by a batch of poses and pedestrians (how drives are recorded).
    w0 = W.unstack_world(ws, 2)
    peds = w0.ped_pos[None] + jnp.linspace(0.0, 1.0, 3)[:, None, None]
    f = lambda r: jax.jit(jax.vmap(lambda p, q: r(w0.replace(ped_pos=q), p, CAM)))(poses, peds)  # noqa: E731
    np.testing.assert_array_equal(np.asarray(f(R.render)), np.asarray(f(_plain_render)))
    # Geometry: the same classes; depth (a float output, not rounded to uint8 like the image)
    # within rounding (a few ulp), as XLA orders the ray-length sum differently in the wide
    # program.
    (da, sa), (db, sb) = (jax.jit(jax.vmap(lambda w, p, r=r: r(w, p, CAM, R.RenderConfig())))(ws, poses)
                          for r in (lambda w, p, c, k: R.render_geometry(w, p, c, k), R._render_geometry))
    np.testing.assert_array_equal(np.asarray(sa), np.asarray(sb))
    np.testing.assert_array_equal(np.isinf(np.asarray(da)), np.isinf(np.asarray(db)))
    fin = np.isfinite(np.asarray(db))
    np.testing.assert_allclose(np.asarray(da)[fin], np.asarray(db)[fin], rtol=6e-7, atol=0)


def test_closed_loop_with_fast_render_drives_the_same(monkeypatch):
    ws = _worlds()
    # Trial 1 arrives at once (goal beside the start): its later frames are skipped.
    ws = ws.replace(goal=ws.goal.at[1].set(ws.start[1, :2] + jnp.array([0.3, 0.0])))
    cfg = L.SimConfig(camera=CAM, max_steps=6, record_images=True)

    def policy(obs, carry):
        # Steers by the image, so a different pixel would change the trajectory.
        m = jnp.mean(obs.image[:, :16].astype(jnp.float32)) - jnp.mean(obs.image[:, 16:].astype(jnp.float32))
        return jnp.stack([0.8, jnp.clip(0.05 * m, -1.0, 1.0)]), carry + 1.0

    keys = jax.random.split(jax.random.key(4), 3)
    run = lambda: jax.jit(jax.vmap(L.make_episode(policy, cfg)))(ws, jnp.zeros(3), keys)  # noqa: E731
    fast = run()
    monkeypatch.setattr(L, "render", _plain_render)
    slow = run()
    (f_final, f_tr, f_carry), (s_final, s_tr, s_carry) = fast, slow
    assert float(jnp.abs(f_tr.action[:, :, 1]).max()) > 0  # the image steered
    active = np.asarray(s_tr.active)
    assert bool(f_final.reached[1]) and active[1].sum() == 1 and active[[0, 2]].all()
    # The two renderers are two programs. Under the production compiler they give the same
    # pixels bit for bit (test_batched_render_is_the_vectorised_render_bit_for_bit checks the
    # frames alone); under the suite's compiler flags (tests/conftest.py) a pixel may round to
    # its neighbouring level, which this image-steered policy turns into a 1e-4 steer. A wrong
    # renderer moves many pixels by many levels: at most 1 level, on under 1 % of the pixels.
    close = lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-3)  # noqa: E731
    jax.tree.map(close, (f_final, f_carry), (s_final, s_carry))
    for name in ("pose", "velocity", "ped_pos", "ped_vel"):
        close(getattr(f_tr, name), getattr(s_tr, name))
    # A LiDAR beam grazing a wall turns a 1e-5 pose difference into millimetres of range.
    np.testing.assert_allclose(np.asarray(f_tr.scan), np.asarray(s_tr.scan), rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(f_tr.active), active)
    np.testing.assert_array_equal(np.asarray(f_final.reached), np.asarray(s_final.reached))
    close(np.asarray(f_tr.action)[active], np.asarray(s_tr.action)[active])
    diff = np.abs(np.asarray(f_tr.image)[active].astype(np.int16) - np.asarray(s_tr.image)[active].astype(np.int16))
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01
    # The finished trial's frames were not rendered.
    assert not np.asarray(f_tr.image)[~active].any() and np.asarray(s_tr.image)[~active].any()
