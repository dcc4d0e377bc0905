"""Body points (the paper's UV-sampled points): one point per valid pixel of the body's UV layout rasterised at
256x256, given by (face id, barycentric coordinates). Computed once per body topology, reused by every stage.

UV image convention: pixel (row, col) has its centre at uv = ((col + 0.5) / res, 1 - (row + 0.5) / res), i.e. the
image is the texture as usually displayed (v = 1 at the top row). Points are ordered pixel-major (row, then col).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.body.geometry import barycentric_interpolate, face_normals, normalize, vertex_normals

# How body-point normals are made: 'vertex' (ours: interpolated area-weighted vertex normals, smooth across edges)
# or 'face' (FreeCloth's: the unit normal (v1 - v0) x (v2 - v1) of the point's face, constant over the face).
NormalKind = Literal["vertex", "face"]
NORMAL_KINDS: tuple[str, ...] = ("vertex", "face")


@dataclass(frozen=True)
class BodyPoints:
    """face: (N,) int32 face id; bary: (N, 3) float32 barycentrics (>= 0, sum 1); pixel: (N, 2) int32 (row, col);
    resolution: side of the square UV raster."""

    face: np.ndarray
    bary: np.ndarray
    pixel: np.ndarray
    resolution: int

    def __len__(self) -> int:
        return int(self.face.shape[0])

    def index_image(self) -> np.ndarray:
        """(res, res) int32 image of point indices, -1 on background pixels."""
        img = np.full((self.resolution, self.resolution), -1, dtype=np.int32)
        img[self.pixel[:, 0], self.pixel[:, 1]] = np.arange(len(self), dtype=np.int32)
        return img

    def face_image(self) -> np.ndarray:
        """(res, res) int32 image of face ids, -1 on background pixels (POP's uv_mask_with_faceid layout)."""
        return uv_image(self.face, self, fill=-1)


def pixel_centers_uv(pixel: np.ndarray, resolution: int) -> np.ndarray:
    """pixel: (N, 2) int (row, col) -> (N, 2) float64 uv of the pixel centres."""
    p = np.asarray(pixel, dtype=np.float64)
    return np.stack([(p[:, 1] + 0.5) / resolution, 1.0 - (p[:, 0] + 0.5) / resolution], axis=1)


def rasterize_uv(corner_uvs: np.ndarray, resolution: int = 256) -> BodyPoints:
    """Rasterise a UV layout at pixel centres: exactly one face per covered pixel.

    corner_uvs: (F, 3, 2) per-face-corner uv in [0, 1] (seams are handled by the per-corner storage).
    A pixel centre belongs to a face when all its barycentrics are >= -1e-9 (computed in float64). Where several
    faces cover one centre (shared edges, overlapping charts), the face in which the centre lies deepest (largest
    minimum barycentric) wins, then the lowest face id: deterministic. Barycentrics are clamped to >= 0 and
    renormalised, so every point lies inside its face. Degenerate uv triangles cover no pixel.
    """
    uv = np.asarray(corner_uvs, dtype=np.float64)
    res = int(resolution)
    # Continuous pixel coordinates in which pixel (r, c) has its centre at (x, y) = (c, r).
    x = uv[..., 0] * res - 0.5
    y = (1.0 - uv[..., 1]) * res - 0.5
    c0 = np.clip(np.ceil(x.min(1)), 0, res).astype(np.int64)
    c1 = np.clip(np.floor(x.max(1)), -1, res - 1).astype(np.int64)
    r0 = np.clip(np.ceil(y.min(1)), 0, res).astype(np.int64)
    r1 = np.clip(np.floor(y.max(1)), -1, res - 1).astype(np.int64)
    nc = np.maximum(c1 - c0 + 1, 0)
    nr = np.maximum(r1 - r0 + 1, 0)
    area2 = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    counts = np.where(np.abs(area2) > 1e-14, nc * nr, 0)

    face = np.repeat(np.arange(len(uv), dtype=np.int64), counts)
    local = np.arange(face.size, dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    rows = r0[face] + local // nc[face]
    cols = c0[face] + local % nc[face]

    px, py = cols.astype(np.float64), rows.astype(np.float64)
    xf, yf, a = x[face], y[face], area2[face]
    w0 = ((xf[:, 1] - px) * (yf[:, 2] - py) - (xf[:, 2] - px) * (yf[:, 1] - py)) / a
    w1 = ((xf[:, 2] - px) * (yf[:, 0] - py) - (xf[:, 0] - px) * (yf[:, 2] - py)) / a
    w2 = 1.0 - w0 - w1
    bary = np.stack([w0, w1, w2], axis=1)
    depth = bary.min(axis=1)
    inside = depth >= -1e-9
    face, rows, cols, bary, depth = face[inside], rows[inside], cols[inside], bary[inside], depth[inside]

    pix = rows * res + cols
    order = np.lexsort((face, -depth, pix))  # by pixel, then deepest, then lowest face id
    pix_sorted = pix[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    keep = order[first]  # ascending pixel index: pixel-major order

    bary = np.clip(bary[keep], 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return BodyPoints(
        face=face[keep].astype(np.int32),
        bary=bary.astype(np.float32),
        pixel=np.stack([rows[keep], cols[keep]], axis=1).astype(np.int32),
        resolution=res,
    )


def interpolate(values: np.ndarray, faces: np.ndarray, bp: BodyPoints) -> np.ndarray:
    """Barycentric interpolation of per-vertex values at the body points. values: (V, ...) -> (N, ...)."""
    return barycentric_interpolate(values, faces, bp.face, bp.bary)


def point_transforms(
    vertex_transforms: np.ndarray,
    faces: np.ndarray,
    bp: BodyPoints,
    canonical_vertices: np.ndarray | None = None,
) -> np.ndarray:
    """Per-point LBS transforms. vertex_transforms: (V, 4, 4) -> (N, 4, 4) float32.

    The barycentric blend T = sum_k b_k T_k. Applied to the canonical body point c = sum_k b_k c_k it misses the
    posed body point (sum_k b_k T_k c_k, on the posed mesh) by the second-order term sum_k b_k (T_k - T)(c_k - c):
    ~1-4 mm on anny's large limb faces near bent joints. Given `canonical_vertices` (V, 3), the translation is
    corrected by exactly that term, so T @ [c, 1] is the posed mesh point (to float32 round-off) while the rotation
    stays the blend: x = T (c + r) = posed point + R r, as POP/FreeCloth apply residuals. Pass it.
    """
    t = np.asarray(vertex_transforms, dtype=np.float64)
    blend = interpolate(t, faces, bp)
    if canonical_vertices is not None:
        c = np.asarray(canonical_vertices, dtype=np.float64)
        posed = np.einsum("vij,vj->vi", t[:, :3, :3], c) + t[:, :3, 3]
        c_p, posed_p = interpolate(c, faces, bp), interpolate(posed, faces, bp)
        blend[:, :3, 3] += posed_p - (np.einsum("nij,nj->ni", blend[:, :3, :3], c_p) + blend[:, :3, 3])
    return blend.astype(np.float32)


def lbs_blend_error(
    vertex_transforms: np.ndarray, faces: np.ndarray, bp: BodyPoints, canonical_vertices: np.ndarray
) -> np.ndarray:
    """How far the plain barycentric blend of the vertex transforms maps the canonical body points from the posed
    surface: |(sum_k b_k T_k) [c, 1] - sum_k b_k T_k [c_k, 1]| per point, (N,) float32 metres. It is the second-order
    term `point_transforms(..., canonical_vertices)` corrects the translation by; zero where a face's three vertex
    transforms are equal. vertex_transforms: (V, 4, 4) or (V, 3, 4)."""
    t = np.asarray(vertex_transforms, dtype=np.float64)[:, :3, :4]
    c = np.asarray(canonical_vertices, dtype=np.float64)
    blend = interpolate(t, faces, bp)
    c_p = interpolate(c, faces, bp)
    posed = interpolate(np.einsum("vij,vj->vi", t[:, :, :3], c) + t[:, :, 3], faces, bp)
    moved = np.einsum("nij,nj->ni", blend[:, :, :3], c_p) + blend[:, :, 3]
    return np.linalg.norm(moved - posed, axis=1).astype(np.float32)


def point_normals(vertices: np.ndarray, faces: np.ndarray, bp: BodyPoints, kind: NormalKind = "vertex") -> np.ndarray:
    """Unit normals at the body points. vertices: (V, 3) -> (N, 3) float32.

    kind 'vertex': interpolated area-weighted vertex normals; 'face': the normal of each point's face (FreeCloth's
    ``sample_points_with_bary``: (v1 - v0) x (v2 - v1), which is (v1 - v0) x (v2 - v0), i.e. ``face_normals``).
    On the SMPL-X template at the 47,911 UV points the two differ by 5.1 deg mean, 12.4 deg p95, 85 deg max.
    """
    if kind == "face":
        return face_normals(vertices, faces)[np.asarray(bp.face)]
    if kind != "vertex":
        raise ValueError(f"point_normals: kind must be one of {NORMAL_KINDS}, got {kind!r}")
    n = interpolate(vertex_normals(vertices, faces), faces, bp)
    return normalize(n.astype(np.float64)).astype(np.float32)


def uv_image(values: np.ndarray, bp: BodyPoints, fill: float | int = 0) -> np.ndarray:
    """Scatter per-point values back into the UV image. values: (N, ...) -> (res, res, ...) in values' dtype,
    `fill` on background pixels."""
    vals = np.asarray(values)
    if vals.shape[0] != len(bp):
        raise ValueError(f"uv_image: values has {vals.shape[0]} rows, body points {len(bp)}")
    img = np.full((bp.resolution, bp.resolution, *vals.shape[1:]), fill, dtype=vals.dtype)
    img[bp.pixel[:, 0], bp.pixel[:, 1]] = vals
    return img


def sample_uv_image(image: np.ndarray, bp: BodyPoints) -> np.ndarray:
    """Inverse of `uv_image`: image: (res, res, ...) -> (N, ...) the values at the body points' pixels."""
    img = np.asarray(image)
    if img.shape[:2] != (bp.resolution, bp.resolution):
        raise ValueError(f"sample_uv_image: image is {img.shape[:2]}, body points are {bp.resolution}^2")
    return img[bp.pixel[:, 0], bp.pixel[:, 1]]
