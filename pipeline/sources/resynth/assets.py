"""The `resynth` source: real loaders for ReSynth (POP) packed frames, the POP/FreeCloth UV assets and the user's
SMPL-X model file, turned into the arrays of our `body` and `frames` artifacts.

Nothing here is redistributable, so nothing is shipped: the user points the manifest at the files
(``resynth.root``, ``resynth.uv_assets``, ``resynth.cut_map``, ``body.model_path``) and these loaders read them in
their published formats (REFERENCE.md section 2), in the folder layouts of POP's or FreeCloth's README
(``layout``). Every problem with a user file is a one-line ``FreeclothError`` naming the file and the field (and the
expected shape where there is one).

Files read
----------
- UV assets (``layout.find_uv_files``): ``uv_mask{R}_with_faceid_smplx.npy`` (R, R) int (-1 background, else
  SMPL-X face id), ``bary_coords_smplx_uv{R}.npy`` (R*R, 3) float, pixel-major (row, then col), and the faces
  ``smplx_faces.npy`` (F, 3) int (POP) or, without it, the SMPL-X model's ``f`` (FreeCloth); when both exist they
  must be equal. R = body.uv_resolution, 256 for the real assets (47,911 valid pixels over 12,543 of the 20,908
  faces; POP's and FreeCloth's 256 rasters are byte-identical).
- SMPL-X model file ``SMPLX_NEUTRAL.npz`` (or a folder holding it, or ``smplx/SMPLX_NEUTRAL.npz`` below it):
  ``v_template`` (V, 3), ``f`` (F, 3), ``weights`` (V, 55) are required; ``kintree_table`` (2, 55), ``vt`` (T, 2)
  and ``ft`` (F, 3) are read when present. Nothing else (``shapedirs``, ``posedirs``, ``J_regressor``, the pickled
  ``joint2num``/``part2num``) is touched, and the npz is opened with ``allow_pickle=False``. No ``smplx`` package.
- ``minimal_body_shape/<subject>.obj`` (FreeCloth's per-subject canonical body, V vertices; searched as
  ``layout.resolve_layout`` says): its vertices are the canonical body (only the ``v`` lines are read, in file
  order). Missing, it is an error unless the manifest says ``resynth.canonical: template`` (then ``v_template``).
- Frames: ``<subject folder>/{train,test}/<subject>*.npz`` with ``body_verts`` (V, 3), ``vtransf`` (V, 3, 3) or
  (V, 4, 4) (the [:3, :3] block is used), ``scan_pc`` (S, 3), ``scan_n`` (S, 3), ``scan_name`` (optional string);
  ``posmap256``/``posmap128`` are not needed and not read. Everything is cast to float32.
- ``cut_map.pkl`` (FreeCloth: {subject: (N,) labels 0 unclothed / 1 deformed / 2 generated}), named by the
  manifest or found beside the subject folders; it is unpickled by a restricted unpickler that resolves nothing but
  numpy's array/scalar reconstruction (a pickle naming any other callable is refused, never executed).

Choices (each named in the manifest, recorded in the body artifact's stats, printed by ``subjects --check``)
----------------------------------------------------------------------------------------------------------
resynth.canonical 'subject' (default) | 'template'; body.normals 'face' (default for ReSynth: FreeCloth's face
normals) | 'vertex'; resynth.part_rule 'skirt' (default: SkiRT's merge of joints > 21 before the argmax) |
'dominant' (``pipeline.body.smplx.smplx_vertex_parts``); resynth.face_parts 'official' (default: FreeCloth's
``assets/smplx_face_part.json``, when it is beside the UV rasters, gives the head/hand/feet and the four leg parts,
as FreeCloth's loader uses its leg lists; the skinning rule labels the rest) | 'skinning' (the rule everywhere).

Body points and corner UVs
--------------------------
The body points are the UV assets' valid pixels (pixel-major, the order of FreeCloth's cut-map labels), not a
rasterisation of SMPL-X's UVs. corner_uvs (F, 3, 2) only feed previews: the model file's vt[ft] when it has them
(v flipped if that fits the raster better), else recovered from the raster (``corner_uvs_from_raster``).

Axes
----
SMPL-X/ReSynth data is Y up with the body facing +Z (left at +X); freecloth's bodies are Z up, facing -Y, left at +X
(``pipeline.body.model``), which the front/back renders rely on. With ``to_freecloth_axes=True`` (the default of every
function here; the body and frames branches must use the same value) every position and normal is mapped by
``SMPLX_TO_FREECLOTH`` (x, y, z) -> (x, -z, y), a proper rotation, and every rotation R becomes A R A^T. Undo it with
``SMPLX_TO_FREECLOTH.T`` (e.g. for the official ReSynth evaluation camera of REFERENCE section 3).

Frame arrays (the lead's frames contract)
-----------------------------------------
pose (3 * 12,) float32: ReSynth stores no pose vector, so the pose is a summary of the LBS rotations: for each body
part (``pipeline.body.parts.Part`` order) the axis-angle of the chordal mean of ``vtransf`` over the part's vertices
(SVD projection onto SO(3)); parts without vertices get zeros. posed_vertices (V, 3) = body_verts;
vertex_transforms (V, 4, 4) with rotation = vtransf[:3, :3] and translation t_i = posed_i - R_i canonical_i
(computed in float64), so T_i @ [canonical_i, 1] = [posed_i, 1] exactly (to float32 round-off); scan_points,
scan_normals (S, 3) (normals renormalised); scan_label (S,) uint8 all 255 (unknown: real scans carry no garment
labels); bp_gt_label (N,) uint8 all 255 (the cutmap stage reads FreeCloth's cut map); clearance (1,) float32 NaN;
scan_vertices (Vs, 3) float32, scan_faces (Fs, 3) int32, scan_face_label (Fs,) uint8 all 255: the screened-Poisson
mesh of the scan points when ``with_mesh`` (only the near-canonical frame needs it), else empty (0, 3)/(0,) arrays.

The near-canonical frame is the train frame with the smallest ``rotation_distance(vtransf)``: the mean over vertices
of the rotation angle of vtransf_i against the identity (radians; invariant under the axis change).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.body.arrays import body_arrays
from pipeline.body.parts import LEG_PARTS, NO_SEGMENT, UNCLOTHED_PARTS, Part, label_vertices, point_parts
from pipeline.body.points import BodyPoints, NormalKind, pixel_centers_uv
from pipeline.body.smplx import PartRule, SmplxModel, axes_points, load_obj_vertices, load_smplx_model
from pipeline.errors import FreeclothError
from pipeline.sources.resynth.layout import (
    FACES_FILE,
    Canonical,
    face_part_file,
    find_uv_files,
    resolve_layout,
    uv_file_names,
)
from pipeline.userfiles import check_array, load_npy

UV_MASK_FILE, UV_BARY_FILE = uv_file_names(256)
UV_FACES_FILE = FACES_FILE


# --------------------------------------------------------------------------------------------------------------------
# 1. UV assets -> body points


@dataclass(frozen=True)
class UVAssets:
    """The POP/FreeCloth UV assets.

    faces: (F, 3) int32 SMPL-X faces (``smplx_faces.npy``, or the model's ``f``); face_image: (R, R) int32, -1
    background else face id; points: the body points, one per valid pixel in pixel-major order (face (N,) int32,
    bary (N, 3) float32, pixel (N, 2) int32 (row, col)); folder: resynth.uv_assets; mask_path, bary_path: the
    raster files read; faces_path: the faces file, or the model file whose ``f`` was taken; layout: 'pop' |
    'freecloth'.
    """

    faces: np.ndarray
    face_image: np.ndarray
    points: BodyPoints
    folder: Path
    mask_path: Path
    bary_path: Path
    faces_path: Path
    layout: str

    @property
    def resolution(self) -> int:
        return int(self.face_image.shape[0])


def uv_body_points(
    face_image: np.ndarray,
    bary: np.ndarray,
    n_faces: int,
    mask_path: Path | str = UV_MASK_FILE,
    bary_path: Path | str = UV_BARY_FILE,
) -> BodyPoints:
    """Body points from POP's UV rasters.

    face_image: (R, R) int, -1 background else face id in [0, n_faces); bary: (R*R, 3) float barycentrics,
    pixel-major (row * R + col). Returns BodyPoints over the valid pixels in pixel-major order (the order FreeCloth's
    ``cut_map.pkl`` labels use): face (N,) int32, bary (N, 3) float32 (clamped to >= 0 and renormalised), pixel
    (N, 2) int32 (row, col), resolution R. mask_path / bary_path name the files in error messages.
    """
    mp, bpth = Path(mask_path), Path(bary_path)
    img = np.asarray(face_image)
    b = np.asarray(bary)
    res = int(img.shape[0]) if img.ndim == 2 else 0
    check_array(img, mp, "face ids", (res, res), "i", "(R, R) e.g. (256, 256)")
    if res == 0:
        raise FreeclothError(f"{mp}: face ids: expected (R, R) e.g. (256, 256) int, got {img.shape}")
    check_array(b, bpth, "barycentrics", (res * res, 3), "f", f"({res * res}, 3) (R*R, 3)")
    flat = img.reshape(-1).astype(np.int64)
    bad = (flat < -1) | (flat >= n_faces)
    if bad.any():
        raise FreeclothError(
            f"{mp}: face ids: value {int(flat[bad][0])} outside [-1, {n_faces}) (the faces have {n_faces} rows)"
        )
    idx = np.flatnonzero(flat >= 0)
    if len(idx) == 0:
        raise FreeclothError(f"{mp}: face ids: no valid pixel (all -1)")
    w = b[idx].astype(np.float64)
    if not np.all(np.isfinite(w)):
        raise FreeclothError(f"{bpth}: barycentrics: NaN or infinite at a valid pixel")
    w = np.clip(w, 0.0, None)
    s = w.sum(axis=1, keepdims=True)
    if np.any(s <= 1e-8):
        raise FreeclothError(f"{bpth}: barycentrics: all-zero row at a valid pixel")
    w /= s
    return BodyPoints(
        face=flat[idx].astype(np.int32),
        bary=w.astype(np.float32),
        pixel=np.stack([idx // res, idx % res], axis=1).astype(np.int32),
        resolution=res,
    )


def _faces_of(path: Path, faces: np.ndarray) -> np.ndarray:
    check_array(faces, path, "faces", (None, 3), "i", "(F, 3) e.g. (20908, 3)")
    if len(faces) == 0 or faces.min() < 0:
        raise FreeclothError(f"{path}: faces: empty or negative vertex index")
    return np.ascontiguousarray(faces, dtype=np.int32)


def load_uv_assets(folder: Path | str, resolution: int = 256, model: SmplxModel | None = None) -> UVAssets:
    """Read the UV assets from `folder` in POP's or FreeCloth's layout (``layout.find_uv_files``) and build the
    body points.

    resolution: the raster side R (body.uv_resolution): the file names carry it and the raster must be R x R.
    model: the SMPL-X model; its ``f`` are the faces when the folder has no ``smplx_faces.npy`` (FreeCloth's
    layout) and must equal that file when both exist. Real SMPL-X assets give N = 47,911 points. Errors name the
    file and the expected shape.
    """
    files = find_uv_files(folder, resolution)
    if files.faces is not None:
        faces = _faces_of(files.faces, load_npy(files.faces))
        faces_path = files.faces
        if model is not None and not np.array_equal(faces, model.faces):
            raise FreeclothError(
                f"{files.faces}: faces: differ from f of {model.path} ({len(faces)} vs {len(model.faces)} rows): "
                "the UV face ids must refer to the model's faces"
            )
    elif model is not None:
        faces, faces_path = model.faces, model.path
    else:
        raise FreeclothError(
            f"{files.folder}: no {FACES_FILE} (FreeCloth's layout takes the faces from the SMPL-X model: "
            "body.model_path)"
        )
    mask = load_npy(files.mask)
    if mask.shape != (resolution, resolution):
        raise FreeclothError(
            f"{files.mask}: face ids: expected ({resolution}, {resolution}) int (body.uv_resolution), "
            f"got {mask.dtype} {mask.shape}"
        )
    bary = load_npy(files.bary)
    bp = uv_body_points(mask, bary, len(faces), files.mask, files.bary)
    return UVAssets(
        faces=np.ascontiguousarray(faces, dtype=np.int32),
        face_image=np.ascontiguousarray(mask, dtype=np.int32),
        points=bp,
        folder=files.folder,
        mask_path=files.mask,
        bary_path=files.bary,
        faces_path=faces_path,
        layout=files.layout,
    )


def corner_uvs_from_raster(faces: np.ndarray, bp: BodyPoints) -> np.ndarray:
    """Per-face-corner UVs recovered from a UV raster (for previews only, when the model file has no vt/ft).

    faces: (F, 3) int; bp: body points of the raster -> (F, 3, 2) float32 in our UV convention
    (``pipeline.body.points``: pixel (row, col) centre at ((col + .5) / R, 1 - (row + .5) / R)).

    For a face holding >= 3 points with independent barycentrics, the corners C (3, 2) solve bary @ C = uv of the
    pixel centres in the least-squares sense (exact for a linear raster). Every vertex then takes its corner uv from
    the lowest-id solved face that uses it (no averaging across seams), and the other faces use those vertex uvs;
    a vertex with none takes the mean pixel uv of its face's points, or else the mean uv of its solved neighbours,
    or else (0, 0). An unsolved face whose borrowed corners span more than (its points + 2) pixels of area (corners
    taken across a seam), or that puts one of its own points more than 1 px from its pixel, is collapsed to a point:
    a degenerate uv triangle simply covers no pixel in previews. On anny's layout (real, contiguous charts) this
    covers 93 % of the raster's pixels again (155 spurious of 40,898), 99.9 % of them with the right part label.
    """
    f = np.asarray(faces, dtype=np.int64)
    n_f, n_v = len(f), int(f.max()) + 1 if len(f) else 0
    uv = pixel_centers_uv(bp.pixel, bp.resolution)  # (N, 2)
    w = np.asarray(bp.bary, dtype=np.float64)
    face = np.asarray(bp.face, dtype=np.int64)
    m = np.zeros((n_f, 3, 3))
    r = np.zeros((n_f, 3, 2))
    np.add.at(m, face, w[:, :, None] * w[:, None, :])
    np.add.at(r, face, w[:, :, None] * uv[:, None, :])
    count = np.bincount(face, minlength=n_f)
    solved = np.zeros(n_f, dtype=bool)
    corners = np.zeros((n_f, 3, 2))
    cand = np.flatnonzero(count >= 3)
    if len(cand):
        cond = np.linalg.cond(m[cand])
        ok = np.isfinite(cond) & (cond < 1e4)  # collinear pixel centres: rank 2 up to float32 noise
        cand = cand[ok]
        corners[cand] = np.linalg.solve(m[cand], r[cand])
        solved[cand] = True

    vert_uv = np.full((n_v, 2), np.nan)
    fs = np.flatnonzero(solved)  # ascending: the first occurrence of a vertex is in its lowest solved face
    uniq, first = np.unique(f[fs].reshape(-1), return_index=True)
    vert_uv[uniq] = corners[fs].reshape(-1, 2)[first]
    # Faces with 1-2 points: their mean pixel uv for corners whose vertex is still unknown (lowest face id wins).
    mean_uv = np.zeros((n_f, 2))
    np.add.at(mean_uv, face, uv)
    mean_uv /= np.maximum(count, 1)[:, None]
    fp = np.flatnonzero(~solved & (count > 0))
    vv = f[fp].reshape(-1)
    need = np.isnan(vert_uv[vv, 0])
    uniq, first = np.unique(vv[need], return_index=True)
    vert_uv[uniq] = np.repeat(mean_uv[fp], 3, axis=0)[need][first]
    # Still unknown: mean of known neighbours (a few sweeps over the edges), else (0, 0).
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    for _ in range(8):
        unknown = np.isnan(vert_uv[:, 0])
        if not unknown.any():
            break
        src_known = ~unknown[edges[:, 1]] & unknown[edges[:, 0]]
        if not src_known.any():
            break
        e = edges[src_known]
        acc = np.zeros((n_v, 2))
        cnt = np.zeros(n_v)
        np.add.at(acc, e[:, 0], vert_uv[e[:, 1]])
        np.add.at(cnt, e[:, 0], 1.0)
        fill = cnt > 0
        vert_uv[fill] = acc[fill] / cnt[fill, None]
    vert_uv = np.nan_to_num(vert_uv, nan=0.0)
    out = vert_uv[f]
    out[solved] = corners[solved]
    # An unsolved face covers < 3 pixel centres; one whose borrowed corners span a large uv triangle took them
    # across a seam from another chart: collapse it (to its points' mean uv, or its centroid) so it covers nothing.
    d = (out[:, 1:] - out[:, :1]) * bp.resolution
    area_px = 0.5 * np.abs(d[:, 0, 0] * d[:, 1, 1] - d[:, 0, 1] * d[:, 1, 0])
    bad = ~solved & (area_px > count + 2.0)
    # ... or whose own points do not land on their pixels (> 1 px off) under the borrowed corners.
    off = np.abs(np.einsum("nk,nkd->nd", w, out[face]) - uv).max(axis=1) * bp.resolution
    worst = np.zeros(n_f)
    np.maximum.at(worst, face, off)
    bad |= ~solved & (worst > 1.0)
    centre = np.where((count > 0)[:, None], mean_uv, out.mean(axis=1))
    out[bad] = centre[bad, None, :]
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def orient_corner_uvs(corner_uvs: np.ndarray, bp: BodyPoints) -> np.ndarray:
    """Flip v of a model file's corner UVs when that matches the raster better (the raster's row direction is not
    documented). corner_uvs: (F, 3, 2) -> (F, 3, 2) float32, as given or with v -> 1 - v."""
    c = np.asarray(corner_uvs, dtype=np.float64)
    centres = pixel_centers_uv(bp.pixel, bp.resolution)
    uv = np.einsum("nk,nkd->nd", np.asarray(bp.bary, np.float64), c[bp.face])
    flipped = uv.copy()
    flipped[:, 1] = 1.0 - flipped[:, 1]
    err, err_flip = np.abs(uv - centres).mean(), np.abs(flipped - centres).mean()
    if err_flip < err:
        c = c.copy()
        c[..., 1] = 1.0 - c[..., 1]
    return c.astype(np.float32)


def body_arrays_from_smplx(
    model: SmplxModel,
    uv: UVAssets,
    canonical_vertices: np.ndarray | None = None,
    to_freecloth_axes: bool = True,
    normals: NormalKind = "face",
    part_rule: PartRule = "skirt",
    face_lists: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The `body` artifact's arrays (exactly ``pipeline.body.arrays.BODY_KEYS`` and dtypes) for an SMPL-X body whose
    body points come from POP's UV assets (not from rasterising its UVs).

    model: the SMPL-X model file; uv: the UV assets (their faces are the body's faces: the face ids refer to them);
    canonical_vertices: (V, 3) the subject's canonical body (minimal_body_shape), default model.v_template (both in
    SMPL-X axes; mapped to freecloth axes when `to_freecloth_axes`); normals: bp_normal as FreeCloth's face normals
    ('face') or interpolated vertex normals ('vertex'); part_rule: ``smplx_vertex_parts``'s rule. corner_uvs
    (F, 3, 2) are the file's vt[ft] (v flipped to match the raster when needed) when its faces equal the assets',
    else `corner_uvs_from_raster`. face_lists: (F,) `load_face_parts` codes: the parts of their faces
    (`parts_from_face_lists`), the skinning rule elsewhere.
    """
    faces = np.asarray(uv.faces, dtype=np.int32)
    n_v = model.n_vertices
    if int(faces.max()) >= n_v:
        raise FreeclothError(
            f"{uv.faces_path}: faces: vertex index {int(faces.max())} >= {n_v} vertices of {model.path}"
        )
    cano = model.v_template if canonical_vertices is None else np.asarray(canonical_vertices)
    if cano.shape != (n_v, 3):
        raise ValueError(f"body_arrays_from_smplx: canonical_vertices must be ({n_v}, 3), got {cano.shape}")
    verts = axes_points(cano, to_freecloth_axes).astype(np.float32)
    bp = uv.points
    parts = model.vertex_parts(part_rule)
    if model.corner_uvs is not None and model.faces.shape == faces.shape and np.array_equal(model.faces, faces):
        corner_uvs = orient_corner_uvs(model.corner_uvs, bp)
    else:
        corner_uvs = corner_uvs_from_raster(faces, bp)
    arrays = body_arrays(verts, faces, corner_uvs, parts, bp, normals)
    if face_lists is not None:
        arrays["vertex_parts"], arrays["bp_part"] = parts_from_face_lists(
            face_lists, faces, parts, arrays["bp_face"], arrays["bp_bary"]
        )
    return arrays


