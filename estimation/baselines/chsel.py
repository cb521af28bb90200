"""The CHSEL baseline (Zhong et al., RSS 2023) through its official package, ``chsel``.

CHSEL registers a semantic point cloud to an object SDF: known-surface points must lie on the
surface, free points must lie outside the object; gradient-based registration of a batch of
transforms is followed by a quality-diversity search (CMA-MEGA) over their archive. Here
(paper section VI-A): the surface points are the t = 0 point cloud; at every step, points on
the environment's surface near the object, moved into the grasp frame (by (g_t δ_t)⁻¹, the
frame in which the object sits at o_r), are added as free points; the reset and each update
run 2 CHSEL iterations, warm-started from the previous step's transforms and archive elites.
The batch starts from TacGraph's initial particles (the same heuristic and ICP, called the
same way).
Contact is labelled as for ICP (:func:`estimation.baselines.icp.closest_point_contact`).

CHSEL works in the convention "world to link": ``object_T_gripper = o_r⁻¹`` here, the grasp
frame standing for CHSEL's world. Its SDF is the project's own cached grid of the object,
wrapped as a ``pytorch_volumetric`` SDF (the same values TacGraph's factors see). CHSEL draws
from numpy's and torch's global generators; each call runs under generators seeded from the
estimator's own ``numpy.random.Generator`` and restores the global state afterwards, so the
same seed gives the same estimate and nothing outside is disturbed.

Needs the optional extra: ``pip install -e ".[baselines]"`` (``chsel``, ``pytorch_volumetric``;
their Open3D needs the system library ``libusb-1.0-0`` on Debian).
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from estimation.baselines.icp import closest_point_contact
from estimation.config_checks import check_fields
from estimation.geometry.metrics import surface_points
from estimation.geometry.sdf import ExactSignedDistance, SdfConfig, SignedDistanceField
from estimation.geometry.se3 import invert_pose, transform_points
from estimation.interface import Estimate, Estimator, Observation, Particle, Scene
from estimation.tacgraph.particles import ParticleConfig, initial_particles
from estimation.validate import check_number, check_positive, check_positive_int

__all__ = ["INSTALL_HINT", "Chsel", "ChselConfig"]

INSTALL_HINT = 'pip install -e ".[baselines]"'
#: The fewest transforms CHSEL is given (its re-initialisation needs two elites of a fifth).
_MIN_BATCH = 10


@dataclass(frozen=True)
class ChselConfig:
    """The CHSEL baseline's settings. SI units.

    Attributes:
        particles: Transforms CHSEL registers (TacGraph's K, from the same initialisation).
        iterations: CHSEL iterations per update (the paper: 2).
        qd_iterations: Quality-diversity iterations per CHSEL iteration (CHSEL's default 100).
        max_points: Surface points: a random subset of the t = 0 cloud of this many.
        free_points: Environment surface points added as free points per step.
        free_radius_m: They are drawn within this distance of the object's estimated bounding
            sphere (the rest of the environment cannot touch it).
        resolution_m: CHSEL's voxel resolution (duplicate removal, free-space voxels, and its
            surface threshold).
        object_samples: Object surface samples searched for the contact point.
        object_sdf: Grid settings of the object's SDF (TacGraph's).
        particle: The initialisation's heuristic (TacGraph's).
    """

    particles: int = 16
    iterations: int = 2
    qd_iterations: int = 100
    max_points: int = 300
    free_points: int = 300
    free_radius_m: float = 0.01
    resolution_m: float = 0.002
    object_samples: int = 400
    object_sdf: SdfConfig = field(default_factory=SdfConfig)
    particle: ParticleConfig = field(default_factory=ParticleConfig)

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type (estimation.config_checks)
        for name in (
            "particles",
            "iterations",
            "qd_iterations",
            "max_points",
            "free_points",
            "object_samples",
        ):
            check_positive_int(f"ChselConfig.{name}", getattr(self, name))
        check_number("ChselConfig.free_radius_m", self.free_radius_m, minimum=0.0)
        check_positive("ChselConfig.resolution_m", self.resolution_m)


def _import_chsel():
    """The optional packages, or an ImportError that says how to install them."""
    try:
        import chsel
        import pytorch_volumetric
        import torch
    except ImportError as error:  # Open3D without libusb-1.0 fails here too
        raise ImportError(
            f"the 'chsel' estimator needs the optional extra 'baselines': {INSTALL_HINT} "
            f"(on Debian, Open3D also needs: apt-get install libusb-1.0-0); import failed: {error}"
        ) from error
    return chsel, pytorch_volumetric, torch


def _torch_sdf(pv: Any, torch: Any, field: SignedDistanceField, mesh: trimesh.Trimesh) -> Any:
    """Our grid SDF of the object as a ``pytorch_volumetric.ObjectFrameSDF``.

    Values and gradients come from the grid; autograd goes through the gradient, as in
    pytorch_volumetric's own SDFs.
    """
    bounds = np.asarray(mesh.bounds, float)

    class GridSdf(pv.ObjectFrameSDF):
        def __call__(self, points_in_object_frame, compute_grad=True):
            if compute_grad:
                return self.apply(points_in_object_frame)
            values, _ = _evaluate(points_in_object_frame, with_gradient=False)
            return values, None

        @staticmethod
        def forward(ctx, points_in_object_frame):
            values, gradients = _evaluate(points_in_object_frame, with_gradient=True)
            ctx.save_for_backward(gradients)
            ctx.num_inputs = 1
            return values, gradients

        def surface_bounding_box(self, padding=0.0, padding_ratio=0.0):
            extent = bounds[1] - bounds[0]
            grow = padding + padding_ratio * extent
            return torch.tensor(np.stack([bounds[0] - grow, bounds[1] + grow], axis=1))

    def _evaluate(points, with_gradient: bool):
        flat = points.detach().reshape(-1, 3).cpu().numpy().astype(np.float64)
        if with_gradient:
            values, gradients = field.value_and_gradient(flat)
        else:
            values, gradients = field.value(flat), None
        shape = points.shape[:-1]
        values = torch.as_tensor(values.reshape(shape), dtype=points.dtype)
        if gradients is not None:
            gradients = torch.as_tensor(gradients.reshape((*shape, 3)), dtype=points.dtype)
        return values, gradients

    with warnings.catch_warnings():
        # pytorch_volumetric's SDFs are autograd Functions used as instances (its own are too);
        # torch warns about instantiating one.
        warnings.simplefilter("ignore", DeprecationWarning)
        return GridSdf()


class Chsel(Estimator):
    """The CHSEL baseline. See the module docstring.

    Args:
        config: Its settings.

    Raises:
        ImportError: Without the ``baselines`` extra (the message says how to install it).
    """

    name = "chsel"

    def __init__(self, config: ChselConfig = ChselConfig()):
        super().__init__()
        if not isinstance(config, ChselConfig):
            raise ValueError(f"config must be a ChselConfig, got {type(config).__name__}")
        self.config = config
        self._chsel, self._pv, self._torch = _import_chsel()

    # ------------------------------------------------------------------------- reset
    def _reset(self, scene: Scene, observation: Observation, rng: np.random.Generator) -> Estimate:
        cfg = self.config
        chsel, torch = self._chsel, self._torch
        self._rng = rng
        self._environment_mesh = scene.environment_mesh
        self._environment_sdf = ExactSignedDistance(scene.environment_mesh)
        self._object_samples = surface_points(scene.object_mesh, cfg.object_samples)
        self._radius_m = float(np.linalg.norm(scene.object_mesh.extents) / 2)
        self._center_object = np.asarray(scene.object_mesh.bounds, float).mean(axis=0)
        self._t = 0

        object_sdf, points, seeds = initial_particles(
            scene, observation, rng, cfg.particles, cfg.max_points, cfg.object_sdf, cfg.particle
        )
        self._rest_T = np.stack([pose for pose, _ in seeds])
        costs = np.array([cost for _, cost in seeds])
        self._listing = _listing(self._rest_T, costs)
        self._elites = None

        # Surface points and free points together, by semantics: chsel 0.2's constructor
        # fails with surface_pts=/free_pts= (it reads positions.dtype before building them).
        free = self._free_points(observation)
        positions = torch.as_tensor(np.vstack([points, free]), dtype=torch.float32)
        semantics = [chsel.SemanticsClass.SURFACE] * len(points)
        semantics += [chsel.SemanticsClass.FREE] * len(free)
        sdf = _torch_sdf(self._pv, torch, object_sdf, scene.object_mesh)
        resolution = cfg.resolution_m
        # CHSEL's default grid for the object's interior points pads its box by 0.1 m, most of
        # it off our SDF's grid (slow exact distances): two voxels of padding instead, the
        # bounds on whole voxels so that a thin object's mid-plane (the wrench is 6 mm thick)
        # still holds interior grid points.
        bounds = sdf.surface_bounding_box().numpy()
        bounds = np.stack(
            [
                (np.floor(bounds[:, 0] / resolution) - 2) * resolution,
                (np.ceil(bounds[:, 1] / resolution) + 2) * resolution,
            ],
            axis=1,
        )
        query = self._pv.VoxelGrid(resolution, bounds, dtype=torch.float32)
        with self._seeded_globals():
            self._registration = chsel.CHSEL(
                sdf,
                positions=positions,
                semantics=semantics,
                resolution=resolution,
                qd_iterations=cfg.qd_iterations,
                query_voxel_grid=query,
            )
        self._register()
        return self._estimate_from(observation)

    # ------------------------------------------------------------------------- update
    def _update(self, observation: Observation) -> Estimate:
        chsel, torch = self._chsel, self._torch
        self._t += 1
        free = self._free_points(observation)
        if len(free):
            semantics = torch.full((len(free),), chsel.SemanticsClass.FREE.value, dtype=torch.long)
            self._registration.update(torch.as_tensor(free, dtype=torch.float32), semantics)
        self._register()
        return self._estimate_from(observation)

    def _register(self) -> None:
        """Runs ``iterations`` CHSEL iterations from the current transforms and archive elites.

        Keeps the finite results, best (lowest RMSE) first.
        """
        cfg = self.config
        chsel, torch = self._chsel, self._torch
        # CHSEL re-draws its batch about the best fifth between iterations, and with fewer
        # than two of them that spread is NaN: keep at least _MIN_BATCH transforms.
        repeat = np.arange(max(len(self._rest_T), _MIN_BATCH)) % len(self._rest_T)
        object_T_gripper = torch.as_tensor(
            np.stack([invert_pose(p) for p in self._rest_T[repeat]]), dtype=torch.float32
        )
        with self._seeded_globals():
            result, self._elites = self._registration.register(
                iterations=cfg.iterations,
                initial_tsf=object_T_gripper,
                low_cost_transform_set=self._elites,
            )
        world_to_link = chsel.solution_to_world_to_link_matrix(result).detach().cpu().numpy()
        rmse = result.rmse.detach().cpu().numpy().astype(float)
        finite = np.isfinite(rmse) & np.all(np.isfinite(world_to_link), axis=(1, 2))
        rest_T = np.stack(
            [
                invert_pose(_rigid(m)) if ok else np.eye(4)
                for m, ok in zip(world_to_link, finite, strict=True)
            ]
        )
        self._trusted = bool(finite.any())
        if self._trusted:
            order = np.argsort(np.where(finite, rmse, np.inf), kind="stable")
            self._rest_T = rest_T[order][: finite.sum()]
            self._listing = _listing(self._rest_T, rmse[order][: finite.sum()])

    # ------------------------------------------------------------------------- helpers
    def _free_points(self, observation: Observation) -> np.ndarray:
        """Environment surface points near the object at this step, grasp frame (m).

        Sampled on the environment faces that come within ``free_radius_m`` of the object's
        bounding sphere at the current best estimate, then moved by (g_t δ_t)⁻¹.
        """
        cfg = self.config
        world_T_hand = observation.world_T_gripper @ observation.in_hand_T
        world_center = transform_points(world_T_hand @ self._rest_T[0], self._center_object[None])[
            0
        ]
        mesh = self._environment_mesh
        reach = self._radius_m + cfg.free_radius_m
        near = _faces_within(mesh, world_center, reach)
        if not near.any():
            return np.zeros((0, 3))
        # Area-uniform on the nearby faces, then only the points within reach: a few large
        # faces (the plate) reach the sphere with most of their area outside it.
        draws = 20 * cfg.free_points
        area = mesh.area_faces * near
        face = self._rng.choice(len(area), draws, p=area / area.sum())
        corners = mesh.triangles[face]
        u, v = self._rng.random((2, draws))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        world_p = corners[:, 0] + u[:, None] * (corners[:, 1] - corners[:, 0])
        world_p += v[:, None] * (corners[:, 2] - corners[:, 0])
        world_p = world_p[np.linalg.norm(world_p - world_center, axis=1) <= reach]
        world_p = world_p[: cfg.free_points]
        return transform_points(invert_pose(world_T_hand), world_p)

    @contextlib.contextmanager
    def _seeded_globals(self):
        """Numpy's and torch's global generators seeded from this estimator's, torch on one thread.

        For the duration only; all restored afterwards. CHSEL and its CMA-ES draw from the
        global generators, and its many small tensor operations run slower on several
        threads than on one (thread contention).
        """
        torch = self._torch
        seed = int(self._rng.integers(2**31 - 1))
        numpy_state = np.random.get_state()  # noqa: NPY002 (CHSEL's own draws, restored)
        threads = torch.get_num_threads()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            np.random.seed(seed)  # noqa: NPY002 (restored below)
            torch.set_num_threads(1)
            try:
                yield
            finally:
                torch.set_num_threads(threads)
                np.random.set_state(numpy_state)  # noqa: NPY002

    def _estimate_from(self, observation: Observation) -> Estimate:
        rest_T = self._rest_T[0]
        world_T_object = observation.world_T_gripper @ observation.in_hand_T @ rest_T
        contact = force = None
        if observation.in_contact:
            contact, force = closest_point_contact(
                world_T_object, self._object_samples, self._environment_sdf, observation
            )
        return Estimate(
            gripper_T_object_rest=rest_T.copy(),
            world_T_object=world_T_object,
            contact_point_world=contact,
            contact_force_world=force,
            rest_covariance=None,
            particles=self._listing,
            trusted=self._trusted,
            t=self._t,
        )


def _faces_within(mesh: trimesh.Trimesh, center: np.ndarray, reach: float) -> np.ndarray:
    """(F,) faces of ``mesh`` that come within ``reach`` of ``center`` (m)."""
    distance = np.linalg.norm(mesh.triangles_center - center, axis=1)
    # A face reaches the sphere if its centre is within reach plus its own circumradius.
    radius = np.linalg.norm(mesh.triangles - mesh.triangles_center[:, None], axis=2).max(axis=1)
    return distance <= reach + radius


def _rigid(matrix: np.ndarray) -> np.ndarray:
    """The nearest rigid transform (CHSEL's float rotations drift from orthonormal)."""
    u, _, vt = np.linalg.svd(matrix[:3, :3])
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = matrix[:3, 3]
    return pose


def _listing(rest_T: np.ndarray, costs: np.ndarray) -> tuple[Particle, ...]:
    """Particles best first; weights ∝ exp(-(cost - best) / spread), spread the cost range."""
    costs = np.asarray(costs, float)
    spread = max(float(np.ptp(costs)), 1e-12)
    weights = np.exp(-(costs - costs.min()) / spread)
    weights /= weights.sum()
    order = np.argsort(costs, kind="stable")
    return tuple(Particle(rest_T[i].copy(), float(costs[i]), float(weights[i])) for i in order)
