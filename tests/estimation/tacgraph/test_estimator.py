"""The TacGraph estimator on simulated episodes: accuracy, the paper's core claim, robustness."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import trimesh

from estimation.geometry.metrics import add_m, surface_points, symmetry_group
from estimation.geometry.se3 import invert_pose, rotation_angle_rad
from estimation.interface import Observation, Scene
from estimation.registry import make_estimator
from estimation.tacgraph import estimator as tacgraph
from estimation.tacgraph.estimator import TacGraph, TacGraphConfig
from estimation.tacgraph.particles import ParticleConfig
from policies.evaluation.runner import EvaluationConfig, episode_rngs
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.source import OracleNoiseConfig, OracleTactileSource

EXACT = OracleNoiseConfig(
    points_sigma_m=0.0,
    max_points_per_pad=400,
    displacement_sigma_m=0.0,
    displacement_sigma_rad=0.0,
    force_sigma_n=0.0,
    torque_sigma_nm=0.0,
)


def _episode(name: str, seed: int, noise: OracleNoiseConfig, vision: bool = False):
    """Frames and observations of one paper-protocol episode."""
    with TactileWorld(WorldConfig(object=name, vision=vision)) as world:
        rng = np.random.default_rng(seed)
        source = OracleTactileSource(noise)
        frames = [world.reset(seed=seed)] + [world.poke(poke) for poke in PAPER_POKES]
        observations = [source.observe(frame, rng) for frame in frames]
        scene = Scene(world.object.mesh, world.environment.mesh)
    return scene, frames, observations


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


@pytest.fixture(scope="module")
def wrench_exact():
    return _episode("wrench", seed=4, noise=EXACT)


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
def test_contact_resolves_what_local_geometry_cannot(name, seed):
    """The paper's core claim, tactile-only: after the pokes the error is far below t = 0."""
    scene, frames, observations = _episode(name, seed, OracleNoiseConfig())
    estimates, adds = _run(TacGraph(), scene, frames, observations)
    assert adds[0] > 3e-3  # the touch alone leaves the pose along the fingers open
    assert adds[-1] < 0.25 * adds[0] and adds[-1] < 3e-3, [a * 1e3 for a in adds]
    assert all(np.all(np.isfinite(e.world_T_object)) for e in estimates)


def test_oversampled_particles_are_culled_to_the_k_lowest_costs_at_the_first_contact(
    monkeypatch,
):
    scene, frames, observations = _episode("rectangle", 3, OracleNoiseConfig())
    estimator = TacGraph(TacGraphConfig(particles=4, oversample=3, tie_ratio=None))
    first = estimator.reset(scene, observations[0], np.random.default_rng(0))
    assert len(first.particles) == 12
    before = []
    original = TacGraph._keep_best

    def record(self, count):
        before.append(sorted(p.cost if p.alive else np.inf for p in self._particles))
        original(self, count)

    monkeypatch.setattr(TacGraph, "_keep_best", record)
    estimates = [estimator.update(observation) for observation in observations[1:]]
    assert observations[1].in_contact and len(before) == 1  # once, at the first contact
    assert len(before[0]) == 12
    assert [p.cost for p in estimates[0].particles] == before[0][:4]
    assert all(len(estimate.particles) == 4 for estimate in estimates)


def _evaluation_episode_final_adds(name: str, seed: int, configs: list) -> list[float]:
    """Final ADDs, m, of the evaluation's episode ``seed`` (oracle inputs, the paper's pokes)
    with each of ``configs``, all from the same estimator random state."""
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
    paper = TacGraphConfig(oversample=1, tie_ratio=None, particle=ParticleConfig())
    finals = _evaluation_episode_final_adds("slanted_rectangle", 15, [paper, TacGraphConfig()])
    assert finals[0] > 20e-3 and finals[1] < 4e-3, [1e3 * add for add in finals]


