"""The ``cutmap`` stage: the garment-specific clothing-cut map (paper supp., "Garment-specific Clothing-cut Map").

Every body point (the UV-sampled points of the body artifact) gets one label:

- ``UNCLOTHED`` (0): head, hands and feet by part, plus exposed skin: body points whose outward normal meets the scan
  within `CutmapParams.skin_distance` (bare legs below the hem, bare arms);
- ``GENERATED`` (2): body points under the loose garment. Two tests, unioned: (a) as in the paper, the nearest
  rendered scan point of a body point (over the hit points of both views) lies in a loose mask; (b) a visual-hull
  test that also covers what front/back views never see (the inner legs): the point projects into the loose mask in
  BOTH views and its depth lies between the front and the back loose surface. Then a closing over the posed body
  points (dilate, erode, majority vote within a radius) fills pinholes, and only torso and leg parts may be generated;
- ``DEFORMED`` (1): the rest (under the near-body garment).

All geometry happens on the posed, near-canonical frame that was rendered. Pure functions over arrays; the DAG stage
stores `cutmap_arrays`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from .errors import FreeclothError
from .geometry import OrthoCamera, barycentric_interpolate, normalize, vertex_normals
from .parts import LEG_PARTS, UNCLOTHED_PARTS, Part

UNCLOTHED, DEFORMED, GENERATED = 0, 1, 2
LABEL_NAMES = ("unclothed", "deformed", "generated")
NO_POINT = 255  # UV label image value of pixels without a body point
LABEL_COLORS = np.array([[240, 200, 40], [60, 110, 220], [70, 180, 80]], dtype=np.uint8)  # paper: yellow/blue/green
DEFAULT_LOOSE_PARTS: tuple[int, ...] = (int(Part.TORSO), *(int(p) for p in LEG_PARTS))


class CutmapParams(BaseModel):
    """Parameters of `compute_cutmap` (metres)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    skin_distance: float = Field(
        0.003, gt=0.0, le=0.05, description="a body point is skin when the scan meets its normal this close"
    )
    hull_tolerance: float = Field(0.01, ge=0.0, le=0.1, description="depth slack of the visual-hull test")
    nn_max_distance: float = Field(0.25, gt=0.0, description="ignore rendered points farther than this (NN test)")
    closing_radius: float = Field(0.02, ge=0.0, le=0.2, description="radius of the closing over body points")
    vote_radius: float = Field(0.015, ge=0.0, le=0.2, description="radius of the final majority vote")
    closing: bool = True
    loose_parts: tuple[int, ...] = DEFAULT_LOOSE_PARTS


# --------------------------------------------------------------------------------------------------------------------
# Helpers


def posed_body_points(body: Mapping[str, np.ndarray], posed_vertices: np.ndarray) -> np.ndarray:
    """Body points on a posed body: (V, 3) posed vertices -> (N, 3) float32 (barycentric interpolation)."""
    return barycentric_interpolate(
        np.asarray(posed_vertices, dtype=np.float32), body["faces"], body["bp_face"], body["bp_bary"]
    ).astype(np.float32)


