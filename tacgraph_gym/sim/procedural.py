"""A seeded family of procedural pegs, split into disjoint training and test sets.

Every peg is a prism: a 2-D profile extruded along the object z axis, with the object-frame
conventions of the built-ins (:mod:`tacgraph_gym.sim.objects`): the tip at z = 0, the peg
along +z, insertion along -z, the profile's centroid at x = y = 0, lengths in metres.

The profiles are regular polygons (3–8 sides), random convex polygons, random stars (star-
shaped polygons with 4–6 points), and L and T sections; a regular or convex profile may carry
a key (a rib) or a notch (a slot) along its longest side, which makes the hole, and so the
insertion, one-way. The tip is flat, chamfered, rounded (a faceted fillet) or slanted (cut by
a plane that rises from the tip to the far side of the profile, as on ``slanted_rectangle``).
Every profile lies within 24 mm of its centroid and the pegs are 72–95 mm long, so each one
fits the 70 mm gripper and the 70 mm fixture with its 5 mm walls.

Each peg is a union of convex solids, so PyBullet gets exact convex parts as for the
built-ins, without V-HACD: the profile is split into convex pieces along its own corners
(:func:`convex_pieces`), and each piece becomes the convex hull of its outlines at a few
heights (the top, and the bottom: flat, lifted onto the slanted plane, or the inset outlines
of the chamfer or fillet). Neighbouring parts share faces, and the mesh is their boolean
union, so it is watertight.

Peg ``i`` of a split is drawn from its own generator, seeded by
``SeedSequence(config.seed, spawn_key=(split_key, i))`` with a different ``split_key`` per
split, so the training and test sets come from disjoint random streams; its profile kind is
``PROFILE_KINDS[i % 5]``, so each set holds every kind about equally often. Their names are
``procedural-train-000`` … ``procedural-train-199`` and ``procedural-test-000`` …
``procedural-test-023``; :func:`tacgraph_gym.sim.objects.load_object` builds them (with the
default :class:`ProceduralPegConfig`) and caches them like the built-ins.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

import mapbox_earcut
import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from shapely.geometry import Polygon

__all__ = [
    "PEG_COUNTS",
    "PROFILE_KINDS",
    "SIDE_FEATURES",
    "SPLITS",
    "TEST_PEG_COUNT",
    "TIP_STYLES",
    "TRAIN_PEG_COUNT",
    "PegSpec",
    "ProceduralPegConfig",
    "build_peg",
    "convex_pieces",
    "draw_peg",
    "is_peg_name",
    "parse_peg_name",
    "peg_name",
    "peg_names",
    "peg_parts",
    "peg_rng",
    "peg_spec",
]

SPLITS = ("train", "test")
TRAIN_PEG_COUNT = 200
TEST_PEG_COUNT = 24
#: How many pegs each split has.
PEG_COUNTS = {"train": TRAIN_PEG_COUNT, "test": TEST_PEG_COUNT}
PROFILE_KINDS = ("regular", "convex", "star", "L", "T")
TIP_STYLES = ("flat", "chamfer", "round", "slant")
SIDE_FEATURES = ("none", "key", "notch")

# The spawn key that tells the splits' random streams apart.
_SPLIT_KEYS = {"train": 0, "test": 1}
_NAME_PATTERN = re.compile(r"procedural-(train|test)-(\d{3})")
# Sections of a rounded tip's fillet (heights between the bottom face and the full outline).
_FILLET_SECTIONS = 4
# A key or notch keeps this far from the ends of its side, m.
_EDGE_MARGIN_M = 0.0015
# No part of a profile is thinner than this, m.
_MIN_FEATURE_M = 0.002
# Profiles drawn before giving up (a few are redrawn: notches by a corner, the largest L).
_MAX_DRAWS = 100
# Polygon corners are this fraction of their even spacing away from it at most; below 0.5
# the corners stay in order round the centre, so the ring is simple.
_ANGLE_JITTER = 0.35
# Areas and cross products (m^2) below this count as zero: degenerate triangles, straight
# corners, pieces a bevel narrows to nothing.
_DEGENERATE_M2 = 1e-14


@dataclass(frozen=True)
class ProceduralPegConfig:
    """The peg family's ranges. Lengths in m, angles in rad; each range is (low, high).

    The defaults suit the default gripper (70 mm opening, 18 x 24 mm pads) and fixture
    (70 x 70 mm block, 5 mm walls, 3 mm clearance): no profile point is farther than
    ``max_radius_m`` from the centroid, so every peg is at most 48 mm across and its hole
    leaves a wall of at least 9 mm.

    Attributes:
        seed: Root entropy of every peg's seed sequence.
        length_range_m: Peg length along z (the longest side where the tip is slanted).
        radius_range_m: Circumradius of regular, convex and star-shaped profiles.
        sides_range: Number of sides of a regular polygon.
        convex_corners_range: Corners drawn for a convex profile (its hull may drop some).
        convex_radius_fraction_range: A convex profile's corners' radii, as fractions of its
            circumradius.
        star_points_range: Points of a star-shaped profile (it has twice as many corners).
        star_tip_fraction_range: A star's outer corners' radii, as fractions of its
            circumradius.
        star_dent_fraction_range: A star's inner corners' radii, as fractions of the radius
            at which the star would turn convex there (the chord between its neighbours).
        bar_length_range_m: Length of each bar of an L or T profile.
        bar_thickness_range_m: Thickness of each bar of an L or T profile.
        chamfer_range_m: Size of a chamfered tip's 45-degree bevel.
        fillet_radius_range_m: Radius of a rounded tip's fillet.
        slant_rise_range_m: How far a slanted tip rises from its lowest to its highest point.
        key_width_range_m: Width of a key along its side.
        key_height_range_m: How far a key stands out of its side.
        notch_width_range_m: Width of a notch along its side.
        notch_depth_range_m: Depth of a notch into the profile.
        feature_probability: Chance that a regular or convex profile carries a key or notch.
        max_radius_m: Largest distance of a profile point from the centroid.
        min_short_side_m: Shortest length of a slanted peg (its side at the slant's top).
    """

    seed: int = 20_240_611
    length_range_m: tuple[float, float] = (0.072, 0.095)
    radius_range_m: tuple[float, float] = (0.010, 0.020)
    sides_range: tuple[int, int] = (3, 8)
    convex_corners_range: tuple[int, int] = (5, 9)
    convex_radius_fraction_range: tuple[float, float] = (0.75, 1.0)
    star_points_range: tuple[int, int] = (4, 6)
    star_tip_fraction_range: tuple[float, float] = (0.8, 1.0)
    star_dent_fraction_range: tuple[float, float] = (0.6, 0.85)
    bar_length_range_m: tuple[float, float] = (0.020, 0.034)
    bar_thickness_range_m: tuple[float, float] = (0.007, 0.012)
    chamfer_range_m: tuple[float, float] = (0.001, 0.0025)
    fillet_radius_range_m: tuple[float, float] = (0.0015, 0.003)
    slant_rise_range_m: tuple[float, float] = (0.004, 0.012)
    key_width_range_m: tuple[float, float] = (0.004, 0.007)
    key_height_range_m: tuple[float, float] = (0.0025, 0.004)
    notch_width_range_m: tuple[float, float] = (0.006, 0.009)
    notch_depth_range_m: tuple[float, float] = (0.003, 0.005)
    feature_probability: float = 0.6
    max_radius_m: float = 0.024
    min_short_side_m: float = 0.060


@dataclass(frozen=True)
class PegSpec:
    """The shape parameters of one peg: everything :func:`peg_parts` needs to build it.

    Attributes:
        name: ``procedural-<split>-<index>``, or ``""`` for a peg drawn outside the sets.
        kind: One of :data:`PROFILE_KINDS`.
        feature: One of :data:`SIDE_FEATURES`.
        tip: One of :data:`TIP_STYLES`.
        profile_xy_m: The profile's corners ((x, y), ...), object xy, m, counter-clockwise;
            a simple polygon whose centroid is the origin.
        length_m: Length along object z (the longest side where the tip is slanted).
        tip_size_m: The chamfer, the fillet radius or the slant's rise; 0 for a flat tip.
        slant_azimuth_rad: Direction in object xy in which a slanted bottom rises; 0 otherwise.
    """

    name: str
    kind: str
    feature: str
    tip: str
    profile_xy_m: tuple[tuple[float, float], ...]
    length_m: float
    tip_size_m: float
    slant_azimuth_rad: float

    def profile(self) -> Polygon:
        """The peg's cross-section above its tip, object xy, m."""
        return Polygon(self.profile_xy_m)


# ---------------------------------------------------------------- names and seeds


def peg_name(split: str, index: int) -> str:
    """The name of peg ``index`` of ``split``, e.g. ``procedural-test-007``."""
    _check_index(split, index)
    return f"procedural-{split}-{index:03d}"


def peg_names(split: str) -> tuple[str, ...]:
    """Every peg name of ``split`` (``"train"`` or ``"test"``), in index order."""
    _check_split(split)
    return tuple(peg_name(split, index) for index in range(PEG_COUNTS[split]))


def is_peg_name(name: object) -> bool:
    """Whether ``name`` is the name of a peg of one of the two sets."""
    if not isinstance(name, str):
        return False
    match = _NAME_PATTERN.fullmatch(name)
    return match is not None and int(match[2]) < PEG_COUNTS[match[1]]


def parse_peg_name(name: str) -> tuple[str, int]:
    """(split, index) of a peg name.

    Raises:
        ValueError: If ``name`` is not ``procedural-train-NNN`` or ``procedural-test-NNN``
            with NNN within the set; the message gives the valid range.
    """
    match = _NAME_PATTERN.fullmatch(name)
    if match is None or int(match[2]) >= PEG_COUNTS[match[1]]:
        ranges = ", ".join(
            f"procedural-{split}-000 … procedural-{split}-{PEG_COUNTS[split] - 1:03d}"
            for split in SPLITS
        )
        raise ValueError(f"unknown procedural peg {name!r}: the pegs are {ranges}")
    return match[1], int(match[2])


def peg_rng(
    split: str, index: int, config: ProceduralPegConfig = ProceduralPegConfig()
) -> np.random.Generator:
    """The generator that peg ``index`` of ``split`` is drawn from; split streams never meet."""
    _check_index(split, index)
    sequence = np.random.SeedSequence(config.seed, spawn_key=(_SPLIT_KEYS[split], index))
    return np.random.default_rng(sequence)


def peg_spec(
    split: str, index: int, config: ProceduralPegConfig = ProceduralPegConfig()
) -> PegSpec:
    """The shape parameters of peg ``index`` of ``split``; the same for the same arguments.

    The kinds take turns (``PROFILE_KINDS[index % 5]``), so every set holds each kind about
    equally often; everything else is drawn from :func:`peg_rng`.
    """
    kind = PROFILE_KINDS[index % len(PROFILE_KINDS)]
    spec = draw_peg(peg_rng(split, index, config), config, kind)
    return dataclasses.replace(spec, name=peg_name(split, index))


def build_peg(
    split: str, index: int, config: ProceduralPegConfig = ProceduralPegConfig()
) -> list[trimesh.Trimesh]:
    """The convex parts, object frame, m, of peg ``index`` of ``split``; their union is the peg."""
    return peg_parts(peg_spec(split, index, config))


# ---------------------------------------------------------------- drawing the shape


def draw_peg(
    rng: np.random.Generator,
    config: ProceduralPegConfig = ProceduralPegConfig(),
    kind: str | None = None,
) -> PegSpec:
    """Draws one peg of the family from ``rng``: of ``kind``, or of a random kind if None.

    A profile that is not a simple polygon (a notch cut through a corner), that has a part
    thinner than 2 mm, or that reaches farther than ``config.max_radius_m`` from its
    centroid, is drawn again from the same generator, so the result depends on ``rng`` alone.

    Raises:
        ValueError: If ``kind`` is not one of :data:`PROFILE_KINDS`.
        RuntimeError: If no drawn profile is sound (ranges that cannot fit ``max_radius_m``).
    """
    if kind is not None and kind not in PROFILE_KINDS:
        raise ValueError(f"kind must be one of {', '.join(PROFILE_KINDS)}, got {kind!r}")
    for _ in range(_MAX_DRAWS):
        drawn_kind = str(rng.choice(PROFILE_KINDS)) if kind is None else kind
        corners_m, feature = _draw_profile(drawn_kind, rng, config)
        # A random turn about z, then the profile's centroid moved onto the z axis.
        turn_rad = float(rng.uniform(0.0, 2 * np.pi))
        cos, sin = np.cos(turn_rad), np.sin(turn_rad)
        corners_m = corners_m @ np.array([[cos, sin], [-sin, cos]])
        if not _is_sound(corners_m, config):
            continue
        corners_m = corners_m - np.asarray(Polygon(corners_m).centroid.coords)
        tip = str(rng.choice(TIP_STYLES))
        tip_size_m, azimuth_rad = _draw_tip(tip, rng, config)
        low_m = config.length_range_m[0]
        if tip == "slant":
            low_m = max(low_m, config.min_short_side_m + tip_size_m)
        return PegSpec(
            name="",
            kind=drawn_kind,
            feature=feature,
            tip=tip,
            profile_xy_m=tuple((float(x), float(y)) for x, y in corners_m),
            length_m=float(rng.uniform(low_m, config.length_range_m[1])),
            tip_size_m=tip_size_m,
            slant_azimuth_rad=azimuth_rad,
        )
    raise RuntimeError(f"no sound peg profile in {_MAX_DRAWS} draws: check the config's ranges")


def _is_sound(corners_m: np.ndarray, config: ProceduralPegConfig) -> bool:
    """Whether a profile is simple, fits ``max_radius_m`` and has no part under 2 mm thick.

    Thin parts are what an opening by half the smallest feature (shrinking, then growing
    back) removes.
    """
    profile = Polygon(corners_m)
    if not profile.is_valid:
        return False
    radii_m = np.linalg.norm(corners_m - np.asarray(profile.centroid.coords), axis=1)
    if radii_m.max() > config.max_radius_m:
        return False
    half_m = _MIN_FEATURE_M / 2
    opened = profile.buffer(-half_m, join_style="mitre", mitre_limit=10.0).buffer(
        half_m, join_style="mitre", mitre_limit=10.0
    )
    return opened.area >= 0.99 * profile.area


def _draw_profile(
    kind: str, rng: np.random.Generator, config: ProceduralPegConfig
) -> tuple[np.ndarray, str]:
    """(N, 2) m counter-clockwise corners of a profile of ``kind``, and its side feature."""
    if kind in ("L", "T"):
        # Bar lengths (a, b) and thicknesses (s, t): the first bar along x, the second along y.
        a_m, b_m = rng.uniform(*config.bar_length_range_m, 2)
        s_m, t_m = rng.uniform(*config.bar_thickness_range_m, 2)
        if kind == "L":
            corners = [(0.0, 0.0), (a_m, 0.0), (a_m, s_m), (t_m, s_m), (t_m, b_m), (0.0, b_m)]
        else:
            neck_m = b_m - s_m  # where the stem meets the bar
            corners = [
                (-t_m / 2, 0.0),
                (t_m / 2, 0.0),
                (t_m / 2, neck_m),
                (a_m / 2, neck_m),
                (a_m / 2, b_m),
                (-a_m / 2, b_m),
                (-a_m / 2, neck_m),
                (-t_m / 2, neck_m),
            ]
        return np.array(corners), "none"
    if kind == "star":
        points = int(rng.integers(*config.star_points_range, endpoint=True))
        radii = np.empty(2 * points)
        radii[0::2] = rng.uniform(*config.star_tip_fraction_range, points)
        chord = np.minimum(radii[0::2], np.roll(radii[0::2], -1)) * np.cos(np.pi / points)
        radii[1::2] = rng.uniform(*config.star_dent_fraction_range, points) * chord
        radius_m = rng.uniform(*config.radius_range_m)
        return _polar_corners(rng, 2 * points, radii * radius_m), "none"
    if kind == "regular":
        sides = int(rng.integers(*config.sides_range, endpoint=True))
        angles = np.arange(sides) * 2 * np.pi / sides
        radius_m = rng.uniform(*config.radius_range_m)
        base = np.column_stack([np.cos(angles), np.sin(angles)]) * radius_m
    else:  # convex
        count = int(rng.integers(*config.convex_corners_range, endpoint=True))
        radius_m = rng.uniform(*config.radius_range_m)
        radii = rng.uniform(*config.convex_radius_fraction_range, count)
        corners_m = _polar_corners(rng, count, radii * radius_m)
        base = corners_m[np.sort(ConvexHull(corners_m).vertices)]
    if rng.random() >= config.feature_probability:
        return base, "none"
    feature = str(rng.choice(SIDE_FEATURES[1:]))
    return _with_side_feature(base, feature, rng, config), feature


def _polar_corners(rng: np.random.Generator, count: int, radii_m: np.ndarray) -> np.ndarray:
    """(count, 2) m corners at jittered, evenly spaced angles: a star-shaped CCW ring."""
    step_rad = 2 * np.pi / count
    jitter = rng.uniform(-_ANGLE_JITTER, _ANGLE_JITTER, count)
    angles = (np.arange(count) + jitter) * step_rad
    return np.column_stack([np.cos(angles), np.sin(angles)]) * radii_m[:, None]


def _with_side_feature(
    base: np.ndarray, feature: str, rng: np.random.Generator, config: ProceduralPegConfig
) -> np.ndarray:
    """The (N, 2) m CCW corners of ``base`` with a key or a notch on its longest side."""
    edges = np.roll(base, -1, axis=0) - base
    lengths_m = np.linalg.norm(edges, axis=1)
    longest = int(np.argmax(lengths_m))
    edge_m = float(lengths_m[longest])
    width_range_m = config.key_width_range_m if feature == "key" else config.notch_width_range_m
    width_m = min(float(rng.uniform(*width_range_m)), edge_m - 2 * _EDGE_MARGIN_M)
    slack_m = max(0.0, edge_m / 2 - width_m / 2 - _EDGE_MARGIN_M)
    centre_m = edge_m / 2 + float(rng.uniform(-slack_m, slack_m))
    along = edges[longest] / edge_m
    outward = np.array([along[1], -along[0]])  # the ring is counter-clockwise
    if feature == "key":
        height_m = float(rng.uniform(*config.key_height_range_m))
    else:
        # A notch leaves at least half the profile's depth behind it.
        depth_m = -float(((base - base[longest]) @ outward).min())
        height_m = -min(float(rng.uniform(*config.notch_depth_range_m)), depth_m / 2)
    mouth_m = [centre_m - width_m / 2, centre_m + width_m / 2]
    mouth = base[longest] + np.outer(mouth_m, along)
    side = np.vstack([mouth[0], mouth + height_m * outward, mouth[1]])
    return np.vstack([base[: longest + 1], side, base[longest + 1 :]])


def _draw_tip(
    tip: str, rng: np.random.Generator, config: ProceduralPegConfig
) -> tuple[float, float]:
    """(tip size in m, slant azimuth in rad) of a tip style; zeros where they do not apply."""
    if tip == "chamfer":
        return float(rng.uniform(*config.chamfer_range_m)), 0.0
    if tip == "round":
        return float(rng.uniform(*config.fillet_radius_range_m)), 0.0
    if tip == "slant":
        rise_m = float(rng.uniform(*config.slant_rise_range_m))
        return rise_m, float(rng.uniform(-np.pi, np.pi))
    return 0.0, 0.0


# ---------------------------------------------------------------- building the solid


def peg_parts(spec: PegSpec) -> list[trimesh.Trimesh]:
    """The convex parts of a peg, object frame, m: one hull per convex piece of the profile.

    The profile is cut into convex pieces (:func:`convex_pieces`). Each part is the hull of
    its piece's outlines at a few heights: the top (z = length) and the bottom, which is the
    piece itself for a flat tip, the piece lifted onto the slanted plane for a slanted tip, and
    the piece within the profile's inset outlines (by the chamfer, or along the fillet's
    quarter circle) for a chamfered or rounded tip. The union of the parts is the peg.
    """
    corners_m = np.array(spec.profile_xy_m)
    profile = Polygon(corners_m)
    direction = np.array([np.cos(spec.slant_azimuth_rad), np.sin(spec.slant_azimuth_rad)])
    along_m = corners_m @ direction
    parts = []
    for piece in convex_pieces(corners_m):
        xy = corners_m[piece]
        outlines = [np.column_stack([xy, np.full(len(xy), spec.length_m)])]
        if spec.tip == "slant":
            rise = (xy @ direction - along_m.min()) / (along_m.max() - along_m.min())
            outlines.append(np.column_stack([xy, spec.tip_size_m * rise]))
        else:
            for z_m, inset_m in _bevel_levels(spec):
                ring = _inset_piece(Polygon(xy), profile, inset_m)
                if ring is not None:
                    outlines.append(np.column_stack([ring, np.full(len(ring), z_m)]))
        parts.append(trimesh.convex.convex_hull(np.vstack(outlines)))
    return parts


def convex_pieces(corners_m: np.ndarray) -> list[np.ndarray]:
    """Splits a simple polygon into convex pieces that meet along shared corners.

    The polygon is triangulated (ear cutting), then neighbouring pieces are merged while the
    merged piece stays convex (Hertel–Mehlhorn). The pieces are index arrays into the
    polygon's own corners, so neighbours share their edges exactly and the union of their
    prisms has no slivers.

    Args:
        corners_m: (N, 2) corners, counter-clockwise, m.

    Returns:
        Index arrays into ``corners_m``, each a convex polygon's corners, counter-clockwise.
    """
    corners_m = np.asarray(corners_m, dtype=float)
    triangles = mapbox_earcut.triangulate_float64(
        corners_m, np.array([len(corners_m)], dtype=np.uint32)
    ).reshape(-1, 3)
    pieces = []
    for triangle in triangles:
        area2_m2 = _turn_m2(*corners_m[triangle])
        if abs(area2_m2) > _DEGENERATE_M2:
            pieces.append([int(i) for i in (triangle if area2_m2 > 0 else triangle[::-1])])
    merged = True
    while merged:
        merged = False
        for a in range(len(pieces)):
            for b in range(a + 1, len(pieces)):
                joined = _joined(pieces[a], pieces[b])
                if joined is not None and _is_convex(corners_m[joined]):
                    pieces[a] = joined
                    del pieces[b]
                    merged = True
                    break
            if merged:
                break
    return [np.array(piece, dtype=int) for piece in pieces]


def _joined(first: list[int], second: list[int]) -> list[int] | None:
    """The ring of two CCW index rings that share an edge (i -> j in one, j -> i in the other)."""
    for k in range(len(first)):
        i, j = first[k], first[(k + 1) % len(first)]
        for m in range(len(second)):
            if second[m] == j and second[(m + 1) % len(second)] == i:
                # first from j round to i, then second from i round to j, without i and j.
                head = first[k + 1 :] + first[: k + 1]
                tail = second[m + 1 :] + second[: m + 1]
                return head + tail[1:-1]
    return None


def _is_convex(ring_m: np.ndarray) -> bool:
    """Whether a CCW ring never turns clockwise (straight corners allowed)."""
    following = np.roll(ring_m, -1, axis=0)
    after = np.roll(ring_m, -2, axis=0)
    turns = [_turn_m2(a, b, c) for a, b, c in zip(ring_m, following, after, strict=True)]
    return min(turns) > -_DEGENERATE_M2


def _turn_m2(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Cross product of (b - a) and (c - b), m^2: positive for a left turn at b."""
    return float((b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]))


def _bevel_levels(spec: PegSpec) -> list[tuple[float, float]]:
    """(height, inset) pairs in m of the bottom outlines: a 45-degree chamfer or a fillet."""
    size_m = spec.tip_size_m
    if spec.tip == "chamfer":
        return [(0.0, size_m), (size_m, 0.0)]
    if spec.tip == "round":
        angles = np.linspace(0.0, np.pi / 2, _FILLET_SECTIONS + 1)
        return [
            (size_m * (1.0 - np.cos(angle)), size_m * (1.0 - np.sin(angle))) for angle in angles
        ]
    return [(0.0, 0.0)]


def _inset_piece(piece: Polygon, profile: Polygon, inset_m: float) -> np.ndarray | None:
    """(V, 2) m corners of the part of ``piece`` inside the profile shrunk by ``inset_m``.

    The hull of that part where it is not convex; None where nothing is left (a key that a
    bevel cuts away low down starts higher up).
    """
    if inset_m == 0.0:
        return np.asarray(piece.exterior.coords)[:-1]
    shrunk = profile.buffer(-inset_m, join_style="mitre")
    inner = piece.intersection(shrunk)
    if inner.area < _DEGENERATE_M2:
        return None
    return np.asarray(inner.convex_hull.exterior.coords)[:-1]


# ---------------------------------------------------------------- small helpers


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")


def _check_index(split: str, index: int) -> None:
    _check_split(split)
    if not 0 <= index < PEG_COUNTS[split]:
        raise ValueError(
            f"peg index {index} is out of range for the {split} set of {PEG_COUNTS[split]}"
        )
