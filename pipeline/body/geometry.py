"""Shared geometry helpers: the one place for normals, barycentric interpolation, surface sampling, per-point 4x4
transforms and orthographic ray casting. Pure numpy (float32 in, float32 out), no state.

Conventions: Z up, the body faces -Y, its left is +X. Orthographic views: 'front' looks along +Y at the body's -Y side
(image columns grow with +X, i.e. the body's left is on the image's right); 'back' looks along -Y (columns grow with
-X). Image rows grow with -Z (head at the top). Pixel (row, col) has its centre at (row + 0.5, col + 0.5) pixels.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.errors import FreeclothError

View = Literal["front", "back"]
ORTHO_VIEWS: tuple[View, ...] = ("front", "back")


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """vertices: (V, 3), faces: (F, 3) int -> (F,) float32 triangle areas."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return (0.5 * np.linalg.norm(cross, axis=1)).astype(np.float32)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """vertices: (V, 3), faces: (F, 3) int -> (F, 3) float32 unit normals (right-hand rule; 0 if degenerate)."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return normalize(n).astype(np.float32)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals. vertices: (V, 3), faces: (F, 3) int -> (V, 3) float32 unit normals."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area: area weighting for free
    acc = np.zeros((v.shape[0], 3), dtype=np.float64)
    for k in range(3):
        np.add.at(acc, faces[:, k], n)
    return normalize(acc).astype(np.float32)


