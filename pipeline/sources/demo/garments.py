"""Procedural garments for the demo source, built per frame from the *posed* body (no simulation, no state).

Loose garment (skirt / dress / longdress): a triangle-strip grid, rows = height levels from the waist down to the
hem, columns = fixed angles around each level's centre (column 0 faces the body's front, angles grow towards its
left). Construction, per frame:

1. Slice the posed body (pelvis, legs and feet; never the arms or the head) with horizontal planes between the
   waist and the hem (at half the row spacing) and take the support function h(n) of each slice's convex hull in
   M directions (the support function of the points *is* that of their hull).
2. Offset by the ease, then drape: take the concave majorant over the levels (the cloth is taut between the
   points that hold it out: hips, a knee or foot that moves forward, back or apart), then
   h_k = max(h_k, h_{k-1} + flare * dz) - the cloth hangs from every higher level with a slope of at least `flare`
   (an A-line). Smooth across levels (never below h_req). The skirt thus follows and bridges the legs.
3. Turn each level into a radial function around its Steiner point (inside the convex region) at C fixed angles,
   and add the folds as a non-negative radial sinusoid growing towards the hem. Every level is a star-shaped curve
   and every row lies at one height, so the sheet cannot self-intersect (each strip's horizontal cross-sections are
   star-shaped polygons around one point).
4. A waistband annulus (one extra row at the waist height) closes the gap between the waist edge and the top.
5. Check the clearance at every vertex and triangle centroid against the posed body (a fast capped BVH query, then
   the exact winding-number signed distance of ``pipeline.body.sdf`` for every point within 1 cm) and push the grid out
   radially where it is below `clearance` + 1 mm; repeat.

The near-body top (tank / t-shirt / bodice) and the per-body garment rig live in ``pipeline.sources.demo.rig``, the
clearance queries in ``pipeline.sources.demo.clearance``; this module re-exports them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from pipeline.body.parts import Part
from pipeline.params import GarmentSpec, GarmentType
from pipeline.sources.demo.clearance import CHECK_RADIUS, near_signed_distance, signed_distance_capped
from pipeline.sources.demo.rig import GarmentRig, NearBodyTop, TopType, build_top, garment_rig, top_region

__all__ = [
    "CHECK_RADIUS",
    "GarmentRig",
    "GarmentSpec",
    "GarmentType",
    "LooseGarment",
    "NearBodyTop",
    "TopType",
    "build_loose_garment",
    "build_top",
    "garment_rig",
    "near_signed_distance",
    "signed_distance_capped",
    "top_region",
    "waist_ring",
]

N_DIRECTIONS = 96  # support-function directions per level (outer polygon: < 0.2 mm from the hull at r = 0.3 m)


# ----------------------------------------------------------------------------------------------------------------
# The loose garment


@dataclass(frozen=True)
class LooseGarment:
    """One frame's loose garment.

    vertices: (R * C + 2 C, 3) float32: R grid rows (row-major, column 0 at the body's front), the waistband's
    inner ring (C) and a copy of the waist row (C, the band's outer edge); faces: (Fg, 3) int32, outward normals
    (right-hand rule): first the 2 (R - 1) C sheet triangles, then the 2 C waistband triangles; rows, cols: grid
    size; z: (R,) row heights, descending (z[0] = waist, z[-1] = hem); centers: (R, 2) level centres (x, y);
    radii: (R, C) distances of the grid vertices from their level centre; inner_radii: (C,) the waistband's inner
    ring; yaw: rotation (rad) of column 0 from -Y about +Z; min_construction_clearance: the smallest signed distance
    to the body found at the vertices and triangle centroids after pushing out (m); checked_points / checked_sdf:
    those points (Q, 3) and their distances (Q,), float32.
    """

    vertices: np.ndarray
    faces: np.ndarray
    rows: int
    cols: int
    z: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    inner_radii: np.ndarray
    yaw: float
    min_construction_clearance: float
    checked_points: np.ndarray
    checked_sdf: np.ndarray

    @property
    def angles(self) -> np.ndarray:
        """(C,) column angles (rad) relative to the body's front."""
        return 2.0 * np.pi * np.arange(self.cols) / self.cols

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points lie inside the garment's volume (between the waist and the hem planes, inside the sheet),
        grown by `margin` (m: radially, below the hem and above the waist). points: (N, 3) -> (N,) bool."""
        p = np.asarray(points, dtype=np.float64)
        if len(p) == 0:
            return np.zeros(0, dtype=bool)
        z0, dz = float(self.z[0]), float(self.z[0] - self.z[1]) if self.rows > 1 else 1.0
        s = (z0 - p[:, 2]) / dz  # fractional row
        inside_z = (s >= -margin / dz) & (s <= self.rows - 1 + margin / dz)
        s = np.clip(s, 0.0, self.rows - 1)
        k0 = np.minimum(np.floor(s).astype(np.int64), self.rows - 2) if self.rows > 1 else np.zeros(len(p), int)
        w = (s - k0)[:, None] if self.rows > 1 else np.zeros((len(p), 1))
        k1 = np.minimum(k0 + 1, self.rows - 1)
        c = self.centers[k0] * (1 - w) + self.centers[k1] * w
        d = p[:, :2] - c
        rad = np.hypot(d[:, 0], d[:, 1])
        theta = np.mod(np.arctan2(d[:, 0], -d[:, 1]) - self.yaw, 2 * np.pi)  # 0 at the front, +pi/2 at the left
        fj = theta / (2 * np.pi) * self.cols
        j0 = np.floor(fj).astype(np.int64) % self.cols
        j1 = (j0 + 1) % self.cols
        u = fj - np.floor(fj)
        r = self.radii
        rk0 = r[k0, j0] * (1 - u) + r[k0, j1] * u
        rk1 = r[k1, j0] * (1 - u) + r[k1, j1] * u
        rr = rk0 * (1 - w[:, 0]) + rk1 * w[:, 0]
        return inside_z & (rad < rr + margin)


def _directions(m: int) -> np.ndarray:
    a = 2.0 * np.pi * np.arange(m) / m
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def _slice_support(
    vertices: np.ndarray, edges: np.ndarray, z_top: float, dz: float, n_levels: int, dirs: np.ndarray
) -> np.ndarray:
    """Support function of the body's horizontal cross-sections at z_top - i dz (i < n_levels).

    vertices: (V, 3) posed; edges: (E, 2); dirs: (M, 2) -> (n_levels, M) float64, -inf where a level is empty.
    """
    va, vb = vertices[edges[:, 0]].astype(np.float64), vertices[edges[:, 1]].astype(np.float64)
    za, zb = va[:, 2], vb[:, 2]
    lo, hi = np.minimum(za, zb), np.maximum(za, zb)
    k_first = np.ceil((z_top - hi) / dz).astype(np.int64)
    k_last = np.floor((z_top - lo) / dz).astype(np.int64)
    k_first = np.maximum(k_first, 0)
    k_last = np.minimum(k_last, n_levels - 1)
    count = np.maximum(k_last - k_first + 1, 0)
    count[hi - lo <= 0] = 0
    idx = np.repeat(np.arange(len(edges)), count)
    k = k_first[idx] + (np.arange(idx.size) - np.repeat(np.cumsum(count) - count, count))
    zk = z_top - k * dz
    t = (zk - za[idx]) / (zb[idx] - za[idx])
    pts = va[idx, :2] + t[:, None] * (vb[idx, :2] - va[idx, :2])
    out = np.full((n_levels, len(dirs)), -np.inf)
    if idx.size == 0:
        return out
    order = np.argsort(k, kind="stable")
    k, pts = k[order], pts[order].astype(np.float32)
    d32 = dirs.astype(np.float32)
    proj = d32[:, 0:1] * pts[None, :, 0] + d32[:, 1:2] * pts[None, :, 1]  # (M, P)
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    # float32 projections are rounded up by 1 um so that the support never falls inside the hull.
    out[k[starts]] = np.maximum.reduceat(proj, starts, axis=1).T.astype(np.float64) + 1e-6
    return out


def _fill_empty(h: np.ndarray) -> np.ndarray:
    """Replace empty levels (-inf rows) by the nearest non-empty level above (or below)."""
    h = h.copy()
    ok = np.isfinite(h).all(axis=1)
    if not ok.any():
        raise ValueError("garment: the body has no cross-section between the waist and the hem")
    idx = np.where(ok, np.arange(len(h)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.flatnonzero(ok)[0])
    idx[idx < 0] = first
    return h[idx]


def _concave_majorant(h: np.ndarray) -> np.ndarray:
    """Per column, the smallest concave function of the (evenly spaced) row index above h. h: (R, M) -> (R, M)."""
    rows = h.shape[0]
    out = np.empty_like(h)
    x = np.arange(rows, dtype=np.float64)
    for m in range(h.shape[1]):
        y = h[:, m].tolist()
        hull: list[int] = []
        for k in range(rows):
            while len(hull) >= 2:
                i, j = hull[-2], hull[-1]
                # drop j if it lies on or below the chord i -> k
                if (y[j] - y[i]) * (k - i) <= (y[k] - y[i]) * (j - i):
                    hull.pop()
                else:
                    break
            hull.append(k)
        out[:, m] = np.interp(x, hull, [y[i] for i in hull])
    return out


def _radial(h: np.ndarray, centers: np.ndarray, dirs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Radial function of the convex regions with support h (R, M) around centers (R, 2), along unit u (C, 2).
    -> (R, C): r = min over directions n with u.n > 0 of (h(n) - c.n) / (u.n)."""
    un = u @ dirs.T  # (C, M)
    valid = un > 0.05
    num = h - centers @ dirs.T  # (R, M)
    ratio = num[:, None, :] / np.where(valid, un, 1.0)[None]
    ratio = np.where(valid[None], ratio, np.inf)
    return ratio.min(axis=2)


def _fold_profile(spec: GarmentSpec, theta: np.ndarray) -> np.ndarray:
    """(C,) in [0, 1]: the folds' radial shape around the garment (seeded irregularity)."""
    if spec.fold_count == 0:
        return np.zeros_like(theta)
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed & 0xFFFFFFFF, 0x666F6C64]))
    phase = rng.uniform(0, 2 * np.pi)
    wobble = 0.25 * np.sin(theta + rng.uniform(0, 2 * np.pi)) + 0.15 * np.sin(2 * theta + rng.uniform(0, 2 * np.pi))
    shape = 0.5 + 0.5 * np.cos(spec.fold_count * theta + phase + 0.6 * wobble)
    amp = 1.0 + 0.35 * np.sin(3 * theta + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.5, 1.0)
    return shape * amp / 1.35


