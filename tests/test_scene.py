"""Scene generation (DESIGN §3): presets, reproducibility, placement rules, solvability, MJCF round trip,
and clear errors on bad input.

Placement rules are checked independently of the generator: box clearances with pairwise python-fcl
queries and with the exact closed form, slabs and separations from the coordinates.
"""

from __future__ import annotations

import dataclasses

import fcl
import numpy as np
import pytest

from flightgnn.config import ConfigError, load_scenario
from flightgnn.scene import SceneError, blocked_uavs, check_scene_file, generate_scene, is_solvable, load_scene

R = 0.1  # UAV radius, m
SLAB_M = 0.8
CLEARANCE_M = 0.3
SEPARATION_M = 0.6
SCENE_ARRAYS = ("arena_low_m", "arena_high_m", "box_center_m", "box_half_m", "starts_m", "targets_m")
SEEDS = (0, 7, 123)


@pytest.fixture(scope="module")
def scenes():
    """{(scenario, seed): Scene} for every preset and a few seeds (generation is ~10 ms per scene)."""
    return {(name, seed): generate_scene(name, seed=seed) for name in ("easy", "medium", "hard") for seed in SEEDS}


CASES = [(name, seed) for name in ("easy", "medium", "hard") for seed in SEEDS]


# ----------------------------------------------------------------------------------------------- presets


@pytest.mark.parametrize("name, boxes", [("easy", 15), ("medium", 30), ("hard", 45)])
def test_presets_match_design(name, boxes):
    cfg = load_scenario(name)
    assert (cfg.name, cfg.num_obstacles, cfg.num_uavs) == (name, boxes, 5)
    assert cfg.box_half_extent_m == (0.2, 0.5)
    assert cfg.slab_depth_m == SLAB_M
    assert cfg.z_range_m == (0.5, 3.5)
    assert cfg.min_separation_m == SEPARATION_M
    assert cfg.min_clearance_m == CLEARANCE_M


# ------------------------------------------------------------------------------------------ reproducibility


def test_same_seed_reproduces_the_scene_bit_for_bit():
    a = generate_scene("hard", seed=11)
    generate_scene("hard", seed=12)  # no hidden state carried between calls
    generate_scene("easy", seed=11)
    b = generate_scene("hard", seed=11)
    assert a == b
    for name in SCENE_ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.to_mjcf() == b.to_mjcf()


def test_different_seeds_give_different_scenes():
    a, b = generate_scene("medium", seed=1), generate_scene("medium", seed=2)
    assert a != b
    assert not np.array_equal(a.box_center_m, b.box_center_m)
    assert not np.array_equal(a.starts_m, b.starts_m)
    assert not np.array_equal(a.targets_m, b.targets_m)


@pytest.mark.parametrize("name, seed", [("hard", 7), ("easy", 0)])
def test_save_load_round_trip(tmp_path, name, seed):
    scene = generate_scene(name, seed=seed)
    path = scene.save(tmp_path / "sub" / "scene.xml")
    assert path.exists() and not list(path.parent.glob("*.tmp"))
    back = load_scene(path)
    assert back == scene
    assert (back.scenario, back.seed) == (name, seed)
    for a in SCENE_ARRAYS:
        np.testing.assert_array_equal(getattr(back, a), getattr(scene, a), err_msg=a)
    assert back.to_mjcf() == scene.to_mjcf()


def test_round_trip_of_a_hand_built_scene_without_seed(tmp_path, make_scene):
    scene = make_scene([[-3, 0, 1], [-3, 1, 1]], [[3, 0.1, 2], [3, -1.3, 2.5]], [[0.1234567891234, 0.2, 0.3]], [[0.3, 0.2, 0.45]])
    back = load_scene(scene.save(tmp_path / "hand.xml"))
    assert back == scene and back.seed is None and back.scenario == "custom"


def test_round_trip_of_a_scenario_name_with_spaces(tmp_path, make_scene):
    """Scenario names come from user TOML presets; one with a space must survive save -> load."""
    scene = dataclasses.replace(make_scene([[-3, 0, 1]], [[3, 0, 1]]), scenario="my arena", seed=3)
    assert load_scene(scene.save(tmp_path / "named.xml")) == scene


def test_obstacles_are_boxes_then_six_walls(world):
    scene = generate_scene("easy", seed=3)
    centers, halves = scene.obstacles(world)
    assert centers.shape == halves.shape == (15 + 6, 3)
    np.testing.assert_array_equal(centers[:15], scene.box_center_m)
    np.testing.assert_array_equal(halves[:15], scene.box_half_m)


# ------------------------------------------------------------------------------------- placement rules


