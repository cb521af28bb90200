"""The TacGraph estimator on simulated episodes: accuracy, the paper's core claim, robustness,
and the particle schedule at work."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import trimesh

from estimation.geometry.metrics import add_m, surface_points, symmetry_group
from estimation.geometry.se3 import invert_pose, rotation_angle_rad
from estimation.interface import Observation, Scene
from estimation.tacgraph.config import TacGraphConfig
from estimation.tacgraph.estimator import TacGraph
from estimation.tacgraph.particles import ParticleConfig
from estimation.tacgraph.samples import penetration_samples
from estimation.tacgraph.schedule import RedoAction, StepCheck
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.runner import episode_rngs
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.oracle import OracleNoiseConfig, OracleTactileSource

#: Large enough that no particle is ever retired for its H.
NEVER_HOPELESS = 1e12


def _run(estimator, scene, frames, observations, **reset_kwargs):
    points = surface_points(scene.object_mesh)
    symmetries = symmetry_group(scene.object_mesh)
    rng = np.random.default_rng(0)
    estimates = [estimator.reset(scene, observations[0], rng, **reset_kwargs)]
    estimates += [estimator.update(observation) for observation in observations[1:]]
    adds = [
        add_m(points, e.world_T_object, f.truth.world_T_object, symmetries)
        for e, f in zip(estimates, frames, strict=True)
    ]
    return estimates, adds


def test_noise_free_inputs_with_the_true_rest_pose_among_particles_give_the_truth(wrench_exact):
    scene, frames, observations = wrench_exact
    truth = frames[0].truth.gripper_T_object_rest
    # Noise-free wrench: h4's sigmas a half of the defaults' (which allow for the learned
    # models' noise), as one would set them for an exact sensor.
    estimator = TacGraph(TacGraphConfig(particles=4, force_sigma_n=0.3, torque_sigma_nm=0.006))
    estimates, adds = _run(estimator, scene, frames, observations, initial_rest_poses=[truth])
    assert adds[-1] < 0.1e-3, [a * 1e3 for a in adds]
    final = estimates[-1]
    assert final.trusted
    np.testing.assert_allclose(sum(p.weight for p in final.particles), 1.0, atol=1e-9)
    costs = [p.cost for p in final.particles]
    assert costs == sorted(costs)
    covariance = final.rest_covariance
    assert covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(covariance) > 0)
    contact_error = np.linalg.norm(final.contact_point_world - frames[-1].truth.contact_point_world)
    force_error = np.linalg.norm(final.contact_force_world - frames[-1].truth.contact_force_world)
    assert contact_error < 1e-3 and force_error < 0.05


@pytest.mark.parametrize("name, seed", [("rectangle", 0), ("wrench", 1), ("quarter_cylinder", 2)])
def test_contact_resolves_what_local_geometry_cannot(paper_episode, name, seed):
    """The paper's core claim, tactile-only: after the pokes the error is far below t = 0."""
    scene, frames, observations = paper_episode(name, seed, OracleNoiseConfig())
    estimates, adds = _run(TacGraph(), scene, frames, observations)
    assert adds[0] > 3e-3  # the touch alone leaves the pose along the fingers open
    assert adds[-1] < 0.25 * adds[0] and adds[-1] < 3e-3, [a * 1e3 for a in adds]
    assert all(np.all(np.isfinite(e.world_T_object)) for e in estimates)


def test_oversampled_particles_are_culled_to_the_k_lowest_costs_at_the_first_contact(
    paper_episode,
):
    """K = 4 from K₀ = 12 against K = 12 of the same draw, never culled: after the first
    contact the first keeps the 4 lowest H of the second's 12, and then stays at 4. (Without
    step control, where the redo limit that starts at the cull would tell them apart.)"""
    scene, frames, observations = paper_episode("rectangle", 3, OracleNoiseConfig())
    common = dict(tie_ratio=1.0, step_control=False)
    culled = TacGraph(TacGraphConfig(particles=4, oversample=3, max_oversample=6, **common))
    kept = TacGraph(TacGraphConfig(particles=12, oversample=1, max_oversample=2, **common))
    firsts = [e.reset(scene, observations[0], np.random.default_rng(0)) for e in (culled, kept)]
    assert [p.cost for p in firsts[0].particles] == [p.cost for p in firsts[1].particles]
    assert len(firsts[0].particles) == 12
    assert observations[1].in_contact
    after_cull, all_twelve = culled.update(observations[1]), kept.update(observations[1])
    assert len(all_twelve.particles) == 12
    assert [p.cost for p in after_cull.particles] == [p.cost for p in all_twelve.particles][:4]
    assert all(len(culled.update(observation).particles) == 4 for observation in observations[2:])


