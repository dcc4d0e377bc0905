"""Capture-like scans: one fused surface of body + garments, as a multi-view scanner and its reconstruction make it.

A virtual capture rig (rings of cameras around the subject plus one above) looks at the *separate* surfaces of a
frame (the posed body, the near-body top, the loose garment: all of them, overlapping, nothing clipped). Dense
area-uniform samples of those surfaces are kept where at least one camera sees them: facing it at better than a
grazing angle (`ScanSpec.min_cos`) and unoccluded (embree ray towards the camera centre). That leaves the holes a
scanner leaves (under the arms, between the legs, the crotch, under a hem) and hides the skin under the clothes
without any label. The kept points get Gaussian noise along their normals (`ScanSpec.noise`), then screened Poisson
(`pipeline.body.reconstruct.scan_mesh_from_points`, trimmed to the points) welds them into ONE surface; the frame's
scan points and normals are sampled from that surface.

Ground truth (skin / near-body / loose per scan point and per scan face) is carried over from the nearest capture
sample: it serves evaluation only and never reaches the segmenter, which sees one welded mesh, as for ReSynth.
Cloth is seen from outside only (samples face their surface's outward normal); a scanner that saw the inner side of
a hem would add a thin shell there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.body.geometry import RayCaster, barycentric_interpolate, normalize, sample_surface

# The frames' scan options live with the manifest models (pipeline.subject), re-exported here for the source.
from pipeline.params import ScanSpec

__all__ = ["CaptureSamples", "ScanSpec", "Surface", "camera_rig", "capture_samples", "fused_scan"]

# Camera ring heights as fractions of the subject's height above its lowest point; one more camera looks down.
RING_HEIGHTS = (0.12, 0.45, 0.78)
RIG_DISTANCE = 2.2  # m from the subject's vertical axis (a capture stage's radius)


@dataclass(frozen=True)
class Surface:
    """One surface of a frame: vertices (V, 3), faces (F, 3) with outward normals (right-hand rule), label (0 skin,
    1 near-body garment, 2 loose garment)."""

    vertices: np.ndarray
    faces: np.ndarray
    label: int


@dataclass(frozen=True)
class CaptureSamples:
    """points: (K, 3) float32 (noisy), normals: (K, 3) float32 unit, label: (K,) uint8 of the surface seen,
    drawn: the number of samples drawn before the visibility test."""

    points: np.ndarray
    normals: np.ndarray
    label: np.ndarray
    drawn: int


def camera_rig(vertices: np.ndarray, per_ring: int = 8) -> np.ndarray:
    """Camera centres around a subject: `per_ring` azimuths on each of the RING_HEIGHTS rings (rings rotated by half a
    step from each other), at RIG_DISTANCE from the vertical axis through the box centre, plus one camera 1.5 m above
    the top. vertices: (V, 3) -> (3 per_ring + 1, 3) float64."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    cams = []
    for i, frac in enumerate(RING_HEIGHTS):
        z = lo[2] + frac * (hi[2] - lo[2])
        a = 2.0 * np.pi * (np.arange(per_ring) + 0.5 * i) / per_ring
        cams.append(np.stack([cx + RIG_DISTANCE * np.sin(a), cy - RIG_DISTANCE * np.cos(a), np.full(per_ring, z)], 1))
    cams.append(np.array([[cx, cy, hi[2] + 1.5]]))
    return np.concatenate(cams)