def resynth_body_arrays(
    root: Path | str,
    subject: str,
    uv_assets: Path | str,
    model_path: Path | str,
    resolution: int = 256,
    to_freecloth_axes: bool = True,
    canonical: Canonical = "subject",
    normals: NormalKind = "face",
    part_rule: PartRule = "skirt",
) -> dict[str, np.ndarray]:
    """The `body` stage for source 'resynth' (`resynth_body` without the choices record)."""
    return _resynth_body(
        root, subject, uv_assets, model_path, resolution, to_freecloth_axes, canonical, normals, part_rule
    )[0]


# FreeCloth's lists -> our parts; 'hand' and 'feet' hold both sides (split by the side of the face, left = +x).
# Unclothed lists first: a face in both 'feet' and a leg list is a foot (head + hand + feet = the paper's N_u).
FACE_PART_LISTS: tuple[tuple[str, tuple[Part, ...]], ...] = (
    ("head", (Part.HEAD,)),
    ("hand", (Part.HAND_L, Part.HAND_R)),
    ("feet", (Part.FOOT_L, Part.FOOT_R)),
    ("leftupleg", (Part.UPPERLEG_L,)),
    ("rightupleg", (Part.UPPERLEG_R,)),
    ("leftleg", (Part.LOWERLEG_L,)),
    ("rightleg", (Part.LOWERLEG_R,)),
)
# Outside the lists no point is unclothed or a condition part: what the skinning rule would call so is clothed.
_OUTSIDE_LISTS = {Part.HEAD: Part.TORSO, Part.HAND_L: Part.ARM_L, Part.HAND_R: Part.ARM_R}