def _evaluation_episode_final_adds(name: str, seed: int, configs: list) -> list[float]:
    """Final ADDs, m, of the evaluation's episode ``seed`` (oracle inputs, the paper's pokes)
    with each of ``configs``, all from the same estimator random state (keyed by the scripted
    policy, as evaluations keyed it when these episodes were picked)."""
    config = EvaluationConfig(objects=(name,))
    sensor_rng, estimator_rng = episode_rngs(
        seed, name, "tacgraph", "tactile", "oracle", "scripted"
    )
    with TactileWorld(config.world_config(name, "tactile")) as world:
        frames = [world.reset(seed=seed)] + [world.poke(poke) for poke in PAPER_POKES]
        scene = Scene(world.object.mesh, world.environment.mesh)
    source = OracleTactileSource(config.oracle_noise)
    observations = [source.observe(frame, sensor_rng) for frame in frames]
    state = estimator_rng.bit_generator.state
    points, symmetries = surface_points(scene.object_mesh), symmetry_group(scene.object_mesh)
    truth = frames[0].truth.gripper_T_object_rest
    finals = []
    for tacgraph_config in configs:
        estimator_rng.bit_generator.state = state
        estimator = TacGraph(tacgraph_config)
        estimator.reset(scene, observations[0], estimator_rng)
        for observation in observations[1:]:
            estimate = estimator.update(observation)
        finals.append(add_m(points, estimate.gripper_T_object_rest, truth, symmetries))
    return finals


def test_oversampling_finds_the_basin_that_the_paper_s_k_particles_miss():
    """The slanted rectangle's evaluation episode 15 (oracle inputs): the paper's K = 16 from
    the coarse grid all start in wrong basins and the estimate ends in the half-turned twin,
    over 20 mm off; 48 from the finer grid, culled to 16 at the first contact, end near the
    truth."""
    paper = TacGraphConfig(oversample=1, tie_ratio=1.0, particle=ParticleConfig())
    finals = _evaluation_episode_final_adds("slanted_rectangle", 15, [paper, TacGraphConfig()])
    assert finals[0] > 20e-3 and finals[1] < 4e-3, [1e3 * add for add in finals]


def test_candidates_that_tie_at_t0_are_all_kept_until_the_first_contact():
    """The slanted rectangle's evaluation episode 0: the flat face covers the pad, 84 of 96
    candidates fit the cloud within 2x of the best, and 48 chosen by cost leave out the one
    2.6 mm from the truth (final ADD over 4 mm); keeping every tied one, it ends under 2.5."""
    cut = TacGraphConfig(tie_ratio=1.0)
    finals = _evaluation_episode_final_adds("slanted_rectangle", 0, [cut, TacGraphConfig()])
    assert finals[0] > 4e-3 and finals[1] < 2.5e-3, [1e3 * add for add in finals]


def test_tied_particles_are_kept_up_to_the_limit_and_culled_to_k(paper_episode):
    scene, _, observations = paper_episode("slanted_rectangle", 0, OracleNoiseConfig())
    counts = {}
    for tie_ratio, most in ((1.0, 6), (2.0, 6), (2.0, 4)):
        estimator = TacGraph(
            TacGraphConfig(particles=4, oversample=2, tie_ratio=tie_ratio, max_oversample=most)
        )
        estimate = estimator.reset(scene, observations[0], np.random.default_rng(0))
        counts[(tie_ratio, most)] = len(estimate.particles)
        assert len(estimator.update(observations[1]).particles) == 4
    assert counts == {(1.0, 6): 8, (2.0, 6): 24, (2.0, 4): 16}, counts


