"""The ``render`` stage: orthographic front/back ray-cast renders of a scan mesh for the clothing-cut map.

Every pixel keeps the exact 3-D hit point, the hit face and its barycentric coordinates, the depth along the view
direction and a unit normal (smooth: interpolated area-weighted vertex normals, turned to face the camera), so a
segmentation mask back-projects exactly onto the scan.

Cameras are `pipeline.body.geometry.OrthoCamera` (its conventions: 'front' looks along +Y with image columns growing
with +X, 'back' looks along -Y with columns growing with -X, rows grow with -Z, pixel (r, c) has its centre at
(r + 0.5, c + 0.5)). Both views of one call share the same XZ window, so a pixel of the front view and the mirrored
pixel of the back view see the same (x, z) line.

Ray casting goes straight to embreex with one scene for all views (`RayCaster`): ~0.25 s per 1024² view for a 330k-face
mesh on 2 cores, about 6x faster than `pipeline.body.geometry.ray_cast` (which rebuilds a trimesh intersector per call
and goes through trimesh's multi-hit path); hit points are then recomputed in float64 on the hit face's plane as there.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pipeline.body.geometry import (  # the camera helpers live in the body layer; re-exported for the render's readers
    ORTHO_VIEWS,
    OrthoCamera,
    RayCaster,
    camera_arrays,
    camera_direction,
    camera_from_arrays,
    camera_space_normals,
    normalize,
    ortho_camera,
    vertex_normals,
)
from pipeline.engine.cache import Artifact, StageContext
from pipeline.errors import FreeclothError
from pipeline.io import load_npz, save_npz, save_png

VIEWS = ORTHO_VIEWS
DEFAULT_MARGIN = 0.05
# Per-view image arrays of `render_views` (plus the "camera" entry).
VIEW_IMAGE_KEYS = ("normal", "hit", "point", "face", "bary", "depth")


# --------------------------------------------------------------------------------------------------------------------
# Cameras


def frame_cameras(
    vertices: np.ndarray,
    resolution: int = 1024,
    views: Sequence[str] = VIEWS,
    margin: float = DEFAULT_MARGIN,
) -> dict[str, OrthoCamera]:
    """Square orthographic cameras framing all of `vertices` (V, 3) with `margin` (fraction of the extent on each
    side); all views share the XZ window and the pixel size (`pipeline.body.geometry.ortho_camera` on the bounding
    box)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0 or not np.all(np.isfinite(v)):
        raise FreeclothError("render: scan_vertices: empty or not finite")
    if int(resolution) < 8:
        raise FreeclothError(f"render: resolution: must be >= 8, got {resolution}")
    if not 0.0 <= float(margin) < 1.0:
        raise FreeclothError(f"render: margin: must be in [0, 1), got {margin}")
    unknown = [name for name in views if name not in VIEWS]
    if unknown or not views:
        raise FreeclothError(f"render: views: expected a non-empty subset of {list(VIEWS)}, got {list(views)}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    return {
        name: ortho_camera(lo, hi, name, int(resolution), int(resolution), pad=float(margin))  # type: ignore[arg-type]
        for name in views
    }


# --------------------------------------------------------------------------------------------------------------------
# Ray casting


