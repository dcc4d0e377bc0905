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

Near-body top (tank / t-shirt / bodice): the posed body's torso faces (and short sleeves) offset outward along
the posed vertex normals by `top_offset`; the body faces it copies are hidden under it.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.ndimage import gaussian_filter1d

from pipeline.body.geometry import vertex_normals
from pipeline.body.parts import Part

GarmentType = Literal["skirt", "dress", "longdress"]
TopType = Literal["none", "tank", "tshirt", "bodice"]

N_DIRECTIONS = 96  # support-function directions per level (outer polygon: < 0.2 mm from the hull at r = 0.3 m)
CHECK_RADIUS = 0.02  # clearance checks read distances up to this (m); farther points read CHECK_RADIUS


class GarmentSpec(BaseModel):
    """A demo outfit: one loose garment plus a near-body top.

    type: skirt | dress | longdress. length: hem depth below the waist as a fraction of the canonical waist-to-ankle
    height. flare: A-line slope (extra radius per metre below any level the cloth hangs from; 0 = straight).
    waist_height: the waist line between the crotch (0) and the natural waist (1). fold_count / fold_amplitude
    (metres, reached towards the hem): radial folds. top: none | tank | tshirt | bodice. top_offset: distance of the
    top from the skin (m). ease: gap between the body's hull and the loose garment at the waist and hips (m).
    clearance: the minimum garment-body distance guaranteed (m). row_spacing (m), columns: grid resolution.
    seed: fold phases and irregularity.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    type: GarmentType
    length: float = Field(ge=0.1, le=1.0)
    flare: float = Field(ge=0.0, le=2.0)
    waist_height: float = Field(ge=0.0, le=1.3)
    fold_count: int = Field(ge=0, le=48)
    fold_amplitude: float = Field(ge=0.0, le=0.08)
    top: TopType
    top_offset: float = Field(0.008, ge=0.004, le=0.02)
    ease: float = Field(0.016, ge=0.006, le=0.1)
    clearance: float = Field(0.005, ge=0.001, le=0.05)
    row_spacing: float = Field(0.012, ge=0.004, le=0.05)
    columns: int = Field(128, ge=16, le=1024)
    seed: int = 0

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        # Short A-line skirt with a fitted t-shirt: loose.
        "skirt": dict(length=0.45, flare=0.15, waist_height=0.85, fold_count=9, fold_amplitude=0.010, top="tshirt"),
        # Knee-length dress with a fitted bodice: looser.
        "dress": dict(length=0.62, flare=0.28, waist_height=1.0, fold_count=11, fold_amplitude=0.018, top="bodice"),
        # Ankle-length flowing dress: very loose.
        "longdress": dict(
            length=0.96, flare=0.42, waist_height=1.0, fold_count=13, fold_amplitude=0.028, top="bodice", columns=160
        ),
    }

    @classmethod
    def preset(cls, kind: str) -> GarmentSpec:
        """The default spec of a garment type; ValueError naming the known types otherwise."""
        if kind not in cls.PRESETS:
            raise ValueError(f"unknown garment type {kind!r} (known: {', '.join(cls.PRESETS)})")
        return cls(type=kind, **cls.PRESETS[kind])  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------------------
# Per-body data (canonical landmarks, slice topology, top regions)


@dataclass(frozen=True)
class GarmentRig:
    """What the garments need to know about a body topology, from its canonical arrays (see `garment_rig`).

    faces: (F, 3) int32; vertex_parts: (V,) uint8; canonical: (V, 3) float32; slice_edges: (E, 2) int32 edges of the
    faces the loose garment is fitted to (no arm, hand or head vertex); z_crotch, z_waist, z_ankle: canonical
    heights (m) of the crotch, the natural waist and the ankles; arm_roots: (2, 3) canonical centres of the left/right
    arm's boundary with the torso; arm_axes: (2, 3) unit directions down the upper arms; z_neck: lowest canonical
    height of the head part.
    """

    faces: np.ndarray
    vertex_parts: np.ndarray
    canonical: np.ndarray
    slice_edges: np.ndarray
    z_crotch: float
    z_waist: float
    z_ankle: float
    z_neck: float
    arm_roots: np.ndarray
    arm_axes: np.ndarray

    def waist_z(self, spec: GarmentSpec) -> float:
        """Canonical height of the garment's waist line."""
        return self.z_crotch + spec.waist_height * (self.z_waist - self.z_crotch)

    def drop(self, spec: GarmentSpec) -> float:
        """Hem depth below the waist (m)."""
        return spec.length * (self.waist_z(spec) - self.z_ankle)