def test_candidates_that_tie_at_t0_are_all_kept_until_the_first_contact():
    """The slanted rectangle's evaluation episode 0: the flat face covers the pad, 84 of 96
    candidates fit the cloud within 2x of the best, and 48 chosen by cost leave out the one
    2.6 mm from the truth (final ADD over 4 mm); keeping every tied one, it ends under 2.5."""
    cut = TacGraphConfig(tie_ratio=None)
    finals = _evaluation_episode_final_adds("slanted_rectangle", 0, [cut, TacGraphConfig()])
    assert finals[0] > 4e-3 and finals[1] < 2.5e-3, [1e3 * add for add in finals]


def test_tied_particles_are_kept_up_to_the_limit_and_culled_to_k():
    scene, _, observations = _episode("slanted_rectangle", 0, OracleNoiseConfig())
    counts = {}
    for tie_ratio, most in ((None, 6), (2.0, 6), (2.0, 4)):
        estimator = TacGraph(
            TacGraphConfig(particles=4, oversample=2, tie_ratio=tie_ratio, max_oversample=most)
        )
        estimate = estimator.reset(scene, observations[0], np.random.default_rng(0))
        costs = [p.cost for p in estimate.particles]
        counts[(tie_ratio, most)] = len(costs)
        assert len(estimator.update(observations[1]).particles) == 4
    assert counts == {(None, 6): 8, (2.0, 6): 24, (2.0, 4): 16}, counts


@pytest.mark.parametrize(
    "changes, match",
    [({"tie_ratio": 0.5}, "tie_ratio"), ({"max_oversample": 2}, "max_oversample")],
)
def test_bad_tie_settings_are_refused(changes, match):
    with pytest.raises(ValueError, match=match):
        TacGraphConfig(**changes)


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
    for duplicate_m in (None, limit_m):
        estimator = TacGraph(TacGraphConfig(duplicate_m=duplicate_m))
        estimates, _ = _run(estimator, scene, frames, observations)
        finals.append(estimates[-1].gripper_T_object_rest)
        alive = sum(p.alive for p in estimator._particles)
        if duplicate_m is None:
            assert closest_pair_m(estimator) < limit_m
        else:
            assert alive == 1 or closest_pair_m(estimator) >= limit_m
    np.testing.assert_allclose(finals[0][:3, 3], finals[1][:3, 3], atol=2e-4)


def test_a_negative_duplicate_distance_is_refused():
    with pytest.raises(ValueError, match="duplicate_m"):
        TacGraphConfig(duplicate_m=-1.0)


def test_a_zero_oversample_is_refused():
    with pytest.raises(ValueError, match="oversample"):
        TacGraphConfig(oversample=0)