def load_face_parts(path: Path, faces: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """FreeCloth's smplx_face_part.json -> (F,) uint8 Part codes, NO_SEGMENT on faces in none of FACE_PART_LISTS.

    faces: (F, 3); vertices: (V, 3) in SMPL-X axes (a hand/foot face is left when its centroid has x > 0).
    Errors name the file and the list.
    """
    import json

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise FreeclothError(f"{path}: not readable JSON ({' '.join(str(e).split())[:200]})") from None
    n_f = len(faces)
    out = np.full(n_f, NO_SEGMENT, dtype=np.uint8)
    left = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)].mean(axis=1)[:, 0] > 0
    for key, parts in reversed(FACE_PART_LISTS):  # reversed: the earlier lists win shared faces
        ids = data.get(key) if isinstance(data, dict) else None
        if not isinstance(ids, list) or not all(isinstance(i, int) and 0 <= i < n_f for i in ids):
            raise FreeclothError(f"{path}: {key}: expected a list of face ids in [0, {n_f})")
        ids_a = np.asarray(ids, dtype=np.int64)
        if len(parts) == 1:
            out[ids_a] = parts[0]
        else:
            out[ids_a] = np.where(left[ids_a], parts[0], parts[1])
    return out


def parts_from_face_lists(
    face_lists: np.ndarray, faces: np.ndarray, skin_parts: np.ndarray, bp_face: np.ndarray, bp_bary: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(vertex_parts (V,), bp_part (N,)) uint8 with the listed faces' parts (`load_face_parts`).

    A body point on a listed face takes the list's part (so the head/hand/feet lists hold exactly their body points);
    elsewhere the nearest corner's part, never an unclothed or leg part. A vertex takes the most common list of its
    faces (`label_vertices`), else its skinning part (skin_parts (V,)) made clothed: head -> torso, hand -> arm, feet
    and legs -> torso.
    """
    outside = np.arange(len(Part))
    for part in (*UNCLOTHED_PARTS, *LEG_PARTS):
        outside[part] = _OUTSIDE_LISTS.get(part, Part.TORSO)
    vparts = label_vertices(faces, face_lists, outside[np.asarray(skin_parts, dtype=np.int64)])
    on_list = face_lists[bp_face]
    nearest = outside[point_parts(vparts, faces, bp_face, bp_bary).astype(np.int64)]
    return vparts, np.where(on_list != NO_SEGMENT, on_list, nearest).astype(np.uint8)


def _resynth_body(
    root: Path | str,
    subject: str,
    uv_assets: Path | str,
    model_path: Path | str,
    resolution: int,
    to_freecloth_axes: bool,
    canonical: Canonical,
    normals: NormalKind,
    part_rule: PartRule,
    face_parts: str = "official",
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    model = load_smplx_model(model_path)
    uv = load_uv_assets(uv_assets, resolution, model)
    obj = resolve_layout(root, subject).canonical_body(canonical)
    cano = load_obj_vertices(obj, model.n_vertices) if obj is not None else None
    lists_file = face_part_file(uv_assets, resolution) if face_parts == "official" else None
    lists = load_face_parts(lists_file, uv.faces, model.v_template) if lists_file is not None else None
    arrays = body_arrays_from_smplx(model, uv, cano, to_freecloth_axes, normals, part_rule, lists)
    other: PartRule = "dominant" if part_rule == "skirt" else "skirt"
    alt = model.vertex_parts(other)
    if lists is not None:
        alt = parts_from_face_lists(lists, arrays["faces"], alt, arrays["bp_face"], arrays["bp_bary"])[0]
    changed = int(np.sum(point_parts(alt, arrays["faces"], arrays["bp_face"], arrays["bp_bary"]) != arrays["bp_part"]))
    choices = {
        "canonical": canonical,
        "canonical_file": str(obj) if obj is not None else f"{model.path} (v_template)",
        "normals": normals,
        "part_rule": part_rule,
        f"body_points_differing_under_{other}": changed,
        "uv_layout": uv.layout,
        "faces_from": str(uv.faces_path),
        "face_parts": face_parts,
        "face_parts_file": str(lists_file) if lists_file is not None else None,
    }
    if lists is not None:  # what the lists change against the skinning rule alone (the counts a user compares)
        skin = point_parts(model.vertex_parts(part_rule), arrays["faces"], arrays["bp_face"], arrays["bp_bary"])
        choices["face_parts_counts"] = part_counts(arrays["bp_part"])
        choices["skinning_counts"] = part_counts(skin)
        choices["body_points_differing_from_skinning"] = int(np.sum(skin != arrays["bp_part"]))
    return arrays, choices


def part_counts(bp_part: np.ndarray) -> dict[str, int]:
    """{'unclothed': N_u, '<leg part>': n, ...}: the body points of the unclothed set and of each condition part."""
    p = np.asarray(bp_part)
    out = {"unclothed": int(np.isin(p, [int(q) for q in UNCLOTHED_PARTS]).sum())}
    out.update({q.name.lower(): int((p == int(q)).sum()) for q in LEG_PARTS})
    return out


def choice_notes(choices: dict[str, Any]) -> list[str]:
    """The lines the CLI prints for the choices of `resynth_body` (each with the manifest key that changes it)."""
    other = "dominant" if choices["part_rule"] == "skirt" else "skirt"
    notes = [
        f"canonical body: {choices['canonical_file']} [resynth.canonical: {choices['canonical']}]",
        f"normals: {choices['normals']} [body.normals]; part rule: {choices['part_rule']} [resynth.part_rule], "
        f"{choices[f'body_points_differing_under_{other}']} body points would differ under '{other}'",
        f"UV assets: {choices['uv_layout']} layout, faces from {choices['faces_from']}",
    ]
    if choices.get("face_parts_file"):
        lists, skin = choices["face_parts_counts"], choices["skinning_counts"]
        notes.append(
            f"face parts: {choices['face_parts_file']} gives the unclothed and leg parts [resynth.face_parts: "
            f"official]: unclothed {lists['unclothed']} body points (skinning rule: {skin['unclothed']}), legs "
            + ", ".join(f"{k} {v} ({skin[k]})" for k, v in lists.items() if k != "unclothed")
            + f"; {choices['body_points_differing_from_skinning']} body points change part"
        )
    else:
        notes.append(f"face parts: the skinning rule [resynth.face_parts: {choices.get('face_parts', 'official')}]")
    return notes


def resynth_body(resynth: Any, body: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The `body` stage for source 'resynth': (arrays, choices) from the manifest's resynth and body sections.

    Reads the SMPL-X model file (body.model_path), the UV assets (resynth.uv_assets, R = body.uv_resolution) and the
    subject's canonical body (resynth.canonical); returns `body_arrays_from_smplx` (exactly BODY_KEYS) with the
    choices made (canonical and its file, normals, part rule and how many body points the other rule labels
    differently, UV layout, where the faces came from), recorded in the artifact's stats (`choice_notes` prints them).
    """
    return _resynth_body(
        resynth.root,
        resynth.subject,
        resynth.uv_assets,
        body.model_path,
        body.uv_resolution,
        True,
        resynth.canonical,
        body.normals or "face",
        resynth.part_rule,
        resynth.face_parts,
    )
