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


def _reflected(world, h):
    """`world` reflected across y = h / 2 by hand (the valid entries; padding stays where it is)."""
    w = {k: np.asarray(v).copy() for k, v in vars(world).items()}
    for name, valid in (("box_center", "box_valid"), ("cyl_center", "cyl_valid"), ("ped_pos", "ped_valid")):
        w[name][w[valid], 1] = h - w[name][w[valid], 1]
    w["box_yaw"][w["box_valid"]] *= -1
    for name in ("ped_vel", "ped_pref_vel"):
        w[name][w["ped_valid"], 1] *= -1
    w["terrain"], w["terrain_rgb"] = w["terrain"][::-1], w["terrain_rgb"][::-1]
    w["start"] = np.array([w["start"][0], h - w["start"][1], -w["start"][2]], np.float32)
    w["goal"] = np.array([w["goal"][0], h - w["goal"][1]], np.float32)
    return w


@pytest.mark.parametrize("family", W.TRAIN_FAMILIES)
def test_a_mirrored_world_is_its_draw_reflected(family):
    h = W.WorldShape().size_m[1]
    for seed in range(3):
        got = {k: np.asarray(v) for k, v in vars(F.make_world(family, seed, mirror=True)).items()}
        want = _reflected(F.make_world(family, seed), h)
        for name in want:
            np.testing.assert_allclose(got[name], want[name], atol=1e-5, err_msg=f"{family} {seed} {name}")


def test_evaluation_scenarios_are_never_mirrored():
    for scenario in W.EVAL_SCENARIOS:
        with pytest.raises(InputError, match="mirror"):
            F.make_world(scenario, 0, mirror=True)
    assert not set(F.HANDED_FAMILIES) & set(W.EVAL_SCENARIOS)


def test_bend_side_by_hand():
    world = F.make_world("plaza", 0)
    cases = [((1, 1, 0.0), (5, 3), 1), ((1, 1, 0.0), (5, -3), -1), ((1, 1, 0.0), (9, 1), 0),
             ((5, 5, np.pi / 2), (2, 9), 1), ((5, 5, np.pi), (1, 8), -1)]
    for (sx, sy, yaw), (gx, gy), want in cases:
        w = world.replace(start=np.array([sx, sy, yaw], np.float32), goal=np.array([gx, gy], np.float32))
        assert F.bend_side(w) == want, ((sx, sy, yaw), (gx, gy))


def test_training_worlds_mirror_every_second_bent_world_of_each_handed_family():
    rows = [(W.TRAIN_FAMILIES[i % 4], 100 + i) for i in range(40)]
    got = F.training_worlds(rows)
    # The reference, by hand: count each handed family's bent draws, mirror the even-numbered ones.
    counts = {}
    for (family, seed), world in zip(rows, got):
        drawn = F.make_world(family, seed)
        if family in F.HANDED_FAMILIES and F.bend_side(drawn) != 0:
            assert F.bend_side(drawn) == 1  # every generator's bend turns left
            counts[family] = counts.get(family, 0) + 1
            want = F.make_world(family, seed, mirror=counts[family] % 2 == 0)
        else:
            want = drawn
        assert _leaves_equal(world, want), (family, seed)
    for family in F.HANDED_FAMILIES:
        sides = [F.bend_side(w) for (f, _), w in zip(rows, got) if f == family]
        assert counts[family] >= 4 and abs(sides.count(1) - sides.count(-1)) <= 1, (family, sides)


def test_a_mirrored_world_renders_the_mirror_image():
    """A camera at the reflected pose in the reflected hallway sees the left-right flip of the
    unmirrored view (geometry: depth and surface class per pixel)."""
    from halo_jax.sim.render import default_camera, render_geometry

    camera = default_camera("jackal", 56)
    h = W.WorldShape().size_m[1]
    plain = F.make_world("corridor", 3)
    mirrored = F.make_world("corridor", 3, mirror=True)
    pose = np.array([6.0, float(plain.start[1]) + 0.3, 0.4], np.float32)
    depth, surface = map(np.asarray, render_geometry(plain, pose, camera))
    pose_m = np.array([6.0, h - pose[1], -0.4], np.float32)
    depth_m, surface_m = map(np.asarray, render_geometry(mirrored, pose_m, camera))
    # The optical axis passes through column cx - 1/2 (pixel centres at u + 1/2), so column u's
    # mirror is column 2 (cx - 1/2) - u: columns 1..55 against 55..1 for this camera.
    axis = camera.cx - 0.5
    assert axis == int(axis)
    u = np.arange(1, camera.width)
    surface, depth = surface[:, u], depth[:, u]
    surface_m, depth_m = surface_m[:, (2 * axis - u).astype(int)], depth_m[:, (2 * axis - u).astype(int)]
    same = surface_m == surface
    assert same.mean() > 0.995, same.mean()  # an edge may fall on either side of a pixel centre
    finite = np.isfinite(depth) & same
    np.testing.assert_allclose(depth_m[finite], depth[finite], rtol=1e-4, atol=1e-4)
    assert len(np.unique(surface)) >= 3  # walls, floor and sky: not a blank frame


def test_bad_inputs():
    with pytest.raises(InputError, match="family"):
        F.make_world("moon", 0)
    with pytest.raises(InputError, match="bad.npz"):
        W.load_world("/nonexistent/bad.npz")


def _open_world(peds=1, max_pedestrians=3):
    b = F.WorldBuilder(W.WorldShape(raster_hw=(48, 48), cell_m=0.5, max_boxes=1, max_cylinders=1,
                                    max_pedestrians=max_pedestrians), np.random.default_rng(0), background=W.SIDEWALK)
    for k in range(peds):
        b.ped(20.0, 3.0 + k, 0.0, 1.0)
    return b.build(start=(1.0, 10.0, 0.0), goal=(21.0, 10.0), family="sidewalk")