def test_hopeless_particles_are_retired_and_stay_out_of_the_estimate(wrench_exact):
    scene, frames, observations = wrench_exact
    keep_all, _ = _run(
        TacGraph(TacGraphConfig(particles=6, retire_cost_margin=None, duplicate_m=None)),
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


def test_old_steps_fold_into_one_gaussian_factor(wrench_exact):
    """The fixed-lag smoother's bound: however many steps, each particle's iSAM2 graph keeps at
    most ``marginalize_lag`` steps of nonlinear factors plus h1, and one folded Gaussian
    factor for all older steps (one per step made the update grow with T)."""
    import gtsam

    scene, frames, observations = wrench_exact
    config = TacGraphConfig(particles=2, marginalize_lag=2, retire_cost_margin=None)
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


def test_registry_builds_tacgraph_and_rejects_unknown_names():
    assert isinstance(make_estimator("tacgraph"), TacGraph)
    with pytest.raises(ValueError, match="tacgraph"):
        make_estimator("kalman")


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
def test_step_control_keeps_a_particle_started_at_the_truth_near_it(seed):
    """Slanted rectangle, default oracle noise, one particle started at the true rest pose:
    Gauss-Newton alone overshoots on some contact steps and ends more than 2 mm off with a
    higher H; redoing those steps by Levenberg-Marquardt ends within 1.5 mm, at a lower H."""
    scene, frames, observations = _episode("slanted_rectangle", seed, OracleNoiseConfig())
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


def test_step_control_redoes_only_the_particles_that_can_still_compete(monkeypatch):
    """A redo is skipped only for a particle whose H before the step was more than the
    margin above the best H after it; every particle within the margin is redone; and on
    the rectangle (16 particles, default noise) some are skipped, so the bound does work."""

    scene, frames, observations = _episode("rectangle", 0, OracleNoiseConfig())
    margin = 5.0
    estimator = TacGraph(
        TacGraphConfig(
            step_control=True, redo_cost_margin=margin, redo_max_particles=None, tie_ratio=None
        )
    )
    asked, redone = [], []
    original_redo = tacgraph._ParticleGraph.redo_step
    original_steps = TacGraph._redo_steps

    def record_steps(self, redos):
        asked.append([(previous_cost, particle) for previous_cost, *_, particle in redos])
        original_steps(self, redos)

    def record_redo(particle, start):
        redone.append(particle)
        original_redo(particle, start)

    monkeypatch.setattr(TacGraph, "_redo_steps", record_steps)
    monkeypatch.setattr(tacgraph._ParticleGraph, "redo_step", record_redo)
    rng = np.random.default_rng(0)
    estimator.reset(scene, observations[0], rng)
    skipped = total_redone = 0
    for observation in observations[1:]:
        asked.clear()
        redone.clear()
        estimator.update(observation)
        total_redone += len(redone)
        best = min(p.cost for p in estimator._particles if np.isfinite(p.cost))
        for previous_cost, particle in asked[0]:
            if any(particle is done for done in redone):
                continue
            skipped += 1
            assert previous_cost > best + margin
    assert skipped > 0 and total_redone > 0


def test_a_step_that_raised_h_past_redo_rise_is_redone_from_its_result(monkeypatch):
    """Slanted rectangle, default noise: every particle whose Gauss-Newton step at a contact
    raised H by more than ``redo_rise`` is handed to LM, from that step's result (its H the
    result's), and LM never leaves it higher. Without ``redo_rise`` only overshoots are
    redone: steps whose result is above staying put."""
    scene, frames, observations = _episode("slanted_rectangle", 13, OracleNoiseConfig())
    limit = 10.0
    original_steps = TacGraph._redo_steps
    for rise in (limit, None):
        estimator = TacGraph(
            TacGraphConfig(redo_rise=rise, redo_max_particles=None, redo_cost_margin=None)
        )
        records = []

        def record_steps(self, redos, records=records):
            after_gn = {id(p): p.cost for p in self._particles}
            original_steps(self, redos)
            records.append((after_gn, [(start_cost, p, p.cost) for _, _, start_cost, p in redos]))

        monkeypatch.setattr(TacGraph, "_redo_steps", record_steps)
        estimator.reset(scene, observations[0], np.random.default_rng(0))
        rises = 0
        for observation in observations[1:]:
            before = {id(p): p.cost for p in estimator._particles if p.alive}
            estimator.update(observation)
            after_gn, redone = records[-1]
            handed = {id(p) for _, p, _ in redone}
            for start_cost, particle, final_cost in redone:
                gn_cost = after_gn[id(particle)]
                assert final_cost <= gn_cost
                if start_cost == gn_cost:  # redone from its own result: a rise
                    assert rise is not None and gn_cost > before[id(particle)] + limit
                    rises += 1
                else:
                    assert start_cost < gn_cost  # an overshoot
            if rise is not None and observation.in_contact:
                for key, cost in before.items():
                    if after_gn[key] > cost + limit:
                        assert key in handed
        assert (rises > 0) == (rise is not None)
        monkeypatch.undo()


def test_hold_moves_a_particle_only_to_a_lower_cost(wrench_exact):
    """``hold`` (a rejected step) puts a particle at the given values only if their H is
    below its own, and the next step removes the priors that held it there."""
    scene, frames, observations = wrench_exact
    estimator = TacGraph(TacGraphConfig(particles=1, oversample=1, tie_ratio=None))
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    estimator.update(observations[1])
    particle = estimator._particles[0]
    here_T, here_cost = particle.rest_T.copy(), particle.cost
    moved = gtsam.Values(particle.values)
    moved_T = gtsam.Pose3(here_T).compose(gtsam.Pose3(gtsam.Rot3(), np.array([1e-3, 0, 0])))
    moved.update(tacgraph.REST, moved_T)
    moved_cost = particle.isam.getFactorsUnsafe().error(moved)
    assert moved_cost > here_cost
    particle.hold(moved, moved_cost)
    np.testing.assert_array_equal(particle.rest_T, here_T)
    assert particle.cost == here_cost and not particle.pins
    particle.cost = moved_cost + 1.0  # as if a Gauss-Newton step had overshot past it
    particle.hold(moved, moved_cost)
    np.testing.assert_allclose(particle.rest_T, moved_T.matrix(), atol=1e-9)
    assert particle.cost == moved_cost and particle.pins
    pins = list(particle.pins)
    estimator.update(observations[2])
    graph = particle.isam.getFactorsUnsafe()
    assert not any(graph.exists(index) for index in pins)


def test_a_redo_solves_the_window_and_scores_the_whole_graph(wrench_exact):
    """Once steps are folded, LM solves only the factors that bear on o_r (the t = 0 ones,
    the kept steps', the folded Gaussian): the folded steps' contact points and forces are
    not in it. The particle's H after the redo is still the whole graph's H at its values
    (the folded steps' priors included), so it compares with every other particle's."""
    scene, frames, observations = wrench_exact
    config = TacGraphConfig(particles=1, oversample=1, tie_ratio=None, marginalize_lag=2)
    estimator = TacGraph(config)
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    for observation in observations[1:] * 2:  # six pokes' worth of contact steps
        estimator.update(observation)
    particle = estimator._particles[0]
    assert particle.folded is not None and particle.folded_priors
    graph, keys = particle.window()
    kept = {key for step in particle.steps for _, factor in step for key in factor.keys()}
    assert set(keys) == kept | {tacgraph.REST}
    assert tacgraph._contact_key(1) not in keys and tacgraph._force_key(1) not in keys
    assert graph.size() == len(particle.fixed) + sum(map(len, particle.steps)) + 1

    # Redo from a start 2 mm off: LM brings it back, and H is the whole graph's.
    start = gtsam.Values(particle.values)
    off = gtsam.Pose3(particle.rest_T).compose(gtsam.Pose3(gtsam.Rot3(), np.array([2e-3, 0, 0])))
    start.update(tacgraph.REST, off)
    particle.cost = np.inf  # let hold take LM's answer whatever it is
    particle.redo_step(start)
    whole = particle.isam.getFactorsUnsafe()
    pins = set(particle.pins)
    h = sum(
        whole.at(i).error(particle.values)
        for i in range(whole.size())
        if whole.exists(i) and i not in pins
    )
    assert np.isfinite(particle.cost)
    assert particle.cost == pytest.approx(h, rel=1e-6, abs=1e-6)
    assert np.linalg.norm(particle.rest_T[:3, 3] - off.translation()) > 1e-3


def test_a_negative_redo_rise_is_refused():
    with pytest.raises(ValueError, match="redo_rise"):
        TacGraphConfig(redo_rise=-1.0)


def test_a_negative_redo_margin_is_refused():
    with pytest.raises(ValueError, match="redo_cost_margin"):
        TacGraphConfig(step_control=True, redo_cost_margin=-1.0)


def test_tacgraph_has_step_control_and_tacgraph_gn_has_not():
    assert make_estimator("tacgraph").config.step_control
    estimator = make_estimator("tacgraph-gn")
    assert estimator.name == "tacgraph-gn" and not estimator.config.step_control


def test_tacgraph_ties_keeps_first_contact_ties_and_tacgraph_does_not():
    assert make_estimator("tacgraph").config.cull_tie_margin is None
    estimator = make_estimator("tacgraph-ties")
    assert estimator.name == "tacgraph-ties" and estimator.config.cull_tie_margin == 0.5
    assert estimator.config.step_control


@pytest.mark.parametrize("contenders", [0, 1])
def test_once_culled_only_the_lowest_cost_particles_are_redone(monkeypatch, contenders):
    """After the first contact's culling, at most ``redo_max_particles`` redos a step (and
    ``contender_redos`` more), the lowest H before the step first; the first contact step
    itself redoes more."""

    scene, frames, observations = _episode("rectangle", 3, OracleNoiseConfig())
    estimator = TacGraph(TacGraphConfig(redo_max_particles=1, contender_redos=contenders))
    asked, redone = [], []
    original_redo = tacgraph._ParticleGraph.redo_step
    original_steps = TacGraph._redo_steps

    def record_steps(self, redos):
        asked.append(sorted(previous_cost for previous_cost, *_ in redos))
        original_steps(self, redos)

    def record_redo(particle, start):
        redone.append(particle.cost)
        original_redo(particle, start)

    monkeypatch.setattr(TacGraph, "_redo_steps", record_steps)
    monkeypatch.setattr(tacgraph._ParticleGraph, "redo_step", record_redo)
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    per_step = []
    for observation in observations[1:]:
        redone.clear()
        estimator.update(observation)
        per_step.append(len(redone))
    assert per_step[0] > 1  # the first contact: every particle within the margin
    assert all(count <= 1 + contenders for count in per_step[1:])
    assert sum(per_step[1:]) >= 1  # and the guard did act on a later step


class _FakeParticle:
    """What ``TacGraph._redo_steps`` reads and calls: H, and a redo that reaches ``converged``."""

    def __init__(self, cost: float, converged: float):
        self.cost, self.converged, self.alive, self.calls = cost, converged, True, []

    def redo_step(self, start) -> None:
        self.calls.append("redo")
        self.cost = min(self.cost, self.converged)

    def hold(self, start, cost: float) -> None:
        self.calls.append("hold")
        self.cost = min(self.cost, cost)


@pytest.mark.parametrize("contenders", [0, 1])
def test_past_the_redo_limit_only_a_particle_that_could_still_win_is_redone(contenders):
    """With one redo a step and one contender: the second-best particle before the step
    (H 1.2) is redone, since the best H after the first redo (1.5) is above it; the third
    (H 1.6, so at least 1.6 after the step) is held, as is every one once the contender is
    spent; with no contender redos, both are held."""
    estimator = TacGraph(
        TacGraphConfig(redo_max_particles=1, contender_redos=contenders, redo_cost_margin=5.0)
    )
    first, second, third = _FakeParticle(5.0, 1.5), _FakeParticle(6.0, 1.3), _FakeParticle(9, 1.7)
    estimator._particles, estimator._culled = [first, second, third], True
    redos = [(1.2, None, 7.0, second), (1.0, None, 7.0, first), (1.6, None, 8.0, third)]
    estimator._redo_steps(redos)
    assert first.calls == ["redo"]
    assert second.calls == (["redo"] if contenders else ["hold"])
    assert third.calls == ["hold"]
    assert second.cost == (1.3 if contenders else 6.0)


def test_a_contender_behind_a_particle_that_needs_no_redo_is_not_redone():
    """A particle outside the redos (its step converged) at H 1.1 is the best after the
    step: a contender whose H before the step was 1.2 cannot pass it."""
    estimator = TacGraph(TacGraphConfig(redo_max_particles=1, contender_redos=1))
    settled, first, second = _FakeParticle(1.1, 1.1), _FakeParticle(5.0, 1.5), _FakeParticle(6, 1)
    estimator._particles, estimator._culled = [settled, first, second], True
    estimator._redo_steps([(1.0, None, 7.0, first), (1.2, None, 7.0, second)])
    assert first.calls == ["redo"] and second.calls == ["hold"] and settled.calls == []


@pytest.mark.parametrize("count", [-1, True, 1.0])
def test_a_bad_contender_redo_count_is_refused(count):
    with pytest.raises(ValueError, match="contender_redos"):
        TacGraphConfig(contender_redos=count)


def test_a_zero_redo_limit_is_refused():
    with pytest.raises(ValueError, match="redo_max_particles"):
        TacGraphConfig(redo_max_particles=0)


def test_step_control_without_lm_iterations_is_refused():
    with pytest.raises(ValueError, match="lm_iterations"):
        TacGraphConfig(step_control=True, lm_iterations=0)


def test_penetration_samples_are_the_area_samples_then_every_vertex():
    mesh = trimesh.creation.cylinder(radius=0.0125, height=0.075, sections=64)
    samples, area_count = tacgraph.penetration_samples(mesh, 400, 500)
    assert area_count == 400
    np.testing.assert_array_equal(samples[:400], surface_points(mesh, 400))
    np.testing.assert_array_equal(samples[400:], mesh.vertices)
    # The deepest point of a polyhedral surface in any direction is a vertex: the samples
    # reach exactly as far as the mesh does, whatever the direction.
    directions = np.random.default_rng(0).normal(size=(200, 3))
    np.testing.assert_allclose(
        (samples @ directions.T).max(axis=0), (mesh.vertices @ directions.T).max(axis=0)
    )
    assert not np.allclose(
        (samples[:400] @ directions.T).max(axis=0), (mesh.vertices @ directions.T).max(axis=0)
    )


def test_penetration_samples_take_a_seeded_subset_of_a_fine_mesh_s_vertices():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.02)  # 2562 vertices
    samples, area_count = tacgraph.penetration_samples(mesh, 100, 300)
    vertices = samples[area_count:]
    assert vertices.shape == (300, 3)
    assert len(np.unique(vertices, axis=0)) == 300
    assert np.isin(vertices.view("V24"), np.asarray(mesh.vertices).view("V24")).all()
    again, _ = tacgraph.penetration_samples(mesh, 100, 300)
    np.testing.assert_array_equal(samples, again)
    alone, count = tacgraph.penetration_samples(mesh, 100, 0)
    assert count == 100 and alone.shape == (100, 3)
    with pytest.raises(ValueError, match="max_vertices"):
        tacgraph.penetration_samples(mesh, 100, -1)


