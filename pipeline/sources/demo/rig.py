"""What the demo garments know about a body topology (the garment rig: canonical landmarks, the slice topology of
the loose garment, the regions of the near-body top) and the near-body top itself: the posed body's torso faces (and
short sleeves) offset outward along the posed vertex normals by `top_offset`; the body faces it copies are hidden
under it.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pipeline.body.geometry import vertex_normals
from pipeline.body.parts import Part
from pipeline.params import TopType

if TYPE_CHECKING:
    from pipeline.params import GarmentSpec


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
