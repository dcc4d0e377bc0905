"""ReSynth frames: listing, reading and the frame arrays of the `frames` artifact (see ``assets`` for the
file formats and the axes)."""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.body.parts import Part
from pipeline.body.reconstruct import scan_mesh_from_points
from pipeline.body.smplx import axes_points, axes_rotations
from pipeline.errors import FreeclothError
from pipeline.labels import NO_LABEL
from pipeline.sources.frames_contract import FRAME_KEYS
from pipeline.sources.resynth.layout import find_subject_dir
from pipeline.userfiles import Npz, check_array, check_finite

SPLITS: tuple[str, ...] = ("train", "test")


UNKNOWN_LABEL = NO_LABEL


def minimal_body_shape_path(root: Path | str, subject: str) -> Path:
    """Where FreeCloth's README keeps a subject's canonical body: ``<root>/minimal_body_shape/<subject>.obj`` (the
    full search over both layouts is ``layout.resolve_layout``)."""
    return Path(root) / "minimal_body_shape" / f"{subject}.obj"


# --------------------------------------------------------------------------------------------------------------------
# 3. ReSynth frames


@dataclass(frozen=True)
class ResynthFrameRef:
    """One ReSynth frame file. path: the npz; split: 'train' | 'test'; sequence: the file name without the subject
    prefix and the trailing frame number (e.g. '96_jerseyShort_ATUsquat'), or the split when nothing is left;
    name: the file stem."""

    path: Path
    split: str
    sequence: str
    name: str


def _sequence_of(stem: str, subject: str) -> str:
    rest = stem[len(subject) :] if stem.startswith(subject) else stem
    rest = re.sub(r"[._-]?\d+$", "", rest).strip("._-")
    return rest


def list_resynth_frames(root: Path | str, subject: str, splits: Iterable[str] = SPLITS) -> list[ResynthFrameRef]:
    """The frame files ``<subject folder>/<split>/<subject>*.npz`` of each split (the names FreeCloth globs), split by
    split, sorted by name. The subject folder is ``<root>/<subject>`` (FreeCloth) or ``<root>/packed/<subject>`` (POP).

    A missing root, subject or split folder, or a split without frames, is a FreeclothError naming the folder.
    """
    subj_dir, _ = find_subject_dir(root, subject)
    out: list[ResynthFrameRef] = []
    for split in splits:
        if split not in SPLITS:
            raise ValueError(f"list_resynth_frames: unknown split {split!r}")
        d = subj_dir / split
        if not d.is_dir():
            raise FreeclothError(f"{d}: split folder not found")
        files = sorted(p for p in d.glob(f"{subject}*.npz") if p.is_file())
        if not files:
            raise FreeclothError(f"{d}: no {subject}*.npz frame files")
        for p in files:
            out.append(ResynthFrameRef(p, split, _sequence_of(p.stem, subject) or split, p.stem))
    return out


@dataclass(frozen=True)
class ResynthFrame:
    """One ReSynth frame as stored (SMPL-X axes), cast to float32.

    body_verts: (V, 3) posed SMPL-X vertices; rotations: (V, 3, 3) per-vertex LBS rotations (vtransf[:3, :3]);
    scan_points, scan_normals: (S, 3) GT points and unit normals; scan_name: str; path: the npz.
    """

    body_verts: np.ndarray
    rotations: np.ndarray
    scan_points: np.ndarray
    scan_normals: np.ndarray
    scan_name: str
    path: Path


def _read_vtransf(z: Npz, n_vertices: int | None) -> np.ndarray:
    t = z.get("vtransf")
    n_v: int | str = n_vertices if n_vertices is not None else (int(t.shape[0]) if t.ndim == 3 else "V")
    if not (t.ndim == 3 and t.shape[0] == n_v and t.shape[1:] in ((3, 3), (4, 4))):
        raise FreeclothError(
            f"{z.path}: vtransf: expected ({n_v}, 3, 3) or ({n_v}, 4, 4) float, got {t.dtype} {t.shape}"
        )
    check_array(t, z.path, "vtransf", (None, None, None), "n", f"({n_v}, 3, 3) or ({n_v}, 4, 4)")
    r = t[:, :3, :3].astype(np.float32)
    check_finite(r, z.path, "vtransf")
    return np.ascontiguousarray(r)