def test_h2_sees_a_rim_that_sinks_between_the_area_samples():
    """The cylinder's first-contact failure: tilted, its rim dips into the plate where no
    area sample lies. With the vertices, h2 pays for it; with area samples alone it cannot."""
    mesh = trimesh.creation.cylinder(radius=0.0125, height=0.075, sections=64)
    plate = trimesh.creation.box((0.2, 0.2, 0.02))
    plate.apply_translation((0.0, 0.0, -0.01))  # top face at z = 0
    sdf = tacgraph.ExactSignedDistance(plate)
    samples, area_count = tacgraph.penetration_samples(mesh, 400, 500)
    # Tilted 30 degrees, the turn about the axis whose lowest area sample stands highest
    # above the lowest vertex (median 0.36 mm, at most 2.2); then that vertex sinks 0.5 mm.
    best = None
    for phase in np.linspace(0.0, 2 * np.pi, 256, endpoint=False):
        rotation = trimesh.transformations.euler_matrix(np.radians(30), 0.0, phase, "rxyz")
        z = samples @ rotation[:3, :3].T[:, 2]
        gap = z[:area_count].min() - z[area_count:].min()
        if best is None or gap > best[0]:
            best = (gap, rotation, z[area_count:].min())
    gap_m, world_T_object, lowest_m = best
    assert gap_m > 1e-3  # the area samples miss the rim's lowest point by over 1 mm
    world_T_object = world_T_object.copy()
    world_T_object[2, 3] = -lowest_m - 5e-4
    values = gtsam.Values()
    values.insert(tacgraph.REST, gtsam.Pose3(world_T_object))
    eye = np.eye(4)

    def h2_cost(points):
        world_z = points @ world_T_object[:3, :3].T[:, 2] + world_T_object[2, 3]
        near = world_z < 0.01
        factor = tacgraph.non_penetration_factor(tacgraph.REST, eye, eye, points[near], sdf, 5e-4)
        return factor.error(values)

    assert h2_cost(samples[:area_count]) == 0.0
    # The plate's distance is the height: each sunk vertex pays (depth / sigma)² / 2, the
    # deepest one 0.5 of it.
    world_z = samples[area_count:] @ world_T_object[:3, :3].T[:, 2] + world_T_object[2, 3]
    depth_m = np.maximum(-world_z, 0.0)
    assert depth_m.max() == pytest.approx(5e-4)
    expected = 0.5 * np.sum((depth_m / 5e-4) ** 2)
    assert h2_cost(samples) == pytest.approx(expected, rel=1e-6)