def _crossing(scene):
    """(axis, start_side): the lateral axis the UAVs cross and the face (-1 low, +1 high) they start at."""
    lo, hi = scene.arena_low_m, scene.arena_high_m
    found = []
    for axis in (0, 1):
        for side in (-1, 1):
            def in_slab(p, s):
                return np.all(p[:, axis] - lo[axis] <= SLAB_M) if s < 0 else np.all(hi[axis] - p[:, axis] <= SLAB_M)

            if in_slab(scene.starts_m, side) and in_slab(scene.targets_m, -side):
                found.append((axis, side))
    assert len(found) == 1, f"starts/targets are not in two opposite slabs: {found}"
    return found[0]


def _fcl_clearance(p, c, h):
    sphere = fcl.CollisionObject(fcl.Sphere(R), fcl.Transform(np.asarray(p, float)))
    box = fcl.CollisionObject(fcl.Box(*(2 * np.asarray(h, float))), fcl.Transform(np.asarray(c, float)))
    return fcl.distance(sphere, box, fcl.DistanceRequest(), fcl.DistanceResult())


@pytest.mark.parametrize("name, seed", CASES)
def test_counts_and_box_placement(scenes, name, seed):
    scene = scenes[name, seed]
    cfg = load_scenario(name)
    assert scene.num_boxes == cfg.num_obstacles and scene.num_uavs == cfg.num_uavs
    lo, hi = scene.arena_low_m, scene.arena_high_m
    np.testing.assert_array_equal(lo, [-4, -4, 0])
    np.testing.assert_array_equal(hi, [4, 4, 4])
    assert np.all((scene.box_half_m >= 0.2) & (scene.box_half_m <= 0.5))
    box_lo, box_hi = scene.box_center_m - scene.box_half_m, scene.box_center_m + scene.box_half_m
    assert np.all(box_lo >= lo - 1e-12) and np.all(box_hi <= hi + 1e-12)  # inside the arena
    axis, _ = _crossing(scene)
    assert np.all(box_lo[:, axis] >= lo[axis] + SLAB_M - 1e-12)  # outside both slabs
    assert np.all(box_hi[:, axis] <= hi[axis] - SLAB_M + 1e-12)


@pytest.mark.parametrize("name, seed", CASES)
def test_starts_and_targets_rules(scenes, name, seed):
    scene = scenes[name, seed]
    lo, hi = scene.arena_low_m, scene.arena_high_m
    _crossing(scene)  # starts in one slab, targets in the opposite one
    for points in (scene.starts_m, scene.targets_m):
        assert np.all((points[:, 2] >= 0.5) & (points[:, 2] <= 3.5))
        wall_clearance = np.minimum(points - lo, hi - points).min(axis=1) - R
        assert np.all(wall_clearance >= CLEARANCE_M - 1e-12)
        gaps = np.linalg.norm(points[:, None] - points[None], axis=-1) + np.eye(len(points)) * 1e9
        assert gaps.min() >= SEPARATION_M
        for p in points:
            for c, h in zip(scene.box_center_m, scene.box_half_m):
                exact = np.linalg.norm(p - np.clip(p, c - h, c + h)) - R
                assert exact >= CLEARANCE_M - 1e-9
                assert _fcl_clearance(p, c, h) >= CLEARANCE_M - 1e-6


@pytest.mark.parametrize("name, seed", CASES)
def test_generated_scenes_are_solvable(scenes, name, seed):
    assert is_solvable(scenes[name, seed])


def test_start_target_assignment_is_shuffled(scenes):
    """Targets are randomly assigned: the lateral order of targets is not always that of their starts."""
    identical = []
    for scene in scenes.values():
        axis, _ = _crossing(scene)
        other = 1 - axis
        identical.append(np.array_equal(np.argsort(scene.starts_m[:, other]), np.argsort(scene.targets_m[:, other])))
    assert not all(identical)


# ------------------------------------------------------------------------------------------- solvability


def test_is_solvable_on_hand_scenes(make_scene):
    starts, targets = [[-3.5, 0.0, 2.0]], [[3.5, 0.0, 2.0]]
    assert is_solvable(make_scene(starts, targets))
    # a box across the whole cross-section between the slabs cuts the arena in two
    assert not is_solvable(make_scene(starts, targets, [[0.0, 0.0, 2.0]], [[0.3, 4.0, 2.0]]))
    # the same box with a 0.6 m gap at one side: a path exists
    assert is_solvable(make_scene(starts, targets, [[0.0, -0.6, 2.0]], [[0.3, 3.4, 2.0]]))
    # the target caged by boxes
    cage = [[3.5, 0.0, 1.3], [3.5, 0.0, 2.7], [3.5, -0.7, 2.0], [3.5, 0.7, 2.0], [2.8, 0.0, 2.0]]
    halves = [[0.5, 0.5, 0.2], [0.5, 0.5, 0.2], [0.5, 0.2, 0.5], [0.5, 0.2, 0.5], [0.2, 0.5, 0.5]]
    assert not is_solvable(make_scene(starts, targets, cage, halves))
    # a start inside a box
    assert not is_solvable(make_scene(starts, targets, [[-3.5, 0.0, 2.0]], [[0.3, 0.3, 0.3]]))
    # one of two UAVs blocked is enough to fail
    two = make_scene([[-3.5, 0.0, 2.0], [-3.5, 2.0, 2.0]], [[3.5, 0.0, 2.0], [3.5, 2.0, 2.0]],
                     [[-3.5, 0.0, 2.0]], [[0.3, 0.3, 0.3]])
    assert not is_solvable(two)