def cast_view(
    caster: RayCaster,
    camera: OrthoCamera,
    smooth_normals: bool = True,
    vertex_normals_: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Ray-cast one orthographic view (one ray per pixel centre, first hit).

    Returns {normal (H, W, 3) float32 world-space unit normal facing the camera (0 on misses), hit (H, W) bool,
    point (H, W, 3) float32 hit point on the hit face's plane (0 on misses), face (H, W) int32 (-1 on misses),
    bary (H, W, 3) float32, depth (H, W) float32 distance from the ray-origin plane along the view direction
    (+inf on misses)}. `vertex_normals_`: (V, 3) precomputed vertex normals for smooth shading.
    """
    h, w = camera.height, camera.width
    rows, cols = np.divmod(np.arange(h * w), w)
    origins = camera.pixel_centers(rows, cols)
    direction = camera_direction(camera).astype(np.float64)
    face, bary = caster.cast(origins, direction)
    hit = face >= 0
    idx = np.nonzero(hit)[0]
    tri_idx = caster.faces[face[idx]]
    tri = caster.vertices[tri_idx]  # (K, 3, 3)
    ng = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    o = origins[idx]
    denom = ng @ direction
    t = np.einsum("ij,ij->i", tri[:, 0] - o, ng) / np.where(np.abs(denom) > 1e-30, denom, 1.0)
    pts = o + t[:, None] * direction
    ng = normalize(ng)
    flip = np.where(denom > 0.0, -1.0, 1.0)  # make every normal face the camera (open garment sheets)
    ng *= flip[:, None]
    n = ng
    if smooth_normals:
        vn = vertex_normals_ if vertex_normals_ is not None else vertex_normals(caster.vertices, caster.faces)
        ns = np.einsum("kj,kjd->kd", bary[idx].astype(np.float64), np.asarray(vn, np.float64)[tri_idx])
        ns = normalize(ns * flip[:, None])
        ok = (ns @ direction) < -1e-3  # grazing smooth normals that turn away fall back to the face normal
        n = np.where(ok[:, None], ns, ng)
    normal = np.zeros((h * w, 3), dtype=np.float32)
    normal[idx] = n
    point = np.zeros((h * w, 3), dtype=np.float32)
    point[idx] = pts
    depth = np.full(h * w, np.inf, dtype=np.float32)
    depth[idx] = t
    return {
        "normal": normal.reshape(h, w, 3),
        "hit": hit.reshape(h, w),
        "point": point.reshape(h, w, 3),
        "face": face.reshape(h, w),
        "bary": bary.reshape(h, w, 3),
        "depth": depth.reshape(h, w),
    }


def render_views(
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    resolution: int = 1024,
    views: Sequence[str] = VIEWS,
    margin: float = DEFAULT_MARGIN,
    cameras: Mapping[str, OrthoCamera] | None = None,
    smooth_normals: bool = True,
) -> dict[str, dict[str, Any]]:
    """Orthographic ray-cast renders of a mesh (the scan) from the front and the back.

    scan_vertices: (Vs, 3) float32; scan_faces: (Fs, 3) int32; resolution: side of the square images; margin: fraction
    of the extent added on each side; cameras: ready-made cameras (e.g. the scan's, to render the posed body in the
    same frame) — `resolution`, `views` and `margin` are then ignored.

    Returns {view: {normal (H, W, 3) float32, hit (H, W) bool, point (H, W, 3) float32, face (H, W) int32 (-1 empty),
    bary (H, W, 3) float32, depth (H, W) float32 (+inf empty), camera: OrthoCamera}} (see `cast_view`).
    """
    v = np.asarray(scan_vertices, dtype=np.float64)
    f = np.asarray(scan_faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise FreeclothError(f"render: scan_vertices: expected (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise FreeclothError(f"render: scan_faces: expected (F, 3), got {f.shape}")
    cams = dict(cameras) if cameras is not None else frame_cameras(v, resolution, views, margin)
    if len(f) == 0 or f.min() < 0 or f.max() >= len(v):
        raise FreeclothError(f"render: scan_faces: empty or index out of range for {len(v)} vertices")
    caster = RayCaster(v, f)
    vn = vertex_normals(caster.vertices, caster.faces) if smooth_normals else None
    out: dict[str, dict[str, Any]] = {}
    for name, cam in cams.items():
        view: dict[str, Any] = cast_view(caster, cam, smooth_normals=smooth_normals, vertex_normals_=vn)
        view["camera"] = cam
        out[name] = view
    return out


# --------------------------------------------------------------------------------------------------------------------
# Images and storage


def normal_image(
    normal: np.ndarray, hit: np.ndarray, camera: OrthoCamera | None = None, background: int = 255
) -> np.ndarray:
    """A normal map as RGB: colour = normal * 127.5 + 128 (clipped), `background` grey where `hit` is False.

    normal: (H, W, 3) world-space unit normals; hit: (H, W) bool; camera: when given, normals are shown in camera space
    (`camera_space_normals`), otherwise in world space. Returns (H, W, 3) uint8.
    """
    n = camera_space_normals(normal, camera) if camera is not None else np.asarray(normal, dtype=np.float32)
    img = np.clip(np.floor(n * 127.5 + 128.0), 0, 255).astype(np.uint8)
    img[~np.asarray(hit, dtype=bool)] = np.uint8(background)
    return img


def view_image(view: Mapping[str, Any], camera_space: bool = True) -> np.ndarray:
    """The normal-coloured RGB image of one rendered view (see `normal_image`): (H, W, 3) uint8."""
    return normal_image(view["normal"], view["hit"], view["camera"] if camera_space else None)


def views_to_arrays(views: Mapping[str, Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Flatten `render_views` output for `pipeline.io.save_npz`: keys
    ``{view}_{normal|hit|point|face|bary|depth}`` and ``{view}_camera_{key}`` for the keys of `camera_arrays`."""
    out: dict[str, np.ndarray] = {}
    for name, view in views.items():
        for key in VIEW_IMAGE_KEYS:
            if key in view:
                out[f"{name}_{key}"] = np.asarray(view[key])
        for key, arr in camera_arrays(view["camera"]).items():
            out[f"{name}_camera_{key}"] = arr
    return out


def views_from_arrays(arrays: Mapping[str, np.ndarray], source: str = "views.npz") -> dict[str, dict[str, Any]]:
    """Inverse of `views_to_arrays`; a missing array raises FreeclothError naming `source` and the key."""
    names = [n for n in VIEWS if f"{n}_camera_view" in arrays]
    if not names:
        raise FreeclothError(f"{source}: no '<view>_camera_view' array (expected views {list(VIEWS)})")
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        view: dict[str, Any] = {}
        for key in VIEW_IMAGE_KEYS:
            full = f"{name}_{key}"
            if full not in arrays:
                raise FreeclothError(f"{source}: missing array '{full}'")
            view[key] = np.asarray(arrays[full])
        cam: dict[str, np.ndarray] = {}
        for key in ("view", "center", "pixel_size", "size", "origin_y"):
            full = f"{name}_camera_{key}"
            if full not in arrays:
                raise FreeclothError(f"{source}: missing array '{full}'")
            cam[key] = np.asarray(arrays[full])
        view["camera"] = camera_from_arrays(cam)
        out[name] = view
    return out


# ----------------------------------------------------------------------------------------------------------- render


def canonical_frame(frames_art: Artifact) -> tuple[int, dict[str, np.ndarray]]:
    from pipeline.stages.frames import frames_index, load_frame

    fid = int(frames_index(frames_art)["canonical_frame"])
    return fid, load_frame(frames_art, fid)


def run_render(ctx: StageContext) -> dict[str, Any]:
    from pipeline.stages.render import render_views, view_image, views_to_arrays

    p = ctx.params
    fid, frame = canonical_frame(ctx.inputs["frames"])
    views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=p.resolution, margin=p.margin)
    save_npz(ctx.out_dir / "views.npz", **views_to_arrays(views))
    imgs = {name: view_image(v) for name, v in views.items()}
    for name, img in imgs.items():
        save_png(ctx.out_dir / f"{name}.png", img)
    save_png(ctx.out_dir / "views.png", np.concatenate([imgs[n] for n in ("front", "back") if n in imgs], axis=1))
    return {"frame": fid, "resolution": p.resolution, "hit_pixels": {n: int(v["hit"].sum()) for n, v in views.items()}}


def load_views(art: Artifact) -> dict[str, dict[str, Any]]:
    from pipeline.stages.render import views_from_arrays

    path = art.file("views.npz")
    return views_from_arrays(load_npz(path), source=str(path))