def load_resynth_frame(path: Path | str, n_vertices: int | None = None) -> ResynthFrame:
    """Read one ReSynth npz (keys body_verts, vtransf, scan_pc, scan_n, scan_name; posmaps are not read).

    n_vertices: the body's vertex count (10,475 for SMPL-X); body_verts and vtransf must match it. Errors name the
    file, the key and the expected shape.
    """
    path = Path(path)
    with Npz(path) as z:
        bv = z.get("body_verts")
        n_v = int(bv.shape[0]) if n_vertices is None and bv.ndim == 2 else n_vertices
        check_array(bv, path, "body_verts", (n_v, 3), "n", f"({n_v if n_v is not None else 'V'}, 3)")
        rot = _read_vtransf(z, int(bv.shape[0]))
        pc = z.get("scan_pc")
        check_array(pc, path, "scan_pc", (None, 3), "n", "(S, 3)")
        n_s = int(pc.shape[0])
        nrm = z.get("scan_n")
        check_array(nrm, path, "scan_n", (n_s, 3), "n", f"({n_s}, 3) (same rows as scan_pc)")
        name = z.get_str("scan_name", default=path.stem)
    if n_s == 0:
        raise FreeclothError(f"{path}: scan_pc: no points")
    for field, a in (("body_verts", bv), ("scan_pc", pc), ("scan_n", nrm)):
        check_finite(a, path, field)
    n64 = nrm.astype(np.float64)
    norm = np.linalg.norm(n64, axis=1, keepdims=True)
    n64 = np.divide(n64, norm, out=np.zeros_like(n64), where=norm > 0)
    return ResynthFrame(
        body_verts=np.ascontiguousarray(bv, dtype=np.float32),
        rotations=rot,
        scan_points=np.ascontiguousarray(pc, dtype=np.float32),
        scan_normals=n64.astype(np.float32),
        scan_name=name,
        path=path,
    )


def rotation_distance(rotations: np.ndarray) -> float:
    """Mean rotation angle (radians) of per-vertex rotations against the identity: the near-canonical measure.

    rotations: (V, 3, 3) or (V, 4, 4) (the 3x3 block is used); angle_i = arccos(clip((tr R_i - 1) / 2, -1, 1)).
    """
    r = np.asarray(rotations, dtype=np.float64)[:, :3, :3]
    tr = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    return float(np.mean(np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))))


def frame_canonical_distance(path: Path | str, n_vertices: int | None = None) -> float:
    """`rotation_distance` of one frame file, reading only its vtransf (for the frames index)."""
    path = Path(path)
    with Npz(path) as z:
        return rotation_distance(_read_vtransf(z, n_vertices))


def nearest_canonical(distances: Sequence[float]) -> int:
    """Index of the smallest distance (the first on ties)."""
    if len(distances) == 0:
        raise ValueError("nearest_canonical: no frames")
    return int(np.argmin(np.asarray(distances, dtype=np.float64)))


def resynth_index(
    root: Path | str, subject: str, n_vertices: int | None = None, splits: Iterable[str] = SPLITS
) -> dict[str, Any]:
    """The frames index of a ReSynth subject, in the frames artifact's index.json layout.

    Returns {"frames": [{id, sequence, split, canonical_distance, name, file}], "canonical_frame": id}: ids 0.. in
    `list_resynth_frames` order, canonical_distance = `frame_canonical_distance` (only vtransf is read), file = the
    npz path relative to `root` (so the index does not depend on where the data lives), canonical_frame = the id of
    the smallest distance among the train frames (as the demo source does: test scans never shape the cut map; all
    frames only when `splits` has no train). n_vertices: the body's vertex count, checked against every vtransf.
    """
    refs = list_resynth_frames(root, subject, splits)
    frames = []
    for i, ref in enumerate(refs):
        frames.append(
            {
                "id": i,
                "sequence": ref.sequence,
                "split": ref.split,
                "canonical_distance": frame_canonical_distance(ref.path, n_vertices),
                "name": ref.name,
                "file": ref.path.relative_to(Path(root)).as_posix(),
            }
        )
    pool = [r for r in frames if r["split"] == "train"] or frames
    best = nearest_canonical([r["canonical_distance"] for r in pool])
    return {"frames": frames, "canonical_frame": pool[best]["id"]}


