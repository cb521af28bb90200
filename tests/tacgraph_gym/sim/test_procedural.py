"""The procedural pegs: seeded, watertight, graspable, insertable, and two disjoint sets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from shapely.geometry import Polygon

from policies.evaluation.config import OBJECT_GROUPS, EvaluationConfig, object_label
from tacgraph_gym.sim import procedural
from tacgraph_gym.sim.environment import EnvironmentConfig
from tacgraph_gym.sim.fixture import MAX_FIXTURE_PARTS, build_fixture
from tacgraph_gym.sim.grasp_sampler import GripperConfig
from tacgraph_gym.sim.objects import OBJECT_NAMES, load_object, min_grasp_width_m
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.procedural import (
    PROFILE_KINDS,
    TEST_PEG_COUNT,
    TRAIN_PEG_COUNT,
    ProceduralPegConfig,
    convex_pieces,
    draw_peg,
    is_peg_name,
    parse_peg_name,
    peg_name,
    peg_names,
    peg_parts,
    peg_spec,
)
from tacgraph_gym.sim.world import TactileWorld, WorldConfig

TEST_PEGS = peg_names("test")
# Every tenth training peg: all kinds, and a spread of tips and features.
TRAIN_SAMPLE = peg_names("train")[::10]


def _all_specs(split: str) -> list[procedural.PegSpec]:
    return [peg_spec(split, index) for index in range(procedural.PEG_COUNTS[split])]


def test_names_and_set_sizes():
    assert TRAIN_PEG_COUNT == len(peg_names("train")) == 200
    assert TEST_PEG_COUNT == len(TEST_PEGS) >= 20
    assert TEST_PEGS[7] == peg_name("test", 7) == "procedural-test-007"
    assert peg_names("train")[-1] == "procedural-train-199"
    for name in (*TEST_PEGS, *peg_names("train")):
        assert is_peg_name(name)
        assert peg_name(*parse_peg_name(name)) == name
    assert not set(OBJECT_NAMES) & set(TEST_PEGS)  # OBJECT_NAMES stays the six built-ins
    for bad in ("procedural-test-024", "procedural-train-200", "procedural-test-7", "cylinder"):
        assert not is_peg_name(bad)
        with pytest.raises(ValueError, match="procedural-test-023"):
            parse_peg_name(bad)
    with pytest.raises(ValueError, match="split"):
        peg_names("validation")
    with pytest.raises(ValueError, match="out of range"):
        peg_name("test", TEST_PEG_COUNT)


def test_the_same_name_builds_identical_vertices():
    first = procedural.build_peg("test", 7)
    again = procedural.build_peg("test", 7)
    assert len(first) == len(again)
    for part, twin in zip(first, again, strict=True):
        np.testing.assert_array_equal(part.vertices, twin.vertices)
        np.testing.assert_array_equal(part.faces, twin.faces)
    obj = load_object("procedural-test-007")
    assert obj is load_object("procedural-test-007")  # cached like the built-ins
    for part, loaded in zip(first, obj.convex_parts, strict=True):
        np.testing.assert_array_equal(part.vertices, loaded)
    # A different peg, and the same index in the other set, are different shapes.
    assert peg_spec("test", 8).profile_xy_m != peg_spec("test", 7).profile_xy_m
    assert peg_spec("train", 7).profile_xy_m != peg_spec("test", 7).profile_xy_m


def test_training_and_test_sets_are_disjoint():
    train, test = _all_specs("train"), _all_specs("test")
    unnamed = [dataclasses.replace(spec, name="") for spec in train]
    assert not {dataclasses.replace(spec, name="") for spec in test} & set(unnamed)
    # No near-duplicates either: a test peg differs from every training peg of its kind,
    # feature and tip by more than 0.1 mm in length or in a corner.
    for spec in test:
        for other in train:
            if (other.kind, other.feature, other.tip) != (spec.kind, spec.feature, spec.tip):
                continue
            same_corners = len(other.profile_xy_m) == len(spec.profile_xy_m) and np.allclose(
                other.profile_xy_m, spec.profile_xy_m, atol=1e-4
            )
            assert not (same_corners and abs(other.length_m - spec.length_m) < 1e-4)


def test_every_set_holds_every_kind_tip_and_feature():
    for split in procedural.SPLITS:
        specs = _all_specs(split)
        assert {spec.kind for spec in specs} == set(PROFILE_KINDS)
        assert {spec.tip for spec in specs} == set(procedural.TIP_STYLES)
        assert {spec.feature for spec in specs} == set(procedural.SIDE_FEATURES)


@pytest.mark.parametrize("name", TEST_PEGS + TRAIN_SAMPLE)
def test_peg_is_a_watertight_graspable_solid_with_its_tip_at_the_origin(name):
    obj = load_object(name)
    spec = peg_spec(*parse_peg_name(name))
    assert obj.name == name and obj.source == "procedural"
    assert obj.mesh.is_watertight and obj.mesh.is_volume
    assert obj.tip_z_m == pytest.approx(0.0, abs=1e-12)
    assert obj.mesh.extents[2] == pytest.approx(spec.length_m, abs=1e-8)  # manifold rounds
    # The grasp sits above the 25 mm that enters the hole, on every side of a slanted peg.
    bottom_z_m = obj.mesh.vertices[obj.mesh.vertices[:, 2] < spec.length_m - 1e-6, 2]
    assert spec.length_m - bottom_z_m.max() >= 0.060 - 1e-8
    # Fits the 70 mm opening with room to spare, and is no thinner than the wrench.
    assert 0.006 <= min_grasp_width_m(obj.mesh) <= GripperConfig().max_opening_m - 0.02
    centroid = obj.cross_section.centroid
    assert (centroid.x, centroid.y) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert obj.cross_section.area == pytest.approx(spec.profile().area, rel=1e-6)


@pytest.mark.parametrize("name", TEST_PEGS + TRAIN_SAMPLE)
def test_peg_parts_are_convex_and_make_up_the_mesh(name):
    obj = load_object(name)
    hulls = [trimesh.convex.convex_hull(part) for part in obj.convex_parts]
    for hull in hulls:
        assert obj.mesh.nearest.signed_distance(hull.vertices).min() > -1e-6
    union = hulls[0] if len(hulls) == 1 else trimesh.boolean.union(hulls, engine="manifold")
    assert union.volume == pytest.approx(obj.mesh.volume, rel=1e-6)


@pytest.mark.parametrize("name", TEST_PEGS + TRAIN_SAMPLE)
def test_peg_hole_fits_the_fixture(name):
    fixture = build_fixture(load_object(name), EnvironmentConfig())
    assert fixture.mesh.is_watertight
    assert len(fixture.convex_parts) < MAX_FIXTURE_PARTS


def test_convex_pieces_split_an_l_along_its_own_corners():
    corners = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.0], [1.0, 1.0], [1.0, 3.0], [0.0, 3.0]])
    pieces = convex_pieces(corners)
    assert len(pieces) == 2
    areas = [Polygon(corners[piece]).area for piece in pieces]
    assert sum(areas) == pytest.approx(Polygon(corners).area)
    for piece in pieces:
        ring = Polygon(corners[piece])
        assert ring.exterior.is_ccw and ring.convex_hull.area == pytest.approx(ring.area)
    assert len(set(pieces[0]) & set(pieces[1])) == 2  # they meet along one shared edge


def test_draw_peg_takes_its_randomness_from_the_generator():
    config = ProceduralPegConfig()
    first = draw_peg(np.random.default_rng(3), config, kind="star")
    assert first == draw_peg(np.random.default_rng(3), config, kind="star")
    assert first.kind == "star" and first.name == ""
    assert first != draw_peg(np.random.default_rng(4), config, kind="star")
    assert len(peg_parts(first)) >= 2  # a star is concave
    with pytest.raises(ValueError, match="kind"):
        draw_peg(np.random.default_rng(0), config, kind="hexagon")


def test_load_object_names_an_unknown_peg():
    with pytest.raises(ValueError, match=r"procedural-test-099.*procedural-test-023"):
        load_object("procedural-test-099")
    with pytest.raises(ValueError, match="procedural-train-NNN"):
        load_object("peg-train-001")


def test_evaluation_config_expands_the_procedural_groups():
    config = EvaluationConfig(objects=("procedural-test",))
    assert config.objects == TEST_PEGS
    assert OBJECT_GROUPS["procedural-train"] == peg_names("train")
    assert EvaluationConfig(objects=("procedural-train-003", "cylinder")).objects == (
        "procedural-train-003",
        "cylinder",
    )
    assert object_label("procedural-test-007") == "procedural-test-007"
    with pytest.raises(ValueError, match="procedural-test-NNN"):
        EvaluationConfig(objects=("procedural-test-099",))


def _touches(world: TactileWorld, seed: int) -> None:
    rest = world.reset(seed=seed)
    assert not rest.in_contact
    for pad in (rest.left, rest.right):
        assert len(pad.points_gripper) > 100
    frame = world.poke(PAPER_POKES[0])
    assert frame.in_contact
    force_n = np.linalg.norm(frame.truth.grasp_wrench[:3])
    assert force_n == pytest.approx(PAPER_POKES[0].force_threshold_n, rel=0.1)
    assert np.all(np.isfinite(frame.truth.world_T_object))
    assert world.max_penetration_m < 1e-3


def test_a_procedural_peg_is_grasped_and_poked():
    with TactileWorld(WorldConfig(object="procedural-test-007")) as world:
        _touches(world, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", TEST_PEGS)
def test_every_test_peg_is_grasped_poked_and_inserted(name):
    with TactileWorld(WorldConfig(object=name)) as world:
        _touches(world, seed=0)
        rest = world.reset(seed=1)
        assert world.insert(rest.truth.gripper_T_object_rest).success