def _union(surfaces: Sequence[Surface]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All surfaces as one (unwelded) mesh: vertices (V, 3) float64, faces (F, 3) int64, face labels (F,) uint8."""
    verts, faces, labels, off = [], [], [], 0
    for s in surfaces:
        f = np.asarray(s.faces, dtype=np.int64)
        if len(f) == 0:
            continue
        verts.append(np.asarray(s.vertices, dtype=np.float64))
        faces.append(f + off)
        labels.append(np.full(len(f), s.label, dtype=np.uint8))
        off += len(s.vertices)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labels)


def capture_samples(surfaces: Sequence[Surface], spec: ScanSpec, seed: int) -> CaptureSamples:
    """Dense samples of the surfaces that the capture rig sees, with noise along the normals (see the module
    docstring). Deterministic for a seed."""
    from pipeline.body.geometry import fast_vertex_normals

    v, f, flab = _union(surfaces)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x63617074]))
    s = sample_surface(v, f, int(spec.capture_points), rng)
    vn = fast_vertex_normals(v, f)
    nrm = np.einsum("sk,skc->sc", s.bary.astype(np.float64), vn[f[s.face]].astype(np.float64))
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.where(length > 0.5, nrm / np.maximum(length, 1e-12), s.normals.astype(np.float64))
    pts = s.points.astype(np.float64)
    caster = RayCaster(v, f)
    seen = np.zeros(len(pts), dtype=bool)
    for cam in camera_rig(v, spec.cameras_per_ring):
        to_cam = cam[None] - pts
        dist = np.linalg.norm(to_cam, axis=1)
        cand = np.flatnonzero(~seen & (np.einsum("ij,ij->i", to_cam, nrm) > spec.min_cos * dist))
        if len(cand) == 0:
            continue
        face, _ = caster.cast_rays(pts[cand] + 2e-4 * nrm[cand], to_cam[cand])
        seen[cand[face < 0]] = True
    keep = np.flatnonzero(seen)
    noise = rng.normal(0.0, 1.0, len(keep)) * float(spec.noise)
    p = pts[keep] + noise[:, None] * nrm[keep]
    return CaptureSamples(
        p.astype(np.float32), nrm[keep].astype(np.float32), flab[s.face[keep]].astype(np.uint8), len(pts)
    )


def fused_scan(surfaces: Sequence[Surface], spec: ScanSpec, n_points: int, seed: int) -> dict[str, np.ndarray]:
    """A capture-like scan of a frame's surfaces: the welded Poisson surface of what the rig sees and `n_points`
    area-uniform scan points on it.

    Returns scan_vertices (Vs, 3) float32, scan_faces (Fs, 3) int32, scan_face_label (Fs,) uint8, scan_points (S, 3)
    float32, scan_normals (S, 3) float32 unit (interpolated vertex normals), scan_label (S,) uint8 (labels: GT from
    the nearest capture sample, evaluation only) and capture stats: captured (1,) int64 samples kept of drawn (1,).
    """
    from scipy.spatial import cKDTree

    from pipeline.body.geometry import fast_vertex_normals
    from pipeline.body.reconstruct import scan_mesh_from_points

    cap = capture_samples(surfaces, spec, seed)
    sv, sf = scan_mesh_from_points(cap.points, cap.normals, depth=int(spec.poisson_depth))
    tree = cKDTree(cap.points.astype(np.float64))
    _, nn_face = tree.query(sv[sf].astype(np.float64).mean(axis=1), k=1, workers=2)
    face_label = cap.label[nn_face]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x73616D70]))
    s = sample_surface(sv, sf, int(n_points), rng)
    vn = fast_vertex_normals(sv, sf)
    nrm = barycentric_interpolate(vn, sf, s.face, s.bary)
    ok = np.linalg.norm(nrm, axis=1) > 0.5
    nrm = np.where(ok[:, None], normalize(nrm), s.normals)
    _, nn_pt = tree.query(s.points.astype(np.float64), k=1, workers=2)
    return {
        "scan_vertices": sv.astype(np.float32),
        "scan_faces": sf.astype(np.int32),
        "scan_face_label": face_label.astype(np.uint8),
        "scan_points": s.points.astype(np.float32),
        "scan_normals": nrm.astype(np.float32),
        "scan_label": cap.label[nn_pt].astype(np.uint8),
        "captured": np.array([len(cap.points)], dtype=np.int64),
        "drawn": np.array([cap.drawn], dtype=np.int64),
    }
