"""The simulated world: physics invariants, sensors, determinism and bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from estimation.geometry.se3 import invert_pose, rotation_angle_rad, transform_points
from tacgraph_gym.sim.objects import OBJECT_NAMES
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.sim.world import Frame, TactileWorld, WorldConfig

SEEDS = (0, 1)


@dataclasses.dataclass
class Episode:
    world: TactileWorld
    seed: int
    frames: list[Frame]
    after_poke: list  # truth right after each poke returned (contact removed)
    max_penetration_m: float
    gap_m: float


@pytest.fixture(scope="module", params=OBJECT_NAMES)
def episodes(request):
    """The paper's protocol on every object, two grasps each; the world stays open."""
    world = TactileWorld(WorldConfig(object=request.param))
    runs = []
    for seed in SEEDS:
        frames, after = [world.reset(seed=seed)], []
        for poke in PAPER_POKES:
            frames.append(world.poke(poke))
            after.append(world.current_truth())
        runs.append(Episode(world, seed, frames, after, world.max_penetration_m, world.gap_m))
    yield runs
    world.close()


def _gripper_T_object(frame: Frame) -> np.ndarray:
    return invert_pose(frame.world_T_gripper) @ frame.truth.world_T_object


def _arrays(frame: Frame):
    truth = frame.truth
    yield frame.world_T_gripper
    yield truth.world_T_object
    yield truth.in_hand_T
    yield truth.grasp_wrench
    for pad in (frame.left, frame.right):
        yield from (pad.rgb, pad.depth_m, pad.marker_rest_px, pad.marker_shift_px)
        yield pad.points_gripper


def test_every_object_simulates_finite_without_deep_penetration(episodes):
    for run in episodes:
        for frame in run.frames:
            for array in _arrays(frame):
                assert np.all(np.isfinite(array))
        assert run.max_penetration_m < 1e-3, f"penetration {run.max_penetration_m * 1e3:.2f} mm"


def test_rest_frame_has_no_contact_and_both_pads_touch(episodes):
    for run in episodes:
        rest = run.frames[0]
        assert not rest.in_contact
        np.testing.assert_array_equal(rest.truth.grasp_wrench, np.zeros(6))
        np.testing.assert_allclose(rest.truth.in_hand_T, np.eye(4), atol=1e-9)
        for pad in (rest.left, rest.right):
            assert len(pad.points_gripper) > 100
            np.testing.assert_allclose(pad.marker_shift_px, 0.0, atol=1e-6)


def test_pokes_touch_the_environment_and_stop_at_the_threshold(episodes):
    for run in episodes:
        for frame in run.frames[1:]:
            assert frame.in_contact
            force_n = np.linalg.norm(frame.truth.grasp_wrench[:3])
            threshold = frame.poke.force_threshold_n
            assert 0.9 * threshold <= force_n <= 1.05 * threshold, force_n


def test_object_returns_to_rest_when_contact_is_removed(episodes):
    for run in episodes:
        for truth in run.after_poke:
            assert truth.contact_point_world is None
            assert np.linalg.norm(truth.in_hand_T[:3, 3]) < 0.05e-3
            assert np.rad2deg(rotation_angle_rad(truth.in_hand_T)) < 0.05


def test_a_placed_return_ends_where_the_simulated_one_does():
    """MotionConfig.simulate_return: the fast path skips the steps, not the state they reach."""
    from tacgraph_gym.sim.world import MotionConfig

    ends = {}
    for simulate in (True, False):
        config = WorldConfig(object="wrench", motion=MotionConfig(simulate_return=simulate))
        with TactileWorld(config) as world:
            world.reset(seed=3)
            frames = [world.poke(poke) for poke in PAPER_POKES[:2]]
            ends[simulate] = (world.current_truth(), frames)
    (full, full_frames), (fast, fast_frames) = ends[True], ends[False]
    np.testing.assert_allclose(fast.in_hand_T, np.eye(4), atol=1e-12)
    assert np.linalg.norm(full.in_hand_T[:3, 3]) < 1e-6
    np.testing.assert_allclose(fast.world_T_object, full.world_T_object, atol=2e-6)
    # The first poke's frame is the same; the second starts from a rest 1 µm apart.
    np.testing.assert_array_equal(fast_frames[0].left.rgb, full_frames[0].left.rgb)
    shift = np.abs(fast_frames[1].truth.in_hand_T - full_frames[1].truth.in_hand_T).max()
    assert shift < 1e-4