def _project(camera: OrthoCamera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points (N, 3) -> (rows (N,) int64, cols (N,) int64, inside (N,) bool) of the pixels they fall in."""
    rc = camera.project(points)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < camera.height) & (rc[:, 1] >= 0) & (rc[:, 1] < camera.width)
    return np.clip(rc[:, 0], 0, camera.height - 1), np.clip(rc[:, 1], 0, camera.width - 1), inside


def visual_hull_test(
    points: np.ndarray,
    views: Mapping[str, Mapping[str, Any]],
    masks: Mapping[str, np.ndarray],
    tolerance: float = 0.01,
) -> np.ndarray:
    """Which points lie inside the loose garment's front/back visual hull.

    points: (N, 3); views: `render.render_views` output with 'front' and 'back' (point (H, W, 3), camera); masks:
    {view: (H, W) bool loose mask}. A point is inside when its pixel is loose in both views and its y lies between the
    front loose surface's y and the back loose surface's y (each widened by `tolerance` metres). Returns (N,) bool.
    """
    for name in ("front", "back"):
        if name not in views or name not in masks:
            raise FreeclothError(f"cutmap: views/masks: the visual-hull test needs a '{name}' view and mask")
    p = np.asarray(points, dtype=np.float64)
    inside = np.ones(len(p), dtype=bool)
    bounds = {}
    for name in ("front", "back"):
        cam: OrthoCamera = views[name]["camera"]
        r, c, ok = _project(cam, p)
        m = np.asarray(masks[name], dtype=bool) & np.asarray(views[name]["hit"], dtype=bool)
        inside &= ok & m[r, c]
        bounds[name] = np.asarray(views[name]["point"], dtype=np.float64)[r, c, 1]
    y = p[:, 1]
    inside &= (y >= bounds["front"] - tolerance) & (y <= bounds["back"] + tolerance)
    return inside


def _knn(tree: cKDTree, points: np.ndarray, radius: float, k: int) -> np.ndarray:
    """(N, k) int64 indices of up to k neighbours within `radius` (the point itself included), -1 padding."""
    dist, idx = tree.query(points, k=min(k, tree.n), distance_upper_bound=radius, workers=2)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(points), -1)
    idx[~np.isfinite(np.asarray(dist).reshape(idx.shape))] = -1
    return idx


def _neighbour_stats(values: np.ndarray, nbrs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(any, mean) of boolean `values` (N,) over the valid entries of `nbrs` (N, k) -> (N,) bool, (N,) float64."""
    valid = nbrs >= 0
    v = np.asarray(values, dtype=bool)[np.maximum(nbrs, 0)] & valid
    cnt = np.maximum(valid.sum(axis=1), 1)
    return v.any(axis=1), v.sum(axis=1) / cnt


def close_labels(
    points: np.ndarray,
    selected: np.ndarray,
    closing_radius: float,
    vote_radius: float,
    allowed: np.ndarray,
    k: int = 48,
) -> np.ndarray:
    """Morphological closing of a point selection on a surface point cloud, then a majority vote.

    points: (N, 3); selected: (N,) bool; allowed: (N,) bool, points that may be selected at all. Dilation selects
    every point with a selected point among its (up to k) neighbours within `closing_radius`, erosion keeps the
    dilated points whose whole neighbourhood is dilated, then each point takes the majority of its neighbours within
    `vote_radius`. Returns (N,) bool (a subset of `allowed`).
    """
    allowed = np.asarray(allowed, dtype=bool)
    sel = np.asarray(selected, dtype=bool) & allowed
    if not sel.any():
        return sel
    p = np.asarray(points, dtype=np.float64)
    tree = cKDTree(p)
    if closing_radius > 0:
        nb = _knn(tree, p, closing_radius, k)
        dil = _neighbour_stats(sel, nb)[0] & allowed
        ero = _neighbour_stats(dil, nb)[1] >= 1.0 - 1e-9
        sel = (dil & ero & allowed) | sel
    if vote_radius > 0:
        nb = _knn(tree, p, vote_radius, k)
        sel = (_neighbour_stats(sel, nb)[1] > 0.5) & allowed
    return sel


def skin_along_normals(
    points: np.ndarray,
    normals: np.ndarray,
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    tolerance: float = 0.003,
) -> np.ndarray:
    """Which body points show as skin: the scan surface met along the point's outward normal is the body itself.

    points, normals: (N, 3) posed body points and unit outward normals; scan mesh (Vs, 3) / (Fs, 3). A ray starts
    `tolerance` inside the body and runs along the normal; the point is skin when the first scan hit lies within
    `tolerance` of the point (i.e. closer than 2 x tolerance from the ray's start). Unlike a nearest-surface test
    this keeps body points right under the edge of a near-body garment (neckline, sleeve, hem of a top) as covered.
    Returns (N,) bool.
    """
    from .geometry import RayCaster

    p = np.asarray(points, dtype=np.float64)
    n = normalize(np.asarray(normals, dtype=np.float64))
    caster = RayCaster(scan_vertices, scan_faces)
    face, bary = caster.cast_rays(p - tolerance * n, n)
    hit = face >= 0
    t = np.full(len(p), np.inf)
    if hit.any():
        tri = caster.vertices[caster.faces[face[hit]]]
        q = np.einsum("kj,kjd->kd", bary[hit].astype(np.float64), tri)
        t[hit] = np.linalg.norm(q - (p[hit] - tolerance * n[hit]), axis=1)
    return t <= 2.0 * tolerance


# --------------------------------------------------------------------------------------------------------------------
# The cut map


def compute_cutmap(
    views: Mapping[str, Mapping[str, Any]],
    masks: Mapping[str, np.ndarray],
    frame: Mapping[str, np.ndarray],
    body: Mapping[str, np.ndarray],
    params: CutmapParams | None = None,
    uv_resolution: int | None = None,
) -> dict[str, np.ndarray]:
    """Label every body point unclothed (0) / deformed (1) / generated (2).

    views: `render.render_views` of the frame's scan (front and back); masks: {view: (H, W) bool loose mask};
    frame: posed_vertices (V, 3), scan_vertices (Vs, 3), scan_faces (Fs, 3) (GT labels are never read);
    body: the body artifact (faces, vertex_parts, bp_face, bp_bary, bp_pixel, bp_part); uv_resolution: side of the
    body's UV raster (default: 256 when every bp_pixel fits, else the next power of two).

    Returns {labels (N,) uint8; face_labels (F,) uint8 (majority of the face's points; faces without a point: the
    label of the nearest body point on the posed body, unclothed parts forced); uv_labels (R, R) uint8 (R the UV
    resolution, NO_POINT where no point); counts (3,) int64 points per label; generated_nn (N,) bool,
    generated_hull (N,) bool, skin (N,) bool (the evidence before the closing)}.
    """
    prm = params or CutmapParams()
    posed = np.asarray(frame["posed_vertices"], dtype=np.float32)
    faces = np.asarray(body["faces"])
    bp_part = np.asarray(body["bp_part"]).astype(np.int64)
    n = len(bp_part)
    pts = posed_body_points(body, posed)

    # (a) nearest rendered scan point of every body point, loose or not (the paper's NN assignment).
    cloud, loose = [], []
    for name, view in views.items():
        hit = np.asarray(view["hit"], dtype=bool)
        if name not in masks:
            raise FreeclothError(f"cutmap: masks: no mask for view '{name}'")
        m = np.asarray(masks[name], dtype=bool)
        if m.shape != hit.shape:
            raise FreeclothError(f"cutmap: masks: '{name}' mask is {m.shape}, view is {hit.shape}")
        cloud.append(np.asarray(view["point"], dtype=np.float32)[hit])
        loose.append(m[hit])
    cloud_pts = np.concatenate(cloud)
    cloud_loose = np.concatenate(loose)
    gen_nn = np.zeros(n, dtype=bool)
    if len(cloud_pts) and cloud_loose.any():
        dist, nn = cKDTree(cloud_pts, balanced_tree=False, compact_nodes=False).query(
            pts, k=1, distance_upper_bound=prm.nn_max_distance, workers=2
        )
        ok = np.isfinite(dist)
        gen_nn[ok] = cloud_loose[nn[ok]]

    # (b) visual hull of the loose masks (covers the inner legs).
    gen_hull = (
        visual_hull_test(pts, views, masks, prm.hull_tolerance)
        if "front" in views and "back" in views
        else np.zeros(n, dtype=bool)
    )

    allowed = np.isin(bp_part, np.asarray(prm.loose_parts, dtype=np.int64))
    generated = (gen_nn | gen_hull) & allowed
    if prm.closing:
        generated = close_labels(pts, generated, prm.closing_radius, prm.vote_radius, allowed)

    vn = vertex_normals(posed, faces)
    nrm = barycentric_interpolate(vn, faces, body["bp_face"], body["bp_bary"])
    skin = skin_along_normals(pts, nrm, frame["scan_vertices"], frame["scan_faces"], prm.skin_distance)
    unclothed_part = np.isin(bp_part, np.asarray(sorted(int(p) for p in UNCLOTHED_PARTS), dtype=np.int64))

    labels = np.full(n, DEFORMED, dtype=np.uint8)
    labels[skin & ~generated] = UNCLOTHED
    labels[generated] = GENERATED
    labels[unclothed_part] = UNCLOTHED

    face_labels = face_labels_from_points(labels, body["bp_face"], faces, np.asarray(body["vertex_parts"]), posed, pts)
    return {
        "labels": labels,
        "face_labels": face_labels,
        "uv_labels": uv_label_image(labels, body["bp_pixel"], uv_resolution or _uv_resolution(body["bp_pixel"])),
        "counts": np.bincount(labels, minlength=3).astype(np.int64),
        "generated_nn": gen_nn,
        "generated_hull": gen_hull,
        "skin": skin,
    }


def face_labels_from_points(
    labels: np.ndarray,
    bp_face: np.ndarray,
    faces: np.ndarray,
    vertex_parts: np.ndarray,
    vertices: np.ndarray,
    points: np.ndarray,
) -> np.ndarray:
    """Per-face labels: the majority label of the face's body points (ties: the higher label); faces without points
    take the label of the body point nearest their centroid, and faces whose corners are mostly unclothed parts are
    unclothed. labels: (N,) uint8; bp_face: (N,) int; faces: (F, 3); vertex_parts: (V,); vertices: (V, 3) and
    points: (N, 3) in the same (posed) space. Returns (F,) uint8."""
    f = np.asarray(faces, dtype=np.int64)
    nf = len(f)
    counts = np.zeros((nf, 3), dtype=np.int64)
    np.add.at(counts, (np.asarray(bp_face, dtype=np.int64), np.asarray(labels, dtype=np.int64)), 1)
    has = counts.sum(axis=1) > 0
    out = (2 - np.argmax(counts[:, ::-1], axis=1)).astype(np.uint8)
    empty = np.nonzero(~has)[0]
    if len(empty) and len(points):
        cent = np.asarray(vertices, dtype=np.float64)[f[empty]].mean(axis=1)
        _, nn = cKDTree(np.asarray(points, dtype=np.float64)).query(cent, k=1, workers=2)
        out[empty] = np.asarray(labels)[nn]
    unclothed_codes = np.asarray(sorted(int(p) for p in UNCLOTHED_PARTS))
    corner_unclothed = np.isin(np.asarray(vertex_parts)[f], unclothed_codes).sum(axis=1) >= 2
    out[~has & corner_unclothed] = UNCLOTHED
    return out


def _uv_resolution(bp_pixel: np.ndarray) -> int:
    """256 when every pixel fits, else the next power of two above the largest pixel index."""
    top = int(np.max(bp_pixel)) + 1 if len(bp_pixel) else 1
    return 256 if top <= 256 else 1 << (top - 1).bit_length()


def uv_label_image(labels: np.ndarray, bp_pixel: np.ndarray, resolution: int = 256) -> np.ndarray:
    """labels: (N,) uint8, bp_pixel: (N, 2) int (row, col) -> (resolution, resolution) uint8, NO_POINT elsewhere."""
    img = np.full((resolution, resolution), NO_POINT, dtype=np.uint8)
    px = np.asarray(bp_pixel, dtype=np.int64)
    if len(px) and (px.min() < 0 or px.max() >= resolution):
        raise FreeclothError(f"cutmap: bp_pixel: pixel outside the {resolution}x{resolution} UV raster")
    img[px[:, 0], px[:, 1]] = np.asarray(labels, dtype=np.uint8)
    return img


def cutmap_accuracy(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Agreement of two cut maps over body points. pred, gt: (N,) labels 0/1/2 -> {iou_unclothed, iou_deformed,
    iou_generated, accuracy} (an IoU is 1.0 when the label is absent from both)."""
    p = np.asarray(pred).astype(np.int64).reshape(-1)
    g = np.asarray(gt).astype(np.int64).reshape(-1)
    if p.shape != g.shape:
        raise FreeclothError(f"cutmap: accuracy: pred has {p.size} labels, gt {g.size}")
    out: dict[str, float] = {}
    for lab, name in enumerate(LABEL_NAMES):
        inter = np.sum((p == lab) & (g == lab))
        union = np.sum((p == lab) | (g == lab))
        out[f"iou_{name}"] = float(inter / union) if union else 1.0
    out["accuracy"] = float(np.mean(p == g)) if p.size else 1.0
    return out


def cutmap_arrays(result: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What the cutmap artifact stores (for `pipeline.io.save_npz`): labels, face_labels, uv_labels, counts."""
    return {k: np.asarray(result[k]) for k in ("labels", "face_labels", "uv_labels", "counts")}


# --------------------------------------------------------------------------------------------------------------------
# Visualisation


def splat_points(
    points: np.ndarray,
    colors: np.ndarray,
    normals: np.ndarray | None,
    forward: np.ndarray,
    right: np.ndarray,
    size: int,
    radius: int = 2,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Z-buffered orthographic splatting of coloured points into a white (size, size, 3) uint8 image.

    points: (N, 3); colors: (N, 3) uint8; normals: optional (N, 3) for Lambert shading; forward: (3,) viewing
    direction; right: (3,) image-right axis (image up = right x forward); radius: square splat half-size in pixels;
    bounds: (lo (3,), hi (3,)) of the framing (default: the points' box). With normals, back-facing points
    (normal . forward > 0.3) are not drawn.
    """
    p = np.asarray(points, dtype=np.float64)
    fwd = normalize(np.asarray(forward, dtype=np.float64))
    rgt = normalize(np.asarray(right, dtype=np.float64))
    up = np.cross(rgt, fwd)
    lo, hi = bounds if bounds is not None else (p.min(axis=0), p.max(axis=0))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cu, cv = corners @ rgt, corners @ up
    extent = max(cu.max() - cu.min(), cv.max() - cv.min()) * 1.06 + 1e-9
    s = size / extent
    u0, v0 = 0.5 * (cu.max() + cu.min()), 0.5 * (cv.max() + cv.min())
    col = np.floor((p @ rgt - u0) * s + size / 2).astype(np.int64)
    row = np.floor(-(p @ up - v0) * s + size / 2).astype(np.int64)
    depth = p @ fwd
    c = np.asarray(colors, dtype=np.float64)
    if normals is not None:
        facing = -(np.asarray(normals, dtype=np.float64) @ fwd)
        shade = 0.45 + 0.55 * np.clip(facing, 0.0, 1.0)
        c = c * shade[:, None]
        # back-facing points never show through the gaps between front-facing splats
        depth = np.where(facing < -0.3, np.inf, depth)
    c8 = np.clip(c, 0, 255).astype(np.uint8)
    offs = np.arange(-radius, radius + 1)
    dr, dc = (a.reshape(-1) for a in np.meshgrid(offs, offs, indexing="ij"))
    rr = (row[:, None] + dr[None]).reshape(-1)
    cc = (col[:, None] + dc[None]).reshape(-1)
    who = np.repeat(np.arange(len(p)), len(dr))
    ok = (rr >= 0) & (rr < size) & (cc >= 0) & (cc < size) & np.isfinite(depth[who])
    pix, who = rr[ok] * size + cc[ok], who[ok]
    order = np.lexsort((who, depth[who], pix))  # per pixel: nearest first, then lowest index (deterministic)
    pix, who = pix[order], who[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    owner = np.full(size * size, -1, dtype=np.int64)
    owner[pix[first]] = who[first]
    owner = _fill_pinholes(owner.reshape(size, size))
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    have = owner >= 0
    img[have] = c8[owner[have]]
    return img


def _fill_pinholes(owner: np.ndarray) -> np.ndarray:
    """Empty pixels (-1) of an (H, W) owner image with at least 6 of their 8 neighbours filled take the first filled
    neighbour's owner (removes the speckle between splats). -> (H, W) int64."""
    pad = np.pad(owner, 1, constant_values=-1)
    h, w = owner.shape
    shifts = [pad[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w] for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    filled = sum((s >= 0).astype(np.int64) for s in shifts)
    out = owner.copy()
    hole = (owner < 0) & (filled >= 6)
    for s in shifts:
        take = hole & (out < 0) & (s >= 0)
        out[take] = s[take]
    return out


def _label_text(img: np.ndarray, text: str, org: tuple[int, int] = (8, 22), scale: float = 0.6) -> None:
    import cv2

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 4, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), 1, cv2.LINE_AA)


def _fit(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if img.shape[0] == size and img.shape[1] == size:
        return img
    interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_NEAREST
    return cv2.resize(img, (size, size), interpolation=interp)


def cutmap_viz(
    views: Mapping[str, Mapping[str, Any]],
    masks: Mapping[str, np.ndarray],
    result: Mapping[str, np.ndarray],
    body: Mapping[str, np.ndarray],
    posed_vertices: np.ndarray,
    tile: int = 384,
    title: str = "",
) -> np.ndarray:
    """One preview image of a cut map: top row = front/back normal maps with the loose mask overlaid (green tint,
    outlined) and the UV label map; bottom row = the body points coloured by label (yellow unclothed, blue deformed,
    green generated) seen from front, back and the side (z-buffered splats), plus a legend.

    views/masks: as for `compute_cutmap`; result: its output; body: the body artifact; posed_vertices: (V, 3) the
    frame's posed body; tile: side of each panel. Returns (2 * tile + 28, 3 * tile, 3) uint8.
    """
    import cv2

    from .geometry import vertex_normals
    from .render import view_image

    labels = np.asarray(result["labels"]).astype(np.int64)
    panels_top: list[np.ndarray] = []
    for name in ("front", "back"):
        if name not in views:
            panels_top.append(np.full((tile, tile, 3), 255, np.uint8))
            continue
        img = view_image(views[name]).astype(np.float32)
        m = np.asarray(masks.get(name, np.zeros(img.shape[:2], bool)), dtype=bool)
        green = np.array(LABEL_COLORS[GENERATED], dtype=np.float32)
        img[m] = 0.45 * img[m] + 0.55 * green
        img8 = img.astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        lw = max(1, img8.shape[0] // 256)
        cv2.drawContours(img8, contours, -1, (20, 110, 30), lw, cv2.LINE_AA)
        img8 = _fit(img8, tile)
        _label_text(img8, f"{name} + loose mask")
        panels_top.append(img8)
    uv = np.asarray(result["uv_labels"])
    uv_rgb = np.full((*uv.shape, 3), 255, dtype=np.uint8)
    valid = uv != NO_POINT
    uv_rgb[valid] = LABEL_COLORS[uv[valid]]
    uv_rgb = _fit(uv_rgb, tile)
    _label_text(uv_rgb, "UV cut map")
    panels_top.append(uv_rgb)

    posed = np.asarray(posed_vertices, dtype=np.float32)
    pts = posed_body_points(body, posed)
    vn = vertex_normals(posed, body["faces"])
    nrm = normalize(barycentric_interpolate(vn, body["faces"], body["bp_face"], body["bp_bary"]).astype(np.float64))
    colors = LABEL_COLORS[labels]
    bounds = (pts.min(axis=0), pts.max(axis=0))
    panels_bot: list[np.ndarray] = []
    for name, fwd, rgt in (
        ("front", (0, 1, 0), (1, 0, 0)),
        ("back", (0, -1, 0), (-1, 0, 0)),
        ("side (from +X)", (-1, 0, 0), (0, 1, 0)),
    ):
        img = splat_points(
            pts,
            colors,
            nrm,
            np.asarray(fwd, float),
            np.asarray(rgt, float),
            tile,
            radius=max(1, tile // 256),
            bounds=bounds,
        )
        _label_text(img, f"body points: {name}")
        panels_bot.append(img)
    grid = np.concatenate([np.concatenate(panels_top, axis=1), np.concatenate(panels_bot, axis=1)], axis=0)
    legend = np.full((28, grid.shape[1], 3), 255, dtype=np.uint8)
    counts = np.bincount(labels, minlength=3)
    x = 8
    for lab, name in enumerate(LABEL_NAMES):
        legend[6:22, x : x + 16] = LABEL_COLORS[lab]
        text = f"{name} {int(counts[lab])}"
        cv2.putText(legend, text, (x + 22, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + 9 * len(text)
    if title:
        cv2.putText(legend, title, (x + 10, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([grid, legend], axis=0)


# --------------------------------------------------------------------------------------------------------------------
# A synthetic scene with exact ground truth (tests, benchmarks)


def _tube(
    a: np.ndarray,
    b: np.ndarray,
    radii: np.ndarray,
    t_rings: np.ndarray,
    n_theta: int,
    tile: tuple[float, float, float, float],
    caps: tuple[bool, bool] = (True, True),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tube around the segment a -> b: rings at fractions `t_rings` (R,) of radius `radii` (R,), optional flat caps,
    outward (right-hand) faces, and a UV chart in `tile` = (u0, v0, du, dv) (side in the lower 3/4, caps above).
    Returns vertices (V, 3) float64, faces (F, 3) int64, corner_uvs (F, 3, 2) float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    e = (b - a) / np.linalg.norm(b - a)
    p = np.cross(e, [1.0, 0.0, 0.0] if abs(e[0]) < 0.9 else [0.0, 1.0, 0.0])
    p /= np.linalg.norm(p)
    q = np.cross(e, p)
    t = np.asarray(t_rings, np.float64)
    r = np.broadcast_to(np.asarray(radii, np.float64), t.shape)
    th = 2.0 * np.pi * np.arange(n_theta) / n_theta
    radial = np.cos(th)[:, None] * p + np.sin(th)[:, None] * q
    verts = (a + t[:, None, None] * (b - a) + r[:, None, None] * radial[None]).reshape(-1, 3)
    u0, v0, du, dv = tile
    nt = len(t)
    i, j = np.meshgrid(np.arange(nt - 1), np.arange(n_theta), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    jn = (j + 1) % n_theta
    q00, q01, q11, q10 = i * n_theta + j, i * n_theta + jn, (i + 1) * n_theta + jn, (i + 1) * n_theta + j
    uv00 = np.stack([u0 + du * j / n_theta, v0 + 0.75 * dv * t[i]], 1)
    uv01 = np.stack([u0 + du * (j + 1) / n_theta, v0 + 0.75 * dv * t[i]], 1)
    uv11 = np.stack([u0 + du * (j + 1) / n_theta, v0 + 0.75 * dv * t[i + 1]], 1)
    uv10 = np.stack([u0 + du * j / n_theta, v0 + 0.75 * dv * t[i + 1]], 1)
    faces = [np.stack([q00, q01, q11], 1), np.stack([q00, q11, q10], 1)]
    uvs = [np.stack([uv00, uv01, uv11], 1), np.stack([uv00, uv11, uv10], 1)]
    for end, (on, ring) in enumerate(zip(caps, (0, nt - 1), strict=True)):
        if not on:
            continue
        centre = len(verts)
        verts = np.concatenate([verts, (a + t[ring] * (b - a))[None]])
        jj = np.arange(n_theta)
        tri = np.stack([np.full(n_theta, centre), ring * n_theta + jj, ring * n_theta + (jj + 1) % n_theta], 1)
        cu, cv, rr = u0 + du * (0.25 + 0.5 * end), v0 + 0.875 * dv, 0.12 * min(du, dv)
        ang0, ang1 = th, np.roll(th, -1)
        uv = np.stack(
            [
                np.broadcast_to([cu, cv], (n_theta, 2)),
                np.stack([cu + rr * np.cos(ang0), cv + rr * np.sin(ang0)], 1),
                np.stack([cu + rr * np.cos(ang1), cv + rr * np.sin(ang1)], 1),
            ],
            1,
        )
        if end == 0:  # the start cap faces -e
            tri, uv = tri[:, [0, 2, 1]], uv[:, [0, 2, 1]]
        faces.append(tri)
        uvs.append(uv)
    return verts, np.concatenate(faces).astype(np.int64), np.concatenate(uvs)


class SyntheticBody:
    """A capsule-like body (torso, head, two legs, two A-pose arms as tubes), just enough of
    `pipeline.bodymodel.BodyModel` for `pipeline.body.build_body_arrays`: canonical_vertices (V, 3) float32, faces
    (F, 3) int32 (several closed, overlapping shells: signed distance by winding number still works), corner_uvs
    (F, 3, 2) float32, vertex_parts (V,) uint8."""

    name = "synthetic"
    pose_dim = 0

    def __init__(self, canonical_vertices: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray, parts: np.ndarray):
        self.canonical_vertices = canonical_vertices
        self.faces = faces
        self.corner_uvs = corner_uvs
        self.vertex_parts = parts


def synthetic_scene(
    hem_z: float = -0.35, waist_z: float = 0.30, hem_radius: float = 0.26, top_offset: float = 0.007
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A skirt scene with exact ground truth, in the data contract's units and axes (Z up, facing -Y, left = +X).

    Body: torso tube r = 0.14 m over z in [0, 0.55], head sphere, legs r = 0.065 m at x = +-0.08 over [-0.85, 0]
    (feet: the lowest 8 cm; upper/lower legs split at z = -0.42), arms hanging outwards (hands: the last 7 cm).
    Scan: visible skin (head, arms, legs below the hem, foot soles) + a near-body top (torso offset by `top_offset`
    above the waist, with a shoulder cap) + a frustum skirt from the waist (r = torso + 5 mm) to `hem_z`
    (`hem_radius`). GT per body point: generated inside the skirt's z range on torso and legs, unclothed for
    head/hands/feet/arms outside the top and bare legs, deformed under the top.

    Returns (body arrays as `pipeline.body.build_body_arrays`, frame {pose (0,), posed_vertices, vertex_transforms
    (identity), scan_vertices, scan_faces, scan_face_label (0 skin / 1 top / 2 skirt), scan_points, scan_normals,
    scan_label, bp_gt_label, clearance ()}).
    """
    from .body import build_body_arrays
    from .geometry import sample_surface

    torso_r, leg_r, leg_x, arm_r = 0.14, 0.065, 0.08, 0.04
    pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # verts, faces, uvs, vertex part

    def add(v: np.ndarray, f: np.ndarray, uv: np.ndarray, part: np.ndarray) -> None:
        pieces.append((v, f, uv, part))

    # torso (rings include the waist), tile top-left
    tz = np.unique(np.concatenate([np.linspace(0.0, 0.55, 23), [waist_z]]))
    v, f, uv = _tube((0, 0, 0), (0, 0, 0.55), torso_r, tz / 0.55, 64, (0.0, 0.5, 0.5, 0.5))
    add(v, f, uv, np.full(len(v), int(Part.TORSO)))
    # head: a sphere as a tube with varying radius (closed by small caps)
    phi = np.linspace(-0.48 * np.pi, 0.48 * np.pi, 17)
    hc, hr = np.array([0.0, 0.0, 0.64]), 0.1
    zs = hr * np.sin(phi)
    v, f, uv = _tube(
        hc + np.array([0.0, 0.0, zs[0]]),
        hc + np.array([0.0, 0.0, zs[-1]]),
        hr * np.cos(phi),
        (zs - zs[0]) / (zs[-1] - zs[0]),
        32,
        (0.0, 0.0, 0.25, 0.5),
    )
    add(v, f, uv, np.full(len(v), int(Part.HEAD)))
    # legs
    lz = np.unique(np.concatenate([np.linspace(-0.85, 0.0, 35), [hem_z, -0.42, -0.77]]))
    for side, x, tile in ((1, leg_x, (0.5, 0.5, 0.25, 0.5)), (-1, -leg_x, (0.75, 0.5, 0.25, 0.5))):
        v, f, uv = _tube((x, 0, -0.85), (x, 0, 0.0), leg_r, (lz + 0.85) / 0.85, 32, tile)
        z = v[:, 2]
        upper, lower, foot = (
            (Part.UPPERLEG_L, Part.LOWERLEG_L, Part.FOOT_L)
            if side > 0
            else (Part.UPPERLEG_R, Part.LOWERLEG_R, Part.FOOT_R)
        )
        part = np.where(z > -0.42, int(upper), np.where(z > -0.77, int(lower), int(foot)))
        add(v, f, uv, part)
    # bare arms beside the torso (not touching the top), down and outwards
    for side, tile in ((1, (0.25, 0.0, 0.125, 0.5)), (-1, (0.375, 0.0, 0.125, 0.5))):
        a = np.array([side * 0.195, 0.0, 0.50])
        b = np.array([side * 0.33, 0.0, 0.04])
        t = np.linspace(0.0, 1.0, 21)
        v, f, uv = _tube(a, b, arm_r, t, 24, tile)
        along = (v - a) @ (b - a) / np.sum((b - a) ** 2)
        arm, hand = (Part.ARM_L, Part.HAND_L) if side > 0 else (Part.ARM_R, Part.HAND_R)
        add(v, f, uv, np.where(along > 1.0 - 0.07 / np.linalg.norm(b - a), int(hand), int(arm)))

    verts, faces, uvs, parts, offset = [], [], [], [], 0
    for v, f, uv, part in pieces:
        verts.append(v)
        faces.append(f + offset)
        uvs.append(uv)
        parts.append(part)
        offset += len(v)
    V = np.concatenate(verts).astype(np.float32)
    F = np.concatenate(faces).astype(np.int32)
    body_model = SyntheticBody(V, F, np.concatenate(uvs).astype(np.float32), np.concatenate(parts).astype(np.uint8))
    body = build_body_arrays(body_model, 256)

    # ---- scan: visible skin + top + skirt
    vf = V[F].astype(np.float64)
    cz = vf[..., 2].mean(axis=1)
    fpart = np.asarray(body_model.vertex_parts)[F[:, 0]].astype(np.int64)
    is_leg = np.isin(fpart, [int(p) for p in (*LEG_PARTS, Part.FOOT_L, Part.FOOT_R)])
    is_arm = np.isin(fpart, [int(p) for p in (Part.ARM_L, Part.ARM_R, Part.HAND_L, Part.HAND_R)])
    skin_face = (
        (fpart == int(Part.HEAD)) & (cz > 0.55 + top_offset)
        | is_leg & (vf[..., 2].max(axis=1) <= hem_z + 1e-6)
        | is_arm
    )
    parts_v, parts_f, parts_l = [V.astype(np.float64)], [F[skin_face].astype(np.int64)], [np.zeros(skin_face.sum())]
    n_off = len(V)
    top_z = np.linspace(waist_z, 0.55 + top_offset, 12)
    tv, tf, _ = _tube(
        (0, 0, 0),
        (0, 0, 0.55 + top_offset),
        torso_r + top_offset,
        top_z / (0.55 + top_offset),
        64,
        (0, 0, 1, 1),
        caps=(False, True),
    )
    parts_v.append(tv)
    parts_f.append(tf + n_off)
    parts_l.append(np.ones(len(tf)))
    n_off += len(tv)
    sz = np.linspace(0.0, 1.0, 40)
    sr = torso_r + 0.005 + (hem_radius - torso_r - 0.005) * sz
    sv, sf, _ = _tube((0, 0, waist_z), (0, 0, hem_z), sr, sz, 96, (0, 0, 1, 1), caps=(False, False))
    parts_v.append(sv)
    parts_f.append(sf + n_off)
    parts_l.append(np.full(len(sf), 2))
    scan_v = np.concatenate(parts_v).astype(np.float32)
    scan_f = np.concatenate(parts_f).astype(np.int32)
    used = np.unique(scan_f)
    remap = np.full(len(scan_v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    scan_v, scan_f = scan_v[used], remap[scan_f].astype(np.int32)
    scan_face_label = np.concatenate(parts_l).astype(np.uint8)
    samples = sample_surface(scan_v, scan_f, 20000, np.random.default_rng(0))

    # ---- GT per body point
    bp = body["bp_canonical"].astype(np.float64)
    part = body["bp_part"].astype(np.int64)
    torso_or_leg = np.isin(part, [int(Part.TORSO), *(int(p) for p in LEG_PARTS)])
    gt = np.full(len(bp), DEFORMED, dtype=np.uint8)
    under_skirt = torso_or_leg & (bp[:, 2] < waist_z) & (bp[:, 2] > hem_z)
    bare_leg = np.isin(part, [int(p) for p in LEG_PARTS]) & (bp[:, 2] <= hem_z)
    bare_arm = np.isin(part, [int(Part.ARM_L), int(Part.ARM_R)])
    gt[under_skirt] = GENERATED
    gt[bare_leg | bare_arm] = UNCLOTHED
    gt[np.isin(part, sorted(int(p) for p in UNCLOTHED_PARTS))] = UNCLOTHED
    frame = {
        "pose": np.zeros(0, dtype=np.float32),
        "posed_vertices": V.copy(),
        "vertex_transforms": np.broadcast_to(np.eye(4, dtype=np.float32), (len(V), 4, 4)).copy(),
        "scan_vertices": scan_v,
        "scan_faces": scan_f,
        "scan_face_label": scan_face_label,
        "scan_points": samples.points,
        "scan_normals": samples.normals,
        "scan_label": scan_face_label[samples.face],
        "bp_gt_label": gt,
        "clearance": np.asarray(hem_radius - torso_r, dtype=np.float32),
    }
    return body, frame