def _body_yaw(rig: GarmentRig, posed: np.ndarray, waist_z: float) -> float:
    """Yaw (rad, about +Z) of the posed pelvis: from the right to the left half of the hip ring."""
    v = rig.canonical
    ring = (rig.vertex_parts == Part.TORSO) & (np.abs(v[:, 2] - (rig.z_crotch + waist_z) / 2) < 0.03)
    left, right = ring & (v[:, 0] > 0.02), ring & (v[:, 0] < -0.02)
    d = posed[left].mean(axis=0) - posed[right].mean(axis=0)
    return float(np.arctan2(d[1], d[0]))


def waist_ring(rig: GarmentRig, spec: GarmentSpec) -> np.ndarray:
    """Canonical vertex ids of the body's waist line for `spec` (torso vertices within 1.2 cm of its height)."""
    wz = rig.waist_z(spec)
    v = rig.canonical
    trunk = np.isin(rig.vertex_parts, [Part.TORSO, Part.UPPERLEG_L, Part.UPPERLEG_R])
    ids = np.flatnonzero(trunk & (np.abs(v[:, 2] - wz) < 0.012))
    if len(ids) < 8:
        ids = np.flatnonzero(trunk & (np.abs(v[:, 2] - wz) < 0.03))
    return ids


def build_loose_garment(
    rig: GarmentRig, posed_vertices: np.ndarray, spec: GarmentSpec, max_push_rounds: int = 6
) -> LooseGarment:
    """The loose garment on one posed body. posed_vertices: (V, 3) float32 (same topology as the rig).

    At most `max_push_rounds` push-outs; `min_construction_clearance` is measured on the returned vertices (it can
    stay below the target only if the rounds run out: callers such as the random-pose rejection test it).
    """
    posed = np.asarray(posed_vertices, dtype=np.float32)
    shape = _garment_shape(rig, posed, spec)
    faces = _grid_faces(shape.rows, shape.cols)
    verts, radii, inner, min_clear, pts, sdf = _push_out(rig, posed, spec, shape, faces, max_push_rounds)
    return LooseGarment(
        vertices=verts.astype(np.float32),
        faces=faces,
        rows=shape.rows,
        cols=shape.cols,
        z=shape.z.astype(np.float64),
        centers=shape.centers.astype(np.float64),
        radii=radii.astype(np.float64),
        inner_radii=inner.astype(np.float64),
        yaw=shape.yaw,
        min_construction_clearance=min_clear,
        checked_points=pts,
        checked_sdf=sdf.astype(np.float32),
    )


