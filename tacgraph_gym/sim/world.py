"""The simulated robot cell: an elastic grasp, two gel pads, a known environment, a fixture.

This is the public API that the estimator, the env and the evaluation use::

    world = TactileWorld(WorldConfig(object="wrench"))
    frame0 = world.reset(seed=0)            # a new random grasp, no contact yet
    frame = world.poke(PAPER_POKES[0])       # guarded move into the environment
    result = world.insert(gripper_T_object_rest)   # open loop from a rest-pose estimate
    world.close()

Physics (see :mod:`tacgraph_gym.sim.grasp_spring`): the object is a free PyBullet body held
by a 6-D spring-damper at its rest pose in hand; gravity is off (the grasp balances it); the
gripper is kinematic and never collides (the spring is the grasp). Motions are slow and every
observation is taken after the object has settled, so frames are quasi-static equilibria.
The insertion protocol's geometry and verdict are in :mod:`tacgraph_gym.sim.insertion`, the
figure overlay of an estimate in :mod:`tacgraph_gym.sim.overlay`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from estimation.config_checks import check_fields
from estimation.geometry.se3 import invert_pose, make_pose, transform_points
from estimation.interface import MAX_IN_HAND_M
from estimation.validate import check_finite, check_rigid_transform, check_seed
from tacgraph_gym.sim.bullet import BulletSim
from tacgraph_gym.sim.camera import CameraConfig, view_projection, vision_point_cloud
from tacgraph_gym.sim.environment import EnvironmentConfig, build_environment, load_environment
from tacgraph_gym.sim.fixture import build_fixture
from tacgraph_gym.sim.frame import Frame, Truth
from tacgraph_gym.sim.grasp_sampler import Grasp, GraspSampler, GripperConfig
from tacgraph_gym.sim.grasp_spring import ElasticGrasp, ElasticGraspConfig, SpringState
from tacgraph_gym.sim.insertion import (
    InsertionConfig,
    InsertionResult,
    insertion_result,
    start_pose,
)
from tacgraph_gym.sim.objects import load_object
from tacgraph_gym.sim.overlay import ESTIMATE_RGB, TRUTH_RGB, CameraView, compose, rgba
from tacgraph_gym.sim.pokes import POKE_START_DISTANCE_M, WORLD_R_GRIPPER_HOME, Poke, free_travel_m
from tacgraph_gym.tactile.pad import GelPadConfig, PadReading, PadRenderer, with_pad_stream

__all__ = ["Frame", "MotionConfig", "TactileWorld", "Truth", "WorldConfig"]

#: Where the estimate's visual-only copy of the object waits between renders: far below the
#: plate, out of every camera's view (the external camera's far plane is 2 m).
_PARKED_T = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -10.0], [0, 0, 0, 1.0]])


@dataclass(frozen=True)
class MotionConfig:
    """How the gripper moves and when the object counts as settled. SI units.

    Attributes:
        home_clearance_m: Height of the object's tip above the step top at home.
        poke_standoff_m: Distance from the leading point to the target when a poke starts.
        fast_speed_m_s: Speed in free space.
        slow_speed_m_s: Speed once the object is within ``slow_zone_m`` of a surface.
        slow_zone_m: Distance from a surface within which the gripper slows down.
        settle_speed_m_s: The object is settled when its speed is below this ...
        settle_angular_rad_s: ... and its angular speed below this.
        max_settle_steps: Upper bound on settling steps.
        simulate_return: Simulate the gripper's move back after a poke's observation and the
            object's return to rest in the grasp (about half a poke's simulator steps).
            False: the object is placed at rest in the grasp back at the poke's start pose,
            where the simulated return ends (within 1 µm and 10 µrad): the poke's start pose
            is clear of the environment and the spring returns the object to rest.
    """

    home_clearance_m: float = 0.04
    poke_standoff_m: float = 0.005
    fast_speed_m_s: float = 0.08
    slow_speed_m_s: float = 0.02
    slow_zone_m: float = 0.001
    settle_speed_m_s: float = 1e-4
    settle_angular_rad_s: float = 1e-3
    max_settle_steps: int = 1500
    simulate_return: bool = False

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("fast_speed_m_s", "slow_speed_m_s", "slow_zone_m", "settle_speed_m_s",
                      "settle_angular_rad_s", "max_settle_steps"),
            non_negative=("home_clearance_m", "poke_standoff_m"),
        )  # fmt: skip


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a world. Frozen: build a new world to change it.

    Attributes:
        object: A built-in object name (``tacgraph_gym.sim.objects.OBJECT_NAMES``), a
            procedural peg's name (``tacgraph_gym.sim.procedural``), or a path to a watertight
            STL/OBJ/PLY mesh in metres.
        environment: None for the built-in plate with a step, or a path to a mesh file.
        vision: Render the external camera's point cloud at reset (vision+tactile regime).
        friction: Coulomb friction between object and environment.
        time_step_s: Simulator step.
        env: Where the plate, the step and the fixture are.
        gripper: The gripper and how it grasps.
        grasp: The elastic grasp's stiffness.
        pad: The gel pads (both, unless ``right_pad`` is given).
        right_pad: The right pad's own sensor, for two that differ
            (:class:`tacgraph_gym.tactile.sensors.SensorVariation`); None: the same as ``pad``.
        pad_stream_frames: The images each pad streams during a poke, the observed one
            included (``PadReading.stream_rgb`` holds the others). A camera at 25 Hz sees the
            grasp load over several frames; they are rendered along the in-hand motion from
            rest to the observed one, in equal steps, each with its own noise. A marker
            tracker follows large shears through them. 1: the observed image alone.
        camera: The external camera of the vision regime.
        motion: How the gripper moves.
        insertion: The insertion protocol.
    """

    object: str | os.PathLike = "cylinder"
    environment: str | os.PathLike | None = None
    vision: bool = False
    friction: float = 0.4
    time_step_s: float = 1e-3
    env: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    grasp: ElasticGraspConfig = field(default_factory=ElasticGraspConfig)
    pad: GelPadConfig = field(default_factory=GelPadConfig)
    right_pad: GelPadConfig | None = None
    pad_stream_frames: int = 1
    camera: CameraConfig = field(default_factory=CameraConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    insertion: InsertionConfig = field(default_factory=InsertionConfig)

    def __post_init__(self) -> None:
        check_fields(
            self, positive=("time_step_s", "pad_stream_frames"), non_negative=("friction",)
        )
        if isinstance(self.object, str) and not self.object.strip():
            raise ValueError(
                "WorldConfig.object is empty: give a built-in name (e.g. 'cylinder'), a "
                "procedural peg's name or a mesh file"
            )
        if self.time_step_s > 0.01:
            raise ValueError(
                f"WorldConfig.time_step_s must be at most 0.01 s (the grasp spring is stiff), "
                f"got {self.time_step_s}"
            )


class TactileWorld:
    """A PyBullet robot cell with a held object. See the module docstring for the API.

    Args:
        config: The world's configuration.

    Raises:
        ValueError, FileNotFoundError: For a bad object or environment (see ``load_object``).
    """

    def __init__(self, config: WorldConfig = WorldConfig()):
        self.config = config
        self.object = load_object(config.object, max_width_m=config.gripper.max_opening_m)
        if config.environment is None:
            self.environment = build_environment(config.env)
        else:
            self.environment = load_environment(config.environment, config.env)
        self.fixture = build_fixture(self.object, config.env)
        self._grasps = GraspSampler(self.object, config.gripper)
        self._pads = PadRenderer(self.object.mesh, config.pad, config.right_pad)
        self._spring = ElasticGrasp(config.grasp)
        self._vertices = np.asarray(self.object.mesh.vertices)
        self._seeds = np.random.SeedSequence()
        # Set by every reset, before anything reads them.
        self._world_T_gripper: np.ndarray
        self._home_T: np.ndarray
        self._gripper_velocity: tuple[np.ndarray, np.ndarray]
        self._last_state: SpringState

        self._sim = BulletSim(config.time_step_s)
        try:
            self._build_scene()
        except BaseException:
            self._sim.close()  # nothing half-built is left connected
            raise
        self._closed = False
        self._episode: _Episode | None = None
        # The object's own colour, kept when render_scene first draws an estimate.
        self._object_rgba: tuple[float, ...] | None = None

    def _build_scene(self) -> None:
        config = self.config
        self._sim.add_static(
            "environment",
            self.environment.convex_parts,
            self.environment.mesh,
            rgba=(0.55, 0.58, 0.62, 1.0),
            friction=config.friction,
        )
        self._sim.add_static(
            "fixture",
            self.fixture.convex_parts,
            self.fixture.mesh,
            rgba=(0.35, 0.45, 0.6, 1.0),
            friction=config.friction,
        )
        grasp = config.grasp
        self._sim.add_dynamic(
            "object",
            self.object.convex_parts,
            self.object.mesh,
            mass_kg=grasp.sim_mass_kg,
            inertia_kg_m2=grasp.sim_inertia_kg_m2,
            center_of_mass_m=self.object.mesh.center_mass,
            friction=config.friction,
        )
        self._add_gripper_visuals()

    # ------------------------------------------------------------------------- public API
    def reset(self, seed: int | None = None) -> Frame:
        """Grasps the object anew (random grasp from ``seed``) and returns the t = 0 frame.

        Raises:
            ValueError: For a seed that is not a non-negative integer (the world is left as
                it was).
        """
        self._check_open()
        seed = check_seed("seed", seed)
        if seed is None:
            seed = int(self._seeds.spawn(1)[0].generate_state(1)[0])
        rng = np.random.default_rng(seed)
        grasp = self._grasps.sample(rng)
        self._episode = _Episode(seed=int(seed), grasp=grasp, t=0)

        top_z = self.environment.mesh.bounds[1, 2]
        world_T_gripper = make_pose(WORLD_R_GRIPPER_HOME)
        tip = self._object_points_world(world_T_gripper, grasp.gripper_T_object_rest).min(axis=0)
        region = np.mean(self.environment.poke_region_m, axis=1)
        world_T_gripper[:3, 3] = [
            region[0],
            region[1],
            top_z + self.config.motion.home_clearance_m - tip[2],
        ]
        self._teleport(world_T_gripper, in_hand_T=np.eye(4))
        self._home_T = world_T_gripper.copy()
        vision = None
        if self.config.vision:
            self._place_gripper_visuals()
            target = self._sim.pose("object") @ np.append(self.object.mesh.centroid, 1.0)
            vision = vision_point_cloud(
                self._sim, "object", target[:3], self.config.camera, self._frame_rng(0, "camera")
            )
        return self._observe(poke=None, travel_m=0.0, vision=vision)

    def poke(self, poke: Poke) -> Frame:
        """Performs one guarded poke and returns the frame at its deepest point.

        The gripper starts at ``poke.start_pose`` (its approach axis through the target,
        well back from it), moves along its approach axis until the grasp force reaches the
        threshold (or the travel limit), waits for the object to settle, observes, backs off
        out of contact and lets the object return to rest (simulated with
        ``MotionConfig.simulate_return``, else placed there). The free-space part of the
        approach is done in one move to just short of the first contact (found by casting
        the object's and the environment's vertices at each other along the approach); that
        is what a slow approach through free space would reach, in a fraction of the steps.

        Raises:
            TypeError: If ``poke`` is not a :class:`~tacgraph_gym.sim.pokes.Poke`.
            ValueError: If its target is not above the environment.
            RuntimeError: Before :meth:`reset`, or if the start pose touches the environment.
        """
        self._check_episode()
        if not isinstance(poke, Poke):
            raise TypeError(
                f"poke must be a Poke (see Poke.from_action), got {type(poke).__name__}"
            )
        motion = self.config.motion
        direction = poke.direction_world
        world_T_gripper = poke.start_pose(self._surface_point(poke.target_xy_m))
        self._teleport(world_T_gripper)
        if self._sim.closest_distance("object", "environment", 0.01) < 0.002:
            raise RuntimeError("the poke's start pose touches the environment")
        travel_max = POKE_START_DISTANCE_M + poke.travel_limit_m
        skip = self._skip_free_space(
            world_T_gripper, direction, travel_max, "environment", motion.poke_standoff_m, 0.001
        )
        guarded = self._guarded_move(
            direction,
            travel_max - skip,
            stop=lambda s: bool(np.linalg.norm(s.grasp_wrench[:3]) >= poke.force_threshold_n),
            obstacle="environment",
            force_scale_n=poke.force_threshold_n,
        )
        self._settle()
        frame = self._observe(poke=poke, travel_m=skip + guarded, vision=None)
        if motion.simulate_return:
            self._move_to(world_T_gripper[:3, 3], motion.fast_speed_m_s)
            self._settle(until_rest=True)
            self._teleport(self._home_T)
        else:
            self._teleport(self._home_T, in_hand_T=np.eye(4))
        return frame

    def _skip_free_space(
        self,
        world_T_gripper: np.ndarray,
        direction: np.ndarray,
        distance_m: float,
        obstacle: str,
        standoff_m: float,
        clear_m: float,
        whole: bool = False,
    ) -> float:
        """Teleports gripper and object along ``direction`` through the free space before a move.

        What a move through free space would reach, without its steps: the object goes to
        ``standoff_m`` short of its first touch of ``obstacle`` (found by casting the meshes'
        vertices at each other along the direction,
        :func:`tacgraph_gym.sim.pokes.free_travel_m`), at most ``distance_m``; with ``whole``,
        all of ``distance_m`` when the object touches nothing on the way. Vertex rays can
        miss an edge-on-edge first touch, so the skip backs off by 2 mm until the object is
        more than ``clear_m`` from the obstacle.

        Args:
            world_T_gripper: (4, 4) the gripper's pose, moved in place.
            direction: (3,) unit direction, world frame.
            distance_m: The move's length, m.
            obstacle: ``"environment"`` or ``"fixture"``.
            standoff_m: How far short of the first touch the skip stops, m.
            clear_m: The least distance to the obstacle after the skip, m.
            whole: Skip the whole move when nothing is in the way.

        Returns:
            The distance skipped, m.
        """
        mesh = self.environment.mesh if obstacle == "environment" else self.fixture.mesh
        free_m, _ = free_travel_m(self.object.mesh, self._sim.pose("object"), mesh, direction)
        if whole and free_m > distance_m + standoff_m:
            skip = distance_m
        else:
            skip = max(0.0, min(free_m, distance_m) - standoff_m)
        start_m = world_T_gripper[:3, 3].copy()
        while True:
            world_T_gripper[:3, 3] = start_m + direction * skip
            self._teleport(world_T_gripper)
            if skip == 0.0 or self._sim.closest_distance("object", obstacle, 0.002) > clear_m:
                return skip
            skip = max(0.0, skip - 0.002)

    def insert(self, gripper_T_object_rest: np.ndarray) -> InsertionResult:
        """Open-loop insertion from a rest-pose estimate (the paper's protocol); ends the episode.

        The gripper starts over the hole (:func:`~tacgraph_gym.sim.insertion.start_pose`),
        raised until the true object clears the fixture, as a robot coming from above would,
        and descends until the estimated tip reaches the release height or the fixture's
        force passes the limit; :func:`~tacgraph_gym.sim.insertion.insertion_result` judges
        where the object ended up.

        Args:
            gripper_T_object_rest: (4, 4) estimated rest pose o_r.

        Raises:
            ValueError: If the pose is not a rigid transform.
            RuntimeError: Before :meth:`reset`.
        """
        self._check_episode()
        estimate = check_rigid_transform("gripper_T_object_rest", gripper_T_object_rest)
        offset_m = float(np.linalg.norm(estimate[:3, 3]))
        if offset_m > MAX_IN_HAND_M:
            raise ValueError(
                f"gripper_T_object_rest puts the object {offset_m:.3g} m from the gripper; a "
                f"held object is within {MAX_IN_HAND_M} m (metres, gripper frame)"
            )
        cfg = self.config.insertion
        world_T_gripper, rise = start_pose(self.fixture, estimate, cfg)
        self._teleport(world_T_gripper)
        lift = 0.0
        while self._sim.closest_distance("object", "fixture", 0.01) < 0.001 and lift < 0.1:
            world_T_gripper[2, 3] += 0.005
            lift += 0.005
            self._teleport(world_T_gripper)
        descent = rise + lift - cfg.release_height_m
        down = np.array([0.0, 0.0, -1.0])
        skip = self._skip_free_space(
            world_T_gripper, down, descent, "fixture", cfg.standoff_m, 0.0, whole=True
        )
        max_force_n = 0.0

        def over_force(_state: SpringState) -> bool:
            nonlocal max_force_n
            force_world, penetration_m = self._sim.contact_force("object", "fixture")
            self._note_penetration(penetration_m)
            force = float(np.linalg.norm(force_world))
            max_force_n = max(max_force_n, force)
            return force > cfg.force_limit_n

        self._guarded_move(
            down,
            descent - skip,
            stop=over_force,
            obstacle=None,
            speed_m_s=cfg.speed_m_s,
        )
        world_p_vertices = transform_points(self._sim.pose("object"), self._vertices)
        self._check_episode().inserted = True  # over; the scene can still be rendered
        return insertion_result(world_p_vertices, max_force_n, self.fixture, cfg)

    def render_scene(
        self,
        frame: Frame | None = None,
        width_px: int = 640,
        height_px: int = 480,
        camera: CameraConfig | None = None,
        target_world_m: tuple[float, float, float] = (-0.04, 0.0, 0.04),
        estimate_world_T_object: np.ndarray | None = None,
        estimate_contact_world: np.ndarray | None = None,
    ) -> np.ndarray:
        """An RGB image (H, W, 3) uint8 of the cell, with the object and gripper as in ``frame``.

        Rendered on the CPU (TinyRenderer); the simulation state is left untouched.

        With an estimate (either keyword), it is drawn beside the truth in the paper's figure
        colours (:mod:`tacgraph_gym.sim.overlay`): the true object green, outlined, the
        estimated object a yellow-olive copy, outlined, drawn over the truth (nearly opaque
        beside it, a tint over it, so both show where they overlap), the true contact
        (``frame.truth``; none without ``frame``) a red disc and the estimated contact a
        purple one, both on top. The estimate's copy of the object is visual only (no
        collision) and waits far off-camera between renders; it is created by the first such
        call, so a world that never draws an estimate is unchanged.

        Args:
            frame: The frame to show (default: the current state).
            width_px: Image width.
            height_px: Image height.
            camera: Viewpoint (distance, yaw, pitch); its resolution and field of view are
                replaced.
            target_world_m: (3,) m, world frame, where the camera looks.
            estimate_world_T_object: (4, 4) estimated object pose o_t, or None.
            estimate_contact_world: (3,) m estimated contact point c_t, world frame, or None.
        """
        self._check_episode(after_insertion=True)
        overlay = estimate_world_T_object is not None or estimate_contact_world is not None
        if estimate_world_T_object is not None:
            estimate_world_T_object = check_rigid_transform(
                "estimate_world_T_object", estimate_world_T_object
            )
        if estimate_contact_world is not None:
            estimate_contact_world = check_finite(
                "estimate_contact_world", estimate_contact_world, (3,)
            )
        view_of = self.scene_camera(width_px, height_px, camera, target_world_m)
        if overlay:
            self._add_estimate_visuals()  # before the state is saved: restoring needs the bodies
        # PyBullet's own snapshot, restored bit for bit: putting the object back through a 4x4
        # pose rounds its quaternion's last bits, and the physics after a render would then
        # differ from the physics without one.
        saved_gripper, saved_state = self._world_T_gripper, self._sim.save_state()
        if frame is not None:
            self._world_T_gripper = frame.world_T_gripper
            self._sim.set_pose("object", frame.truth.world_T_object)
        try:
            self._place_gripper_visuals()
            view, projection = view_of.view, view_of.projection
            if overlay:
                truth_contact = None if frame is None else frame.truth.contact_point_world
                rgb = self._render_with_estimate(
                    view_of,
                    estimate_world_T_object,
                    estimate_contact_world,
                    truth_contact,
                )
            else:
                rgb, _, _ = self._sim.camera_image(view, projection, width_px, height_px)
        finally:
            self._world_T_gripper = saved_gripper
            self._sim.restore_state(saved_state)
        return rgb

    def scene_camera(
        self,
        width_px: int = 640,
        height_px: int = 480,
        camera: CameraConfig | None = None,
        target_world_m: tuple[float, float, float] = (-0.04, 0.0, 0.04),
    ) -> CameraView:
        """The camera :meth:`render_scene` renders with, for the same arguments."""
        camera = camera or CameraConfig(distance_m=0.3, yaw_deg=70.0, pitch_deg=-20.0)
        camera = replace(camera, resolution_px=(height_px, width_px), fov_deg=40.0)
        view, projection = view_projection(camera, target_world_m)
        return CameraView(view, projection, (width_px, height_px))

    def _render_with_estimate(
        self,
        camera: CameraView,
        world_T_estimate: np.ndarray | None,
        estimate_contact: np.ndarray | None,
        truth_contact: np.ndarray | None,
    ) -> np.ndarray:
        """The truth, then the estimate with the true object moved away, composed in one image.

        The fingers and the palm are see-through: both objects are rendered without them, and
        a render with them (the gripper's own pixels) is blended in at half strength, so an
        object the fingers hide still shows.
        """
        sim, (width_px, height_px) = self._sim, camera.size_px
        view, projection = camera.view, camera.projection
        object_id = sim.body_id("object")
        object_rgba = self._object_rgba
        assert object_rgba is not None, "render_scene adds the estimate's visuals first"
        gripper = ("finger_left", "finger_right", "palm")
        sim.set_color("object", rgba(TRUTH_RGB))
        try:
            with_gripper, _, seg = sim.camera_image(view, projection, width_px, height_px)
            gripper_mask = np.isin(seg, [sim.body_id(name) for name in gripper])
            for name in gripper:  # render_scene puts them back
                sim.set_pose(name, _PARKED_T)
            truth_rgb, _, truth_seg = sim.camera_image(view, projection, width_px, height_px)
            estimate_rgb, ghost = truth_rgb, np.zeros(truth_seg.shape, bool)
            if world_T_estimate is not None:
                sim.set_pose("object", _PARKED_T)  # render_scene puts it back
                sim.set_pose("estimate_object", world_T_estimate)
                estimate_rgb, _, estimate_seg = sim.camera_image(
                    view, projection, width_px, height_px
                )
                ghost = estimate_seg == sim.body_id("estimate_object")
        finally:
            sim.set_color("object", object_rgba)
        composed = compose(
            camera,
            truth_rgb,
            truth_seg == object_id,
            estimate_rgb,
            ghost,
            truth_contact,
            estimate_contact,
        )
        blend = 0.5 * with_gripper[gripper_mask] + 0.5 * composed[gripper_mask]
        composed[gripper_mask] = np.round(blend).astype(np.uint8)
        return composed

    def current_truth(self) -> Truth:
        """Ground truth now, without rendering the pads (for tests and debugging)."""
        self._check_episode()
        return self._truth()

    def close(self) -> None:
        """Releases the simulator. Safe to call twice."""
        if not self._closed:
            self._sim.close()
            self._closed = True

    def __enter__(self) -> TactileWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def max_penetration_m(self) -> float:
        """Deepest penetration of the object into the environment or fixture since reset, m.

        Sampled every few steps of each move, and at every observation.
        """
        return self._check_episode().max_penetration_m

    @property
    def gap_m(self) -> float:
        """Distance between the undeformed gels in the current grasp, m."""
        return self._check_episode().grasp.gap_m

    # ------------------------------------------------------------------------- physics
    def _step(self) -> None:
        """One simulator step with the spring's wrench applied."""
        state, com = self._spring_state()
        self._sim.apply_wrench("object", state.force_world, state.torque_com_world, com)
        self._sim.step()
        self._last_state = state

    def _spring_state(self) -> tuple[SpringState, np.ndarray]:
        """The spring now, and the object's (3,) centre of mass, m, world frame."""
        sim = self._sim
        world_T_object, com = sim.pose_and_center_of_mass("object")
        state = self._spring.state(
            self._world_T_gripper,
            world_T_object,
            self._check_episode().grasp.gripper_T_object_rest,
            com,
            sim.velocity("object"),
            self._gripper_velocity,
        )
        return state, com

    def _teleport(self, world_T_gripper: np.ndarray, in_hand_T: np.ndarray | None = None) -> None:
        """Moves gripper and object together through free space, as a slow transfer would.

        The object keeps its current in-hand displacement (pass ``in_hand_T`` to set it, as
        a new grasp does), so a poke that did not let the object return to rest shows.
        """
        rest = self._check_episode().grasp.gripper_T_object_rest
        if in_hand_T is None:
            in_hand_T = invert_pose(self._world_T_gripper) @ self._sim.pose("object")
            in_hand_T = in_hand_T @ invert_pose(rest)
        self._world_T_gripper = world_T_gripper.copy()
        self._gripper_velocity = (np.zeros(3), np.zeros(3))
        self._sim.set_pose("object", world_T_gripper @ in_hand_T @ rest)

    def _guarded_move(
        self,
        direction: np.ndarray,
        distance_m: float,
        stop: Callable[[SpringState], bool],
        obstacle: str | None,
        speed_m_s: float | None = None,
        force_scale_n: float = 3.0,
    ) -> float:
        """Translates the gripper along ``direction`` until ``stop(spring_state)`` or the distance.

        Near ``obstacle`` the speed drops to the slow speed as the grasp force approaches
        ``force_scale_n``; ``speed_m_s`` replaces the fast speed.

        Returns:
            The distance travelled, m.
        """
        motion = self.config.motion
        dt = self.config.time_step_s
        travelled = 0.0
        fast = speed_m_s or motion.fast_speed_m_s
        speed = fast
        step_index = 0
        # Every step moves at least the slow speed's distance: a bound, not a guess.
        slowest = min(fast, motion.slow_speed_m_s)
        most_steps = int(np.ceil(distance_m / (slowest * dt))) + 10
        while travelled < distance_m:
            if step_index > most_steps:
                raise RuntimeError(
                    f"guarded move of {distance_m * 1e3:.1f} mm did not finish in "
                    f"{most_steps} simulator steps (moved {travelled * 1e3:.1f} mm); check "
                    "MotionConfig's speeds and WorldConfig.time_step_s"
                )
            if obstacle is not None and step_index % 5 == 0:
                near = self._sim.closest_distance("object", obstacle, motion.slow_zone_m)
                self._note_penetration(-near)
                # Touch down slowly, then let the speed follow the force still to go: fast
                # while sliding with little force, slow as the threshold nears.
                speed = fast
                if near < motion.slow_zone_m:
                    force = np.linalg.norm(self._last_state.grasp_wrench[:3]) if step_index else 0.0
                    remaining = max(0.0, 1.0 - force / force_scale_n)
                    speed = motion.slow_speed_m_s + (fast - motion.slow_speed_m_s) * remaining**2
                    if force < 0.2:
                        speed = motion.slow_speed_m_s
            ds = min(speed * dt, distance_m - travelled)
            self._world_T_gripper[:3, 3] += direction * ds
            self._gripper_velocity = (direction * ds / dt, np.zeros(3))
            self._step()
            travelled += ds
            step_index += 1
            if stop(self._last_state):
                break
        self._gripper_velocity = (np.zeros(3), np.zeros(3))
        return travelled

    def _move_to(self, position_m: np.ndarray, speed_m_s: float) -> None:
        delta = np.asarray(position_m) - self._world_T_gripper[:3, 3]
        distance = float(np.linalg.norm(delta))
        if distance > 0:
            self._guarded_move(delta / distance, distance, lambda s: False, None, speed_m_s)

    def _settle(self, until_rest: bool = False) -> None:
        """Holds the gripper still until the object stops moving (and, optionally, is at rest)."""
        motion = self.config.motion
        for step_index in range(motion.max_settle_steps):
            self._step()
            if step_index < 10:
                continue
            linear, angular = self._sim.velocity("object")
            still = (
                np.linalg.norm(linear) < motion.settle_speed_m_s
                and np.linalg.norm(angular) < motion.settle_angular_rad_s
            )
            if until_rest:
                delta = self._last_state.in_hand_T
                still = (
                    still
                    and np.linalg.norm(delta[:3, 3]) < 1e-6
                    and np.trace(delta[:3, :3]) > 3.0 - 1e-10  # angle below ~1e-5 rad
                )
            if still:
                return

    # ------------------------------------------------------------------------- observation
    def _note_penetration(self, depth_m: float) -> None:
        episode = self._check_episode()
        episode.max_penetration_m = max(episode.max_penetration_m, float(depth_m))

    def _truth(self) -> Truth:
        # Contact points are only refreshed by a simulation step; after a teleport (reset,
        # or the move home) detect them anew, or a previous episode's contact would show.
        self._sim.detect_collisions()
        state, _ = self._spring_state()
        contact = self._sim.contacts("object", "environment")
        fixture = self._sim.contacts("object", "fixture")
        self._note_penetration(max(contact.max_penetration_m, fixture.max_penetration_m))
        if fixture.count and not contact.count:
            contact = fixture
        in_contact = contact.count > 0 and np.linalg.norm(contact.force_world) > 1e-6
        return Truth(
            gripper_T_object_rest=self._check_episode().grasp.gripper_T_object_rest.copy(),
            world_T_object=self._sim.pose("object"),
            in_hand_T=state.in_hand_T,
            contact_point_world=contact.point_world if in_contact else None,
            contact_force_world=contact.force_world if in_contact else None,
            grasp_wrench=state.grasp_wrench if in_contact else np.zeros(6),
        )

    def _observe(self, poke: Poke | None, travel_m: float, vision: np.ndarray | None) -> Frame:
        episode = self._check_episode()
        truth = self._truth()
        gripper_T_object = invert_pose(self._world_T_gripper) @ truth.world_T_object
        left, right = self._pads.render(
            gripper_T_object,
            truth.in_hand_T,
            episode.grasp.gap_m,
            self._frame_rng(episode.t, "pads"),
        )
        if poke is not None and self.config.pad_stream_frames > 1:
            left, right = self._with_stream(left, right, truth, episode.grasp.gap_m, episode.t)
        frame = Frame(
            t=episode.t,
            world_T_gripper=self._world_T_gripper.copy(),
            left=left,
            right=right,
            vision_points_world=vision,
            truth=truth,
            poke=poke,
            travel_m=float(travel_m),
            gripper_gap_m=float(episode.grasp.gap_m),
        )
        episode.t += 1
        return frame

    def _with_stream(
        self, left: PadReading, right: PadReading, truth: Truth, gap_m: float, t: int
    ) -> tuple[PadReading, PadReading]:
        """The readings with the images streamed before them (see ``pad_stream_frames``)."""
        return with_pad_stream(
            self._pads,
            left,
            right,
            truth.in_hand_T,
            truth.gripper_T_object_rest,
            gap_m,
            self.config.pad_stream_frames,
            self._frame_rng(t, "stream"),
        )

    def _frame_rng(self, t: int, stream: str) -> np.random.Generator:
        """The sensor noise of one (episode seed, step, sensor).

        Each has its own stream, so rendering more or less never changes the grasp or the
        physics (nor the observed images: the streamed ones draw from their own).
        """
        code = {"pads": 1, "camera": 2, "stream": 3}[stream]
        return np.random.default_rng([self._check_episode().seed, t, code])

    # ------------------------------------------------------------------------- helpers
    def _object_points_world(
        self, world_T_gripper: np.ndarray, gripper_T_object: np.ndarray
    ) -> np.ndarray:
        return transform_points(world_T_gripper @ gripper_T_object, self._vertices)

    def _surface_point(self, xy: tuple[float, float]) -> np.ndarray:
        """The environment's top surface under (x, y), world frame."""
        top = self.environment.mesh.bounds[1, 2] + 0.05
        hits, _, _ = self.environment.mesh.ray.intersects_location(
            [[xy[0], xy[1], top]], [[0.0, 0.0, -1.0]], multiple_hits=False
        )
        if len(hits) == 0:
            raise ValueError(f"poke target {tuple(xy)} is not above the environment")
        return hits[0]

    def _add_gripper_visuals(self) -> None:
        cfg = self.config.gripper
        length = cfg.finger_length_m
        half = (cfg.finger_width_m / 2, cfg.finger_thickness_m / 2, length / 2)
        for side in ("left", "right"):
            self._sim.add_visual_box(f"finger_{side}", half, (0.25, 0.25, 0.28, 1.0))
        self._sim.add_visual_box(
            "palm", (cfg.finger_width_m / 2, 0.045, cfg.palm_thickness_m / 2), (0.2, 0.2, 0.22, 1.0)
        )

    def _add_estimate_visuals(self) -> None:
        """Creates, once, the visual-only copy of the object that draws an estimate.

        A body without a collision shape never enters the physics.
        """
        if self._object_rgba is not None:
            return
        self._object_rgba = self._sim.color("object")  # put back after each such render
        self._sim.add_visual_mesh("estimate_object", self.object.mesh, rgba(ESTIMATE_RGB))
        self._sim.set_pose("estimate_object", _PARKED_T)

    def _place_gripper_visuals(self) -> None:
        """Puts fingers and palm where the gripper is (only needed for images)."""
        cfg = self.config.gripper
        gap = self._check_episode(after_insertion=True).grasp.gap_m
        z_mid = cfg.fingertip_z_m - cfg.finger_length_m / 2
        for side, sign in (("left", -1.0), ("right", 1.0)):
            y = sign * (gap / 2 + cfg.finger_thickness_m / 2)
            self._sim.set_pose(
                f"finger_{side}", self._world_T_gripper @ make_pose(translation_m=[0, y, z_mid])
            )
        z_palm = cfg.palm_z_m - cfg.palm_thickness_m / 2
        self._sim.set_pose("palm", self._world_T_gripper @ make_pose(translation_m=[0, 0, z_palm]))

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this TactileWorld is closed; create a new one")

    def _check_episode(self, after_insertion: bool = False) -> _Episode:
        """The current episode; refuses a closed world, or one without a grasp.

        An episode that its insertion ended is refused too, unless ``after_insertion``: its
        scene may still be drawn.
        """
        self._check_open()
        if self._episode is None or (self._episode.inserted and not after_insertion):
            raise RuntimeError("no grasp: call reset() first (an insertion ends the episode too)")
        return self._episode


@dataclass
class _Episode:
    """Mutable per-episode state: the grasp, the step counter, the worst penetration."""

    seed: int
    grasp: Grasp
    t: int = 0
    max_penetration_m: float = 0.0
    inserted: bool = False
