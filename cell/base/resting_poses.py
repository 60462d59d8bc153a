"""How a part comes to rest on a flat floor: its stable poses, how likely each is, and what each
looks like from above (height, footprint, the width a gripper closes across).

The poses come from `trimesh.poses.compute_stable_poses` (Goldberg et al.'s quasi-static drop
model: the chance of landing on a face is the solid angle it subtends from the centre of mass; a
face whose centre-of-mass projection falls outside it topples onto a neighbour). It runs on the
*convex hull* of the part's collision primitives, and that is the right shape, not an
approximation: a rigid part on a flat floor touches it only at points of its convex hull, so the
hull alone decides which faces it can rest on and its support polygon in each. The union of
the primitives would offer faces no floor can reach (a bolt head's underside around the shank);
a headed fastener's hull joins the head's rim to the shank's far end by a sloping face instead,
and that face is the pose of a bolt lying on its side, propped up by the head. The centre of
mass is the primitives' volume-weighted centroid (solid: a nut's bore is symmetric about it).

Poses that look the same from above (equal height, footprint and flat top within `SAME_POSE_M`:
the six faces of a cube, the side facets of a cylinder, the two ends of a pin) are merged and their
probabilities summed; a screw on its head and on its tip stay two poses.

Computing the poses of one part takes tens of milliseconds; `poses_of` caches them per set of
primitives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import shapely
import trimesh
from scipy.spatial import ConvexHull

if TYPE_CHECKING:
    from cell.base.parts import Primitive

ROUND_SECTIONS = 48
"""Sides of the polygon that stands in for a round primitive (cylinder, capsule, sphere). Its flats
lie on the true radius (a multiple of 4 sides: the footprint's sides and the height lying down are
flat to flat, so exact); its corners stand out by 0.2 % of the radius."""
_UP_COSINE = math.cos(math.radians(1.0))
SAME_POSE_M = 1e-4
"""Poses whose height, footprint length and width agree within this (and their flat tops' areas
within this times the footprint's length plus width) are one pose."""


@dataclass(frozen=True)
class RestingPose:
    """One stable way a part lies on a flat floor.

    Attributes:
        probability: the chance a randomly dropped part comes to rest so (all poses sum to 1).
        height_m: the part's height above the floor.
        footprint_m: (length, width) of the minimum-area rectangle around the part seen from
            above, length ≥ width.
        outline_area_m2: the area of the part's outline seen from above (its convex hull's: a
            bore or the gap beside a shank counts in).
        silhouette_area_m2: the area the part covers seen from above: the union of its collision
            primitives' outlines (a bore counts in, as the primitives are solid; the gap beside a
            bolt's shank does not). What a segmented instance's mask measures.
        top_area_m2: the area of the hull's face that looks straight up (0 for a rounded or
            sloping top): large for a nut or washer lying flat and a spacer on its end.
        grasp_width_m: the width two fingers close across: the footprint's narrower side.
        rotation: part frame → floor frame (z up, the footprint's length along x), row-major.
        origin_height_m: the part frame's origin above the floor.
        faces: how many hull faces rest alike (merged into this pose).
    """

    probability: float
    height_m: float
    footprint_m: tuple[float, float]
    outline_area_m2: float
    silhouette_area_m2: float
    top_area_m2: float
    grasp_width_m: float
    rotation: tuple[tuple[float, float, float], ...]
    origin_height_m: float
    faces: int = 1


def primitive_mesh(prim: Primitive, round_sections: int = ROUND_SECTIONS) -> trimesh.Trimesh:
    """One collision primitive as a closed mesh in the part frame (MuJoCo's half-size conventions),
    a round one as a polygon of `round_sections` sides (a multiple of `ROUND_SECTIONS`) with its
    flats on the true radius, turned so that `ROUND_SECTIONS`' flats are among its own: a finer
    polygon lies on a flat wherever the resting poses (computed with `ROUND_SECTIONS`) put one."""
    if round_sections % ROUND_SECTIONS:
        raise ValueError(f"round_sections {round_sections}: must be a multiple of {ROUND_SECTIONS}")
    corner_per_flat = 1.0 / math.cos(math.pi / round_sections)
    if prim.kind == "mesh":
        mesh = trimesh.convex.convex_hull(np.array(prim.vertices_m))
    elif prim.kind == "box":
        mesh = trimesh.creation.box(extents=2 * np.array(prim.size_m[:3]))
    elif prim.kind == "cylinder":
        radius, half = prim.size_m[0] * corner_per_flat, prim.size_m[1]
        mesh = trimesh.creation.cylinder(radius=radius, height=2 * half, sections=round_sections)
    elif prim.kind == "capsule":
        radius, half = prim.size_m[0] * corner_per_flat, prim.size_m[1]
        count = [round_sections, round_sections]
        mesh = trimesh.creation.capsule(height=2 * half, radius=radius, count=count)
    elif prim.kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=prim.size_m[0])
    else:
        kinds = "box, cylinder, capsule, sphere, mesh"
        raise ValueError(f"primitive kind '{prim.kind}': no mesh for it (allowed: {kinds})")
    if prim.kind in ("cylinder", "capsule"):
        # trimesh puts a vertex at angle 0, so the flats are centred at pi/n + k·2pi/n.
        turn = math.pi / ROUND_SECTIONS - math.pi / round_sections
        mesh.apply_transform(trimesh.transformations.rotation_matrix(turn, (0.0, 0.0, 1.0)))
    mesh.apply_translation(prim.pos_m)
    return mesh


