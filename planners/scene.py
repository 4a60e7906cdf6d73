"""A scene for the lidar to see: boxes, spheres, cylinders, planes and triangle meshes, and rays cast into it.

Pure geometry over numpy arrays: every function takes all rays at once (origins and unit directions, shape (N, 3))
and returns the distance along each ray to its first hit, ``inf`` where it hits nothing. Lengths in mm. A ray
that starts inside a solid hits its wall from the inside; hits closer than ``EPS_MM`` are ignored, so a beam
leaving a surface does not hit that surface again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

EPS_MM = 1e-6
#: Ray-triangle pairs tested at once on a mesh (bounds the memory of one cast).
MESH_BLOCK = 1 << 18


class Shape(Protocol):
    @property
    def name(self) -> str: ...

    def distances(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        """Distance along each ray to its first hit; inf where there is none."""
        ...


def _first(*candidates: FloatArray) -> FloatArray:
    """The nearest candidate distance beyond EPS_MM per ray (NaN and misses count as inf)."""
    stack = np.stack(candidates)
    stack = np.where(np.isfinite(stack) & (stack > EPS_MM), stack, np.inf)
    return np.asarray(stack.min(axis=0), dtype=np.float64)


def rotation_z(yaw_rad: float) -> FloatArray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def slab_interval(origins: FloatArray, directions: FloatArray, low: FloatArray, high: FloatArray
                  ) -> tuple[FloatArray, FloatArray]:
    """Entry and exit distances of each ray through the axis-aligned box [low, high] (entry > exit: a miss)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t1 = (low - origins) / directions
        t2 = (high - origins) / directions
    # A ray parallel to a pair of faces: inside the slab it is never limited by it, outside it never enters.
    parallel = directions == 0.0
    inside = (origins >= low) & (origins <= high)
    t1 = np.where(parallel, np.where(inside, -np.inf, np.inf), t1)
    t2 = np.where(parallel, np.inf, t2)
    near = np.minimum(t1, t2).max(axis=1)
    far = np.maximum(t1, t2).min(axis=1)
    return near, far


