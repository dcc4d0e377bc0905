"""The `resynth` source: real loaders for ReSynth (POP) packed frames, the POP/FreeCloth UV assets and the user's
SMPL-X model file, turned into the arrays of our `body` and `frames` artifacts.

Nothing here is redistributable, so nothing is shipped: the user points the manifest at the files
(``resynth.root``, ``resynth.uv_assets``, ``resynth.cut_map``, ``body.model_path``) and these loaders read them in
their published formats (REFERENCE.md section 2). Every problem with a user file is a one-line ``FreeclothError``
naming the file and the field (and the expected shape where there is one).

Files read
----------
- UV assets folder: ``uv_mask256_with_faceid_smplx.npy`` (R, R) int (-1 background, else SMPL-X face id),
  ``bary_coords_smplx_uv256.npy`` (R*R, 3) float, pixel-major (row, then col), ``smplx_faces.npy`` (F, 3) int.
  R = 256 for the real assets (47,911 valid pixels over 12,543 of the 20,908 faces); any square R is accepted.
- SMPL-X model file ``SMPLX_NEUTRAL.npz`` (or a folder holding it, or ``smplx/SMPLX_NEUTRAL.npz`` below it):
  ``v_template`` (V, 3), ``f`` (F, 3), ``weights`` (V, 55) are required; ``kintree_table`` (2, 55), ``vt`` (T, 2)
  and ``ft`` (F, 3) are read when present. Nothing else (``shapedirs``, ``posedirs``, ``J_regressor``, the pickled
  ``joint2num``/``part2num``) is touched, and the npz is opened with ``allow_pickle=False``. No ``smplx`` package.
- ``<root>/minimal_body_shape/<subject>.obj`` (FreeCloth's per-subject canonical body, V vertices): when present its
  vertices replace ``v_template`` as the canonical body (only the ``v`` lines are read, in file order).
- Frames: ``<root>/<subject>/{train,test}/<subject>*.npz`` with ``body_verts`` (V, 3), ``vtransf`` (V, 3, 3) or
  (V, 4, 4) (the [:3, :3] block is used), ``scan_pc`` (S, 3), ``scan_n`` (S, 3), ``scan_name`` (optional string);
  ``posmap256``/``posmap128`` are not needed and not read. Everything is cast to float32.
- ``cut_map.pkl`` (FreeCloth: {subject: (N,) labels 0 unclothed / 1 deformed / 2 generated}) only when the
  manifest names it; it is unpickled by a restricted unpickler that resolves nothing but numpy's array/scalar
  reconstruction (a pickle naming any other callable is refused, never executed).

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
labels); bp_gt_label (N,) uint8 from the cut map, else all 255; clearance (1,) float32 NaN (unknown);
scan_vertices (Vs, 3) float32, scan_faces (Fs, 3) int32, scan_face_label (Fs,) uint8 all 255: the screened-Poisson
mesh of the scan points when ``with_mesh`` (only the near-canonical frame needs it), else empty (0, 3)/(0,) arrays.

The near-canonical frame is the one with the smallest ``rotation_distance(vtransf)``: the mean over vertices of the
rotation angle of vtransf_i against the identity (radians; invariant under the axis change).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.body.arrays import body_arrays
from pipeline.body.points import BodyPoints, pixel_centers_uv
from pipeline.body.smplx import SmplxModel, axes_points, load_obj_vertices, load_smplx_model
from pipeline.errors import FreeclothError
from pipeline.sources.resynth.frames import minimal_body_shape_path
from pipeline.userfiles import check_array, load_npy

UV_MASK_FILE = "uv_mask256_with_faceid_smplx.npy"
UV_BARY_FILE = "bary_coords_smplx_uv256.npy"
UV_FACES_FILE = "smplx_faces.npy"


# --------------------------------------------------------------------------------------------------------------------
# 1. UV assets -> body points


@dataclass(frozen=True)
class UVAssets:
    """The POP/FreeCloth UV assets.

    faces: (F, 3) int32 SMPL-X faces (``smplx_faces.npy``); face_image: (R, R) int32, -1 background else face id;
    points: the body points, one per valid pixel in pixel-major order (face (N,) int32, bary (N, 3) float32,
    pixel (N, 2) int32 (row, col)); folder: where they were read.
    """

    faces: np.ndarray
    face_image: np.ndarray
    points: BodyPoints
    folder: Path

    @property
    def resolution(self) -> int:
        return int(self.face_image.shape[0])


def uv_body_points(
    face_image: np.ndarray, bary: np.ndarray, n_faces: int, source: Path | str = "uv assets"
) -> BodyPoints:
    """Body points from POP's UV rasters.

    face_image: (R, R) int, -1 background else face id in [0, n_faces); bary: (R*R, 3) float barycentrics,
    pixel-major (row * R + col). Returns BodyPoints over the valid pixels in pixel-major order (the order FreeCloth's
    ``cut_map.pkl`` labels use): face (N,) int32, bary (N, 3) float32 (clamped to >= 0 and renormalised), pixel
    (N, 2) int32 (row, col), resolution R. `source` names the folder in error messages.
    """
    src = Path(source)
    img = np.asarray(face_image)
    b = np.asarray(bary)
    res = int(img.shape[0]) if img.ndim == 2 else 0
    check_array(img, src / UV_MASK_FILE, "face ids", (res, res), "i", "(R, R) e.g. (256, 256)")
    if res == 0:
        raise FreeclothError(f"{src / UV_MASK_FILE}: face ids: expected (R, R) e.g. (256, 256) int, got {img.shape}")
    check_array(b, src / UV_BARY_FILE, "barycentrics", (res * res, 3), "f", f"({res * res}, 3) (R*R, 3)")
    flat = img.reshape(-1).astype(np.int64)
    bad = (flat < -1) | (flat >= n_faces)
    if bad.any():
        raise FreeclothError(
            f"{src / UV_MASK_FILE}: face ids: value {int(flat[bad][0])} outside [-1, {n_faces}) "
            f"({UV_FACES_FILE} has {n_faces} faces)"
        )
    idx = np.flatnonzero(flat >= 0)
    if len(idx) == 0:
        raise FreeclothError(f"{src / UV_MASK_FILE}: face ids: no valid pixel (all -1)")
    w = b[idx].astype(np.float64)
    if not np.all(np.isfinite(w)):
        raise FreeclothError(f"{src / UV_BARY_FILE}: barycentrics: NaN or infinite at a valid pixel")
    w = np.clip(w, 0.0, None)
    s = w.sum(axis=1, keepdims=True)
    if np.any(s <= 1e-8):
        raise FreeclothError(f"{src / UV_BARY_FILE}: barycentrics: all-zero row at a valid pixel")
    w /= s
    return BodyPoints(
        face=flat[idx].astype(np.int32),
        bary=w.astype(np.float32),
        pixel=np.stack([idx // res, idx % res], axis=1).astype(np.int32),
        resolution=res,
    )


def load_uv_assets(folder: Path | str, resolution: int | None = None) -> UVAssets:
    """Read the three UV asset files from `folder` (see the module docstring) and build the body points.

    resolution: when given, the raster must be resolution x resolution (the body spec's uv_resolution).
    Real SMPL-X assets give N = 47,911 points. Errors name the file and the expected shape.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FreeclothError(f"{folder}: UV assets folder not found (resynth.uv_assets)")
    faces = load_npy(folder / UV_FACES_FILE)
    check_array(faces, folder / UV_FACES_FILE, "faces", (None, 3), "i", "(F, 3) e.g. (20908, 3)")
    if len(faces) == 0 or faces.min() < 0:
        raise FreeclothError(f"{folder / UV_FACES_FILE}: faces: empty or negative vertex index")
    mask = load_npy(folder / UV_MASK_FILE)
    if resolution is not None and mask.shape != (resolution, resolution):
        raise FreeclothError(
            f"{folder / UV_MASK_FILE}: face ids: expected ({resolution}, {resolution}) int (body.uv_resolution), "
            f"got {mask.dtype} {mask.shape}"
        )
    bary = load_npy(folder / UV_BARY_FILE)
    bp = uv_body_points(mask, bary, len(faces), folder)
    return UVAssets(
        faces=np.ascontiguousarray(faces, dtype=np.int32),
        face_image=np.ascontiguousarray(mask, dtype=np.int32),
        points=bp,
        folder=folder,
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
) -> dict[str, np.ndarray]:
    """The `body` artifact's arrays (exactly ``pipeline.body.arrays.BODY_KEYS`` and dtypes) for an SMPL-X body whose
    body points come from POP's UV assets (not from rasterising its UVs).

    model: the SMPL-X model file; uv: the UV assets (their faces are the body's faces: the face ids refer to them);
    canonical_vertices: (V, 3) the subject's canonical body (minimal_body_shape), default model.v_template (both in
    SMPL-X axes; mapped to freecloth axes when `to_freecloth_axes`). corner_uvs (F, 3, 2) are the file's vt[ft]
    (v flipped to match the raster when needed) when its faces equal the assets', else `corner_uvs_from_raster`.
    """
    faces = np.asarray(uv.faces, dtype=np.int32)
    n_v = model.n_vertices
    if int(faces.max()) >= n_v:
        raise FreeclothError(
            f"{uv.folder / UV_FACES_FILE}: faces: vertex index {int(faces.max())} >= {n_v} vertices of {model.path}"
        )
    cano = model.v_template if canonical_vertices is None else np.asarray(canonical_vertices)
    if cano.shape != (n_v, 3):
        raise ValueError(f"body_arrays_from_smplx: canonical_vertices must be ({n_v}, 3), got {cano.shape}")
    verts = axes_points(cano, to_freecloth_axes).astype(np.float32)
    bp = uv.points
    parts = model.vertex_parts()
    if model.corner_uvs is not None and model.faces.shape == faces.shape and np.array_equal(model.faces, faces):
        corner_uvs = orient_corner_uvs(model.corner_uvs, bp)
    else:
        corner_uvs = corner_uvs_from_raster(faces, bp)
    return body_arrays(verts, faces, corner_uvs, parts, bp)


def resynth_body_arrays(
    root: Path | str,
    subject: str,
    uv_assets: Path | str,
    model_path: Path | str,
    resolution: int | None = 256,
    to_freecloth_axes: bool = True,
) -> dict[str, np.ndarray]:
    """The `body` stage for source 'resynth': read the SMPL-X model file, the UV assets and, when present,
    ``<root>/minimal_body_shape/<subject>.obj``; return `body_arrays_from_smplx` (exactly BODY_KEYS).

    root/subject/uv_assets: the manifest's resynth section; model_path: body.model_path; resolution: body.uv_resolution
    (the raster must match; None skips the check).
    """
    model = load_smplx_model(model_path)
    uv = load_uv_assets(uv_assets, resolution)
    obj = minimal_body_shape_path(root, subject)
    cano = load_obj_vertices(obj, model.n_vertices) if obj.is_file() else None
    return body_arrays_from_smplx(model, uv, cano, to_freecloth_axes)