# -------------------------------------------------------------------------------------------- bad input


def test_unknown_scenario_is_a_config_error():
    with pytest.raises(ConfigError, match="nightmare"):
        generate_scene("nightmare", seed=0)


@pytest.mark.parametrize("field, value", [("num_obstacles", -1), ("num_uavs", 0), ("num_uavs", -3), ("max_retries", 0)])
def test_negative_counts_name_the_parameter(field, value):
    with pytest.raises(ConfigError, match=field):
        generate_scene("easy", seed=0, **{field: value})


def test_unknown_override_names_the_field():
    with pytest.raises((ConfigError, TypeError), match="num_obstacle"):
        generate_scene("easy", seed=0, num_obstacle=3)


def test_two_thousand_obstacles_fail_clearly_in_bounded_time(bounded_cpu):
    # each attempt gives up in ~70 ms of CPU (the default 200 attempts: ~14 s), so 5 attempts show that the
    # generator gives up and names the cause; the bound catches an attempt that never does
    with bounded_cpu(10.0), pytest.raises(SceneError, match="num_obstacles=2000"):
        generate_scene("easy", seed=0, num_obstacles=2000, max_retries=5)


def test_fifty_uavs_in_a_tiny_arena_fail_clearly(world, bounded_cpu):
    arena = dataclasses.replace(world.arena, low_m=(-2.0, -2.0, 0.0), high_m=(2.0, 2.0, 4.0))
    tiny = dataclasses.replace(world, arena=arena)
    with bounded_cpu(20.0), pytest.raises(SceneError, match="num_uavs=50"):
        generate_scene("easy", seed=0, world=tiny, num_uavs=50)


def test_too_many_uavs_for_the_slab_fail_clearly(bounded_cpu):
    with pytest.raises(SceneError, match="num_uavs=100"):
        generate_scene("easy", seed=0, num_uavs=100)
    # passes the packing pre-check but not sampling: named after the retries run out
    with bounded_cpu(20.0), pytest.raises(SceneError, match="num_uavs=60"):
        generate_scene("easy", seed=0, num_uavs=60, max_retries=5)


@pytest.mark.parametrize(
    "field, value",
    [("slab_depth_m", 4.0), ("slab_depth_m", 0.3), ("z_range_m", (0.1, 3.5)), ("box_half_extent_m", (0.2, 4.0))],
)
def test_impossible_geometry_names_the_parameter(field, value):
    with pytest.raises((SceneError, ConfigError), match=field):
        generate_scene("easy", seed=0, **{field: value})


# ------------------------------------------------------------------------------------ reading scene files

NOT_A_SCENE = '<mujoco model="plain"><worldbody><geom type="sphere" size="0.1"/></worldbody></mujoco>\n'


@pytest.fixture
def scene_file(tmp_path):
    return generate_scene("easy", seed=5).save(tmp_path / "good.xml")


def test_check_scene_file_accepts_a_saved_scene(scene_file):
    assert check_scene_file(scene_file) == load_scene(scene_file)


@pytest.mark.parametrize("reader", [load_scene, check_scene_file])
def test_missing_file(reader, tmp_path):
    with pytest.raises(SceneError, match="not found"):
        reader(tmp_path / "nope.xml")


@pytest.mark.parametrize("reader", [load_scene, check_scene_file])
@pytest.mark.parametrize("text", ["<mujoco><worldbody>", "", "not xml at all"])
def test_malformed_xml(reader, text, tmp_path):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    with pytest.raises(SceneError, match="malformed"):
        reader(path)


@pytest.mark.parametrize("reader", [load_scene, check_scene_file])
def test_non_scene_mjcf(reader, tmp_path):
    path = tmp_path / "plain.xml"
    path.write_text(NOT_A_SCENE)
    with pytest.raises(SceneError, match="not a flightgnn scene"):
        reader(path)
    path.write_text("<robot name='urdf'/>")
    with pytest.raises(SceneError, match="not an MJCF"):
        reader(path)


def test_non_numeric_or_inconsistent_scene_elements(scene_file, tmp_path):
    text = scene_file.read_text()
    broken = tmp_path / "nan.xml"
    broken.write_text(text.replace('name="box3" pos="', 'name="box3" pos="a ', 1))
    with pytest.raises(SceneError, match="box3.pos"):
        load_scene(broken)
    no_target = tmp_path / "no_target.xml"
    start = text.index('<site name="target4"')
    no_target.write_text(text[:start] + text[text.index("/>", start) + 2:])
    with pytest.raises(SceneError, match="target"):
        load_scene(no_target)