def hull_and_centre_of_mass(primitives: tuple[Primitive, ...]) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The convex hull of the primitives and their volume-weighted centroid (part frame, m)."""
    return _hull_and_centre_of_mass(_primitive_meshes(primitives))


def _hull_and_centre_of_mass(meshes: list[trimesh.Trimesh]) -> tuple[trimesh.Trimesh, np.ndarray]:
    volumes = np.array([m.volume for m in meshes])
    centres = np.array([m.center_mass for m in meshes])
    com = (volumes[:, None] * centres).sum(axis=0) / volumes.sum()
    hull = trimesh.convex.convex_hull(np.vstack([m.vertices for m in meshes]))
    return hull, com


def _primitive_meshes(primitives: tuple[Primitive, ...]) -> list[trimesh.Trimesh]:
    if not primitives:
        raise ValueError("a part needs at least one collision primitive")
    return [primitive_mesh(p) for p in primitives]


def _silhouette_area_m2(meshes: list[trimesh.Trimesh], rot: np.ndarray) -> float:
    """The area of the union of the (convex) primitives' outlines seen from above, turned by `rot`."""
    outlines = []
    for mesh in meshes:
        xy = (mesh.vertices @ rot.T)[:, :2]
        outlines.append(shapely.Polygon(xy[ConvexHull(xy).vertices]))
    return float(shapely.union_all(outlines).area)


def _seen_from_above(
    hull: trimesh.Trimesh, transform: np.ndarray
) -> tuple[np.ndarray, float, float, tuple[float, float], float, float]:
    """For the hull placed by `transform` (part → floor, as trimesh gives it): the rotation that
    also turns the footprint's length onto x, the height, the origin's height, (length, width),
    the outline's area and the area of the face looking straight up."""
    rot = transform[:3, :3]
    verts = hull.vertices @ rot.T
    z_lo = float(verts[:, 2].min())
    height = float(verts[:, 2].max()) - z_lo
    up = (hull.face_normals @ rot.T)[:, 2] > _UP_COSINE
    top_area = float(hull.area_faces[up].sum())
    outline = ConvexHull(verts[:, :2])
    to_rect, (ex, ey) = trimesh.bounds.oriented_bounds_2D(outline.points[outline.vertices])
    yaw = math.atan2(to_rect[1, 0], to_rect[0, 0])
    if ey > ex:
        yaw -= math.pi / 2
        ex, ey = ey, ex
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ rot, height, -z_lo, (float(ex), float(ey)), float(outline.volume), top_area


@lru_cache(maxsize=256)
def poses_of(primitives: tuple[Primitive, ...]) -> tuple[RestingPose, ...]:
    """The distinct resting poses of a rigid body made of `primitives`, most probable first.
    Deterministic: trimesh samples the centre of mass only when given a spread (sigma), and none is."""
    meshes = _primitive_meshes(primitives)
    hull, com = _hull_and_centre_of_mass(meshes)
    transforms, probs = trimesh.poses.compute_stable_poses(hull, center_mass=com)
    raw = []
    for transform, prob in zip(transforms, probs, strict=True):
        rot, height, origin_h, footprint, area, top_area = _seen_from_above(hull, transform)
        raw.append((float(prob), height, footprint, area, top_area, rot, origin_h))
    raw.sort(key=lambda r: (-r[0], r[1]))
    # [probability, height, footprint, area, top area, rotation, origin height, faces]
    merged: list[list] = []
    for prob, height, footprint, area, top_area, rot, origin_h in raw:
        for pose in merged:
            if (
                abs(pose[1] - height) <= SAME_POSE_M
                and abs(pose[2][0] - footprint[0]) <= SAME_POSE_M
                and abs(pose[2][1] - footprint[1]) <= SAME_POSE_M
                and abs(pose[4] - top_area) <= SAME_POSE_M * (footprint[0] + footprint[1])
            ):
                pose[0] += prob
                pose[7] += 1
                break
        else:
            merged.append([prob, height, footprint, area, top_area, rot, origin_h, 1])
    total = sum(p[0] for p in merged)
    merged.sort(key=lambda p: (-round(p[0], 9), p[1]))
    return tuple(
        RestingPose(
            probability=p[0] / total,
            height_m=p[1],
            footprint_m=p[2],
            outline_area_m2=p[3],
            silhouette_area_m2=_silhouette_area_m2(meshes, p[5]),
            top_area_m2=p[4],
            grasp_width_m=p[2][1],
            rotation=tuple(tuple(float(v) for v in row) for row in p[5]),
            origin_height_m=p[6],
            faces=p[7],
        )
        for p in merged
    )