def test_a_negative_vertex_count_is_refused():
    with pytest.raises(ValueError, match="vertex_samples"):
        TacGraphConfig(vertex_samples=-1)


@pytest.mark.parametrize("vertex_samples", [500, 0])
def test_h2_of_tacgraph_takes_the_mesh_vertices(wrench_exact, vertex_samples):
    scene, _, observations = wrench_exact
    estimator = TacGraph(TacGraphConfig(vertex_samples=vertex_samples))
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    expected, _ = tacgraph.penetration_samples(scene.object_mesh, 400, vertex_samples)
    np.testing.assert_array_equal(estimator._object_samples, expected)
    assert len(expected) == 400 + (len(scene.object_mesh.vertices) if vertex_samples else 0)


def test_the_contact_guess_keeps_to_the_area_samples(wrench_exact):
    """The vertices are in h2 only: a vertex deeper than every area sample is not the guess."""
    scene, _, observations = wrench_exact
    estimator = TacGraph()
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    count = len(estimator._object_samples)
    area = estimator._area_count
    world_p = np.random.default_rng(1).normal(size=(count, 3))
    value = np.linspace(0.001, 0.002, count)
    gradient = np.tile([0.0, 0.0, 1.0], (count, 1))
    value[area + 3] = -0.005  # a vertex, deepest of all
    value[7] = -0.001  # the deepest area sample
    contact, _ = estimator._contact_guess(observations[1], world_p, value, gradient)
    np.testing.assert_allclose(contact, world_p[7] + [0.0, 0.0, 0.001])


