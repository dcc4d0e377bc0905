"""The demo's ground-truth scan of one frame, the exact body-point labels, and the `frames` stage's per-frame function.

Scan = the *outer* surface only, as one triangle mesh with a label per face (0 skin, 1 near-body garment, 2 loose
garment): the skin that shows, the near-body top, the loose garment. Body faces under the top and body or top faces
inside the loose garment's volume are removed. N points are sampled on it area-uniformly (seeded) with unit outward
normals (interpolated vertex normals) and the label of their face.

Body-point labels (FreeCloth's cut-map convention, exact here): 2 *generated* = inside the loose garment's volume
(between the waist and the hem, the inner thighs between the legs included); 0 *unclothed* = head, hands, feet, or
skin that shows in the scan; 1 *deformed* = the rest (under the near-body top).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.body.geometry import (
    barycentric_interpolate,
    camera_space_normals,
    fast_vertex_normals,
    ortho_camera,
    ray_cast,
    sample_surface,
)
from pipeline.body.parts import UNCLOTHED_PARTS
from pipeline.labels import DEFORMED, GENERATED, LABEL_LOOSE, LABEL_NEAR, LABEL_SKIN, UNCLOTHED
from pipeline.params import ScanSpec
from pipeline.sources.demo.garments import (
    CHECK_RADIUS,
    GarmentRig,
    GarmentSpec,
    LooseGarment,
    NearBodyTop,
    build_loose_garment,
    build_top,
    garment_rig,
    near_signed_distance,
)
from pipeline.sources.frames_contract import FRAME_ARRAYS, FRAME_KEYS, contract_frame  # noqa: F401 (re-exported)

GT_UNCLOTHED, GT_DEFORMED, GT_GENERATED = UNCLOTHED, DEFORMED, GENERATED


@dataclass(frozen=True)
class ScanMesh:
    """vertices: (Vs, 3) float32; faces: (Fs, 3) int32; face_label: (Fs,) uint8 (0 skin, 1 top, 2 loose);
    body_visible: (F,) bool, the body faces that are in the scan whole (not hidden, not clipped); top_visible: (Ft,)
    bool, the same for the top's faces."""

    vertices: np.ndarray
    faces: np.ndarray
    face_label: np.ndarray
    body_visible: np.ndarray
    top_visible: np.ndarray


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop unreferenced vertices. -> (vertices (V', 3), faces re-indexed)."""
    if len(faces) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(vertices)[used], remap[faces].astype(np.int32)


def _clip_at_plane(
    vertices: np.ndarray, faces: np.ndarray, z0: float, keep_above: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Replace triangles that cross the plane z = z0 by their part above it (or below it), keeping orientation.

    vertices: (V, 3), faces: (F, 3) all crossing -> (new vertices (V + K, 3) float32, faces (F', 3) int32). Edge
    intersections are computed from the edge's lower-index end, so neighbours share bit-identical points.
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return v, f.astype(np.int32)
    side = (v[f, 2] > z0) if keep_above else (v[f, 2] < z0)  # (F, 3) vertex is kept
    n_keep = side.sum(axis=1)
    new_v: list[np.ndarray] = [v]
    out: list[np.ndarray] = []
    count = len(v)

    def cut(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        pa, pb = v[lo].astype(np.float64), v[hi].astype(np.float64)
        t = (z0 - pa[:, 2]) / np.where(pb[:, 2] != pa[:, 2], pb[:, 2] - pa[:, 2], 1.0)
        p = pa + np.clip(t, 0.0, 1.0)[:, None] * (pb - pa)
        p[:, 2] = z0
        return p.astype(np.float32)

    for kept, odd_is_kept in ((1, True), (2, False)):
        sel = np.flatnonzero(n_keep == kept)
        if len(sel) == 0:
            continue
        ff, ss = f[sel], side[sel]
        odd = np.argmax(ss if odd_is_kept else ~ss, axis=1)  # the vertex alone on its side
        rows = np.arange(len(sel))[:, None]
        rot = ff[rows, (odd[:, None] + np.arange(3)[None]) % 3]  # (c0, c1, c2), c0 the odd one, same orientation
        c0, c1, c2 = rot[:, 0], rot[:, 1], rot[:, 2]
        p01, p20 = cut(c0, c1), cut(c2, c0)
        i01 = count + np.arange(len(sel))
        i20 = count + len(sel) + np.arange(len(sel))
        new_v += [p01, p20]
        count += 2 * len(sel)
        if odd_is_kept:  # keep the corner triangle (c0, p01, p20)
            out.append(np.stack([c0, i01, i20], axis=1))
        else:  # keep the quad (p01, c1, c2, p20)
            out.append(np.stack([i01, c1, c2], axis=1))
            out.append(np.stack([i01, c2, i20], axis=1))
    faces_out = np.concatenate(out) if out else np.zeros((0, 3), np.int64)
    return np.concatenate(new_v), faces_out.astype(np.int32)


def _visible_part(
    vertices: np.ndarray, faces: np.ndarray, garment: LooseGarment
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part of a surface outside the loose garment's volume.

    Faces with every vertex inside are dropped; faces with vertices inside that cross the waist plane (or the hem
    plane) are clipped there, keeping the part above the waist (below the hem); other faces are kept whole.
    vertices: (V, 3), faces: (F, 3) -> (vertices, faces, kept_whole (F,) bool) of the visible surface (compacted).
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, bool)
    inside = garment.contains(v)[f]  # (F, 3)
    n_in = inside.sum(axis=1)
    z0, z1 = float(garment.z[0]), float(garment.z[-1])
    fz = v[f, 2]
    crosses_waist = (fz.max(axis=1) > z0) & (fz.min(axis=1) <= z0)
    crosses_hem = (fz.min(axis=1) < z1) & (fz.max(axis=1) >= z1)
    mixed = (n_in > 0) & (n_in < 3)
    clip_waist = mixed & crosses_waist
    clip_hem = mixed & crosses_hem & ~clip_waist
    whole = (n_in == 0) | (mixed & ~clip_waist & ~clip_hem)
    vw, fw = _clip_at_plane(v, f[clip_waist], z0, keep_above=True)
    vh, fh = _clip_at_plane(v, f[clip_hem], z1, keep_above=False)
    n_waist = len(vw) - len(v)
    fh = np.where(fh >= len(v), fh + n_waist, fh)
    allv = np.concatenate([v, vw[len(v) :], vh[len(v) :]])
    allf = np.concatenate([f[whole], fw, fh]).astype(np.int64)
    cv, cf = _compact(allv, allf)
    return cv.astype(np.float32), cf, whole


def assemble_scan(posed_vertices: np.ndarray, faces: np.ndarray, top: NearBodyTop, garment: LooseGarment) -> ScanMesh:
    """The outer surface of one frame. posed_vertices: (V, 3), faces: (F, 3) the body; top, garment: its clothes.

    Body faces under the top are dropped; the body and the top are cut to their parts outside the loose garment
    (see `_visible_part`); the loose garment is kept whole.
    """
    v = np.asarray(posed_vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int32)
    covered = np.zeros(len(f), dtype=bool)
    covered[top.body_faces] = True
    uncovered = np.flatnonzero(~covered)
    bv, bf, b_whole = _visible_part(v, f[uncovered], garment)
    body_visible = np.zeros(len(f), dtype=bool)
    body_visible[uncovered[b_whole]] = True
    tv, tf, t_whole = _visible_part(top.vertices, top.faces, garment)
    gv, gf = garment.vertices, garment.faces
    vertices = np.concatenate([bv, tv, gv]).astype(np.float32)
    faces_out = np.concatenate([bf, tf + len(bv), gf + len(bv) + len(tv)]).astype(np.int32)
    label = np.concatenate(
        [
            np.full(len(bf), LABEL_SKIN, np.uint8),
            np.full(len(tf), LABEL_NEAR, np.uint8),
            np.full(len(gf), LABEL_LOOSE, np.uint8),
        ]
    )
    return ScanMesh(vertices, faces_out, label, body_visible, t_whole)


@dataclass(frozen=True)
class ScanSamples:
    """points: (S, 3) float32; normals: (S, 3) float32 unit, outward; label: (S,) uint8; face: (S,) int32."""

    points: np.ndarray
    normals: np.ndarray
    label: np.ndarray
    face: np.ndarray


def sample_scan(scan: ScanMesh, n: int, seed: int) -> ScanSamples:
    """n area-uniform points on the scan (``geometry.sample_surface``, seeded), with normals interpolated from the
    scan's vertex normals (the face normal where that is degenerate)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x7363616E]))
    s = sample_surface(scan.vertices, scan.faces, n, rng, smooth_normals=False)
    vn = fast_vertex_normals(scan.vertices, scan.faces)
    corners = vn[scan.faces[s.face]]  # (S, 3, 3)
    normals = np.einsum("sk,skc->sc", s.bary.astype(np.float32), corners)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    ok = length[:, 0] > 0.5
    normals = np.where(ok[:, None], normals / np.maximum(length, 1e-12), s.normals)
    return ScanSamples(s.points, normals.astype(np.float32), scan.face_label[s.face], s.face)


def body_point_labels(
    posed_vertices: np.ndarray,
    faces: np.ndarray,
    bp_face: np.ndarray,
    bp_bary: np.ndarray,
    bp_part: np.ndarray,
    top: NearBodyTop,
    garment: LooseGarment,
) -> np.ndarray:
    """GT label per body point: 2 inside the loose garment's volume, 0 on head/hands/feet or visible skin, 1 under
    the near-body top. bp_face: (N,), bp_bary: (N, 3), bp_part: (N,) -> (N,) uint8."""
    pos = barycentric_interpolate(np.asarray(posed_vertices, np.float32), faces, bp_face, bp_bary)
    covered = np.zeros(len(faces), dtype=bool)
    covered[top.body_faces] = True
    label = np.full(len(bp_face), GT_UNCLOTHED, dtype=np.uint8)
    label[covered[bp_face]] = GT_DEFORMED
    label[garment.contains(pos)] = GT_GENERATED
    label[np.isin(bp_part, [int(p) for p in UNCLOTHED_PARTS])] = GT_UNCLOTHED
    return label


@dataclass(frozen=True)
class Outfit:
    """One frame's clothes: the loose garment and the near-body top."""

    garment: LooseGarment
    top: NearBodyTop


def dress_body(
    rig: GarmentRig, posed_vertices: np.ndarray, spec: GarmentSpec, normals: np.ndarray | None = None
) -> Outfit:
    """Build the outfit of `spec` on a posed body: posed_vertices (V, 3), normals (V, 3) its unit vertex normals
    (computed if None)."""
    return Outfit(build_loose_garment(rig, posed_vertices, spec), build_top(rig, posed_vertices, spec, normals))


def build_frame(
    model: Any,
    body_point_arrays: Mapping[str, np.ndarray],
    pose_vec: np.ndarray,
    garment_spec: GarmentSpec | Mapping[str, Any],
    n_scan_points: int,
    seed: int,
    scan_spec: ScanSpec | Mapping[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """Everything the `frames` stage stores for one demo frame (pure; the same inputs give identical arrays).

    model: a BodyModel (``pose(pose_vec) -> PosedBody``); body_point_arrays: the `body` artifact's arrays
    (canonical_vertices, faces, vertex_parts, bp_face, bp_bary, bp_part, ...); pose_vec: (P,); garment_spec: a
    GarmentSpec (or its dict). Returns exactly FRAME_KEYS: pose (P,) f32, posed_vertices (V, 3) f32,
    vertex_transforms (V, 4, 4) f32, scan_vertices (Vs, 3) f32, scan_faces (Fs, 3) i32, scan_face_label (Fs,) u8,
    scan_points (S, 3) f32, scan_normals (S, 3) f32, scan_label (S,) u8, bp_gt_label (N,) u8, clearance (1,) f32
    (the smallest loose-garment-to-body signed distance found, m, over its vertices, triangle centroids and the
    loose scan points). scan_spec (``pipeline.subject.ScanSpec``, default exact): 'fused' makes the scan
    capture-like (``pipeline.sources.demo.capture``: one welded Poisson surface, scan labels carried over as GT).
    """
    spec = garment_spec if isinstance(garment_spec, GarmentSpec) else GarmentSpec.model_validate(dict(garment_spec))
    pose = np.asarray(pose_vec, dtype=np.float32)
    posed = model.pose(pose)
    verts = np.asarray(posed.vertices, dtype=np.float32)
    faces = np.asarray(body_point_arrays["faces"], dtype=np.int32)
    rig = garment_rig(dict(body_point_arrays))
    transforms = np.asarray(posed.transforms, dtype=np.float32)
    if "vertex_normals" in body_point_arrays:  # the canonical normals rotated by the LBS transforms
        normals = np.einsum("vij,vj->vi", transforms[:, :3, :3], body_point_arrays["vertex_normals"])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    else:
        normals = fast_vertex_normals(verts, faces)
    outfit = dress_body(rig, verts, spec, normals)
    scan_arrays = _scan_arrays(verts, faces, outfit, int(n_scan_points), seed, scan_spec)
    labels = body_point_labels(
        verts,
        faces,
        body_point_arrays["bp_face"],
        body_point_arrays["bp_bary"],
        body_point_arrays["bp_part"],
        outfit.top,
        outfit.garment,
    )
    loose_pts = scan_arrays["scan_points"][scan_arrays["scan_label"] == LABEL_LOOSE]
    clear = float(outfit.garment.checked_sdf.min())
    if len(loose_pts):
        clear = min(clear, float(near_signed_distance(loose_pts, verts, faces, CHECK_RADIUS).min()))
    out = {
        "pose": pose,
        "posed_vertices": verts,
        "vertex_transforms": transforms,
        **scan_arrays,
        "bp_gt_label": labels,
        "clearance": np.array([clear], dtype=np.float32),
    }
    return contract_frame(out)


def _scan_arrays(
    verts: np.ndarray,
    faces: np.ndarray,
    outfit: Outfit,
    n_points: int,
    seed: int,
    scan_spec: ScanSpec | Mapping[str, Any] | None,
) -> dict[str, np.ndarray]:
    """The scan_* arrays of a frame: the exact outer surface (separate meshes, labels per face) or a fused capture."""
    spec = scan_spec if isinstance(scan_spec, ScanSpec) else ScanSpec.model_validate(dict(scan_spec or {}))
    if spec.mode == "fused":
        from pipeline.sources.demo.capture import Surface, fused_scan

        surfaces = [
            Surface(verts, faces, LABEL_SKIN),
            Surface(outfit.top.vertices, outfit.top.faces, LABEL_NEAR),
            Surface(outfit.garment.vertices, outfit.garment.faces, LABEL_LOOSE),
        ]
        fused = fused_scan(surfaces, spec, n_points, seed)
        return {k: v for k, v in fused.items() if k.startswith("scan_")}
    scan = assemble_scan(verts, faces, outfit.top, outfit.garment)
    samples = sample_scan(scan, n_points, seed)
    return {
        "scan_vertices": scan.vertices,
        "scan_faces": scan.faces,
        "scan_face_label": scan.face_label,
        "scan_points": samples.points,
        "scan_normals": samples.normals,
        "scan_label": samples.label,
    }


# ----------------------------------------------------------------------------------------------------------------
# Contact sheet

LABEL_COLORS = np.array([[225, 185, 160], [70, 130, 220], [220, 80, 90]], dtype=np.float32)


def frames_contact_sheet(
    frames: Sequence[Mapping[str, np.ndarray]],
    height: int = 256,
    color: str = "normal",
    max_frames: int = 12,
    gap: int = 4,
) -> np.ndarray:
    """Front (top row) and back (bottom row) orthographic renders of several frames' scans.

    frames: build_frame outputs; each is ray-cast as a mesh (scan_vertices, scan_faces, scan_face_label) or, when
    it has no faces, splatted as points (scan_points, scan_normals, scan_label; one pixel per point, z-buffered).
    height: pixels per view; color: 'normal' (camera-space normal map, n * 127.5 + 128) or 'label' (label colour
    shaded by the normal's view component); at most `max_frames` evenly chosen frames, all at one scale.
    -> (2 height + gap, W, 3) uint8 on white.
    """
    if not frames:
        raise ValueError("frames_contact_sheet: no frames")
    if color not in ("normal", "label"):
        raise ValueError(f"frames_contact_sheet: color must be 'normal' or 'label', got {color!r}")
    pick = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), max_frames)).round().astype(int))
    chosen = [frames[i] for i in pick]
    lo = np.min([_sheet_geometry(f).min(axis=0) for f in chosen], axis=0)
    hi = np.max([_sheet_geometry(f).max(axis=0) for f in chosen], axis=0)
    ext = hi - lo
    width = max(int(np.ceil(height * ext[0] / max(ext[2], 1e-6))), 8)
    white_v = np.full((height, gap, 3), 255, dtype=np.uint8)
    rows = []
    for view in ("front", "back"):
        parts: list[np.ndarray] = []
        for i, f in enumerate(chosen):
            if i:
                parts.append(white_v)
            cam = ortho_camera(lo, hi, view, height, width, pad=0.03)  # type: ignore[arg-type]
            parts.append(_sheet_tile(f, cam, color))
        rows.append(np.concatenate(parts, axis=1))
    white_h = np.full((gap, rows[0].shape[1], 3), 255, dtype=np.uint8)
    return np.concatenate([rows[0], white_h, rows[1]], axis=0)


def _has_mesh(f: Mapping[str, np.ndarray]) -> bool:
    return "scan_faces" in f and len(f["scan_faces"]) > 0


def _sheet_geometry(f: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.asarray(f["scan_vertices"] if _has_mesh(f) else f["scan_points"])


def _sheet_tile(f: Mapping[str, np.ndarray], cam: Any, color: str) -> np.ndarray:
    """One frame seen by one orthographic camera: ray-cast mesh or z-buffered points -> (H, W, 3) uint8 on white."""
    height, width = cam.height, cam.width
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    if _has_mesh(f):
        hits = ray_cast(f["scan_vertices"], f["scan_faces"], cam)
        m = hits.mask
        n = hits.normal[m]
        lab = f["scan_face_label"][hits.face[m]] if color == "label" else None
        rows_cols = None
    else:
        pts = np.asarray(f["scan_points"], dtype=np.float64)
        rc = cam.project(pts)
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < height) & (rc[:, 1] >= 0) & (rc[:, 1] < width)
        depth = cam.direction_y * (pts[:, 1] - cam.origin_y)
        idx = np.flatnonzero(ok)
        pix = rc[idx, 0] * width + rc[idx, 1]
        order = np.lexsort((depth[idx], pix))
        first = np.r_[True, pix[order][1:] != pix[order][:-1]]
        sel = idx[order[first]]
        rows_cols = rc[sel]
        n = np.asarray(f["scan_normals"], dtype=np.float32)[sel]
        lab = np.asarray(f["scan_label"])[sel] if color == "label" else None
        m = None
    if color == "normal":  # camera-space normals, as the render stage shows them (front and back alike)
        col = np.clip(camera_space_normals(n, cam) * 127.5 + 128.0, 0, 255).astype(np.uint8)
    else:
        assert lab is not None
        col = np.clip(LABEL_COLORS[lab] * (0.3 + 0.7 * np.abs(n[:, 1:2])), 0, 255).astype(np.uint8)
    if m is not None:
        img[m] = col
    else:
        assert rows_cols is not None
        img[rows_cols[:, 0], rows_cols[:, 1]] = col
    return img
