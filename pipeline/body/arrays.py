"""The `body` stage's arrays: canonical body, UV layout, parts and body points, computed once per body model.

`build_body_arrays` is pure (a body model in, arrays out); the DAG stage writes them with `pipeline.io.save_npz`
and
`load_body_arrays` reads them back, checking every key.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.body.geometry import vertex_normals
from pipeline.body.model import BodyModel
from pipeline.body.parts import point_parts
from pipeline.body.points import BodyPoints, NormalKind, interpolate, point_normals, rasterize_uv
from pipeline.errors import ArtifactError
from pipeline.io import load_npz

BODY_ARRAYS: dict[str, tuple[np.dtype, int]] = {
    # name: (dtype, ndim)
    "canonical_vertices": (np.dtype(np.float32), 2),  # (V, 3)
    "faces": (np.dtype(np.int32), 2),  # (F, 3)
    "corner_uvs": (np.dtype(np.float32), 3),  # (F, 3, 2)
    "vertex_parts": (np.dtype(np.uint8), 1),  # (V,)
    "vertex_normals": (np.dtype(np.float32), 2),  # (V, 3)
    "bp_face": (np.dtype(np.int32), 1),  # (N,)
    "bp_bary": (np.dtype(np.float32), 2),  # (N, 3)
    "bp_pixel": (np.dtype(np.int32), 2),  # (N, 2) (row, col)
    "bp_canonical": (np.dtype(np.float32), 2),  # (N, 3)
    "bp_normal": (np.dtype(np.float32), 2),  # (N, 3)
    "bp_part": (np.dtype(np.uint8), 1),  # (N,)
}
BODY_KEYS: tuple[str, ...] = tuple(BODY_ARRAYS)


def build_body_arrays(model: BodyModel, resolution: int = 256, normals: NormalKind = "vertex") -> dict[str, np.ndarray]:
    """Everything the `body` artifact stores, from a body model (pure, deterministic).

    Returns exactly BODY_KEYS: canonical_vertices (V, 3) f32, faces (F, 3) i32, corner_uvs (F, 3, 2) f32,
    vertex_parts (V,) u8, vertex_normals (V, 3) f32, bp_face (N,) i32, bp_bary (N, 3) f32, bp_pixel (N, 2) i32,
    bp_canonical (N, 3) f32, bp_normal (N, 3) f32, bp_part (N,) u8 (N body points of the UV raster at
    `resolution`^2). normals: how bp_normal is made (``pipeline.body.points.point_normals``).
    """
    bp = rasterize_uv(model.corner_uvs, resolution)
    return body_arrays(model.canonical_vertices, model.faces, model.corner_uvs, model.vertex_parts, bp, normals)


def body_arrays(
    vertices: np.ndarray,
    faces: np.ndarray,
    corner_uvs: np.ndarray,
    vertex_parts: np.ndarray,
    bp: BodyPoints,
    normals: NormalKind = "vertex",
) -> dict[str, np.ndarray]:
    """The body artifact's arrays (exactly BODY_KEYS and dtypes) from a canonical mesh and its body points.

    vertices: (V, 3), faces: (F, 3), corner_uvs: (F, 3, 2), vertex_parts: (V,), bp: the N body points; normals:
    bp_normal as interpolated vertex normals ('vertex', ours) or face normals ('face', FreeCloth's); the
    vertex_normals key is the vertex normals either way.
    """
    verts = np.asarray(vertices, dtype=np.float32)
    faces = np.asarray(faces, dtype=np.int32)
    parts = np.asarray(vertex_parts, dtype=np.uint8)
    arrays = {
        "canonical_vertices": verts,
        "faces": faces,
        "corner_uvs": np.asarray(corner_uvs, dtype=np.float32),
        "vertex_parts": parts,
        "vertex_normals": vertex_normals(verts, faces),
        "bp_face": bp.face,
        "bp_bary": bp.bary,
        "bp_pixel": bp.pixel,
        "bp_canonical": interpolate(verts, faces, bp).astype(np.float32),
        "bp_normal": point_normals(verts, faces, bp, normals),
        "bp_part": point_parts(parts, faces, bp.face, bp.bary),
    }
    return {k: np.ascontiguousarray(arrays[k], dtype=BODY_ARRAYS[k][0]) for k in BODY_KEYS}


def load_body_arrays(path: Path) -> dict[str, np.ndarray]:
    """Read a body artifact's npz, checking keys, dtypes and ranks; ArtifactError naming the file and key."""
    arrays = load_npz(Path(path), keys=BODY_KEYS)
    for key, (dtype, ndim) in BODY_ARRAYS.items():
        a = arrays[key]
        if a.dtype != dtype or a.ndim != ndim:
            raise ArtifactError(f"{path}: {key}: expected {dtype} with {ndim} dims, got {a.dtype} {a.shape}")
    return {k: arrays[k] for k in BODY_KEYS}


def body_points_of(arrays: dict[str, np.ndarray], resolution: int = 256) -> BodyPoints:
    """The BodyPoints stored in body arrays."""
    return BodyPoints(arrays["bp_face"], arrays["bp_bary"], arrays["bp_pixel"], resolution)
