"""Normal-map rendering of point clouds (z-buffered disk splatting, pure torch) and of meshes (ray casting).

Both renderers take the same cameras and views (`model.eval.cameras`: frames, view rotations, projections) and return
the same `RenderResult`, so a point cloud's render can be compared pixel by pixel with the ray-cast render of a GT mesh
(normal-map MSE, FID on the colour images).

Outputs
-------
* **Colour**: rgb = clamp(floor(n * 127.5 + 128), 0, 255) as uint8 (the official `normal * 255 / 2 + 128` truncated to
  ubyte); background colour configurable (default white, Open3D's default background).
* **Depth**: camera-frame z in metres (+inf where empty). **Index**: point id (point renderer) or face id (mesh
  renderer), -1 where empty.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from model.eval.cameras import Camera, NormalFrame, PinholeCamera, View

__all__ = [
    "RenderResult",
    "SplatShape",
    "auto_point_radius",
    "normal_to_rgb",
    "render_mesh_normals",
    "render_points",
]

_INT64_MAX = torch.iinfo(torch.int64).max
SplatShape = Literal["disk", "square"]


# ----------------------------------------------------------------------------------------------------------- output


@dataclass
class RenderResult:
    """Per-pixel render. Leading dims (V,) present when several views were rendered at once.

    normal: (..., H, W, 3) float32 unit normals in the chosen normal frame, 0 where empty.
    depth: (..., H, W) float32 camera-frame z in metres, +inf where empty.
    index: (..., H, W) int64 point id (points) or face id (mesh), -1 where empty.
    mask: (..., H, W) bool, True where covered.
    colors: (..., H, W, C) per-point colours/labels gathered per pixel (background `fill`), or None.
    """

    normal: torch.Tensor
    depth: torch.Tensor
    index: torch.Tensor
    mask: torch.Tensor
    colors: torch.Tensor | None = field(default=None)

    def rgb(self, background: Sequence[int] = (255, 255, 255)) -> torch.Tensor:
        """(..., H, W, 3) uint8 normal-colour image (normal * 127.5 + 128, background colour where empty)."""
        return normal_to_rgb(self.normal, self.mask, background)


def normal_to_rgb(
    normal: torch.Tensor, mask: torch.Tensor | None = None, background: Sequence[int] = (255, 255, 255)
) -> torch.Tensor:
    """normal (..., H, W, 3) float in [-1, 1], mask (..., H, W) bool -> (..., H, W, 3) uint8.

    rgb = clamp(floor(n * 127.5 + 128), 0, 255); pixels outside `mask` get `background`.
    """
    rgb = torch.floor(normal.float() * 127.5 + 128.0).clamp_(0, 255).to(torch.uint8)
    if mask is not None:
        bg = torch.tensor(list(background), dtype=torch.uint8, device=rgb.device)
        rgb = torch.where(mask[..., None], rgb, bg)
    return rgb


def _stack(results: list[RenderResult]) -> RenderResult:
    colors = None if results[0].colors is None else torch.stack([r.colors for r in results])  # type: ignore[misc]
    return RenderResult(
        normal=torch.stack([r.normal for r in results]),
        depth=torch.stack([r.depth for r in results]),
        index=torch.stack([r.index for r in results]),
        mask=torch.stack([r.mask for r in results]),
        colors=colors,
    )


# ----------------------------------------------------------------------------------------------------------- points


def _to_tensor(x: torch.Tensor | np.ndarray, device: torch.device | None = None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))
    return t.to(device) if device is not None else t


def _transform(points: torch.Tensor, camera: Camera, view: View) -> torch.Tensor:
    m, b = camera.world_to_camera(view)
    mt = torch.as_tensor(m, dtype=points.dtype, device=points.device)
    bt = torch.as_tensor(b, dtype=points.dtype, device=points.device)
    return points @ mt.T + bt


def auto_point_radius(
    points: torch.Tensor | np.ndarray,
    camera: Camera,
    view: View = "front",
    k: int = 8,
    scale: float = 1.0,
    min_radius: float = 0.5,
    max_radius: float = 8.0,
    max_samples: int = 20000,
    seed: int = 0,
) -> float:
    """Splat radius in pixels from the points' own spacing: `scale` × the median, over (up to `max_samples`, seeded)
    points, of the distance to their k-th nearest neighbour converted to pixels at that point's depth; clamped to
    [min_radius, max_radius].

    points: (N, 3) object frame. With k = 8 a disk holds ~8 points' worth of area (ρπr² ≈ 8), so a uniformly sampled
    surface seen face-on has an uncovered-pixel probability of about e^-8 and little back-surface bleed-through.
    Uses scipy cKDTree on the CPU (a one-off scalar; the splatting itself stays on the points' device).
    """
    from scipy.spatial import cKDTree

    pts = _to_tensor(points).detach().to("cpu", torch.float64)
    n = pts.shape[0]
    if n < k + 1:
        return float(max_radius)
    arr = pts.numpy()
    sel = np.random.default_rng(seed).choice(n, size=max_samples, replace=False) if n > max_samples else np.arange(n)
    dist, _ = cKDTree(arr).query(arr[sel], k=k + 1, workers=2)
    spacing = torch.from_numpy(dist[:, k])
    depth = _transform(pts[sel], camera, view)[:, 2]
    spacing_px = spacing * camera.pixels_per_metre(depth)
    r = scale * float(torch.median(spacing_px))
    return float(min(max(r, min_radius), max_radius))


def _disk_offsets(r_max: float, device: torch.device) -> torch.Tensor:
    """(K, 2) int64 pixel offsets (dx, dy) of the window that can hold a disk of radius r_max around any sub-pixel
    centre: |d| <= floor(r_max + 0.5)."""
    rr = math.floor(r_max + 0.5)
    ax = torch.arange(-rr, rr + 1, device=device)
    dy, dx = torch.meshgrid(ax, ax, indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=1)


def _splat_zbuffer(
    uv: torch.Tensor,
    depth: torch.Tensor,
    radius: torch.Tensor | float,
    height: int,
    width: int,
    max_candidates: int = 1 << 23,
    shape: SplatShape = "disk",
) -> torch.Tensor:
    """Z-buffered disk (or square) splatting. uv (N, 2) float pixel coords, depth (N,) float (any sign), radius float
    or (N,) pixels -> (H*W,) int64 winning point index, -1 where empty.

    Each point covers the pixels whose centres lie within `radius` of (u, v) — Euclidean ("disk") or per axis
    ("square": Open3D's / OpenGL's `point_size` 2·radius squares) — and always at least its nearest pixel.
    Key = (float32 bits of depth - min(depth)) << 32 | point id, reduced per pixel with `scatter_reduce(amin)`: the
    nearest point wins, ties go to the lower id. The N × K candidate pairs go in chunks of at most `max_candidates`.
    """
    device = uv.device
    n = uv.shape[0]
    hw = height * width
    if n == 0:
        return torch.full((hw,), -1, dtype=torch.int64, device=device)
    if n >= 1 << 31:
        raise ValueError("render_points: at most 2^31 - 1 points")
    rad = torch.as_tensor(radius, dtype=uv.dtype, device=device)
    rr = math.floor(float(rad.max()) + 0.5)
    offsets = _disk_offsets(float(rad.max()), device)  # (K, 2), |offset| <= rr
    base = torch.round(uv).to(torch.int64)  # (N, 2) nearest pixel
    # Points whose whole window is off the image cannot contribute; the rest write into a z-buffer padded by 2·rr so
    # no per-candidate bounds test is needed (the padding is cropped away at the end).
    keep = (base[:, 0] >= -rr) & (base[:, 0] <= width - 1 + rr) & (base[:, 1] >= -rr) & (base[:, 1] <= height - 1 + rr)
    ids = torch.nonzero(keep).squeeze(1)
    n_keep = ids.shape[0]
    pad = 2 * rr
    wp, hp = width + 2 * pad, height + 2 * pad
    zbuf = torch.full((hp * wp + 1,), _INT64_MAX, dtype=torch.int64, device=device)  # last slot takes the rejects
    dump = hp * wp
    if n_keep:
        d32 = (depth - depth.min()).to(torch.float32).clamp_min(0.0).contiguous()
        key_hi = d32.view(torch.int32).to(torch.int64) << 32  # bits of a non-negative float are monotone in it
        keys = (key_hi | torch.arange(n, device=device, dtype=torch.int64))[ids]
        b_k = base[ids]
        frac = uv[ids] - b_k.to(uv.dtype)  # (n, 2) in [-0.5, 0.5]
        base_flat = (b_k[:, 1] + pad) * wp + (b_k[:, 0] + pad)  # (n,)
        off_flat = offsets[:, 1] * wp + offsets[:, 0]  # (K,)
        r2 = rad * rad
        r2 = r2[ids] if r2.ndim else r2
        is_centre = (offsets[:, 0] == 0) & (offsets[:, 1] == 0)
        off_f = offsets.to(uv.dtype)
        k = offsets.shape[0]
        step = max(1, max_candidates // k)
        for s in range(0, n_keep, step):
            e = min(n_keep, s + step)
            dx = off_f[None, :, 0] - frac[s:e, None, 0]  # (n, K) pixel centre - point centre
            dy = off_f[None, :, 1] - frac[s:e, None, 1]
            r2_c = r2[s:e, None] if r2.ndim else r2
            inside = (dx * dx + dy * dy) <= r2_c if shape == "disk" else torch.maximum(dx * dx, dy * dy) <= r2_c
            ok = inside | is_centre[None, :]
            flat = torch.where(ok, base_flat[s:e, None] + off_flat[None, :], dump)
            zbuf.scatter_reduce_(0, flat.reshape(-1), keys[s:e, None].expand(-1, k).reshape(-1), "amin")
    zb = zbuf[:dump].reshape(hp, wp)[pad : pad + height, pad : pad + width].reshape(-1)
    return torch.where(zb == _INT64_MAX, -1, zb & 0xFFFFFFFF)


def _render_points_one(
    points: torch.Tensor,
    normals: torch.Tensor,
    camera: Camera,
    view: View,
    radius: float | torch.Tensor | Literal["auto"],
    colors: torch.Tensor | None,
    fill: float | int,
    cull_backfaces: bool,
    normal_frame: NormalFrame,
    shape: SplatShape = "disk",
) -> RenderResult:
    """One view of `render_points` (same arguments) -> (H, W, ...) outputs."""
    h, w = camera.height, camera.width
    device = points.device
    pc = _transform(points, camera, view)  # (N, 3) camera frame
    uv, valid = camera.project(pc)
    if isinstance(radius, str):
        if radius != "auto":
            raise ValueError(f"radius must be a number, an (N,) tensor or 'auto', got {radius!r}")
        radius = auto_point_radius(points, camera, view)
    rad = torch.as_tensor(radius, dtype=pc.dtype, device=device)
    if rad.ndim and rad.shape != (points.shape[0],):
        raise ValueError(f"radius tensor must be (N,) = ({points.shape[0]},), got {tuple(rad.shape)}")
    margin = math.floor(float(rad.max()) + 0.5) + 1 if rad.numel() else 1
    valid &= (uv[:, 0] > -margin) & (uv[:, 0] < w - 1 + margin) & (uv[:, 1] > -margin) & (uv[:, 1] < h - 1 + margin)
    m, _ = camera.world_to_camera(view)
    n_cam = normals @ torch.as_tensor(m, dtype=normals.dtype, device=device).T  # (N, 3) camera frame
    if cull_backfaces:
        # Keep the points whose normal faces the camera: n_cam · (camera centre - point) > 0.
        to_cam = -pc if isinstance(camera, PinholeCamera) else pc.new_tensor([0.0, 0.0, -1.0]).expand_as(pc)
        valid &= (n_cam * to_cam).sum(-1) > 0
    sel = torch.nonzero(valid).squeeze(1)
    win = _splat_zbuffer(uv[sel], pc[sel, 2], rad[sel] if rad.ndim else rad, h, w, shape=shape)
    mask = win >= 0
    pid = torch.where(mask, sel[win.clamp_min(0)], -1)
    g = pid.clamp_min(0)
    if normal_frame == "view":
        n_out = n_cam * n_cam.new_tensor([1.0, -1.0, -1.0])  # OpenCV camera frame -> OpenGL view frame
    elif normal_frame in ("object", "world"):
        n_out = normals @ torch.as_tensor(camera.normal_rotation(view, normal_frame), dtype=normals.dtype).to(device).T
    else:
        raise ValueError(f"normal_frame must be 'view', 'object' or 'world', got {normal_frame!r}")
    n_out = torch.nn.functional.normalize(n_out.float(), dim=-1)
    normal = torch.where(mask[:, None], n_out[g], 0.0)
    depth = torch.where(mask, pc[g, 2].float(), math.inf)
    col = None
    if colors is not None:
        c = colors if colors.ndim == 2 else colors[:, None]
        col = torch.where(mask[:, None], c[g], torch.full((), fill, dtype=c.dtype, device=device))
        col = col.reshape(h, w, -1) if colors.ndim == 2 else col.reshape(h, w)
    return RenderResult(
        normal=normal.reshape(h, w, 3),
        depth=depth.reshape(h, w),
        index=pid.reshape(h, w),
        mask=mask.reshape(h, w),
        colors=col,
    )


def render_points(
    points: torch.Tensor | np.ndarray,
    normals: torch.Tensor | np.ndarray,
    camera: Camera,
    view: View | Sequence[View] = "front",
    *,
    radius: float | torch.Tensor | Literal["auto"] = 2.5,
    colors: torch.Tensor | np.ndarray | None = None,
    fill: float | int = -1,
    cull_backfaces: bool = False,
    normal_frame: NormalFrame = "view",
    shape: SplatShape = "disk",
) -> RenderResult:
    """Render a point cloud as a normal map by z-buffered disk splatting (pure torch, runs on the points' device).

    points: (N, 3) float object-frame positions; normals: (N, 3) float (normalised here);
    camera: `PinholeCamera` (e.g. `PinholeCamera.resynth()`) or `OrthographicCamera`;
    view: one view ("front", "back", "left", "right" or a yaw in degrees) -> (H, W, ...) outputs, or a sequence of
    views -> outputs stacked as (V, H, W, ...);
    radius: disk radius in pixels (float, or an (N,) tensor per point), or "auto" (`auto_point_radius` per view).
    Open3D's `point_size 5` of the official renders is a 5-px square: radius 2.5 with `shape="square"`;
    colors: optional (N, C) or (N,) per-point values/labels, gathered per pixel into `RenderResult.colors` with `fill`
    where empty; cull_backfaces: drop points whose normal faces away from the camera before splatting;
    normal_frame: "view" (default; OpenGL view frame, +z to the viewer), "object" (un-rotated input normals) or
    "world" (the canonical frame, Y up, un-rotated by the view: the official renders' colours);
    shape: "disk" (default) or "square" (pixels within `radius` per axis: Open3D's `point_size` = 2 · radius).
    """
    pts = _to_tensor(points)
    nrm = _to_tensor(normals, pts.device).to(pts.dtype)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ValueError(f"points and normals must both be (N, 3), got {tuple(pts.shape)} and {tuple(nrm.shape)}")
    col = None if colors is None else _to_tensor(colors, pts.device)
    if col is not None and col.shape[0] != pts.shape[0]:
        raise ValueError(f"colors must have N={pts.shape[0]} rows, got {tuple(col.shape)}")
    views = [view] if isinstance(view, str | int | float) else list(view)
    out = [
        _render_points_one(pts, nrm, camera, v, radius, col, fill, cull_backfaces, normal_frame, shape) for v in views
    ]
    return out[0] if isinstance(view, str | int | float) else _stack(out)


# ----------------------------------------------------------------------------------------------------------- meshes


def render_mesh_normals(
    vertices: torch.Tensor | np.ndarray,
    faces: torch.Tensor | np.ndarray,
    camera: Camera,
    view: View | Sequence[View] = "front",
    *,
    smooth: bool = True,
    normal_frame: NormalFrame = "view",
) -> RenderResult:
    """Ray-cast normal map of a triangle mesh (embreex), same frames and outputs as `render_points`.

    vertices: (V, 3) float object frame; faces: (F, 3) int. One ray per pixel centre, first hit (any facing).
    smooth: barycentric interpolation of area-weighted vertex normals (else flat face normals); normals come from the
    shared helpers of `pipeline.body.geometry` (right-hand winding = outward); rays go through
    `pipeline.body.geometry.RayCaster`.
    Returns `RenderResult` with `index` = face id (-1 where the ray misses); CPU tensors.
    """
    from pipeline.body.geometry import RayCaster, barycentric_interpolate, face_normals, normalize, vertex_normals

    v = np.asarray(vertices.detach().cpu() if isinstance(vertices, torch.Tensor) else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices and faces must be (V, 3) and (F, 3), got {v.shape} and {f.shape}")
    caster = RayCaster(v, f)
    vn = vertex_normals(v, f) if smooth else None
    fn = None if smooth else face_normals(v, f)
    views = [view] if isinstance(view, str | int | float) else list(view)
    out: list[RenderResult] = []
    h, w = camera.height, camera.width
    o_cam, d_cam = camera.pixel_rays()
    for vw in views:
        m, b = camera.world_to_camera(vw)
        origins = (o_cam - b) @ m  # X = M^T (X_cam - b)
        dirs = d_cam @ m
        face, bary_all = caster.cast_rays(origins, dirs)
        ray = np.flatnonzero(face >= 0)
        tri = face[ray].astype(np.int64)
        bary = bary_all[ray].astype(np.float64)
        loc = np.einsum("kj,kji->ki", bary, v[f[tri]])
        if vn is not None:
            nrm = normalize(barycentric_interpolate(vn, f, tri, bary).astype(np.float64))
        else:
            nrm = fn[tri].astype(np.float64)  # type: ignore[index]
        nrm = nrm @ camera.normal_rotation(vw, normal_frame).T
        normal = np.zeros((h * w, 3), np.float32)
        depth = np.full(h * w, np.inf, np.float32)
        index = np.full(h * w, -1, np.int64)
        normal[ray] = nrm
        depth[ray] = (loc @ m.T + b)[:, 2]
        index[ray] = tri
        out.append(
            RenderResult(
                normal=torch.from_numpy(normal.reshape(h, w, 3)),
                depth=torch.from_numpy(depth.reshape(h, w)),
                index=torch.from_numpy(index.reshape(h, w)),
                mask=torch.from_numpy(index.reshape(h, w) >= 0),
            )
        )
    return out[0] if isinstance(view, str | int | float) else _stack(out)