def test_particles_that_converge_onto_a_better_one_are_retired():
    """Nine pokes of the rectangle: without the rule, particles end on top of each other;
    with it, no two particles still updated are closer than ``duplicate_m``, and the
    estimate is the same."""
    with TactileWorld(WorldConfig(object="rectangle")) as world:
        rng = np.random.default_rng(1)
        source = OracleTactileSource()
        frames = [world.reset(seed=1)] + [world.poke(poke) for poke in PAPER_POKES * 3]
        observations = [source.observe(frame, rng) for frame in frames]
        scene = Scene(world.object.mesh, world.environment.mesh)

    def closest_pair_m(estimator):
        rest = [p.rest_T for p in estimator._particles if p.alive]
        return min(
            np.linalg.norm(a[:3, 3] - b[:3, 3]) + 0.02 * rotation_angle_rad(invert_pose(a) @ b)
            for i, a in enumerate(rest)
            for b in rest[i + 1 :]
        )

    limit_m = TacGraphConfig().duplicate_m
    finals = []
    for duplicate_m in (0.0, limit_m):
        estimator = TacGraph(TacGraphConfig(duplicate_m=duplicate_m))
        estimates, _ = _run(estimator, scene, frames, observations)
        finals.append(estimates[-1].gripper_T_object_rest)
        alive = sum(p.alive for p in estimator._particles)
        if duplicate_m == 0.0:
            assert closest_pair_m(estimator) < limit_m
        else:
            assert alive == 1 or closest_pair_m(estimator) >= limit_m
    np.testing.assert_allclose(finals[0][:3, 3], finals[1][:3, 3], atol=2e-4)


def test_hopeless_particles_are_retired_and_stay_out_of_the_estimate(wrench_exact):
    scene, frames, observations = wrench_exact
    keep_all, _ = _run(
        TacGraph(TacGraphConfig(particles=6, retire_cost_margin=NEVER_HOPELESS, duplicate_m=0.0)),
        scene,
        frames,
        observations,
    )
    assert all(np.isfinite(p.cost) for p in keep_all[-1].particles)
    # A margin of 0 retires every particle but the best at each update: later updates then
    # refine that one alone, and the retired ones are listed with infinite cost, weight 0.
    only_best, _ = _run(
        TacGraph(TacGraphConfig(particles=6, retire_cost_margin=0.0)), scene, frames, observations
    )
    final = only_best[-1]
    assert final.trusted and np.isfinite(final.particles[0].cost)
    assert all(not np.isfinite(p.cost) and p.weight == 0.0 for p in final.particles[1:])
    assert final.particles[0].weight == 1.0


def test_update_before_reset_is_refused(wrench_exact):
    _, _, observations = wrench_exact
    with pytest.raises(RuntimeError, match="reset"):
        TacGraph().update(observations[1])
    with pytest.raises(RuntimeError, match="reset"):
        _ = TacGraph().estimate


def test_bad_observations_are_refused(wrench_exact):
    _, _, observations = wrench_exact
    good = observations[0]
    fields = dict(
        world_T_gripper=good.world_T_gripper,
        points_gripper=good.points_gripper,
        in_hand_T=good.in_hand_T,
        grasp_wrench=good.grasp_wrench,
        in_contact=False,
        gripper_gap_m=good.gripper_gap_m,
    )
    for name, value, message in [
        ("points_gripper", np.full((5, 3), np.nan), "NaN or inf"),
        ("points_gripper", np.zeros((5, 2)), "shape"),
        ("grasp_wrench", np.zeros(5), "shape"),
        ("world_T_gripper", np.diag([1.0, 1.0, 2.0, 1.0]), "rigid"),
        ("gripper_gap_m", 0.0, "positive"),
    ]:
        with pytest.raises(ValueError, match=message):
            Observation(**{**fields, name: value})


def test_empty_cloud_and_open_mesh_are_refused(wrench_exact):
    scene, _, observations = wrench_exact
    good = observations[0]
    empty = Observation(
        good.world_T_gripper,
        np.zeros((0, 3)),
        good.in_hand_T,
        good.grasp_wrench,
        False,
        good.gripper_gap_m,
    )
    with pytest.raises(ValueError, match="no points"):
        TacGraph().reset(scene, empty, np.random.default_rng(0))
    open_mesh = trimesh.creation.box((0.02, 0.02, 0.05))
    open_mesh.update_faces(np.arange(len(open_mesh.faces) - 1))
    with pytest.raises(ValueError, match="watertight"):
        Scene(open_mesh, scene.environment_mesh)