def fast_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, as `vertex_normals` but accumulated with bincount (several times faster;
    the sums run in another order, so both stay: each keeps its callers' bytes). vertices: (V, 3), faces: (F, 3)
    -> (V, 3) float32 (zero for unreferenced vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    idx = f.reshape(-1)
    acc = np.stack([np.bincount(idx, weights=np.repeat(n[:, c], 3), minlength=len(v)) for c in range(3)], axis=1)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0).astype(np.float32)


def barycentric_interpolate(values: np.ndarray, faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Interpolate per-vertex values at points given by (face id, barycentrics).

    values: (V, ...) any float dtype; faces: (F, 3) int; face: (N,) int; bary: (N, 3) -> (N, ...) in values' dtype
    (computed in float64).
    """
    vals = np.asarray(values)
    corners = vals[faces[face]].astype(np.float64)  # (N, 3, ...)
    w = np.asarray(bary, dtype=np.float64).reshape(bary.shape[0], 3, *([1] * (vals.ndim - 1)))
    out = (corners * w).sum(axis=1)
    return out.astype(vals.dtype if np.issubdtype(vals.dtype, np.floating) else np.float32)


@dataclass(frozen=True)
class SurfaceSamples:
    """Points sampled on a triangle mesh.

    points: (N, 3) float32; normals: (N, 3) float32 unit; face: (N,) int32; bary: (N, 3) float32.
    """

    points: np.ndarray
    normals: np.ndarray
    face: np.ndarray
    bary: np.ndarray


def sample_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator,
    smooth_normals: bool = False,
) -> SurfaceSamples:
    """Area-uniform random points on a mesh (deterministic for a seeded `rng`).

    vertices: (V, 3), faces: (F, 3) int, n: number of points. Normals are the face normals, or the interpolated
    area-weighted vertex normals when `smooth_normals`.
    """
    areas = face_areas(vertices, faces).astype(np.float64)
    total = areas.sum()
    if total <= 0:
        raise ValueError("sample_surface: mesh has zero area")
    cdf = np.cumsum(areas) / total
    face = np.searchsorted(cdf, rng.random(n), side="right").clip(0, len(faces) - 1).astype(np.int32)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    points = barycentric_interpolate(np.asarray(vertices, np.float32), faces, face, bary)
    if smooth_normals:
        normals = normalize(barycentric_interpolate(vertex_normals(vertices, faces), faces, face, bary))
    else:
        normals = face_normals(vertices, faces)[face]
    return SurfaceSamples(points.astype(np.float32), normals.astype(np.float32), face, bary.astype(np.float32))


def apply_transforms(transforms: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply per-point rigid/affine transforms. transforms: (..., 4, 4), points: (..., 3) -> (..., 3) float32."""
    t = np.asarray(transforms)
    p = np.asarray(points)
    out = np.einsum("...ij,...j->...i", t[..., :3, :3], p) + t[..., :3, 3]
    return out.astype(np.float32)


def apply_rotations(transforms: np.ndarray, vectors: np.ndarray, unit: bool = True) -> np.ndarray:
    """Rotate direction vectors by the 3x3 block of per-point transforms (e.g. normals by LBS transforms).

    transforms: (..., 4, 4) or (..., 3, 3), vectors: (..., 3) -> (..., 3) float32, unit length when `unit`.
    """
    t = np.asarray(transforms)
    out = np.einsum("...ij,...j->...i", t[..., :3, :3], np.asarray(vectors))
    return (normalize(out) if unit else out).astype(np.float32)


def normalize(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> unit vectors along the last axis (zero vectors stay zero)."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


# --------------------------------------------------------------------------------------------------------------------
# Orthographic cameras and ray casting


@dataclass(frozen=True)
class OrthoCamera:
    """An orthographic camera looking along +Y ('front') or -Y ('back') at the XZ plane.

    center: (x, z) world point at the image centre; pixel_size: metres per pixel; height, width: pixels.
    Ray origins sit on the plane y = origin_y and travel along direction_y (+1 front, -1 back).
    """

    view: View
    center: tuple[float, float]
    pixel_size: float
    height: int
    width: int
    origin_y: float

    @property
    def direction_y(self) -> float:
        return 1.0 if self.view == "front" else -1.0

    @property
    def _x_sign(self) -> float:
        return 1.0 if self.view == "front" else -1.0

    def pixel_centers(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Pixel indices -> the world points of their centres on the ray-origin plane.

        rows, cols: (N,) int pixel indices -> (N, 3) float64 points with y = origin_y.
        """
        r = np.asarray(rows, dtype=np.float64) + 0.5
        c = np.asarray(cols, dtype=np.float64) + 0.5
        x = self.center[0] + self._x_sign * (c - 0.5 * self.width) * self.pixel_size
        z = self.center[1] - (r - 0.5 * self.height) * self.pixel_size
        return np.stack([x, np.full_like(x, self.origin_y), z], axis=-1)

    def world_to_image(self, points: np.ndarray) -> np.ndarray:
        """World points -> continuous image coordinates. points: (N, 3) -> (N, 2) float64 (row, col), pixel (i, j)
        spanning [i, i + 1) x [j, j + 1) (its centre at (i + 0.5, j + 0.5)); y is ignored (orthographic)."""
        p = np.asarray(points, dtype=np.float64)
        col = self._x_sign * (p[:, 0] - self.center[0]) / self.pixel_size + 0.5 * self.width
        row = -(p[:, 2] - self.center[1]) / self.pixel_size + 0.5 * self.height
        return np.stack([row, col], axis=-1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """points: (N, 3) -> (N, 2) int64 (row, col) of the pixel each point falls in (may lie outside the image)."""
        return np.floor(self.world_to_image(points)).astype(np.int64)


def ortho_camera(
    bounds_min: np.ndarray,
    bounds_max: np.ndarray,
    view: View,
    height: int,
    width: int | None = None,
    pad: float = 0.05,
) -> OrthoCamera:
    """Frame an axis-aligned box in an orthographic view.

    bounds_min, bounds_max: (3,) world box; height (and width, default = height) in pixels; pad: fraction of the box
    extent added on every side. The same box gives front and back cameras that see the same XZ window.
    """
    lo = np.asarray(bounds_min, dtype=np.float64)
    hi = np.asarray(bounds_max, dtype=np.float64)
    width = height if width is None else width
    ext_x, ext_z = (hi[0] - lo[0]) * (1 + 2 * pad), (hi[2] - lo[2]) * (1 + 2 * pad)
    pixel_size = max(ext_x / width, ext_z / height, 1e-9)
    margin = max(hi[1] - lo[1], 1e-3)
    origin_y = lo[1] - margin if view == "front" else hi[1] + margin
    center = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2]))
    return OrthoCamera(view, (float(center[0]), float(center[1])), float(pixel_size), height, width, float(origin_y))


def camera_direction(camera: OrthoCamera) -> np.ndarray:
    """(3,) float32 unit viewing direction of an orthographic camera: (0, +1, 0) front, (0, -1, 0) back."""
    return np.array([0.0, camera.direction_y, 0.0], dtype=np.float32)


def camera_arrays(camera: OrthoCamera) -> dict[str, np.ndarray]:
    """Camera parameters as arrays (for npz): origin (3,) float32 = world centre of pixel (0, 0) on the ray-origin
    plane; right, down, direction (3,) float32 unit axes of columns, rows and rays; pixel_size () float64 metres;
    size (2,) int32 (H, W); view () unicode; center (2,) float64 (x, z); origin_y () float64.
    (`pipeline.io.save_npz` stores 0-d arrays as (1,): `camera_from_arrays` accepts both.)"""
    o = camera.pixel_centers(np.array([0]), np.array([0]))[0]
    sx = 1.0 if camera.view == "front" else -1.0
    return {
        "origin": o.astype(np.float32),
        "right": np.array([sx, 0.0, 0.0], dtype=np.float32),
        "down": np.array([0.0, 0.0, -1.0], dtype=np.float32),
        "direction": camera_direction(camera),
        "pixel_size": np.asarray(camera.pixel_size, dtype=np.float64),
        "size": np.array([camera.height, camera.width], dtype=np.int32),
        "view": np.asarray(camera.view),
        "center": np.asarray(camera.center, dtype=np.float64),
        "origin_y": np.asarray(camera.origin_y, dtype=np.float64),
    }


def camera_from_arrays(arrays: Mapping[str, np.ndarray]) -> OrthoCamera:
    """Inverse of `camera_arrays` (reads view, center, pixel_size, size, origin_y)."""
    h, w = (int(x) for x in np.asarray(arrays["size"]).reshape(2))
    view = str(np.asarray(arrays["view"]).reshape(-1)[0])
    if view not in ORTHO_VIEWS:
        raise FreeclothError(f"render: camera view: expected one of {ORTHO_VIEWS}, got {view!r}")
    cx, cz = (float(x) for x in np.asarray(arrays["center"]).reshape(2))
    return OrthoCamera(
        view,  # type: ignore[arg-type]
        (cx, cz),
        float(np.asarray(arrays["pixel_size"], dtype=np.float64).reshape(-1)[0]),
        h,
        w,
        float(np.asarray(arrays["origin_y"], dtype=np.float64).reshape(-1)[0]),
    )


def camera_space_normals(normal: np.ndarray, camera: OrthoCamera) -> np.ndarray:
    """normal: (H, W, 3) world-space -> (H, W, 3) float32 in camera space (x = image right, y = image up,
    z = towards the viewer), the usual normal-map convention (front and back views then look alike)."""
    a = camera_arrays(camera)
    basis = np.stack([a["right"], -a["down"], -a["direction"]], axis=0)  # (3, 3) rows: camera axes in world
    return (np.asarray(normal, dtype=np.float32) @ basis.T).astype(np.float32)


@dataclass(frozen=True)
class RayHits:
    """Per-pixel first hits of a ray cast.

    mask: (H, W) bool; points: (H, W, 3) float32 hit points (0 where no hit); face: (H, W) int32 (-1 where no hit);
    bary: (H, W, 3) float32 barycentrics of the hit in its face; normal: (H, W, 3) float32 unit face normals.
    """

    mask: np.ndarray
    points: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    normal: np.ndarray


def ray_cast(vertices: np.ndarray, faces: np.ndarray, camera: OrthoCamera) -> RayHits:
    """Cast one orthographic ray per pixel centre and keep the first hit (embreex via `RayCaster`).

    vertices: (V, 3), faces: (F, 3) int. Hit points are the barycentric blend of the hit face's corners in float64,
    so they lie on the mesh.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    h, w = camera.height, camera.width
    rows, cols = np.divmod(np.arange(h * w), w)
    face, bary = RayCaster(v, f).cast(camera.pixel_centers(rows, cols), np.array([0.0, camera.direction_y, 0.0]))
    hit = face >= 0
    tri = v[f[face[hit]]]  # (K, 3, 3)
    points = np.zeros((h * w, 3), dtype=np.float32)
    points[hit] = np.einsum("kj,kji->ki", bary[hit].astype(np.float64), tri)
    normal = np.zeros((h * w, 3), dtype=np.float32)
    normal[hit] = normalize(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    return RayHits(
        hit.reshape(h, w),
        points.reshape(h, w, 3),
        face.reshape(h, w),
        bary.reshape(h, w, 3),
        normal.reshape(h, w, 3),
    )


class RayCaster:
    """First-hit ray casting against one triangle mesh with embreex; build once, cast many views.

    vertices: (V, 3) float; faces: (F, 3) int. The mesh is recentred before it goes to embree (float32) for precision.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = np.ascontiguousarray(np.asarray(faces).reshape(-1, 3), dtype=np.int32)
        if len(f) == 0:
            raise FreeclothError("ray cast: faces: the mesh has no triangles")
        if f.min() < 0 or f.max() >= len(v):
            raise FreeclothError(f"ray cast: faces: index out of range for {len(v)} vertices")
        self.vertices = v
        self.faces = f.astype(np.int64)
        self.shift = 0.5 * (v.min(axis=0) + v.max(axis=0))
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(
            scene=self._scene, vertices=np.ascontiguousarray(v - self.shift, dtype=np.float32), indices=f
        )

    def cast(self, origins: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """origins: (R, 3) float; direction: (3,) one direction for all rays -> (face (R,) int32, -1 on a miss;
        bary (R, 3) float32 barycentrics of the hit in its face, 0 on a miss)."""
        d = np.asarray(direction, dtype=np.float64).reshape(3)
        return self.cast_rays(origins, np.broadcast_to(d, np.shape(origins)))

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """origins, directions: (R, 3) float (directions need not be unit) -> (face (R,) int32, -1 on a miss;
        bary (R, 3) float32 barycentrics of the first hit in its face, 0 on a miss)."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64) - self.shift, dtype=np.float32)
        d = np.asarray(directions, dtype=np.float64).reshape(o.shape)
        d = np.ascontiguousarray(d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-30), dtype=np.float32)
        res = self._scene.run(o, d, output=1)
        face = np.asarray(res["primID"], dtype=np.int32).copy()
        hit = np.nonzero(face >= 0)[0]
        face[face < 0] = -1
        u = np.asarray(res["u"], dtype=np.float32)[hit]
        w = np.asarray(res["v"], dtype=np.float32)[hit]
        b = np.clip(np.stack([1.0 - u - w, u, w], axis=1), 0.0, None)
        bary = np.zeros((len(face), 3), dtype=np.float32)
        bary[hit] = b / np.maximum(b.sum(axis=1, keepdims=True), 1e-30)
        return face, bary
