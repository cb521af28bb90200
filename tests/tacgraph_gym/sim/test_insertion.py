"""The open-loop insertion: its start pose and verdict, and its rates in the simulator."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from shapely.geometry import box

from estimation.geometry.se3 import make_pose, transform_points
from tacgraph_gym.sim.environment import EnvironmentConfig
from tacgraph_gym.sim.fixture import build_fixture
from tacgraph_gym.sim.insertion import InsertionConfig, insertion_result, inside_hole, start_pose
from tacgraph_gym.sim.objects import INSERTION_OBJECTS, load_object
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig

PROTOCOL = InsertionConfig()


@pytest.fixture(scope="module")
def cylinder_fixture():
    obj = load_object("cylinder")
    return obj, build_fixture(obj, EnvironmentConfig())


def test_the_start_pose_holds_the_estimated_tip_over_the_hole(cylinder_fixture):
    obj, fixture = cylinder_fixture
    gripper_T_object = make_pose(translation_m=[0.001, -0.002, -0.04])
    world_T_gripper, tip_height_m = start_pose(fixture, gripper_T_object, PROTOCOL)
    world_T_object = world_T_gripper @ gripper_T_object
    expected = fixture.world_T_hole.copy()
    expected[2, 3] += fixture.top_z_m - fixture.floor_z_m + PROTOCOL.start_height_m
    np.testing.assert_allclose(world_T_object, expected, atol=1e-12)
    tip_z = transform_points(world_T_object, obj.mesh.vertices)[:, 2].min()
    assert tip_z - fixture.floor_z_m == pytest.approx(tip_height_m, abs=1e-9)
    assert tip_z - fixture.top_z_m == pytest.approx(PROTOCOL.start_height_m, abs=1e-9)


def test_the_verdict_needs_the_depth_the_hole_and_the_force_limit(cylinder_fixture):
    obj, fixture = cylinder_fixture
    released = fixture.world_T_hole @ make_pose(translation_m=[0, 0, PROTOCOL.release_height_m])
    world_p = transform_points(released, obj.mesh.vertices)
    result = insertion_result(world_p, 1.0, fixture, PROTOCOL)
    assert result.success and result.max_force_n == 1.0
    assert result.depth_m == pytest.approx(fixture.top_z_m - fixture.floor_z_m - 0.005)
    assert not insertion_result(world_p, PROTOCOL.force_limit_n + 0.1, fixture, PROTOCOL).success
    too_high = world_p + [0.0, 0.0, PROTOCOL.depth_tolerance_m + 1e-4]
    assert not insertion_result(too_high, 0.0, fixture, PROTOCOL).success
    beside = world_p + [0.004, 0.0, 0.0]
    assert not insertion_result(beside, 0.0, fixture, PROTOCOL).success


def test_the_hole_test_has_a_tolerance_and_refuses_nothing_inside():
    hole = box(-0.01, -0.01, 0.01, 0.01)
    assert inside_hole(np.array([[0.0, 0.0, 0.0], [0.0101, 0.0, 0.0]]), hole)
    assert not inside_hole(np.array([[0.0, 0.0, 0.0], [0.0103, 0.0, 0.0]]), hole)
    assert not inside_hole(np.zeros((0, 3)), hole)


def _insertion_rates(world: TactileWorld, seeds) -> tuple[float, float]:
    true_ok, shifted_ok = [], []
    rng = np.random.default_rng(0)
    for seed in seeds:
        rest = world.reset(seed=seed).truth.gripper_T_object_rest
        true_ok.append(world.insert(rest).success)
        world.reset(seed=seed)
        angle = rng.uniform(0, 2 * np.pi)
        shifted = rest.copy()
        shifted[:3, 3] += rest[:3, :3] @ (0.003 * np.array([np.cos(angle), np.sin(angle), 0.0]))
        shifted_ok.append(world.insert(shifted).success)
    return float(np.mean(true_ok)), float(np.mean(shifted_ok))


@pytest.mark.parametrize("name", INSERTION_OBJECTS)
def test_insertion_discriminates_a_3mm_error(name):
    with TactileWorld(WorldConfig(object=name)) as world:
        true_rate, shifted_rate = _insertion_rates(world, range(10))
    assert true_rate >= 0.98
    assert shifted_rate <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("name", INSERTION_OBJECTS)
def test_insertion_rates_over_fifty_grasps(name):
    """The issue's rates: >= 98 % with the true rest pose, <= 5 % with a 3 mm error."""
    with TactileWorld(WorldConfig(object=name)) as world:
        true_rate, shifted_rate = _insertion_rates(world, range(100, 150))
    assert true_rate >= 0.98
    assert shifted_rate <= 0.05