def test_degenerate_inputs_never_give_nan(wrench_exact):
    """Three identical points and a wild wrench: the estimate stays finite and says so."""
    scene, frames, observations = wrench_exact
    base = observations[0]
    degenerate = Observation(
        base.world_T_gripper,
        np.repeat(base.points_gripper[:1], 3, axis=0),
        base.in_hand_T,
        base.grasp_wrench,
        False,
        base.gripper_gap_m,
    )
    estimator = TacGraph(TacGraphConfig(particles=4))
    estimate = estimator.reset(scene, degenerate, np.random.default_rng(0))
    assert np.all(np.isfinite(estimate.gripper_T_object_rest))
    poke = observations[1]
    wild = Observation(
        poke.world_T_gripper,
        poke.points_gripper,
        poke.in_hand_T,
        poke.grasp_wrench * 1e4,
        True,
        poke.gripper_gap_m,
    )
    estimate = estimator.update(wild)
    assert np.all(np.isfinite(estimate.world_T_object))
    assert isinstance(estimate.trusted, bool)
    for particle in estimate.particles:
        assert np.isfinite(particle.weight)


@pytest.mark.parametrize("seed", [10, 11])
def test_step_control_keeps_a_particle_started_at_the_truth_near_it(paper_episode, seed):
    """Slanted rectangle, default oracle noise, one particle started at the true rest pose:
    Gauss-Newton alone overshoots on some contact steps and ends more than 2 mm off with a
    higher H; redoing those steps by Levenberg-Marquardt ends within 1.5 mm, at a lower H."""
    scene, frames, observations = paper_episode("slanted_rectangle", seed, OracleNoiseConfig())
    truth = frames[0].truth.gripper_T_object_rest
    base = TacGraphConfig(particles=1)
    base = dataclasses.replace(base, particle=dataclasses.replace(base.particle, icp_iterations=0))
    finals, costs = [], []
    for step_control in (False, True):
        estimator = TacGraph(dataclasses.replace(base, step_control=step_control))
        estimates, adds = _run(estimator, scene, frames, observations, initial_rest_poses=[truth])
        finals.append(adds[-1])
        costs.append(estimates[-1].particles[0].cost)
    assert finals[0] > 2e-3 and finals[1] < 1.5e-3
    assert costs[1] < costs[0]


def _redone(estimator) -> int:
    """How many particles the last update redid by LM."""
    return sum(r.action in (RedoAction.REDO, RedoAction.CONTEND) for r in estimator.last_redos)


def test_step_control_redoes_only_the_particles_that_can_still_compete(paper_episode):
    """A redo is skipped only for a particle whose H before the step was more than the
    margin above the best H after it; every particle within the margin is redone; and on
    the rectangle (16 particles, default noise) some are skipped, so the bound does work."""
    scene, _, observations = paper_episode("rectangle", 0, OracleNoiseConfig())
    margin = 5.0
    estimator = TacGraph(
        TacGraphConfig(redo_cost_margin=margin, redo_max_particles=1000, tie_ratio=1.0)
    )
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    skipped = total_redone = 0
    for observation in observations[1:]:
        estimator.update(observation)
        total_redone += _redone(estimator)
        best = min(p.cost for p in estimator._particles if np.isfinite(p.cost))
        for record in estimator.last_redos:
            assert record.action in (RedoAction.REDO, RedoAction.SKIP)
            if record.action is RedoAction.SKIP:
                skipped += 1
                assert record.previous_cost > best + margin
    assert skipped > 0 and total_redone > 0


@pytest.mark.parametrize("limit", [10.0, 1e9])
def test_a_step_that_raised_h_past_redo_rise_is_redone_from_its_result(paper_episode, limit):
    """Slanted rectangle, default noise: every particle whose Gauss-Newton step at a contact
    raised H by more than ``redo_rise`` is handed to LM, from that step's result (its H the
    result's), and LM never leaves it higher. With a limit no step reaches, only overshoots
    are redone: steps whose result is above staying put."""
    scene, _, observations = paper_episode("slanted_rectangle", 13, OracleNoiseConfig())
    estimator = TacGraph(
        TacGraphConfig(redo_rise=limit, redo_max_particles=1000, redo_cost_margin=1e9)
    )
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    rises = 0
    for observation in observations[1:]:
        before = [(p, p.cost) for p in estimator._particles if p.alive]
        estimator.update(observation)
        handed = {id(record.particle) for record in estimator.last_redos}
        for record in estimator.last_redos:
            assert record.action is RedoAction.REDO
            assert record.particle.cost <= record.step_cost
            assert (record.check is StepCheck.RISE) == (record.start_cost == record.step_cost)
            if record.check is StepCheck.RISE:
                assert record.step_cost > record.previous_cost + limit
                rises += 1
            else:
                assert record.check is StepCheck.OVERSHOOT
                assert record.start_cost < record.step_cost
        if observation.in_contact:  # a particle left alone kept its Gauss-Newton H
            for particle, cost in before:
                if id(particle) not in handed and np.isfinite(particle.cost):
                    assert particle.cost <= cost + limit
    assert (rises > 0) == (limit == 10.0)