@dataclass(frozen=True)
class _Shape:
    """Steps 1-4 of the construction: rows x cols grid; z (R,) row heights; centers (R, 2); radii (R, C); inner (C,)
    the waistband's inner ring; u (C, 2) unit column directions; yaw (rad)."""

    rows: int
    cols: int
    z: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    inner: np.ndarray
    u: np.ndarray
    yaw: float


def _garment_shape(rig: GarmentRig, posed: np.ndarray, spec: GarmentSpec) -> _Shape:
    """Cross-sections, ease, drape, smoothing, radial functions, folds and the waistband (steps 1-4)."""
    wz_c = rig.waist_z(spec)
    z_top = float(posed[waist_ring(rig, spec), 2].mean())
    drop = rig.drop(spec)
    rows = max(int(np.ceil(drop / spec.row_spacing)) + 1, 3)
    dz = drop / (rows - 1)
    cols = spec.columns
    dirs = _directions(N_DIRECTIONS)

    # 1. Cross-sections at half the row spacing; each row takes the max of its own and the two half-levels around it.
    sub = _slice_support(posed, rig.slice_edges, z_top + dz / 2, dz / 2, 2 * rows + 1, dirs)
    sub = _fill_empty(sub)
    h_body = np.maximum(np.maximum(sub[0:-2:2], sub[1:-1:2]), sub[2::2])  # (rows, M)
    # 2. Ease, drape, smoothing.
    inner_margin = max((spec.top_offset if spec.top != "none" else 0.0), spec.clearance) + 0.0015
    ease = max(spec.ease, inner_margin + spec.clearance, spec.clearance + 0.002)
    h_req = h_body + ease
    h = _concave_majorant(h_req)  # taut between the supports (hips, a knee or a foot pushing the cloth out)
    for k in range(1, rows):
        h[k] = np.maximum(h[k], h[k - 1] + spec.flare * dz)
    sigma = max(0.025 / dz, 0.5)
    h = np.maximum(gaussian_filter1d(h, sigma, axis=0, mode="nearest"), h_req)
    # 3. Radial functions around the Steiner points; folds.
    centers = (2.0 / N_DIRECTIONS) * (h @ dirs)  # (rows, 2)
    yaw = _body_yaw(rig, posed, wz_c)
    theta = 2.0 * np.pi * np.arange(cols) / cols
    ang = theta + yaw
    u = np.stack([np.sin(ang), -np.cos(ang)], axis=1)  # column 0 at the front (-Y), then towards +X (left)
    radii = _radial(h, centers, dirs, u)
    depth = np.arange(rows) * dz
    ramp = np.clip(depth / max(0.6 * drop, 1e-6), 0.0, 1.0)
    ramp = ramp * ramp * (3 - 2 * ramp)
    radii = radii + spec.fold_amplitude * ramp[:, None] * _fold_profile(spec, theta)[None]
    # 4. Waistband: the inner ring, just outside the top (or the skin).
    inner = _radial(h_body[:1] + inner_margin, centers[:1], dirs, u)[0]
    inner = np.minimum(inner, radii[0] - 0.001)
    return _Shape(rows, cols, z_top - depth, centers, radii, inner, u, yaw)


