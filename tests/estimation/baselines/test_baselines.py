"""The paper's baselines: ICP, the contact particle filter, SCOPE and CHSEL, each on its own
mechanics, on real simulated observations where the mechanics need them."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import trimesh

from estimation.baselines.contact_particle_filter import (
    ContactParticleFilter,
    ContactParticleFilterConfig,
    fit_cone_wrench,
    low_variance_resample,
    object_surface,
)
from estimation.baselines.icp import Icp, IcpConfig
from estimation.baselines.scope import SCOPE_V2, Scope, ScopeConfig, ScopeV1, ScopeV2
from estimation.geometry.metrics import add_m, surface_points, symmetry_group
from estimation.geometry.sdf import SdfConfig, signed_distance_field
from estimation.geometry.se3 import pose_from_rotvec, transform_points
from estimation.interface import Observation, Scene
from estimation.registry import make_estimator
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.oracle import OracleNoiseConfig, OracleTactileSource

# The mechanics tests run on light, fixed input noise (every sigma spelled out, so that the
# oracle's defaults, which follow the tactile models, do not move them): what they check is
# how each baseline works, not how it copes.
LIGHT_NOISE = OracleNoiseConfig(
    points_sigma_m=1e-4,
    max_points_per_pad=800,
    displacement_sigma_m=1e-4,
    displacement_sigma_rad=0.0035,
    force_sigma_n=0.1,
    torque_sigma_nm=0.002,
    contact_threshold_n=0.5,
)


def _episode(name: str, seed: int):
    """Frames and default-noise oracle observations of one paper-protocol episode."""
    with TactileWorld(WorldConfig(object=name)) as world:
        rng = np.random.default_rng(seed)
        source = OracleTactileSource(LIGHT_NOISE)
        frames = [world.reset(seed=seed)] + [world.poke(poke) for poke in PAPER_POKES]
        observations = [source.observe(frame, rng) for frame in frames]
        scene = Scene(world.object.mesh, world.environment.mesh)
    return scene, frames, observations


def _run(estimator, scene, observations, seed: int = 0):
    rng = np.random.default_rng(seed)
    estimates = [estimator.reset(scene, observations[0], rng)]
    return estimates + [estimator.update(observation) for observation in observations[1:]]


def _adds(scene, frames, estimates):
    points = surface_points(scene.object_mesh)
    symmetries = symmetry_group(scene.object_mesh)
    return [
        add_m(points, e.world_T_object, f.truth.world_T_object, symmetries)
        for e, f in zip(estimates, frames, strict=True)
    ]


@pytest.fixture(scope="module")
def wrench():
    return _episode("wrench", seed=1)


# ----------------------------------------------------------------------------- ICP
def test_icp_recovers_a_known_transform(wrench):
    """A cloud all over the wrench, placed by a known rest pose: ICP finds that pose."""
    scene, frames, observations = wrench
    truth = frames[0].truth.gripper_T_object_rest
    cloud = transform_points(truth, surface_points(scene.object_mesh, 600, seed=3))
    base = observations[0]
    observation = Observation(
        base.world_T_gripper, cloud, base.in_hand_T, np.zeros(6), False, base.gripper_gap_m
    )
    estimate = Icp().reset(scene, observation, np.random.default_rng(0))
    points = surface_points(scene.object_mesh)
    # The wrench maps onto itself under a half turn: either pose fits the cloud exactly, and
    # which one ICP lands on is decided by rounding (it changed with a fresh install).
    symmetries = symmetry_group(scene.object_mesh)
    assert len(symmetries) > 1
    assert add_m(points, estimate.gripper_T_object_rest, truth, symmetries) < 0.3e-3
    assert estimate.trusted and estimate.contact_point_world is None
    weights = [particle.weight for particle in estimate.particles]
    assert np.isclose(sum(weights), 1.0) and weights[0] == max(weights)
    assert np.all(np.linalg.eigvalsh(estimate.rest_covariance) > 0)


def test_icp_keeps_its_rest_pose_and_labels_the_closest_object_point(wrench):
    scene, frames, observations = wrench
    estimates = _run(Icp(), scene, observations)
    object_sdf = signed_distance_field(scene.object_mesh, SdfConfig(voxel_m=5e-4))
    fit = object_sdf.value(
        transform_points(
            np.linalg.inv(estimates[0].gripper_T_object_rest), observations[0].points_gripper
        )
    )
    assert np.median(np.abs(fit)) < 0.5e-3  # geometric consistency with the t = 0 cloud
    for estimate, observation in zip(estimates[1:], observations[1:], strict=True):
        np.testing.assert_array_equal(
            estimate.gripper_T_object_rest, estimates[0].gripper_T_object_rest
        )
        assert observation.in_contact
        # On the object surface, and carrying the measured force in the world frame.
        object_p = transform_points(
            np.linalg.inv(estimate.world_T_object), estimate.contact_point_world[None]
        )
        assert abs(scene.object_mesh.nearest.signed_distance(object_p)[0]) < 1e-6
        force = observation.world_T_gripper[:3, :3] @ observation.grasp_wrench[:3]
        np.testing.assert_allclose(estimate.contact_force_world, force)


# ----------------------------------------------------------------------------- CPF
BOX = trimesh.creation.box((0.03, 0.02, 0.075))
GRIPPER_T_BOX = pose_from_rotvec([0.2, -0.1, 0.3], [0.002, -0.001, 0.04])


def _box_wrench(object_p, object_f):
    """The grasp wrench of a force on the box at a point, both in the box frame."""
    point = transform_points(GRIPPER_T_BOX, object_p[None])[0]
    force = GRIPPER_T_BOX[:3, :3] @ object_f
    return np.concatenate([force, np.cross(point, force)])


def test_cone_fit_is_exact_inside_the_cone_and_rejects_a_pull():
    config = ContactParticleFilterConfig()
    surface = object_surface(BOX, config)
    index = int(np.argmin(surface.object_p_points[:, 2]))  # a sample on the bottom face
    object_p = surface.object_p_points[index]
    push = np.array([0.4, -0.3, 4.0])  # into the box (+z on its bottom face), 12° off normal
    points = transform_points(GRIPPER_T_BOX, object_p[None])
    rays = surface.object_f_rays[index][None] @ GRIPPER_T_BOX[:3, :3].T
    chi2, force = fit_cone_wrench(points, rays, _box_wrench(object_p, push), 0.3, 0.006)
    assert chi2[0] < 1e-6
    np.testing.assert_allclose(force[0], GRIPPER_T_BOX[:3, :3] @ push, atol=1e-6)
    chi2, _ = fit_cone_wrench(points, rays, _box_wrench(object_p, -push), 0.3, 0.006)
    assert chi2[0] > 100.0  # a pull fits no force the contact can push with


def test_contact_particle_filter_localises_a_known_contact_on_a_box():
    config = ContactParticleFilterConfig(particles=100)
    contact_filter = ContactParticleFilter(object_surface(BOX, config), config)
    object_p = np.array([0.008, -0.004, -0.0375])  # on the bottom face
    push = np.array([0.5, -0.3, 4.0])
    wrench = _box_wrench(object_p, push)
    rng = np.random.default_rng(0)
    particles = contact_filter.initial(1, rng)
    for _ in range(15):
        moved, fit = contact_filter.step(particles, GRIPPER_T_BOX[None], wrench, rng)
        particles = contact_filter.resample(moved, fit, rng)
    best = int(np.argmax(fit.weights[0]))
    found = contact_filter.surface.object_p_points[moved[0, best]]
    assert np.linalg.norm(found - object_p) < 3e-3
    np.testing.assert_allclose(
        fit.gripper_f_contacts[0, best], GRIPPER_T_BOX[:3, :3] @ push, atol=0.3
    )
    # Most of the particle mass has gathered near the contact.
    spread = np.linalg.norm(contact_filter.surface.object_p_points[particles[0]] - object_p, axis=1)
    assert np.mean(spread < 8e-3) > 0.5


def test_low_variance_resampling_is_proportional_and_refuses_bad_weights():
    rng = np.random.default_rng(0)
    indices = low_variance_resample(np.array([0.0, 3.0, 1.0, 0.0]), rng)
    assert sorted(indices.tolist()) == [1, 1, 1, 2]
    for weights in (np.zeros(3), np.array([1.0, -1.0]), np.array([np.nan, 1.0])):
        with pytest.raises(ValueError):
            low_variance_resample(weights, rng)


# ----------------------------------------------------------------------------- SCOPE
def test_scope_runs_an_episode_and_resolves_a_wrong_start():
    """Seed 0 of the wrench starts 31 mm off (the t = 0 cloud leaves the pose along the
    fingers open); SCOPE's pokes bring it to about 6 mm. From a start already within a few
    millimetres its random-walk moves drift by as much (3.3 -> 7.7 mm on seed 1), so the
    improvement is asserted where there is something to resolve."""
    scene, frames, observations = _episode("wrench", seed=0)
    estimates = _run(ScopeV1(), scene, observations)
    adds = _adds(scene, frames, estimates)
    assert all(e.trusted and np.all(np.isfinite(e.world_T_object)) for e in estimates)
    assert adds[0] > 0.02 and adds[-1] < 0.5 * adds[0], [a * 1e3 for a in adds]
    assert len(estimates[0].particles) == 8
    for estimate in estimates[1:]:
        assert estimate.contact_point_world.shape == (3,)
        assert np.isclose(sum(p.weight for p in estimate.particles), 1.0)
        costs = [p.cost for p in estimate.particles]
        assert costs == sorted(costs)
    error = np.linalg.norm(estimates[-1].contact_force_world - frames[-1].truth.contact_force_world)
    assert error < 1.0  # the cone fit recovers the force the tactile wrench implies


def test_scope_and_icp_are_deterministic_by_seed(wrench):
    scene, _, observations = wrench
    for make in (ScopeV1, Icp):
        first = _run(make(), scene, observations[:2], seed=5)[-1]
        second = _run(make(), scene, observations[:2], seed=5)[-1]
        np.testing.assert_array_equal(first.world_T_object, second.world_T_object)
        np.testing.assert_array_equal(first.contact_point_world, second.contact_point_world)


def test_registry_builds_every_baseline_with_the_papers_settings():
    assert isinstance(make_estimator("icp"), Icp)
    v1, v2 = make_estimator("scope-v1"), make_estimator("scope-v2")
    assert isinstance(v1, ScopeV1) and isinstance(v2, ScopeV2)
    assert (v1.config.pose_particles, v1.config.contact.particles, v1.config.iterations) == (
        8,
        30,
        3,
    )
    assert v2.config == SCOPE_V2
    assert (v2.config.pose_particles, v2.config.contact.particles, v2.config.iterations) == (
        64,
        200,
        20,
    )
    assert (v1.name, v2.name) == ("scope-v1", "scope-v2")


def test_bad_configs_and_misuse_are_refused(wrench):
    for build, message in [
        (lambda: ScopeConfig(pose_particles=0), "pose_particles"),
        (lambda: ScopeConfig(temperature=-1.0), "temperature"),
        (lambda: ContactParticleFilterConfig(cone_rays=2), "cone_rays"),
        (lambda: ContactParticleFilterConfig(step_m=float("nan")), "step_m must be finite"),
        (lambda: IcpConfig(particles=0), "particles"),
        (lambda: Scope(config="v1"), "ScopeConfig"),
        (lambda: Icp(config=ScopeConfig()), "IcpConfig"),
    ]:
        with pytest.raises(ValueError, match=message):
            build()
    with pytest.raises(ValueError, match="shape"):
        fit_cone_wrench(np.zeros((2, 3)), np.zeros((2, 8, 3)), np.zeros(5), 0.3, 0.006)
    _, _, observations = wrench
    with pytest.raises(RuntimeError, match="reset"):
        ScopeV1().update(observations[1])
    contact_filter = ContactParticleFilter(object_surface(BOX))
    with pytest.raises(ValueError, match="pose hypotheses"):
        contact_filter.step(
            np.zeros((2, 30), int), GRIPPER_T_BOX[None], np.zeros(6), np.random.default_rng(0)
        )


# ----------------------------------------------------------------------------- CHSEL
def test_chsel_without_its_extra_names_the_extra(monkeypatch):
    from estimation.baselines.chsel import Chsel

    monkeypatch.setitem(sys.modules, "chsel", None)  # what a missing package looks like
    with pytest.raises(ImportError, match=r"pip install -e \"\.\[baselines\]\""):
        Chsel()


def test_chsel_registers_a_tiny_case_and_is_deterministic(wrench):
    pytest.importorskip("chsel", reason='the CHSEL baseline needs pip install -e ".[baselines]"')
    from estimation.baselines.chsel import Chsel, ChselConfig

    scene, frames, observations = wrench
    config = ChselConfig(particles=4, qd_iterations=5, max_points=100, free_points=100)
    global_state = np.random.get_state()[1].copy()  # noqa: NPY002 (CHSEL must not touch it)
    runs = [_run(Chsel(config), scene, observations[:2], seed=3) for _ in range(2)]
    np.testing.assert_array_equal(np.random.get_state()[1], global_state)  # noqa: NPY002
    first, second = runs
    np.testing.assert_array_equal(first[-1].world_T_object, second[-1].world_T_object)
    estimate = first[-1]
    assert estimate.trusted and np.all(np.isfinite(estimate.world_T_object))
    assert estimate.contact_point_world.shape == (3,)
    # Still consistent with the t = 0 cloud: CHSEL registered it, it did not wander off.
    object_sdf = signed_distance_field(scene.object_mesh, SdfConfig(voxel_m=5e-4))
    object_p = transform_points(
        np.linalg.inv(estimate.gripper_T_object_rest), observations[0].points_gripper
    )
    assert np.median(np.abs(object_sdf.value(object_p))) < 1.5e-3
    assert _adds(scene, frames[:2], first)[-1] < 0.05


def test_bench_rows_of_a_baseline_use_its_own_particles():
    from policies.bench import bench_estimator

    rows = bench_estimator("icp", object_name="rectangle", steps=(3,), episodes=1)
    assert [(row["estimator"], row["steps"]) for row in rows] == [("icp", 3)]
    row = rows[0]
    assert 1 <= row["particles"] <= IcpConfig().particles  # the distinct ones it kept
    assert 0 < row["update_ms_median"] <= row["update_ms_p95"] and row["init_ms_median"] > 0