def test_grasp_wrench_is_the_contact_force_at_the_contact_point(episodes):
    """At equilibrium the pads carry the contact force at the contact point: [R^T f, p x R^T f],
    force within 5 %, torque within 5 % of the contact's moment scale |f| |p| (a point force
    cannot carry the small twisting couple a contact patch adds)."""
    for run in episodes:
        for frame in run.frames[1:]:
            truth = frame.truth
            gripper_T_world = invert_pose(frame.world_T_gripper)
            force = gripper_T_world[:3, :3] @ truth.contact_force_world
            point = transform_points(gripper_T_world, truth.contact_point_world[None])[0]
            torque = np.cross(point, force)
            measured = truth.grasp_wrench
            assert np.linalg.norm(measured[:3] - force) <= 0.05 * np.linalg.norm(force)
            moment_scale = np.linalg.norm(force) * np.linalg.norm(point)
            assert np.linalg.norm(measured[3:] - torque) <= 0.05 * moment_scale


def test_contact_point_lies_on_both_surfaces(episodes):
    for run in episodes:
        world = run.world
        for frame in run.frames[1:]:
            point = frame.truth.contact_point_world
            object_point = transform_points(invert_pose(frame.truth.world_T_object), point[None])
            on_object = trimesh.proximity.signed_distance(world.object.mesh, object_point)[0]
            on_env = trimesh.proximity.signed_distance(world.environment.mesh, point[None])[0]
            assert abs(on_object) < 1e-3 and abs(on_env) < 1e-3, (on_object, on_env)