def test_particles_that_are_one_pose_up_to_the_objects_symmetry_are_retired():
    """The cylinder after its first contact: with ``duplicates_up_to_symmetry`` no two live
    particles are within ``duplicate_m`` up to the cylinder's symmetries; without it, some
    are (the same hypothesis updated twice)."""
    from estimation.tacgraph.particles import close_up_to_symmetry

    scene, _, observations = _episode("cylinder", seed=1, noise=OracleNoiseConfig())
    group = np.stack(symmetry_group(scene.object_mesh))
    live = {}
    for up_to_symmetry in (True, False):
        config = TacGraphConfig(duplicates_up_to_symmetry=up_to_symmetry)
        estimator = TacGraph(config)
        estimator.reset(scene, observations[0], np.random.default_rng(0))
        estimator.update(observations[1])
        rest_T = np.stack([p.rest_T for p in estimator._particles if p.alive])
        close = close_up_to_symmetry(rest_T, group, config.duplicate_m)
        np.fill_diagonal(close, False)
        live[up_to_symmetry] = len(rest_T)
        assert close.any() != up_to_symmetry
    assert live[True] < live[False]


def test_the_first_contact_keeps_the_particles_tied_with_the_kth_and_the_next_keeps_k(
    monkeypatch,
):
    """With ``cull_tie_margin`` the first contact keeps the K lowest H and every particle
    within the margin of the K-th (at most ``max_oversample`` × K); the second contact keeps
    K. Without it, K from the first contact on."""
    scene, _, observations = _episode("rectangle", seed=57, noise=OracleNoiseConfig())
    kept = []
    original = TacGraph._keep_best

    def record(self, count):
        costs = sorted(p.cost for p in self._particles if p.alive)
        original(self, count)
        kept.append((costs, len(self._particles)))

    monkeypatch.setattr(TacGraph, "_keep_best", record)
    margin, k = 0.5, 8
    for tie in (margin, None):
        kept.clear()
        config = TacGraphConfig(particles=k, cull_tie_margin=tie)
        estimator = TacGraph(config)
        estimator.reset(scene, observations[0], np.random.default_rng(0))
        sizes = []
        for observation in observations[1:]:
            estimator.update(observation)
            sizes.append(len(estimator._particles))
        costs, first = kept[0]
        if tie is None:
            assert len(kept) == 1 and sizes == [k] * 3
            continue
        tied = sum(cost <= costs[k - 1] + margin for cost in costs)
        assert first == min(tied, config.max_oversample * k) > k
        assert len(kept) == 2 and sizes[0] == first and sizes[1:] == [k, k]
    with pytest.raises(ValueError, match="cull_tie_margin"):
        TacGraphConfig(cull_tie_margin=-1.0)