_RIG_CACHE: OrderedDict[str, GarmentRig] = OrderedDict()
_TOP_CACHE: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()


def _arrays_key(canonical: np.ndarray, faces: np.ndarray, parts: np.ndarray) -> str:
    h = hashlib.sha1()
    for a in (canonical, faces, parts):
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode() + a.dtype.str.encode())
        h.update(a.tobytes())
    return h.hexdigest()


def garment_rig(body_arrays: dict[str, np.ndarray]) -> GarmentRig:
    """The GarmentRig of a body (memoised on the arrays' content). body_arrays needs canonical_vertices (V, 3),
    faces (F, 3) and vertex_parts (V,) (the `body` artifact's arrays)."""
    v = np.asarray(body_arrays["canonical_vertices"], dtype=np.float32)
    f = np.asarray(body_arrays["faces"], dtype=np.int32)
    parts = np.asarray(body_arrays["vertex_parts"], dtype=np.uint8)
    key = _arrays_key(v, f, parts)
    rig = _RIG_CACHE.get(key)
    if rig is None:
        rig = _build_rig(v, f, parts)
        _RIG_CACHE[key] = rig
        while len(_RIG_CACHE) > 8:
            _RIG_CACHE.popitem(last=False)
    return rig


def _build_rig(v: np.ndarray, f: np.ndarray, parts: np.ndarray) -> GarmentRig:
    arm_like = np.isin(parts, [Part.ARM_L, Part.ARM_R, Part.HAND_L, Part.HAND_R, Part.HEAD])
    face_ok = ~arm_like[f].any(axis=1)
    e = np.concatenate([f[face_ok][:, [0, 1]], f[face_ok][:, [1, 2]], f[face_ok][:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0).astype(np.int32)

    torso = parts == Part.TORSO
    mid = torso & (np.abs(v[:, 0]) < 0.03)
    z_crotch = float(v[mid, 2].min()) if mid.any() else float(v[torso, 2].min())
    feet = np.isin(parts, [Part.FOOT_L, Part.FOOT_R])
    z_ankle = float(v[feet, 2].max())
    head = parts == Part.HEAD
    z_neck = float(v[head, 2].min())

    # Natural waist: the narrowest torso level between the widest hip level and 20 cm below the neck.
    trunk = np.isin(parts, [Part.TORSO, Part.UPPERLEG_L, Part.UPPERLEG_R])
    zs = np.arange(z_crotch - 0.1, z_neck, 0.01)
    width = np.array([_half_width(v, trunk, z) for z in zs])
    width = np.where(np.isfinite(width), width, np.nan)
    low = (zs >= z_crotch - 0.1) & (zs <= z_crotch + 0.15)
    z_hip = float(zs[low][np.nanargmax(width[low])])
    win = (zs >= z_hip + 0.1) & (zs <= z_neck - 0.2)
    smooth = np.convolve(np.nan_to_num(width, nan=1.0), np.ones(5) / 5, mode="same")
    z_waist = float(zs[win][np.argmin(smooth[win])]) if win.any() else z_hip + 0.25

    roots, axes = [], []
    for arm in (Part.ARM_L, Part.ARM_R):
        a = parts == arm
        # Arm vertices that share a face with a torso vertex: the arm's boundary ring.
        fa = f[(a[f].any(axis=1)) & (torso[f].any(axis=1))]
        ring = np.unique(fa[a[fa]])
        root = v[ring].mean(axis=0)
        near = a & (np.linalg.norm(v - root, axis=1) < 0.25)
        d = v[near].mean(axis=0) - root
        roots.append(root)
        axes.append(d / np.linalg.norm(d))
    return GarmentRig(
        faces=f,
        vertex_parts=parts,
        canonical=v,
        slice_edges=e,
        z_crotch=z_crotch,
        z_waist=z_waist,
        z_ankle=z_ankle,
        z_neck=z_neck,
        arm_roots=np.stack(roots).astype(np.float32),
        arm_axes=np.stack(axes).astype(np.float32),
    )


def _half_width(v: np.ndarray, mask: np.ndarray, z: float, band: float = 0.0125) -> float:
    sel = mask & (np.abs(v[:, 2] - z) < band)
    return float(np.abs(v[sel, 0]).max()) if sel.any() else float("nan")


def top_region(rig: GarmentRig, top: TopType, waist_z: float) -> np.ndarray:
    """Canonical vertices covered by the near-body top. -> (V,) bool.

    The torso between 6 cm below the waist line (tucked under the loose garment) and a neckline (3 cm below the head
    part at the back, deeper at the front); 'tank' leaves the shoulders bare (straps), 'bodice' covers them,
    'tshirt' adds short sleeves (the first 13 cm of each upper arm).
    """
    key = (_arrays_key(rig.canonical, rig.faces, rig.vertex_parts), f"{top}:{waist_z:.6f}")
    cached = _TOP_CACHE.get(key)
    if cached is not None:
        return cached
    v, p = rig.canonical, rig.vertex_parts
    if top == "none":
        region = np.zeros(len(v), dtype=bool)
    else:
        front = np.clip(-(v[:, 1] - 0.0) / 0.08, 0.0, 1.0)  # 1 on the chest, 0 on the back
        drop = {"tank": 0.07, "bodice": 0.06, "tshirt": 0.035}[top]
        neck = rig.z_neck - 0.03 - drop * front
        region = (p == Part.TORSO) & (v[:, 2] <= neck) & (v[:, 2] >= waist_z - 0.06)
        if top == "tank":
            strap = 0.55 * float(np.abs(rig.arm_roots[:, 0]).mean())
            armpit = float(rig.arm_roots[:, 2].min()) - 0.03
            region &= ~((np.abs(v[:, 0]) > strap) & (v[:, 2] > armpit))
        if top == "tshirt":
            for arm, root, axis in zip((Part.ARM_L, Part.ARM_R), rig.arm_roots, rig.arm_axes, strict=True):
                s = (v - root) @ axis
                region |= (p == arm) & (s < 0.13)
    _TOP_CACHE[key] = region
    while len(_TOP_CACHE) > 16:
        _TOP_CACHE.popitem(last=False)
    return region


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
    z = z_top - depth

    faces = _grid_faces(rows, cols)
    # 5. Clearance check and push-out.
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
    return LooseGarment(
        vertices=verts.astype(np.float32),
        faces=faces,
        rows=rows,
        cols=cols,
        z=z.astype(np.float64),
        centers=centers.astype(np.float64),
        radii=radii.astype(np.float64),
        inner_radii=inner.astype(np.float64),
        yaw=yaw,
        min_construction_clearance=min_clear,
        checked_points=pts,
        checked_sdf=sdf.astype(np.float32),
    )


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


# ----------------------------------------------------------------------------------------------------------------
# Fast near-surface signed distance


_wp: Any = None
_near_kernel: Any = None
_near_cache: OrderedDict[str, Any] = OrderedDict()


def _warp_near() -> Any:
    """warp (quiet) and an unsigned closest-point kernel with a distance cap (far points exit the BVH early)."""
    global _wp, _near_kernel
    if _wp is None:
        from pipeline.body.sdf import warp_module

        wp = warp_module()  # imported and initialised quietly, once, by the SDF module

        @wp.kernel
        def near_kernel(
            mesh: wp.uint64,
            points: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            max_dist: float,
            dist: wp.array(dtype=float),  # type: ignore[valid-type]
        ):
            tid = wp.tid()
            p = points[tid]
            q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
            if q.result:
                dist[tid] = q.sign * wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
            else:
                dist[tid] = max_dist

        _wp, _near_kernel = wp, near_kernel
    return _wp


def signed_distance_capped(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cap: float) -> np.ndarray:
    """Signed distance to a closed triangle mesh (negative inside), capped: points (N, 3), vertices (V, 3), faces
    (F, 3) -> (N,) float32, `cap` for points farther than `cap`. Fast (the BVH query stops at the cap); the sign is
    warp's angle-weighted pseudo-normal test, exact for a closed mesh away from self-intersections."""
    wp = _warp_near()
    f = np.ascontiguousarray(faces, dtype=np.int32)
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    key = hashlib.sha1(f.tobytes()).hexdigest() + str(v.shape)
    entry = _near_cache.get(key)
    if entry is None:
        pts_arr = wp.array(v, dtype=wp.vec3, device="cpu")
        idx_arr = wp.array(f.reshape(-1), dtype=wp.int32, device="cpu")
        entry = [wp.Mesh(points=pts_arr, indices=idx_arr), pts_arr, idx_arr, v.copy()]
        _near_cache[key] = entry
        while len(_near_cache) > 8:
            _near_cache.popitem(last=False)
    elif not np.array_equal(entry[3], v):
        entry[1].numpy()[:] = v
        entry[0].refit()
        entry[3] = v.copy()
    p = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0, np.float32)
    out = wp.empty(len(p), dtype=float, device="cpu")
    pts = wp.array(p, dtype=wp.vec3, device="cpu")
    wp.launch(_near_kernel, dim=len(p), inputs=[entry[0].id, pts, float(cap)], outputs=[out], device="cpu")
    return out.numpy().astype(np.float32)


def near_signed_distance(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, radius: float, exact_below: float = 0.01
) -> np.ndarray:
    """Signed distance (negative inside) for clearance checks: `radius` for points farther than `radius` from the
    mesh, the pseudo-normal signed distance below it, and the exact winding-number signed distance of
    ``pipeline.body.sdf`` wherever it is below `exact_below` (where a clearance decision is made).
    points: (N, 3), vertices: (V, 3), faces: (F, 3) -> (N,) float32."""
    from pipeline.body.sdf import signed_distance

    d = signed_distance_capped(points, vertices, faces, radius)
    near = d < exact_below
    if near.any():
        s, _ = signed_distance(np.asarray(points, np.float32)[near], vertices, faces)
        d[near] = s
    return d


# ----------------------------------------------------------------------------------------------------------------
# The near-body top


@dataclass(frozen=True)
class NearBodyTop:
    """vertices: (Vt, 3) float32 offset copies of the covered body vertices; faces: (Ft, 3) int32 (the covered body
    faces, re-indexed; orientation kept, so normals point outward); body_faces: (Ft,) int32 ids of the body faces it
    covers; region: (V,) bool covered body vertices."""

    vertices: np.ndarray
    faces: np.ndarray
    body_faces: np.ndarray
    region: np.ndarray


def build_top(
    rig: GarmentRig, posed_vertices: np.ndarray, spec: GarmentSpec, normals: np.ndarray | None = None
) -> NearBodyTop:
    """The near-body top on one posed body: the covered faces offset by `top_offset` along the posed vertex
    normals. posed_vertices: (V, 3); normals: (V, 3) unit posed vertex normals (default: computed from the mesh)."""
    region = top_region(rig, spec.top, rig.waist_z(spec))
    f = rig.faces
    body_faces = np.flatnonzero(region[f].all(axis=1)).astype(np.int32)
    if len(body_faces) == 0:
        return NearBodyTop(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), body_faces, region)
    used = np.unique(f[body_faces])
    remap = np.full(len(region), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    posed = np.asarray(posed_vertices, dtype=np.float32)
    n = vertex_normals(posed, f) if normals is None else np.asarray(normals, dtype=np.float32)
    verts = posed[used] + spec.top_offset * n[used]
    return NearBodyTop(verts.astype(np.float32), remap[f[body_faces]].astype(np.int32), body_faces, region)
