"""The object's surface samples that h2 and the contact guess work on."""

from __future__ import annotations

import numpy as np
import trimesh

from estimation.geometry.metrics import surface_points
from estimation.geometry.sdf import ExactSignedDistance
from estimation.validate import check_int


def penetration_samples(
    mesh: trimesh.Trimesh, area_count: int, max_vertices: int, seed: int = 0
) -> tuple[np.ndarray, int]:
    """h2's object samples: ``area_count`` points spread by area, then the mesh's vertices.

    The deepest point of a polyhedral surface in any direction is one of its vertices, so
    with them h2 sees every corner and rim, which points spread by area miss.

    Args:
        mesh: The object's watertight surface, object frame, m.
        area_count: Points spread uniformly by area (``surface_points``).
        max_vertices: The most vertices taken; a mesh with more gives a random subset drawn
            with ``seed`` (0: none).
        seed: Seed of both samplers (private generators: the global RNG is untouched).

    Returns:
        (N, 3) m, object frame: the area samples first, then the vertices; and the number
        of area samples (the first rows).

    Raises:
        ValueError: For a negative or non-integer ``max_vertices``.
    """
    check_int("max_vertices", max_vertices, 0)
    area = surface_points(mesh, area_count, seed)
    vertices = np.asarray(mesh.vertices, dtype=float)
    if len(vertices) > max_vertices:
        chosen = np.random.default_rng(seed).choice(len(vertices), max_vertices, replace=False)
        vertices = vertices[np.sort(chosen)]
    return np.concatenate([area, vertices]), len(area)


def contact_guess(
    world_p: np.ndarray,
    value: np.ndarray,
    gradient: np.ndarray,
    area_count: int,
    environment_sdf: ExactSignedDistance,
) -> np.ndarray:
    """c_t's initial guess: the area sample deepest into (or closest to) the environment.

    That sample projected onto the environment's surface along its SDF gradient. Only the
    area samples take part (the vertices are h2's), and where none has a value (no sample
    within the broad phase's grid), their exact distances are asked for.

    Args:
        world_p: (N, 3) m, the object samples in the world (area samples first).
        value: (N,) m, their environment SDF values (+inf off the broad phase's grid).
        gradient: (N, 3) the SDF's gradients there.
        area_count: How many of the first samples are area samples.
        environment_sdf: The exact environment SDF, for the fallback.

    Returns:
        (3,) m, world frame.
    """
    world_p, value, gradient = world_p[:area_count], value[:area_count], gradient[:area_count]
    if not np.isfinite(value).any():  # contact reported, but no sample near: ask exactly
        value, gradient = environment_sdf.value_and_gradient(world_p)
    index = int(np.argmin(value))
    return world_p[index] - value[index] * gradient[index]
