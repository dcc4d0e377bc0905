"""Pictures of a cut map: body points splatted in UV and posed views, coloured by label."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.body.geometry import barycentric_interpolate, normalize
from pipeline.stages.cutmap import GENERATED, LABEL_COLORS, LABEL_NAMES, NO_POINT, posed_body_points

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
    labels = np.asarray(result["labels"]).astype(np.int64)
    top = [_mask_panel(views, masks, name, tile) for name in ("front", "back")]
    top.append(_uv_panel(np.asarray(result["uv_labels"]), tile))
    bottom = _body_point_panels(labels, body, posed_vertices, tile)
    grid = np.concatenate([np.concatenate(top, axis=1), np.concatenate(bottom, axis=1)], axis=0)
    return np.concatenate([grid, _legend(labels, grid.shape[1], title)], axis=0)


def _mask_panel(
    views: Mapping[str, Mapping[str, Any]], masks: Mapping[str, np.ndarray], name: str, tile: int
) -> np.ndarray:
    """A view's normal map with its loose mask tinted green and outlined -> (tile, tile, 3) uint8 (white if absent)."""
    import cv2

    from pipeline.stages.render import view_image

    if name not in views:
        return np.full((tile, tile, 3), 255, np.uint8)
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
    return img8


def _uv_panel(uv: np.ndarray, tile: int) -> np.ndarray:
    """The UV label image in the label colours -> (tile, tile, 3) uint8."""
    uv_rgb = np.full((*uv.shape, 3), 255, dtype=np.uint8)
    valid = uv != NO_POINT
    uv_rgb[valid] = LABEL_COLORS[uv[valid]]
    uv_rgb = _fit(uv_rgb, tile)
    _label_text(uv_rgb, "UV cut map")
    return uv_rgb


def _body_point_panels(
    labels: np.ndarray, body: Mapping[str, np.ndarray], posed_vertices: np.ndarray, tile: int
) -> list[np.ndarray]:
    """The posed body points coloured by label from the front, the back and the side -> 3 x (tile, tile, 3) uint8."""
    from pipeline.body.geometry import vertex_normals

    posed = np.asarray(posed_vertices, dtype=np.float32)
    pts = posed_body_points(body, posed)
    vn = vertex_normals(posed, body["faces"])
    nrm = normalize(barycentric_interpolate(vn, body["faces"], body["bp_face"], body["bp_bary"]).astype(np.float64))
    colors = LABEL_COLORS[labels]
    bounds = (pts.min(axis=0), pts.max(axis=0))
    panels: list[np.ndarray] = []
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
        panels.append(img)
    return panels


def _legend(labels: np.ndarray, width: int, title: str) -> np.ndarray:
    """A 28-pixel strip with the label colours, their point counts and the title -> (28, width, 3) uint8."""
    import cv2

    legend = np.full((28, width, 3), 255, dtype=np.uint8)
    counts = np.bincount(labels, minlength=3)
    x = 8
    for lab, name in enumerate(LABEL_NAMES):
        legend[6:22, x : x + 16] = LABEL_COLORS[lab]
        text = f"{name} {int(counts[lab])}"
        cv2.putText(legend, text, (x + 22, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + 9 * len(text)
    if title:
        cv2.putText(legend, title, (x + 10, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return legend