def test_oncoming_walkers_start_where_they_meet_the_robot_and_walk_back_along_its_path():
    """On a straight path at 1 m/s (one point per 0.5 s step), each walker is where, walking back at
    its speed, it reaches its meeting point when the robot does (by hand from the same draws); the
    free slots fill in order and nothing else in the world changes."""
    world = _open_world()
    dt = 0.5
    path = np.stack([1.0 + 0.5 * np.arange(41), np.full(41, 10.0)], -1)  # x 1 -> 21 m at 1 m/s
    got = F.add_oncoming_walkers(world, path, 5, np.random.default_rng(3), dt)
    valid = np.asarray(got.ped_valid)
    assert valid.tolist() == [True, True, True]  # the two free slots, not five
    for name in ("ped_pos", "ped_vel", "ped_radius", "ped_rgb"):
        np.testing.assert_array_equal(np.asarray(getattr(got, name))[0], np.asarray(getattr(world, name))[0])
    for name in ("box_center", "goal", "start", "terrain_rgb"):
        np.testing.assert_array_equal(np.asarray(getattr(got, name)), np.asarray(getattr(world, name)))
    rng = np.random.default_rng(3)
    s = 0.5 * np.arange(41)
    for j in (1, 2):
        u, speed = rng.uniform(0.3, 0.8), rng.uniform(0.6, 1.2)
        side = rng.uniform(-0.3, 0.3)
        rng.uniform(size=2), rng.uniform(size=3)  # radius, height, colour
        i_m = int(np.searchsorted(s, u * 20.0))
        i_q = min(int(np.searchsorted(s, s[i_m] + speed * i_m * dt)), 40)
        np.testing.assert_allclose(np.asarray(got.ped_pos)[j], [path[i_q, 0], 10.0 - side], atol=1e-5)  # left of -x
        np.testing.assert_allclose(np.asarray(got.ped_pref_vel)[j], [-speed, 0.0], atol=1e-6)
        np.testing.assert_allclose(np.asarray(got.ped_vel)[j], [-speed, 0.0], atol=1e-6)
        # It reaches the meeting point when the robot does, to within one 0.5 m path step (its start
        # is the first path point at least its walk away; earlier only where the path ends first).
        walk = (path[i_q, 0] - path[i_m, 0]) / speed
        assert (i_q == 40 or walk >= i_m * dt - 1e-9) and walk <= i_m * dt + 0.5 / speed + 1e-9
    # The same draws give the same walkers; none are added without a free slot or with count 0.
    again = F.add_oncoming_walkers(world, path, 5, np.random.default_rng(3), dt)
    np.testing.assert_array_equal(np.asarray(again.ped_pos), np.asarray(got.ped_pos))
    full = F.add_oncoming_walkers(got, path, 2, np.random.default_rng(4), dt)
    np.testing.assert_array_equal(np.asarray(full.ped_pos), np.asarray(got.ped_pos))
    none = F.add_oncoming_walkers(world, path, 0, np.random.default_rng(3), dt)
    np.testing.assert_array_equal(np.asarray(none.ped_valid), np.asarray(world.ped_valid))
    with pytest.raises(InputError, match="path"):
        F.add_oncoming_walkers(world, path[:, :1], 1, np.random.default_rng(0), dt)


def _seg_dist(points, a, b):
    """Distance of each point to the segment a-b (NumPy, by hand)."""
    ab = b - a
    t = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.hypot(*(points - (a + t[:, None] * ab)).T)


def test_oncoming_walkers_past_a_bend_start_on_the_near_leg():
    """An L-shaped path (east 10 m, then north 10 m, 0.5 m per 0.5 s step): each walker starts at the
    furthest path point up to its full start from which the straight walk back to its meeting point
    stays within 0.4 m of the path (a brute-force reference over the same draws); past the bend that
    is nearer than the full start, for some walkers of these seeds."""
    world = _open_world(peds=0, max_pedestrians=8)
    leg_a = np.stack([np.linspace(1.0, 11.0, 21), np.full(21, 10.0)], -1)
    leg_b = np.stack([np.full(20, 11.0), np.linspace(10.5, 20.0, 20)], -1)
    path = np.concatenate([leg_a, leg_b])
    s = 0.5 * np.arange(len(path))
    nearer = 0
    for seed in range(6):
        got = F.add_oncoming_walkers(world, path, 8, np.random.default_rng(seed), 0.5)
        rng, j = np.random.default_rng(seed), 0
        for _ in range(8):
            u, speed, side = rng.uniform(0.3, 0.8), rng.uniform(0.6, 1.2), rng.uniform(-0.3, 0.3)
            rng.uniform(size=2), rng.uniform(size=3)
            i_m = int(np.searchsorted(s, u * s[-1]))
            full = min(int(np.searchsorted(s, s[i_m] + speed * i_m * 0.5)), len(path) - 1)
            i_q = next(q for q in range(full, i_m, -1)
                       if q == i_m + 1 or _seg_dist(path[i_m:q], path[q], path[i_m]).max() <= 0.4)
            heading = (path[i_m] - path[i_q]) / np.hypot(*(path[i_m] - path[i_q]))
            start = path[i_q] + side * np.array([-heading[1], heading[0]])
            if np.hypot(*(start - path[0])) < 2.5:
                continue
            np.testing.assert_allclose(np.asarray(got.ped_pos)[j], start, atol=1e-5)
            np.testing.assert_allclose(np.asarray(got.ped_pref_vel)[j], speed * heading, atol=1e-5)
            nearer += i_q < full
            j += 1
        assert int(np.asarray(got.ped_valid).sum()) == j
    assert nearer > 0