def vertex_transforms_from(rotations: np.ndarray, canonical: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """Per-vertex 4x4 transforms with the given rotations that map canonical onto posed exactly.

    rotations: (V, 3, 3), canonical, posed: (V, 3) -> (V, 4, 4) float32 with T[:3, :3] = R and
    T[:3, 3] = posed - R canonical (float64), so T @ [canonical, 1] = [posed, 1].
    """
    r = np.asarray(rotations, dtype=np.float64)
    c = np.asarray(canonical, dtype=np.float64)
    p = np.asarray(posed, dtype=np.float64)
    t = np.zeros((len(r), 4, 4), dtype=np.float64)
    t[:, :3, :3] = r
    t[:, :3, 3] = p - np.einsum("vij,vj->vi", r, c)
    t[:, 3, 3] = 1.0
    return t.astype(np.float32)


def part_rotations(rotations: np.ndarray, vertex_parts: np.ndarray, n_parts: int = len(Part)) -> np.ndarray:
    """The pose summary of a frame: per part, the axis-angle of the chordal mean rotation of its vertices.

    rotations: (V, 3, 3); vertex_parts: (V,) int codes in [0, n_parts) -> (3 * n_parts,) float32 (part-major; zeros
    for parts without vertices). The mean is sum_i R_i projected onto SO(3) by SVD.
    """
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotations, dtype=np.float64)
    parts = np.asarray(vertex_parts, dtype=np.int64)
    acc = np.zeros((n_parts, 3, 3))
    np.add.at(acc, parts, r)
    present = np.bincount(parts, minlength=n_parts)[:n_parts] > 0
    out = np.zeros((n_parts, 3))
    if present.any():
        u, _, vt = np.linalg.svd(acc[present])
        d = np.sign(np.linalg.det(u @ vt))
        d[d == 0] = 1.0
        fix = np.ones((len(d), 3))
        fix[:, 2] = d
        mean = (u * fix[:, None, :]) @ vt
        out[present] = Rotation.from_matrix(mean).as_rotvec()
    return out.reshape(-1).astype(np.float32)


def resynth_frame_arrays(
    frame: ResynthFrame,
    canonical_vertices: np.ndarray,
    vertex_parts: np.ndarray,
    n_body_points: int,
    bp_gt_label: np.ndarray | None = None,
    with_mesh: bool = False,
    mesh_depth: int = 8,
    to_freecloth_axes: bool = True,
) -> dict[str, np.ndarray]:
    """One frame in the lead's frames contract (exactly FRAME_KEYS; see the module docstring).

    frame: `load_resynth_frame`; canonical_vertices: (V, 3) the body artifact's (already in freecloth axes when
    `to_freecloth_axes`, as `resynth_body_arrays` makes them); vertex_parts: (V,) the body artifact's part codes
    (for the pose summary); n_body_points: N; bp_gt_label: (N,) from `load_cut_map`, else all 255; with_mesh: build
    the scan mesh with `scan_mesh_from_points(depth=mesh_depth)` (the near-canonical frame), else empty arrays.
    """
    cano = np.asarray(canonical_vertices, dtype=np.float64)
    n_v = len(frame.body_verts)
    if cano.shape != (n_v, 3):
        raise FreeclothError(
            f"{frame.path}: body_verts: {n_v} vertices, but the body has {cano.shape[0]} (expected ({len(cano)}, 3))"
        )
    posed = axes_points(frame.body_verts, to_freecloth_axes)
    rot = axes_rotations(frame.rotations, to_freecloth_axes)
    pts = axes_points(frame.scan_points, to_freecloth_axes).astype(np.float32)
    nrm = axes_points(frame.scan_normals, to_freecloth_axes).astype(np.float32)
    if bp_gt_label is None:
        gt = np.full(int(n_body_points), UNKNOWN_LABEL, dtype=np.uint8)
    else:
        gt = np.asarray(bp_gt_label, dtype=np.uint8)
        if gt.shape != (int(n_body_points),):
            raise ValueError(f"resynth_frame_arrays: bp_gt_label must be ({n_body_points},), got {gt.shape}")
    if with_mesh:
        sv, sf = scan_mesh_from_points(pts, nrm, depth=mesh_depth)
    else:
        sv, sf = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    out = {
        "pose": part_rotations(rot, vertex_parts),
        "posed_vertices": posed.astype(np.float32),
        "vertex_transforms": vertex_transforms_from(rot, cano, posed),
        "scan_points": pts,
        "scan_normals": nrm,
        "scan_label": np.full(len(pts), UNKNOWN_LABEL, dtype=np.uint8),
        "bp_gt_label": gt,
        "clearance": np.full(1, np.nan, dtype=np.float32),
        "scan_vertices": sv,
        "scan_faces": sf,
        "scan_face_label": np.full(len(sf), UNKNOWN_LABEL, dtype=np.uint8),
    }
    return {k: out[k] for k in FRAME_KEYS}  # the contract's order; its dtypes are this function's (tests pin them)


# --------------------------------------------------------------------------------------------------------------------