def test_tactile_points_lie_on_the_true_object_surface(episodes):
    for run in episodes:
        mesh = run.world.object.mesh
        for frame in (run.frames[0], run.frames[2]):
            object_T_gripper = invert_pose(_gripper_T_object(frame))
            for pad in (frame.left, frame.right):
                points = transform_points(object_T_gripper, pad.points_gripper)
                subset = points[:: max(1, len(points) // 300)]
                distance = np.abs(trimesh.proximity.signed_distance(mesh, subset))
                assert distance.max() < 0.2e-3


def test_depth_is_nonzero_only_where_the_object_presses_the_gel(episodes):
    run = episodes[0]
    frame = run.frames[1]
    gap = run.gap_m
    for pad in (frame.left, frame.right):
        contact = pad.depth_m > 0
        assert contact.sum() > 0
        assert pad.depth_m.max() <= run.world.config.pad.gel_thickness_m
        # Every contact pixel's point is inside the undeformed gel slab: |y| >= gap / 2.
        assert np.all(np.abs(pad.points_gripper[:, 1]) >= gap / 2 - 1e-9)


def test_markers_follow_the_in_hand_displacement(episodes):
    """A marker in contact follows the material point it touched at rest: its pixel shift is
    that point's motion under δ, seen along the pad's image axes."""
    pitch_m = np.asarray(episodes[0].world.config.pad.pixel_pitch_m)  # (rows, cols)
    for run in episodes:
        rest = run.frames[0]
        for frame in run.frames[1:]:
            delta = frame.truth.in_hand_T
            for side in ("left", "right"):
                pad, pad_rest = getattr(frame, side), getattr(rest, side)
                # Where each marker touched the object at rest, from the rest depth map.
                u, v = pad_rest.marker_rest_px.T
                rows, cols = np.rint(v).astype(int), np.rint(u).astype(int)
                depth = pad_rest.depth_m[rows, cols]
                touching = (depth > 0) & (pad.depth_m[rows, cols] > 0)
                height, width = pad.depth_m.shape
                pad_p = np.column_stack(
                    [
                        (u + 0.5 - width / 2) * pitch_m[1],
                        (v + 0.5 - height / 2) * pitch_m[0],
                        -depth,
                    ]
                )
                gripper_p = transform_points(pad.gripper_T_pad, pad_p)
                moved = transform_points(delta, gripper_p) - gripper_p
                pad_motion = moved @ pad.gripper_T_pad[:3, :3]
                expected_px = pad_motion[:, :2] / pitch_m[::-1]
                error_px = np.linalg.norm(pad.marker_shift_px - expected_px, axis=1)[touching]
                assert touching.any()
                assert error_px.max() < 0.5, (side, error_px.max())
                assert np.linalg.norm(expected_px[touching], axis=1).max() > 1.0


def test_paper_pokes_move_the_object_by_millimetres_and_degrees(episodes):
    for run in episodes:
        for frame in run.frames[1:]:
            shift_mm = np.linalg.norm(frame.truth.in_hand_T[:3, 3]) * 1e3
            assert 1.0 <= shift_mm <= 3.0, shift_mm


def test_grasps_are_plausible(episodes):
    for run in episodes:
        world = run.world
        cfg = world.config.gripper
        assert 0 < world.gap_m <= cfg.max_opening_m
        rest = run.frames[0].truth.gripper_T_object_rest
        # Enough of the object below the fingertips (along the insertion axis) to insert.
        object_T_gripper = invert_pose(rest)
        tips = np.array([[x, 0.0, cfg.fingertip_z_m] for x in (-0.011, 0.011)])
        lowest_finger_z = transform_points(object_T_gripper, tips)[:, 2].min()
        assert lowest_finger_z - world.object.tip_z_m >= cfg.min_protrusion_m - 1e-9


def test_rotation_at_four_and_five_newtons():
    """At 3–5 N the in-hand displacement is 1–3 mm and, on average, 1–5 degrees."""
    with TactileWorld(WorldConfig(object="rectangle")) as world:
        angles, shifts = [], []
        for seed in (3, 4):
            world.reset(seed=seed)
            for poke in PAPER_POKES:
                for force in (4.0, 5.0):
                    frame = world.poke(dataclasses.replace(poke, force_threshold_n=force))
                    shifts.append(np.linalg.norm(frame.truth.in_hand_T[:3, 3]) * 1e3)
                    angles.append(np.rad2deg(rotation_angle_rad(frame.truth.in_hand_T)))
        assert 1.0 <= min(shifts) and max(shifts) <= 3.0, shifts
        assert 1.0 <= np.mean(angles) <= 5.0, angles


def test_same_seed_same_frames_bit_for_bit():
    """Two worlds, one with a different episode first, produce identical frames."""
    with (
        TactileWorld(WorldConfig(object="wrench")) as a,
        TactileWorld(WorldConfig(object="wrench")) as b,
    ):
        b.reset(seed=11)
        b.poke(PAPER_POKES[1])
        frames_a = [a.reset(seed=5), a.poke(PAPER_POKES[0]), a.poke(PAPER_POKES[2])]
        frames_b = [b.reset(seed=5), b.poke(PAPER_POKES[0]), b.poke(PAPER_POKES[2])]
        for fa, fb in zip(frames_a, frames_b, strict=True):
            for xa, xb in zip(_arrays(fa), _arrays(fb), strict=True):
                np.testing.assert_array_equal(xa, xb)
        other = a.reset(seed=6)
        assert not np.array_equal(
            other.truth.gripper_T_object_rest, frames_a[0].truth.gripper_T_object_rest
        )


def test_vision_cloud_is_a_noisy_partial_view_occluded_by_the_fingers():
    config = WorldConfig(object="rectangle", vision=True)
    with TactileWorld(config) as world:
        frame = world.reset(seed=2)
        cloud = frame.vision_points_world
        assert cloud is not None and cloud.ndim == 2 and cloud.shape[1] == 3 and len(cloud) > 200
        object_points = transform_points(invert_pose(frame.truth.world_T_object), cloud)
        distance = np.abs(trimesh.proximity.signed_distance(world.object.mesh, object_points))
        assert np.median(distance) < 1.5e-3 and np.percentile(distance, 95) < 4e-3
        # Partial: one viewpoint sees about half the surface at most.
        normals = world.object.mesh.face_normals[
            trimesh.proximity.closest_point(world.object.mesh, object_points)[2]
        ]
        assert np.mean(normals @ normals.mean(axis=0)) > 0.2
        # Occlusion: moving the fingers away reveals more of the object.
        from tacgraph_gym.sim.camera import vision_point_cloud

        target = frame.truth.world_T_object @ np.append(world.object.mesh.centroid, 1.0)
        occluded = vision_point_cloud(
            world._sim, "object", target[:3], config.camera, np.random.default_rng(0)
        )
        far = np.eye(4)
        far[:3, 3] = 5.0
        for name in ("finger_left", "finger_right", "palm"):
            world._sim.set_pose(name, far)
        revealed = vision_point_cloud(
            world._sim, "object", target[:3], config.camera, np.random.default_rng(0)
        )
        assert len(revealed) > len(occluded) * 1.05 or len(occluded) == config.camera.max_points
    assert TactileWorld(WorldConfig(object="rectangle")).reset(seed=2).vision_points_world is None


# ----------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def world():
    with TactileWorld(WorldConfig(object="cylinder")) as w:
        yield w


def test_calls_before_reset_and_after_close_are_refused():
    w = TactileWorld(WorldConfig(object="cylinder"))
    with pytest.raises(RuntimeError, match="reset"):
        w.poke(PAPER_POKES[0])
    with pytest.raises(RuntimeError, match="reset"):
        w.insert(np.eye(4))
    rest = w.reset(seed=0).truth.gripper_T_object_rest
    w.insert(rest)
    with pytest.raises(RuntimeError, match="reset"):
        w.poke(PAPER_POKES[0])
    w.close()
    w.close()
    with pytest.raises(RuntimeError, match="closed"):
        w.reset(seed=0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_pokes_are_refused(bad):
    with pytest.raises(ValueError, match="NaN or inf"):
        Poke(tilt_rad=bad, azimuth_rad=0.0, target_xy_m=(0.0, 0.0))
    with pytest.raises(ValueError, match="NaN or inf"):
        Poke(tilt_rad=0.1, azimuth_rad=0.0, target_xy_m=(bad, 0.0))
    with pytest.raises(ValueError, match="NaN or inf"):
        Poke.from_action([0.0, bad, 0.0, 0.0])


def test_bad_poke_actions_are_refused():
    with pytest.raises(ValueError, match="shape"):
        Poke.from_action([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        Poke.from_action([0.0, 2.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="tilt"):
        Poke(tilt_rad=1.5, azimuth_rad=0.0, target_xy_m=(0.0, 0.0))
    poke = Poke.from_action([1.0, -1.0, -1.0, 1.0])
    assert poke.tilt_rad == pytest.approx(np.deg2rad(35.0)) and poke.azimuth_rad == pytest.approx(
        -np.pi
    )


def test_a_poke_that_is_not_a_poke_is_refused(world):
    world.reset(seed=0)
    with pytest.raises(TypeError, match="Poke"):
        world.poke([0.0, 0.0, 0.0, 0.0])


def test_poke_target_off_the_environment_is_refused(world):
    world.reset(seed=0)
    with pytest.raises(ValueError, match="not above the environment"):
        world.poke(Poke(tilt_rad=0.0, azimuth_rad=0.0, target_xy_m=(2.0, 2.0)))


@pytest.mark.parametrize(
    "pose, message",
    [
        (np.full((4, 4), np.nan), "NaN or inf"),
        (np.eye(3), "shape"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rigid transform"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "not a rigid transform"),
        (np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]), "last row"),
    ],
)
def test_bad_rest_poses_are_refused(world, pose, message):
    world.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        world.insert(pose)
    # The episode is still usable: nothing half-done.
    assert world.poke(PAPER_POKES[0]).in_contact


def test_bad_objects_are_refused_before_any_simulator_exists(tmp_path):
    with pytest.raises(ValueError, match="cylinder"):
        TactileWorld(WorldConfig(object="teapot"))
    with pytest.raises(FileNotFoundError):
        TactileWorld(WorldConfig(object=str(tmp_path / "missing.stl")))
    open_box = trimesh.creation.box((0.02, 0.02, 0.05))
    open_box.update_faces(np.arange(len(open_box.faces) - 2))
    path = tmp_path / "open.stl"
    open_box.export(path)
    with pytest.raises(ValueError, match="watertight"):
        TactileWorld(WorldConfig(object=str(path)))
    wide = trimesh.creation.box((0.2, 0.2, 0.05))
    wide_path = tmp_path / "wide.stl"
    wide.export(wide_path)
    with pytest.raises(ValueError, match="wide|width"):
        TactileWorld(WorldConfig(object=str(wide_path)))
