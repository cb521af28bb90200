"""Policies: the free-travel prediction on hand-made scenes, info-gain's choice and score,
the random baseline's determinism and bounds."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from estimation.geometry.se3 import make_pose
from estimation.interface import Estimate, Particle, Scene
from policies.info_gain import InfoGainConfig, InfoGainPolicy, disagreement_m
from policies.scripted import POLICIES, RandomPolicy, ScriptedPolicy, make_policy
from tacgraph_gym.sim.environment import build_environment
from tacgraph_gym.sim.grasp_sampler import GraspSampler
from tacgraph_gym.sim.objects import load_object
from tacgraph_gym.sim.poke_catalogue import CANDIDATE_POKES, PAPER_POKES
from tacgraph_gym.sim.pokes import (
    DEFAULT_POKE_REGION_M,
    MAX_TILT_RAD,
    Poke,
    free_travel,
    free_travel_m,
)

DOWN = np.array([0.0, 0.0, -1.0])


def _box(extents, center, rotation=None) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=make_pose(rotation, center))


def _plate_and_step() -> trimesh.Trimesh:
    """The built-in layout by hand: plate top at z = 0, a 15 mm step on x in [0, 60] mm (two
    boxes side by side: rays need no union)."""
    plate = _box((0.3, 0.24, 0.01), (0.0, 0.0, -0.005))
    step = _box((0.06, 0.12, 0.015), (0.03, 0.0, 0.0075))
    return trimesh.util.concatenate([plate, step])


@pytest.fixture(scope="module")
def step_mesh():
    return _plate_and_step()


# ----------------------------------------------------------------------------- free travel
def test_a_box_above_a_plane_travels_exactly_the_gap():
    plane = _box((0.2, 0.2, 0.01), (0.0, 0.0, -0.005))
    cube = _box((0.02, 0.02, 0.02), (0.0, 0.0, 0.0))
    for gap_m in (0.0007, 0.013, 0.05):
        world_T_object = make_pose(translation_m=[0.01, -0.02, 0.01 + gap_m])
        travel, contact = free_travel_m(cube, world_T_object, plane, DOWN)
        assert travel == pytest.approx(gap_m, abs=1e-12)
        assert contact[2] == pytest.approx(0.0, abs=1e-12)  # on the plane, under the cube
        assert abs(contact[0] - 0.01) <= 0.01 + 1e-9 and abs(contact[1] + 0.02) <= 0.01 + 1e-9
    result = free_travel(cube, make_pose(translation_m=[0, 0, 0.03]), plane, DOWN)
    np.testing.assert_allclose(result.contact_normal_world[0], [0.0, 0.0, 1.0], atol=1e-12)
    # Moving away from the plane it never touches.
    travel, contact = free_travel_m(cube, make_pose(translation_m=[0, 0, 0.03]), plane, -DOWN)
    assert travel == np.inf and contact is None


def test_a_box_over_the_step_edge_lands_on_the_step(step_mesh):
    cube = _box((0.02, 0.02, 0.02), (0.0, 0.0, 0.0))
    # Straddling the wall: its +x half is over the step's top, 5 mm below it.
    travel, contact = free_travel_m(
        cube, make_pose(translation_m=[0.0, 0.0, 0.03]), step_mesh, DOWN
    )
    assert travel == pytest.approx(0.005, abs=1e-12)
    assert contact[0] >= 0.0 and contact[2] == pytest.approx(0.015, abs=1e-12)
    # Entirely in front of the wall it falls to the plate ...
    travel, _ = free_travel_m(cube, make_pose(translation_m=[-0.02, 0.0, 0.03]), step_mesh, DOWN)
    assert travel == pytest.approx(0.02, abs=1e-12)
    # ... and moving toward +x it meets the wall's face.
    result = free_travel(cube, make_pose(translation_m=[-0.05, 0.0, 0.012]), step_mesh, [1, 0, 0])
    assert result.travel_m[0] == pytest.approx(0.04, abs=1e-12)
    np.testing.assert_allclose(result.contact_normal_world[0], [-1.0, 0.0, 0.0], atol=1e-12)


def test_a_face_landing_on_the_step_edge_needs_edge_points(step_mesh):
    """A slab tilted 30 deg about y over the wall's top edge: its bottom face meets the edge
    first, between its vertices, so vertex rays alone overshoot to the plate."""
    rotation = trimesh.transformations.rotation_matrix(np.deg2rad(-30.0), [0, 1, 0])[:3, :3]
    extents = (0.04, 0.02, 0.004)
    slab = _box(extents, (0.0, 0.0, 0.0), rotation)
    world_T_object = make_pose(translation_m=[0.0, 0.0, 0.025])
    local = trimesh.creation.box(extents=extents).vertices
    bottom = local[local[:, 2] < 0] @ rotation.T + [0.0, 0.0, 0.025]
    # Exact: the bottom face's height over the edge (x = 0), and over the plate at its end.
    edge_gap_m = np.polyval(np.polyfit(bottom[:, 0], bottom[:, 2], 1), 0.0) - 0.015
    plate_gap_m = bottom[bottom[:, 0] < 0, 2].min()
    assert edge_gap_m < plate_gap_m  # the edge is touched first

    travel, _ = free_travel_m(slab, world_T_object, step_mesh, DOWN)
    assert travel == pytest.approx(plate_gap_m, abs=1e-12)
    edge = np.column_stack([np.zeros(61), np.linspace(-0.06, 0.06, 61), np.full(61, 0.015)])
    points = np.vstack([step_mesh.vertices, edge])
    result = free_travel(slab, world_T_object, step_mesh, DOWN, environment_points=points)
    assert result.travel_m[0] == pytest.approx(edge_gap_m, abs=1e-9)
    assert result.contact_point_world[0, 0] == pytest.approx(0.0, abs=1e-12)
    # The normal is the slab face's (reversed): tilted 30 deg from vertical toward -x.
    np.testing.assert_allclose(
        result.contact_normal_world[0], [-np.sin(np.pi / 6), 0.0, np.cos(np.pi / 6)], atol=1e-9
    )


def test_culling_changes_no_result(step_mesh):
    obj = load_object("wrench").mesh
    rng = np.random.default_rng(0)
    poses, directions = [], []
    for _ in range(60):
        poke = Poke.from_action(rng.uniform(-1, 1, 4))
        rotation = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
        target = [*poke.target_xy_m, 0.0]
        poses.append(poke.start_pose(target) @ make_pose(rotation, [0.0, 0.0, 0.04]))
        directions.append(poke.direction_world)
    kwargs = dict(tie_m=1e-3, environment_points=np.asarray(step_mesh.vertices))
    every = free_travel(obj, np.stack(poses), step_mesh, np.stack(directions), **kwargs)
    culled = free_travel(obj, np.stack(poses), step_mesh, np.stack(directions), cull=True, **kwargs)
    assert np.isfinite(every.travel_m).all()
    for name in ("travel_m", "contact_point_world", "contact_normal_world"):
        np.testing.assert_allclose(getattr(culled, name), getattr(every, name), atol=1e-12)


def test_box_travel_is_the_slab_test_ray_by_ray():
    """The culling's lower bound: each ray's travel to enter a box (0 inside, inf if it
    misses), against a scalar slab test, with rays parallel to a face among them."""
    from tacgraph_gym.sim.pokes import _box_travel_m

    rng = np.random.default_rng(4)
    bounds = np.array([[-0.01, -0.02, 0.0], [0.03, 0.02, 0.05]])
    origins = rng.uniform(-0.06, 0.09, (5, 40, 3))
    directions = rng.normal(size=(5, 3))
    directions[0] = [0.0, 0.0, -1.0]  # parallel to four faces
    directions[1] = [1.0, 0.0, 0.0]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    travel = _box_travel_m(origins, directions, bounds)
    low, high = bounds[0] - 1e-6, bounds[1] + 1e-6
    for p in range(5):
        for n in range(40):
            near, far = 0.0, np.inf
            for axis in range(3):
                o, d = origins[p, n, axis], directions[p, axis]
                if d == 0.0:
                    if not low[axis] <= o <= high[axis]:
                        near, far = 1.0, 0.0  # misses
                    continue
                a, b = sorted(((low[axis] - o) / d, (high[axis] - o) / d))
                near, far = max(near, a), min(far, b)
            want = near if far >= near else np.inf
            assert travel[p, n] == pytest.approx(want, abs=1e-15), (p, n)
    assert np.isfinite(travel).any() and np.isinf(travel).any()
    assert np.any(travel == 0.0)  # some start inside


# ----------------------------------------------------------------------------- info-gain
@pytest.fixture(scope="module")
def rectangle_scene():
    obj = load_object("rectangle")
    scene = Scene(obj.mesh, build_environment().mesh)
    rest = GraspSampler(obj).sample(np.random.default_rng(0)).gripper_T_object_rest
    return scene, rest


def _estimate(rests, weights=None) -> Estimate:
    weights = np.full(len(rests), 1 / len(rests)) if weights is None else weights
    particles = tuple(
        Particle(gripper_T_object_rest=rest, cost=0.0, weight=float(weight))
        for rest, weight in zip(rests, weights, strict=True)
    )
    return Estimate(rests[0], np.eye(4), None, None, None, particles=particles)


def _sticking_out(rest: np.ndarray, extra_m: float) -> np.ndarray:
    """The same rest pose with the object ``extra_m`` further out along the fingers."""
    return make_pose(translation_m=[0.0, 0.0, extra_m]) @ rest


def test_info_gain_pokes_where_the_particles_predict_different_travel(rectangle_scene):
    scene, rest = rectangle_scene
    policy = InfoGainPolicy()
    policy.reset(scene, np.random.default_rng(0))
    rests = np.stack([rest, _sticking_out(rest, 0.005)])
    poke = policy.next_poke(_estimate(rests), pokes_done=0)
    assert isinstance(poke, Poke) and poke in CANDIDATE_POKES
    travel = policy.predict(rests).travel_m[CANDIDATE_POKES.index(poke)]
    # Further out along the approach axis: it touches 5 mm sooner, wherever it is poked.
    assert travel[0] - travel[1] == pytest.approx(0.005, abs=1e-6)
    # Deterministic: a fresh policy picks the same poke; a poke is not made twice.
    again = InfoGainPolicy()
    again.reset(scene, np.random.default_rng(1))
    assert again.next_poke(_estimate(rests), pokes_done=0) == poke
    assert policy.next_poke(_estimate(rests), pokes_done=1) != poke


def test_info_gain_inserts_when_the_particles_agree(rectangle_scene):
    scene, rest = rectangle_scene
    policy = InfoGainPolicy()
    policy.reset(scene, np.random.default_rng(0))
    assert policy.next_poke(_estimate(np.stack([rest, rest, rest])), pokes_done=0) is None
    # A lone particle agrees with itself: no reason to stop, so it pokes (the paper's first).
    assert policy.next_poke(_estimate(rest[None]), pokes_done=0) == PAPER_POKES[0]
    # After max_pokes it inserts however much they disagree.
    disputed = _estimate(np.stack([rest, _sticking_out(rest, 0.005)]))
    assert policy.next_poke(disputed, pokes_done=3) is None
    lenient = InfoGainPolicy(InfoGainConfig(stop_disagreement_m=0.1))
    lenient.reset(scene, np.random.default_rng(0))
    assert lenient.next_poke(disputed, pokes_done=0) is None


def test_disagreement_is_zero_for_identical_particles_and_grows_with_separation(
    rectangle_scene,
):
    scene, rest = rectangle_scene
    policy = InfoGainPolicy()
    policy.reset(scene, np.random.default_rng(0))
    scores = [
        policy.disagreements(_estimate(np.stack([rest, _sticking_out(rest, shift_m)])))
        for shift_m in (0.0, 0.001, 0.002, 0.004)
    ]
    assert np.all(scores[0] < 1e-12)
    best = [score.max() for score in scores]
    assert best[0] < best[1] < best[2] < best[3]
    assert best[1] >= 0.0005  # two equal weights: the travel alone spreads by half the shift
    # Low-weight particles are left out; the score is a weighted spread.
    far = _sticking_out(rest, 0.004)
    tiny = policy.disagreements(_estimate(np.stack([rest, far]), weights=[1 - 1e-4, 1e-4]))
    assert np.all(tiny == 0.0)
    features = np.array([[[0.0], [2.0]]])
    assert disagreement_m(features, np.array([0.5, 0.5]))[0] == pytest.approx(1.0)
    assert disagreement_m(features, np.array([0.9, 0.1]))[0] == pytest.approx(0.6)


def test_info_gain_config_refuses_bad_values():
    for bad in (
        dict(candidates=()),
        dict(stop_disagreement_m=-1.0),
        dict(max_pokes=-1),
        dict(min_weight=1.0),
        dict(contact_tie_m=0.0),
    ):
        with pytest.raises(ValueError):
            InfoGainConfig(**bad)


# ----------------------------------------------------------------------------- baselines
def test_random_is_deterministic_for_a_seeded_rng_and_in_bounds():
    def pokes(seed: int) -> list[Poke]:
        policy = RandomPolicy()
        policy.reset(None, np.random.default_rng(seed))
        made = []
        while (poke := policy.next_poke(None, len(made))) is not None:
            made.append(poke)
        return made

    first = pokes(7)
    assert first == pokes(7) and first != pokes(8)
    assert len(first) == 3
    (x0, x1), (y0, y1) = DEFAULT_POKE_REGION_M
    for seed in range(20):
        for poke in pokes(seed):
            assert 0.0 <= poke.tilt_rad <= MAX_TILT_RAD
            assert -np.pi <= poke.azimuth_rad <= np.pi
            assert x0 <= poke.target_xy_m[0] <= x1 and y0 <= poke.target_xy_m[1] <= y1


def test_expected_success_ignores_what_the_insertion_tolerates(rectangle_scene):
    """1.5 mm further out along the fingers: info-gain pokes, expected-success inserts."""
    from policies.expected_success import ExpectedSuccessPolicy

    scene, rest = rectangle_scene
    rests = np.stack([rest, _sticking_out(rest, 0.0015)])
    info_gain, expected = InfoGainPolicy(), ExpectedSuccessPolicy()
    for policy in (info_gain, expected):
        policy.reset(scene, np.random.default_rng(0))
    assert info_gain.next_poke(_estimate(rests), pokes_done=0) is not None
    _, now = expected.scores(_estimate(rests))
    assert now == pytest.approx(1.0) and expected.next_poke(_estimate(rests), 0) is None


def test_expected_success_pokes_to_tell_a_sideways_error_apart(rectangle_scene):
    from policies.expected_success import ExpectedSuccessPolicy, tip_errors_m

    scene, rest = rectangle_scene
    sideways = make_pose(translation_m=[0.003, 0.0, 0.0]) @ rest
    rests = np.stack([rest, sideways])
    policy = ExpectedSuccessPolicy()
    policy.reset(scene, np.random.default_rng(0))
    expected, now = policy.scores(_estimate(rests))
    assert now == pytest.approx(0.5)  # the estimate is right for one of the two
    assert expected.shape == (7,) and expected.max() > now  # some poke tells them apart
    poke = policy.next_poke(_estimate(rests), pokes_done=0)
    assert poke == policy.config.candidates[int(np.argmax(expected))]
    assert policy.next_poke(_estimate(rests), pokes_done=1) != poke  # never twice
    assert policy.next_poke(_estimate(rests), pokes_done=3) is None  # max_pokes
    # The error is where the true tip lands when the estimate is lined up with the hole: in
    # the estimate's object frame (z the insertion axis).
    tips = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    estimate = make_pose(translation_m=[0.0, 0.0, 0.05])
    truths = np.stack([estimate, estimate @ make_pose(translation_m=[0.002, 0.0, 0.001])])
    lateral, vertical = tip_errors_m(tips, [np.eye(4)], estimate[None], truths)
    assert lateral[0] == pytest.approx([0.0, 0.002]) and vertical[0] == pytest.approx([0, 0.001])
    half_turn = make_pose(rotation=np.diag([-1.0, -1.0, 1.0]))  # a symmetry about z
    turned = np.stack([estimate @ half_turn])
    assert tip_errors_m(tips, [np.eye(4)], estimate[None], turned)[0][0, 0] > 0.019
    assert tip_errors_m(tips, [np.eye(4), half_turn], estimate[None], turned)[0][0, 0] < 1e-12


def test_every_policy_is_registered_and_scripted_is_the_paper():
    assert set(POLICIES) == {"scripted", "random", "info-gain", "expected-success"}
    for name in POLICIES:
        assert make_policy(name).name == name  # each spec imports and builds
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("greedy")
    policy = ScriptedPolicy()
    policy.reset(None, np.random.default_rng(0))
    assert [policy.next_poke(None, n) for n in range(4)] == [*PAPER_POKES, None]


def test_the_shipped_checkpoint_still_loads_and_acts_on_the_keys_it_knows():
    """It was saved before ``pokes_left`` joined the observation: it acts on its own keys."""
    from estimation.registry import make_estimator
    from tacgraph_gym.envs.episode import EpisodeRunner
    from tacgraph_gym.sim.world import TactileWorld, WorldConfig
    from tacgraph_gym.tactile.source import make_tactile_source

    policy = make_policy("ppo:policies/checkpoints/ppo_wrench.zip")
    with TactileWorld(WorldConfig(object="wrench")) as world:
        runner = EpisodeRunner(world, make_tactile_source("oracle"), make_estimator("tacgraph"))
        step = runner.reset(0, np.random.default_rng(0), np.random.default_rng(1))
        policy.reset(runner.scene, np.random.default_rng(2), budget=1)
        policy.observe(step.observation)
        poke = policy.next_poke(step.estimate, 0)
        assert poke is None or poke.tilt_rad >= 0.0
        assert policy.next_poke(step.estimate, 1) is None  # the budget is spent


def test_the_shipped_active_touch_policy_pokes_its_budget_without_repeats():
    """The learned active-touch checkpoint loads, acts in numpy and spends its budget."""
    from estimation.registry import make_estimator
    from tacgraph_gym.envs.episode import EpisodeRunner
    from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES
    from tacgraph_gym.sim.world import TactileWorld, WorldConfig
    from tacgraph_gym.tactile.source import make_tactile_source

    policy = make_policy("ppo:policies/checkpoints/active_touch.zip")
    assert policy.actor is not None  # the linear model runs without torch's predict
    with TactileWorld(WorldConfig(object="wrench")) as world:
        runner = EpisodeRunner(world, make_tactile_source("oracle"), make_estimator("tacgraph"))
        step = runner.reset(0, np.random.default_rng(0), np.random.default_rng(1))
        policy.reset(runner.scene, np.random.default_rng(2), budget=3)
        policy.observe(step.observation)
        candidates = [named.poke for named in CANONICAL_POKES]
        chosen = [policy.next_poke(step.estimate, done) for done in range(3)]
        assert all(poke in candidates for poke in chosen)
        assert len({candidates.index(poke) for poke in chosen}) == 3  # never the same twice
        assert policy.next_poke(step.estimate, 3) is None  # the budget is spent