def test_malformed_scene_metadata_is_a_scene_error(scene_file, tmp_path):
    text = scene_file.read_text()
    for bad_meta in ("garbage", "version=2 scenario=easy seed=5", ""):
        path = tmp_path / "meta.xml"
        path.write_text(text.replace('data="version=1 scenario=easy seed=5"', f'data="{bad_meta}"', 1))
        with pytest.raises(SceneError, match="version"):
            load_scene(path)
    path.write_text(text.replace("seed=5", "seed=five", 1))
    with pytest.raises(SceneError, match="seed"):
        load_scene(path)


def test_blocked_uavs_name_the_uav_and_what_blocks_it(make_scene):
    starts, targets = [[-3.5, 0.0, 2.0], [-3.5, 2.0, 2.0]], [[3.5, 0.0, 2.0], [3.5, 2.0, 2.0]]
    assert blocked_uavs(make_scene(starts, targets)) == []
    over_start = make_scene(starts, targets, [[0.0, -3.0, 2.0], [-3.5, 2.0, 2.0]], [[0.1, 0.1, 0.1], [0.3, 0.3, 0.3]])
    assert blocked_uavs(over_start) == ["uav1: its start (-3.50, 2.00, 2.00) overlaps box1 (centre (-3.50, 2.00, 2.00))"]
    near_target = make_scene(starts, targets, [[3.5, 0.0, 2.3]], [[0.3, 0.3, 0.15]])  # 0.05 m above uav0's target
    assert blocked_uavs(near_target) == ["uav0: its target (3.50, 0.00, 2.00) is only 0.05 m clear of box0 "
                                         "(centre (3.50, 0.00, 2.30))"]
    wall = make_scene([[-3.5, 0.0, 2.0], [-3.5, 2.0, 2.0]], targets, [[0.0, 0.0, 2.0]], [[0.3, 4.0, 2.0]])
    problems = blocked_uavs(wall)  # one box across the arena cuts both UAVs off
    assert [p.split(":")[0] for p in problems] == ["uav0", "uav1"]
    assert all("not connected" in p and p.endswith("cut off by box0 (centre (0.00, 0.00, 2.00))") for p in problems)
    assert blocked_uavs(make_scene([[-3.5, 0.0, 0.05]], [[3.5, 0.0, 2.0]])) == [
        "uav0: its start (-3.50, 0.00, 0.05) is within 0.15 m of the arena wall"]


def test_check_scene_file_rejects_uncompilable_and_unsolvable(scene_file, tmp_path, make_scene):
    bad = tmp_path / "uncompilable.xml"
    bad.write_text(scene_file.read_text().replace('class="obstacle"', 'class="no_such_class"', 1))
    load_scene(bad)  # still reads as a scene ...
    with pytest.raises(SceneError, match="compile"):
        check_scene_file(bad)  # ... but MuJoCo rejects it
    blocked = make_scene([[-3.5, 0.0, 2.0]], [[3.5, 0.0, 2.0]], [[0.0, 0.0, 2.0]], [[0.3, 4.0, 2.0]])
    path = blocked.save(tmp_path / "blocked.xml")
    with pytest.raises(SceneError, match=r"not connected.*uav0: .*cut off by box0"):
        check_scene_file(path)


def test_boxes_on_path_sit_on_the_straight_lines_and_scenes_stay_valid():
    """The ladder's one-box rung: the first n boxes are centred on the first n UAVs' start -> target lines
    (the middle third), the rest are drawn as usual; the scene is still solvable."""
    for seed in SEEDS:
        scene = generate_scene("easy", seed=seed, num_uavs=2, num_obstacles=3, boxes_on_path=2)
        for k in range(2):
            s, t, c = scene.starts_m[k], scene.targets_m[k], scene.box_center_m[k]
            frac = np.dot(c - s, t - s) / np.dot(t - s, t - s)
            assert 1 / 3 - 1e-9 <= frac <= 2 / 3 + 1e-9
            np.testing.assert_allclose(c, s + frac * (t - s), atol=1e-9)
        assert is_solvable(scene)
    plain = generate_scene("easy", seed=0)
    assert load_scenario("easy").boxes_on_path == 0 and plain == generate_scene("easy", seed=0, boxes_on_path=0)


@pytest.mark.parametrize("value", [-1, 2])
def test_boxes_on_path_beyond_the_uavs_or_boxes_names_the_parameter(value):
    with pytest.raises(ConfigError, match="boxes_on_path"):
        generate_scene("easy", seed=0, num_uavs=1, boxes_on_path=value)