@dataclass(frozen=True)
class Box:
    name: str
    center: FloatArray
    size: FloatArray
    yaw_rad: float = 0.0

    def distances(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        turn = rotation_z(self.yaw_rad)  # the box's frame to the world's; rows of its transpose map back
        local_o = (origins - self.center) @ turn
        local_d = directions @ turn
        near, far = slab_interval(local_o, local_d, -self.size / 2, self.size / 2)
        hit = near <= far
        return _first(np.where(hit, near, np.inf), np.where(hit, far, np.inf))


@dataclass(frozen=True)
class Sphere:
    name: str
    center: FloatArray
    radius: float

    def distances(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        oc = origins - self.center
        b = np.einsum("ij,ij->i", oc, directions)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius**2
        disc = b * b - c
        root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
        return _first(-b - root, -b + root)


@dataclass(frozen=True)
class Cylinder:
    """A solid cylinder from ``base`` along the unit ``axis`` for ``height``, with flat caps."""

    name: str
    base: FloatArray
    axis: FloatArray
    radius: float
    height: float

    def distances(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        oc = origins - self.base
        along_o = oc @ self.axis
        along_d = directions @ self.axis
        perp_o = oc - np.outer(along_o, self.axis)
        perp_d = directions - np.outer(along_d, self.axis)
        a = np.einsum("ij,ij->i", perp_d, perp_d)
        b = np.einsum("ij,ij->i", perp_o, perp_d)
        c = np.einsum("ij,ij->i", perp_o, perp_o) - self.radius**2
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            root = np.sqrt(np.where(b * b - a * c >= 0.0, b * b - a * c, np.nan))
            sides = [(-b - root) / a, (-b + root) / a]
            caps = [(0.0 - along_o) / along_d, (self.height - along_o) / along_d]
            candidates = []
            for t in sides:  # within the cylinder's length
                h = along_o + t * along_d
                candidates.append(np.where((h >= 0.0) & (h <= self.height), t, np.inf))
            for t in caps:  # within the cap's disc
                p = perp_o + t[:, None] * perp_d
                candidates.append(np.where(np.einsum("ij,ij->i", p, p) <= self.radius**2, t, np.inf))
        return _first(*candidates)


@dataclass(frozen=True)
class Plane:
    """An infinite plane through ``point`` with unit ``normal`` (a floor, a wall)."""

    name: str
    point: FloatArray
    normal: FloatArray

    def distances(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = ((self.point - origins) @ self.normal) / (directions @ self.normal)
        return _first(t)


@dataclass(frozen=True)
class Mesh:
    """Triangles, shape (M, 3, 3): M triangles of 3 vertices. Rays are tested only where they cross its bounds."""

    name: str
    triangles: FloatArray
    low: FloatArray = field(init=False)
    high: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        vertices = self.triangles.reshape(-1, 3)
        object.__setattr__(self, "low", vertices.min(axis=0) - EPS_MM)
        object.__setattr__(self, "high", vertices.max(axis=0) + EPS_MM)

    def distances(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        out = np.full(len(origins), np.inf)
        near, far = slab_interval(origins, directions, self.low, self.high)
        candidates = np.flatnonzero((near <= far) & (far > EPS_MM))
        block = max(1, MESH_BLOCK // max(1, len(self.triangles)))
        for start in range(0, len(candidates), block):
            rows = candidates[start:start + block]
            out[rows] = moller_trumbore(origins[rows], directions[rows], self.triangles)
        return out


#: Barycentric slack at a triangle's edges (a fraction of the triangle: 1 nm on a 1 m face).
EDGE_SLACK = 1e-9


def moller_trumbore(origins: FloatArray, directions: FloatArray, triangles: FloatArray) -> FloatArray:
    """Nearest hit of each ray on any of the triangles (Möller and Trumbore's test, all pairs at once)."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    d = directions[:, None, :]
    p = np.cross(d, e2[None, :, :])
    det = np.einsum("mk,nmk->nm", e1, p)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / det
        s = origins[:, None, :] - v0[None, :, :]
        u = np.einsum("nmk,nmk->nm", s, p) * inv
        q = np.cross(s, e1[None, :, :])
        v = np.einsum("nk,nmk->nm", directions, q) * inv
        t = np.einsum("mk,nmk->nm", e2, q) * inv
        # Edges count with a hair of slack: a ray through the edge two triangles share (a face's diagonal) has
        # rounding put it just outside both, and would pass through a closed mesh.
        ok = (np.abs(det) > 1e-12) & (u >= -EDGE_SLACK) & (v >= -EDGE_SLACK) & (u + v <= 1.0 + EDGE_SLACK) & \
            (t > EPS_MM)
    return np.asarray(np.where(ok, t, np.inf).min(axis=1), dtype=np.float64)


@dataclass(frozen=True)
class Hits:
    distance: FloatArray  # mm along each ray; the range where nothing was hit
    hit: npt.NDArray[np.bool_]
    shape: IntArray  # index into Scene.names; -1 where nothing was hit
    point: FloatArray  # (N, 3) the hit point, or the end of the beam


@dataclass(frozen=True)
class Scene:
    shapes: tuple[Shape, ...]

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.shapes]

    def cast(self, origins: FloatArray, directions: FloatArray, range_mm: float) -> Hits:
        """The first hit of every ray within ``range_mm``."""
        n = len(origins)
        # One row per shape (a row of misses when the scene is empty), then the nearest shape per ray.
        rows = [s.distances(origins, directions) for s in self.shapes] or [np.full(n, np.inf)]
        distance = np.stack(rows)
        nearest = np.argmin(distance, axis=0)
        best = distance[nearest, np.arange(n)]
        hit = best <= range_mm
        reach = np.where(hit, best, range_mm)
        return Hits(reach, hit, np.where(hit, nearest, -1).astype(np.int64), origins + directions * reach[:, None])


def directions_in_plane(angles_rad: FloatArray) -> FloatArray:
    """Unit beams in the horizontal plane: angle 0 along +x, growing toward +y."""
    return np.stack([np.cos(angles_rad), np.sin(angles_rad), np.zeros_like(angles_rad)], axis=1)