def _push_out(
    rig: GarmentRig,
    posed: np.ndarray,
    spec: GarmentSpec,
    shape: _Shape,
    faces: np.ndarray,
    max_push_rounds: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
    """Step 5: clearance check at the vertices and triangle centroids, radial push-out where it falls short.
    -> (vertices, radii, inner, min clearance, checked points (Q, 3) float32, their distances (Q,))."""
    rows, cols, z, centers, u = shape.rows, shape.cols, shape.z, shape.centers, shape.u
    radii, inner = shape.radii, shape.inner
    min_clear = np.inf
    pts = sdf = np.zeros((0,), np.float32)
    target = spec.clearance + 0.001
    for round_ in range(max_push_rounds + 1):
        verts = _grid_vertices(z, centers, radii, inner, u)
        pts = np.concatenate([verts, verts[faces].mean(axis=1)]).astype(np.float32)
        sdf = near_signed_distance(pts, posed, rig.faces, CHECK_RADIUS)
        min_clear = float(sdf.min())
        if min_clear >= target or round_ == max_push_rounds:
            break
        deficit = np.maximum(target + 0.001 - sdf, 0.0)
        push = np.zeros(len(verts))
        nv = len(verts)
        np.maximum.at(push, np.arange(nv), deficit[:nv])
        for c in range(3):
            np.maximum.at(push, faces[:, c], deficit[nv:])
        push *= 1.5
        n_grid = rows * cols
        grid_push = push[:n_grid].reshape(rows, cols)
        grid_push[0] = np.maximum(grid_push[0], push[n_grid + cols :])  # the waist row's copy
        radii = radii + grid_push
        inner = inner + push[n_grid : n_grid + cols]
        inner = np.minimum(inner, radii[0] - 0.001)
    return verts, radii, inner, min_clear, pts, sdf


def _grid_vertices(
    z: np.ndarray, centers: np.ndarray, radii: np.ndarray, inner: np.ndarray, u: np.ndarray
) -> np.ndarray:
    """Grid rows, the waistband's inner ring, a copy of the waist row (the band's own outer edge, so that the band
    and the sheet keep separate vertex normals) -> (R * C + 2 C, 3) float64."""
    xy = centers[:, None, :] + radii[..., None] * u[None]
    grid = np.concatenate([xy, np.broadcast_to(z[:, None, None], (*radii.shape, 1))], axis=2).reshape(-1, 3)
    ring = np.concatenate([centers[0] + inner[:, None] * u, np.full((len(u), 1), z[0])], axis=1)
    return np.concatenate([grid, ring, grid[: len(u)]])


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Triangles of the grid (outward: down x around) and of the waistband annulus (facing up). -> (F, 3) int32."""
    k, j = np.meshgrid(np.arange(rows - 1), np.arange(cols), indexing="ij")
    a = k * cols + j
    b = (k + 1) * cols + j
    c = k * cols + (j + 1) % cols
    d = (k + 1) * cols + (j + 1) % cols
    strip = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    jj = np.arange(cols)
    inner = rows * cols + jj
    inner_next = rows * cols + (jj + 1) % cols
    outer, outer_next = (rows + 1) * cols + jj, (rows + 1) * cols + (jj + 1) % cols
    band = np.concatenate([np.stack([inner, outer, inner_next], -1), np.stack([outer, outer_next, inner_next], -1)])
    return np.concatenate([strip, band]).astype(np.int32)