@pytest.mark.parametrize("contenders", [0, 1])
def test_once_culled_only_the_lowest_cost_particles_are_redone(paper_episode, contenders):
    """After the first contact's culling, at most ``redo_max_particles`` redos a step (and
    ``contender_redos`` more); the first contact step itself redoes more."""
    scene, _, observations = paper_episode("rectangle", 3, OracleNoiseConfig())
    estimator = TacGraph(TacGraphConfig(redo_max_particles=1, contender_redos=contenders))
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    per_step = []
    for observation in observations[1:]:
        estimator.update(observation)
        per_step.append(_redone(estimator))
        if len(per_step) > 1:
            contended = [r for r in estimator.last_redos if r.action is RedoAction.CONTEND]
            assert len(contended) <= contenders
    assert per_step[0] > 1  # the first contact: every particle within the margin
    assert all(count <= 1 + contenders for count in per_step[1:])
    assert sum(per_step[1:]) >= 1  # and the guard did act on a later step


def test_the_first_contact_keeps_the_particles_tied_with_the_kth_and_the_next_keeps_k(
    paper_episode,
):
    """With ``cull_ties`` the first contact keeps more than K (at most ``max_oversample`` ×
    K: ``cull_count``) and the second contact K; without it, K from the first contact on."""
    scene, _, observations = paper_episode("rectangle", 57, OracleNoiseConfig())
    k = 8
    for ties in (True, False):
        config = TacGraphConfig(particles=k, cull_ties=ties)
        estimator = TacGraph(config)
        estimator.reset(scene, observations[0], np.random.default_rng(0))
        sizes = []
        for observation in observations[1:]:
            estimator.update(observation)
            sizes.append(len(estimator._particles))
        if ties:
            assert k < sizes[0] <= config.max_oversample * k and sizes[1:] == [k, k]
        else:
            assert sizes == [k] * 3


def test_old_steps_fold_into_one_gaussian_factor(wrench_exact):
    """The fixed-lag smoother's bound: however many steps, each particle's iSAM2 graph keeps at
    most ``marginalize_lag`` steps of nonlinear factors plus h1, and one folded Gaussian
    factor for all older steps (one per step made the update grow with T)."""
    scene, frames, observations = wrench_exact
    config = TacGraphConfig(particles=2, marginalize_lag=2, retire_cost_margin=NEVER_HOPELESS)
    estimator = TacGraph(config)
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    for observation in observations[1:] * 3:  # nine pokes' worth of contact steps
        estimator.update(observation)
    for particle in estimator._particles:
        graph = particle.isam.getFactorsUnsafe()
        factors = [graph.at(i) for i in range(graph.size()) if graph.exists(i)]
        folded = [f for f in factors if isinstance(f, gtsam.LinearContainerFactor)]
        custom = [f for f in factors if isinstance(f, gtsam.CustomFactor)]
        assert len(folded) == 1
        assert len(custom) <= 1 + 3 * config.marginalize_lag  # h1, then h2-h4 per kept step


@pytest.mark.parametrize("vertex_samples", [500, 0])
def test_h2_of_tacgraph_takes_the_mesh_vertices(wrench_exact, vertex_samples):
    scene, _, observations = wrench_exact
    estimator = TacGraph(TacGraphConfig(vertex_samples=vertex_samples))
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    expected, _ = penetration_samples(scene.object_mesh, 400, vertex_samples)
    np.testing.assert_array_equal(estimator._object_samples, expected)
    assert len(expected) == 400 + (len(scene.object_mesh.vertices) if vertex_samples else 0)
