import numpy as np
import pytest

from halo_jax.errors import InputError
from halo_jax.sim import families as F
from halo_jax.sim import world as W


def _np_box_distance(p, c, half, yaw):
    """Distance from point p to an oriented rectangle (0 inside)."""
    d = p - c
    cs, sn = np.cos(yaw), np.sin(yaw)
    local = np.array([cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1]])
    q = np.maximum(np.abs(local) - half, 0.0)
    return float(np.hypot(*q))


def _clearance(w, p):
    w = {k: np.asarray(v) for k, v in vars(w).items()}
    dists = [_np_box_distance(p, w["box_center"][i], w["box_half"][i], w["box_yaw"][i])
             for i in np.flatnonzero(w["box_valid"])]
    dists += [float(np.hypot(*(p - w["cyl_center"][i])) - w["cyl_radius"][i]) for i in np.flatnonzero(w["cyl_valid"])]
    return min(dists) if dists else np.inf


def test_same_seed_same_world_and_different_seeds_differ():
    a, b, c = F.make_world("plaza", 3), F.make_world("plaza", 3), F.make_world("plaza", 4)
    for f in ("terrain_rgb", "box_center", "ped_pos", "goal"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    assert not np.array_equal(np.asarray(a.terrain_rgb), np.asarray(c.terrain_rgb))


@pytest.mark.parametrize("family", W.FAMILIES)
def test_every_family_has_fixed_shapes_and_free_start_and_goal(family):
    shape = W.WorldShape()
    for seed in range(6):
        w = F.make_world(family, seed)
        assert w.terrain.shape == shape.raster_hw and w.terrain_rgb.dtype == np.uint8
        assert w.box_center.shape == (shape.max_boxes, 2) and w.cyl_radius.shape == (shape.max_cylinders,)
        assert w.ped_pos.shape == (shape.max_pedestrians, 2)
        # Start and goal are clear of obstacles by more than a Husky's half width.
        assert _clearance(w, np.asarray(w.start[:2])) > 0.4
        assert _clearance(w, np.asarray(w.goal)) > 0.4
        # Glass only on valid boxes; padding far away.
        assert not np.any(np.asarray(w.box_glass) & ~np.asarray(w.box_valid))
        assert np.all(np.asarray(w.box_center)[~np.asarray(w.box_valid)] > 1e3)


def test_scenarios_mirror_the_paper():
    cross = F.make_world("eval_crosswalk", 0)
    assert np.any(np.asarray(cross.terrain) == W.CROSSWALK) and int(cross.ped_valid.sum()) >= 2
    low = F.make_world("eval_lowlight", 0)
    assert float(low.light) < 0.5 and float(low.noise) > 0 and int(low.ped_valid.sum()) >= 2
    hall = F.make_world("eval_glass_hallway", 0)
    assert int(hall.box_glass.sum()) >= 4 and np.all(np.asarray(hall.terrain) == W.FLOOR)


def test_stack_save_load_roundtrip(tmp_path):
    ws = W.stack_worlds([F.make_world(f, 0) for f in W.TRAIN_FAMILIES])
    assert ws.terrain.shape[0] == len(W.TRAIN_FAMILIES)
    one = W.unstack_world(ws, 2)
    W.save_world(tmp_path / "w.npz", one)
    back = W.load_world(tmp_path / "w.npz")
    for f in ("terrain", "box_glass", "ped_pref_vel", "family", "start"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(one, f)))
    assert int(back.family) == W.FAMILIES.index("corridor")
    # Written through halo_jax.io: shared mode, no temporary left behind.
    assert (tmp_path / "w.npz").stat().st_mode & 0o777 == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.npz"]


def test_family_names_match_the_generators():
    assert W.FAMILIES == W.TRAIN_FAMILIES + W.EVAL_SCENARIOS == F.FAMILIES
    for family in W.FAMILIES:
        assert int(F.make_world(family, 0, W.WorldShape()).family) == W.FAMILIES.index(family)


def _leaves_equal(a, b):
    import jax

    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_relight_moves_only_the_lighting_from_the_world_to_night():
    world = F.make_world("sidewalk", 3)
    assert _leaves_equal(F.relight(world, 0.0), world)
    night = F.relight(world, 1.0)
    np.testing.assert_allclose(float(night.light), F.NIGHT_LIGHT, rtol=1e-6)
    np.testing.assert_allclose(float(night.noise), F.NIGHT_NOISE, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(night.sky_rgb) * 255.0, np.asarray(F.NIGHT_SKY), rtol=1e-5)
    dusk = F.relight(world, 0.25)  # by hand: a quarter of the way from the day's values to the night's
    np.testing.assert_allclose(float(dusk.light), 0.75 * 1.0 + 0.25 * F.NIGHT_LIGHT, rtol=1e-6)
    np.testing.assert_allclose(float(dusk.noise), 0.25 * F.NIGHT_NOISE, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(dusk.sky_rgb[0]) * 255.0,
                               0.75 * np.asarray(F.DAY_SKY[0]) + 0.25 * np.asarray(F.NIGHT_SKY[0]), rtol=1e-5)
    lighting = ("light", "noise", "sky_rgb")
    same = lambda w: w.replace(**{k: getattr(world, k) for k in lighting})  # noqa: E731
    assert _leaves_equal(same(night), world) and _leaves_equal(same(dusk), world)
    indoor = F.make_world("corridor", 3)  # its own sky is a ceiling: lit the same at every hour
    assert _leaves_equal(F.relight(indoor, 1.0), indoor)
    with pytest.raises(InputError, match="time of day"):
        F.relight(world, 1.5)


def test_time_of_day_is_seeded_and_uniform():
    hours = np.array([F.time_of_day(s) for s in range(400)])
    assert np.array_equal(hours, [F.time_of_day(s) for s in range(400)])
    assert hours.min() >= 0.0 and hours.max() < 1.0
    counts = np.histogram(hours, bins=4, range=(0, 1))[0]
    assert counts.min() > 60, counts  # ~100 in each quarter for a uniform draw


def test_bad_inputs():
    with pytest.raises(InputError, match="family"):
        F.make_world("moon", 0)
    with pytest.raises(InputError, match="bad.npz"):
        W.load_world("/nonexistent/bad.npz")