def test_insertion_works_for_a_custom_mesh(tmp_path):
    hexagon = trimesh.creation.cylinder(radius=0.012, height=0.07, sections=6)
    hexagon.apply_translation([0.0, 0.0, 0.035])
    path = tmp_path / "hex_peg.stl"
    hexagon.export(path)
    with TactileWorld(WorldConfig(object=str(path))) as world:
        assert world.object.name == "hex_peg"
        true_rate, shifted_rate = _insertion_rates(world, range(8))
        world.reset(seed=0)
        assert world.poke(PAPER_POKES[0]).in_contact
    assert true_rate >= 0.98 and shifted_rate <= 0.05


def test_insertion_result_reports_force_and_depth():
    with TactileWorld(WorldConfig(object="cylinder")) as world:
        rest = world.reset(seed=0).truth.gripper_T_object_rest
        ok = world.insert(rest)
        assert ok.success and ok.max_force_n <= 5.0 and ok.depth_m > 0.018
        world.reset(seed=0)
        shifted = rest.copy()
        shifted[:3, 3] += rest[:3, :3] @ np.array([0.0, 0.004, 0.0])
        bad = world.insert(shifted)
        assert not bad.success and bad.max_force_n > 5.0 and bad.depth_m < 0.005


def test_a_jammed_insertion_leaves_no_contact_for_the_next_grasp():
    with TactileWorld(WorldConfig(object="rectangle")) as world:
        rest = world.reset(seed=1).truth.gripper_T_object_rest
        shifted = rest.copy()
        shifted[:3, 3] += rest[:3, :3] @ np.array([0.004, 0.0, 0.0])
        assert not world.insert(shifted).success
        frame = world.reset(seed=2)
        assert not frame.in_contact
        np.testing.assert_array_equal(frame.truth.grasp_wrench, np.zeros(6))


@pytest.mark.parametrize("name", INSERTION_OBJECTS)
def test_the_skipped_free_descent_gives_the_full_descents_verdict(name):
    """The descent through free space is skipped; simulating all of it gives the same verdict.

    Estimates 0 to 2.5 mm off, across the 1.5 mm a side the hole leaves: some go in, some jam
    on the rim.
    """
    full = WorldConfig(object=name, insertion=InsertionConfig(standoff_m=float("inf")))
    rng = np.random.default_rng(7)
    with TactileWorld(WorldConfig(object=name)) as fast, TactileWorld(full) as slow:
        for seed, error_m in enumerate((0.0, 0.001, 0.0015, 0.002, 0.0025)):
            rest = fast.reset(seed=seed).truth.gripper_T_object_rest
            slow.reset(seed=seed)
            angle = rng.uniform(0, 2 * np.pi)
            estimate = rest.copy()
            estimate[:3, 3] += rest[:3, :3] @ (
                error_m * np.array([np.cos(angle), np.sin(angle), 0])
            )
            a, b = fast.insert(estimate), slow.insert(estimate)
            assert a.success == b.success, (seed, error_m)
            # Where a jam stops differs a little: the force limit is met a step or two apart.
            assert a.depth_m == pytest.approx(b.depth_m, abs=3e-4 if a.success else 1e-3)
