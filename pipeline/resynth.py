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
(``pipeline.bodymodel``), which the front/back renders rely on. With ``to_freecloth_axes=True`` (the default of every
function here; the body and frames branches must use the same value) every position and normal is mapped by
``SMPLX_TO_FREECLOTH`` (x, y, z) -> (x, -z, y), a proper rotation, and every rotation R becomes A R A^T. Undo it with
``SMPLX_TO_FREECLOTH.T`` (e.g. for the official ReSynth evaluation camera of REFERENCE section 3).

Frame arrays (the lead's frames contract)
-----------------------------------------
pose (3 * 12,) float32: ReSynth stores no pose vector, so the pose is a summary of the LBS rotations: for each body
part (``pipeline.parts.Part`` order) the axis-angle of the chordal mean of ``vtransf`` over the part's vertices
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

import pickle
import re
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .body import body_arrays
from .bodypoints import BodyPoints, pixel_centers_uv
from .errors import FreeclothError
from .parts import Part

UV_MASK_FILE = "uv_mask256_with_faceid_smplx.npy"
UV_BARY_FILE = "bary_coords_smplx_uv256.npy"
UV_FACES_FILE = "smplx_faces.npy"
SMPLX_MODEL_FILE = "SMPLX_NEUTRAL.npz"
SPLITS: tuple[str, ...] = ("train", "test")
SMPLX_JOINTS = 55
UNKNOWN_LABEL = 255
FRAME_KEYS: tuple[str, ...] = (
    "pose",
    "posed_vertices",
    "vertex_transforms",
    "scan_points",
    "scan_normals",
    "scan_label",
    "bp_gt_label",
    "clearance",
    "scan_vertices",
    "scan_faces",
    "scan_face_label",
)

# (x, y, z) SMPL-X (Y up, facing +Z) -> (x, -z, y) freecloth (Z up, facing -Y); left stays +X. det = +1.
SMPLX_TO_FREECLOTH: np.ndarray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=np.float64)

# SMPL-X joint index -> body part of the vertices it dominates (argmax of the LBS weights).
#
#   joints                                                         part
#   0 pelvis, 3 spine1, 6 spine2, 9 spine3, 13 l_collar, 14 r_collar  TORSO
#   12 neck, 15 head, 22 jaw, 23 l_eye, 24 r_eye                      HEAD
#   1 l_hip                                                         UPPERLEG_L
#   2 r_hip                                                         UPPERLEG_R
#   4 l_knee                                                        LOWERLEG_L
#   5 r_knee                                                        LOWERLEG_R
#   7 l_ankle, 10 l_foot                                            FOOT_L
#   8 r_ankle, 11 r_foot                                            FOOT_R
#   16 l_shoulder, 18 l_elbow                                       ARM_L
#   17 r_shoulder, 19 r_elbow                                       ARM_R
#   20 l_wrist, 25-39 left fingers (index, middle, pinky, ring,     HAND_L
#   thumb; 3 joints each)
#   21 r_wrist, 40-54 right fingers                                 HAND_R
#
# REFERENCE section 2 names hands/feet as dominant joint in [7, 8, 10, 11, 20, 21]; with the 55-joint SMPL-X weights
# most finger vertices are dominated by a finger joint (25-54), so those count as hand as well.
_JOINT_PART_GROUPS: dict[Part, tuple[int, ...]] = {
    Part.TORSO: (0, 3, 6, 9, 13, 14),
    Part.HEAD: (12, 15, 22, 23, 24),
    Part.UPPERLEG_L: (1,),
    Part.UPPERLEG_R: (2,),
    Part.LOWERLEG_L: (4,),
    Part.LOWERLEG_R: (5,),
    Part.FOOT_L: (7, 10),
    Part.FOOT_R: (8, 11),
    Part.ARM_L: (16, 18),
    Part.ARM_R: (17, 19),
    Part.HAND_L: (20, *range(25, 40)),
    Part.HAND_R: (21, *range(40, 55)),
}
SMPLX_JOINT_PARTS: np.ndarray = np.zeros(SMPLX_JOINTS, dtype=np.uint8)
for _part, _joints in _JOINT_PART_GROUPS.items():
    SMPLX_JOINT_PARTS[list(_joints)] = int(_part)
assert sorted(j for js in _JOINT_PART_GROUPS.values() for j in js) == list(range(SMPLX_JOINTS))


# --------------------------------------------------------------------------------------------------------------------
# Small validation helpers


def _shape_str(shape: Sequence[int | str]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def _check_array(
    a: np.ndarray, path: Path, field: str, shape: Sequence[int | None], kind: str, shape_text: str | None = None
) -> None:
    """Raise FreeclothError('<path>: <field>: expected <shape> <kind>, got ...') unless `a` has the given rank,
    the given sizes (None = any) and a dtype of `kind` ('f' float, 'i' integer, 'n' number)."""
    expected = shape_text or _shape_str(["*" if s is None else s for s in shape])
    ok_rank = a.ndim == len(shape) and all(s is None or a.shape[k] == s for k, s in enumerate(shape))
    if kind == "f":
        ok_kind = np.issubdtype(a.dtype, np.floating)
    elif kind == "i":
        ok_kind = np.issubdtype(a.dtype, np.integer)
    else:
        ok_kind = np.issubdtype(a.dtype, np.number) and not np.issubdtype(a.dtype, np.complexfloating)
    kind_text = {"f": "float", "i": "int", "n": "numeric"}[kind]
    if not (ok_rank and ok_kind):
        raise FreeclothError(f"{path}: {field}: expected {expected} {kind_text}, got {a.dtype} {a.shape}")


def _check_finite(a: np.ndarray, path: Path, field: str) -> None:
    if not np.all(np.isfinite(a)):
        raise FreeclothError(f"{path}: {field}: contains NaN or infinite values")


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise FreeclothError(f"{path}: file not found") from None
    except (ValueError, OSError, EOFError) as e:
        raise FreeclothError(f"{path}: not a readable .npy file ({e})") from None


class _Npz:
    """An npz opened lazily with allow_pickle=False; `get(key)` reads one member, errors name the file and key."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self._z = np.load(self.path, allow_pickle=False)
        except FileNotFoundError:
            raise FreeclothError(f"{self.path}: file not found") from None
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise FreeclothError(f"{self.path}: not a readable .npz file ({e})") from None
        if not hasattr(self._z, "files"):
            raise FreeclothError(f"{self.path}: expected an .npz archive, got a single array")

    def __enter__(self) -> _Npz:
        return self

    def __exit__(self, *exc: object) -> None:
        self._z.close()

    def has(self, key: str) -> bool:
        return key in self._z.files

    def get_str(self, key: str, default: str) -> str:
        """A string member (0-d or 1-element array); `default` when absent, empty or pickled (object dtype)."""
        if key not in self._z.files:
            return default
        try:
            a = np.asarray(self._z[key]).reshape(-1)
        except ValueError:  # an object array would need allow_pickle
            return default
        return str(a[0]) if len(a) else default

    def get(self, key: str) -> np.ndarray:
        if key not in self._z.files:
            raise FreeclothError(f"{self.path}: missing key '{key}'")
        try:
            return np.asarray(self._z[key])
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise FreeclothError(f"{self.path}: {key}: unreadable ({e})") from None


def _axes(points: np.ndarray, to_freecloth_axes: bool) -> np.ndarray:
    """(..., 3) float -> (..., 3) float64, mapped by SMPLX_TO_FREECLOTH when asked."""
    p = np.asarray(points, dtype=np.float64)
    return p @ SMPLX_TO_FREECLOTH.T if to_freecloth_axes else p


def _axes_rot(rotations: np.ndarray, to_freecloth_axes: bool) -> np.ndarray:
    """(..., 3, 3) float -> (..., 3, 3) float64: A R A^T when asked."""
    r = np.asarray(rotations, dtype=np.float64)
    return SMPLX_TO_FREECLOTH @ r @ SMPLX_TO_FREECLOTH.T if to_freecloth_axes else r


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
    _check_array(img, src / UV_MASK_FILE, "face ids", (res, res), "i", "(R, R) e.g. (256, 256)")
    if res == 0:
        raise FreeclothError(f"{src / UV_MASK_FILE}: face ids: expected (R, R) e.g. (256, 256) int, got {img.shape}")
    _check_array(b, src / UV_BARY_FILE, "barycentrics", (res * res, 3), "f", f"({res * res}, 3) (R*R, 3)")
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
    faces = _load_npy(folder / UV_FACES_FILE)
    _check_array(faces, folder / UV_FACES_FILE, "faces", (None, 3), "i", "(F, 3) e.g. (20908, 3)")
    if len(faces) == 0 or faces.min() < 0:
        raise FreeclothError(f"{folder / UV_FACES_FILE}: faces: empty or negative vertex index")
    mask = _load_npy(folder / UV_MASK_FILE)
    if resolution is not None and mask.shape != (resolution, resolution):
        raise FreeclothError(
            f"{folder / UV_MASK_FILE}: face ids: expected ({resolution}, {resolution}) int (body.uv_resolution), "
            f"got {mask.dtype} {mask.shape}"
        )
    bary = _load_npy(folder / UV_BARY_FILE)
    bp = uv_body_points(mask, bary, len(faces), folder)
    return UVAssets(
        faces=np.ascontiguousarray(faces, dtype=np.int32),
        face_image=np.ascontiguousarray(mask, dtype=np.int32),
        points=bp,
        folder=folder,
    )


# --------------------------------------------------------------------------------------------------------------------
# 2. The SMPL-X model file


@dataclass(frozen=True)
class SmplxModel:
    """What freecloth needs of an SMPL-X model file (no posing: ReSynth frames carry posed vertices and rotations).

    v_template: (V, 3) float32 template (SMPL-X axes); faces: (F, 3) int32 (``f``); weights: (V, 55) float32 LBS
    weights; parents: (55,) int64 parent joint (-1 for the root) or None without ``kintree_table``;
    corner_uvs: (F, 3, 2) float32 = vt[ft] when the file has ``vt``/``ft``, else None; path: the npz read.
    """

    v_template: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    parents: np.ndarray | None
    corner_uvs: np.ndarray | None
    path: Path

    @property
    def n_vertices(self) -> int:
        return int(self.v_template.shape[0])

    def dominant_joint(self) -> np.ndarray:
        """(V,) int32 index of each vertex's largest LBS weight (lowest index on ties)."""
        return np.argmax(self.weights, axis=1).astype(np.int32)

    def vertex_parts(self) -> np.ndarray:
        """(V,) uint8 part codes (pipeline.parts.Part) of the dominant joints (``SMPLX_JOINT_PARTS``)."""
        return smplx_vertex_parts(self.weights)


def smplx_vertex_parts(weights: np.ndarray) -> np.ndarray:
    """weights: (V, 55) SMPL-X LBS weights -> (V,) uint8 Part code of each vertex's dominant joint.

    See the table above ``SMPLX_JOINT_PARTS``: hands/feet are the dominant joints 20/21 (+ fingers 25-54) and 7/10,
    8/11; head 12, 15, 22, 23, 24; upper legs 1/2; lower legs 4/5; arms 16/18, 17/19; torso otherwise.
    """
    w = np.asarray(weights)
    if w.ndim != 2 or w.shape[1] != SMPLX_JOINTS:
        raise ValueError(f"smplx_vertex_parts: weights must be (V, {SMPLX_JOINTS}), got {w.shape}")
    return SMPLX_JOINT_PARTS[np.argmax(w, axis=1)]


def smplx_model_file(model_path: Path | str) -> Path:
    """The SMPL-X npz named by body.model_path: the file itself, or SMPLX_NEUTRAL.npz in the folder (or in its
    ``smplx/`` subfolder)."""
    p = Path(model_path)
    if p.is_file():
        if p.suffix != ".npz":
            raise FreeclothError(f"{p}: body.model_path: expected the SMPL-X .npz release (e.g. {SMPLX_MODEL_FILE})")
        return p
    if p.is_dir():
        for cand in (p / SMPLX_MODEL_FILE, p / "smplx" / SMPLX_MODEL_FILE):
            if cand.is_file():
                return cand
        raise FreeclothError(f"{p}: body.model_path: no {SMPLX_MODEL_FILE} in this folder or in its smplx/ subfolder")
    raise FreeclothError(f"{p}: body.model_path: SMPL-X model file not found")


def load_smplx_model(model_path: Path | str) -> SmplxModel:
    """Read the user's SMPL-X npz (file or folder, see `smplx_model_file`); no smplx package, no pickles.

    Required keys: v_template (V, 3), f (F, 3), weights (V, 55); optional: kintree_table (2, 55), vt (T, 2) + ft
    (F, 3). Errors name the file, the key and the expected shape.
    """
    path = smplx_model_file(model_path)
    with _Npz(path) as z:
        v = z.get("v_template")
        _check_array(v, path, "v_template", (None, 3), "f", "(V, 3) e.g. (10475, 3)")
        n_v = int(v.shape[0])
        f = z.get("f")
        _check_array(f, path, "f", (None, 3), "i", "(F, 3) e.g. (20908, 3)")
        w = z.get("weights")
        _check_array(w, path, "weights", (n_v, SMPLX_JOINTS), "f", f"({n_v}, {SMPLX_JOINTS}) (V, 55)")
        parents = None
        if z.has("kintree_table"):
            k = z.get("kintree_table")
            _check_array(k, path, "kintree_table", (2, SMPLX_JOINTS), "i")
            parents = k[0].astype(np.int64)
            parents[(parents < 0) | (parents >= SMPLX_JOINTS)] = -1  # the root is stored as uint32 max
        corner_uvs = None
        if z.has("vt") and z.has("ft"):
            vt, ft = z.get("vt"), z.get("ft")
            _check_array(vt, path, "vt", (None, 2), "f")
            _check_array(ft, path, "ft", (len(f), 3), "i", f"({len(f)}, 3) (F, 3)")
            if ft.min() < 0 or ft.max() >= len(vt):
                raise FreeclothError(f"{path}: ft: index outside the {len(vt)} rows of vt")
            corner_uvs = vt.astype(np.float32)[ft.astype(np.int64)]
    _check_finite(v, path, "v_template")
    _check_finite(w, path, "weights")
    if f.min() < 0 or f.max() >= n_v:
        raise FreeclothError(f"{path}: f: vertex index outside [0, {n_v})")
    return SmplxModel(
        v_template=np.ascontiguousarray(v, dtype=np.float32),
        faces=np.ascontiguousarray(f, dtype=np.int32),
        weights=np.ascontiguousarray(w, dtype=np.float32),
        parents=parents,
        corner_uvs=corner_uvs,
        path=path,
    )


def minimal_body_shape_path(root: Path | str, subject: str) -> Path:
    """Where FreeCloth keeps a subject's canonical body: ``<root>/minimal_body_shape/<subject>.obj``."""
    return Path(root) / "minimal_body_shape" / f"{subject}.obj"


def load_obj_vertices(path: Path | str, n_vertices: int | None = None) -> np.ndarray:
    """The ``v x y z`` lines of an OBJ file, in file order -> (V, 3) float32 (faces, normals, uvs are ignored).

    n_vertices: the expected count (10,475 for SMPL-X); a mismatch is a FreeclothError naming the file.
    """
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        raise FreeclothError(f"{path}: file not found") from None
    rows = [ln.split()[1:4] for ln in text.splitlines() if ln.startswith("v ")]
    try:
        v = np.asarray(rows, dtype=np.float64)
    except ValueError:
        raise FreeclothError(f"{path}: vertices: a 'v' line does not hold three numbers") from None
    if v.ndim != 2 or v.shape[1:] != (3,) or len(v) == 0:
        raise FreeclothError(f"{path}: vertices: no 'v x y z' lines")
    if n_vertices is not None and len(v) != n_vertices:
        raise FreeclothError(f"{path}: vertices: expected {n_vertices} (the SMPL-X topology), got {len(v)}")
    _check_finite(v, path, "vertices")
    return v.astype(np.float32)


def corner_uvs_from_raster(faces: np.ndarray, bp: BodyPoints) -> np.ndarray:
    """Per-face-corner UVs recovered from a UV raster (for previews only, when the model file has no vt/ft).

    faces: (F, 3) int; bp: body points of the raster -> (F, 3, 2) float32 in our UV convention
    (``pipeline.bodypoints``: pixel (row, col) centre at ((col + .5) / R, 1 - (row + .5) / R)).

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
    """The `body` artifact's arrays (exactly ``pipeline.body.BODY_KEYS`` and dtypes) for an SMPL-X body whose body
    points come from POP's UV assets (not from rasterising its UVs).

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
    verts = _axes(cano, to_freecloth_axes).astype(np.float32)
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
    """The frame files ``<root>/<subject>/<split>/<subject>*.npz`` of each split, split by split, sorted by name.

    A missing root, subject or split folder, or a split without frames, is a FreeclothError naming the folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise FreeclothError(f"{root}: ReSynth root folder not found (resynth.root)")
    subj_dir = root / subject
    if not subj_dir.is_dir():
        raise FreeclothError(f"{subj_dir}: subject folder not found (resynth.root / resynth.subject)")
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


def _read_vtransf(z: _Npz, n_vertices: int | None) -> np.ndarray:
    t = z.get("vtransf")
    n_v: int | str = n_vertices if n_vertices is not None else (int(t.shape[0]) if t.ndim == 3 else "V")
    if not (t.ndim == 3 and t.shape[0] == n_v and t.shape[1:] in ((3, 3), (4, 4))):
        raise FreeclothError(
            f"{z.path}: vtransf: expected ({n_v}, 3, 3) or ({n_v}, 4, 4) float, got {t.dtype} {t.shape}"
        )
    _check_array(t, z.path, "vtransf", (None, None, None), "n", f"({n_v}, 3, 3) or ({n_v}, 4, 4)")
    r = t[:, :3, :3].astype(np.float32)
    _check_finite(r, z.path, "vtransf")
    return np.ascontiguousarray(r)


def load_resynth_frame(path: Path | str, n_vertices: int | None = None) -> ResynthFrame:
    """Read one ReSynth npz (keys body_verts, vtransf, scan_pc, scan_n, scan_name; posmaps are not read).

    n_vertices: the body's vertex count (10,475 for SMPL-X); body_verts and vtransf must match it. Errors name the
    file, the key and the expected shape.
    """
    path = Path(path)
    with _Npz(path) as z:
        bv = z.get("body_verts")
        n_v = int(bv.shape[0]) if n_vertices is None and bv.ndim == 2 else n_vertices
        _check_array(bv, path, "body_verts", (n_v, 3), "n", f"({n_v if n_v is not None else 'V'}, 3)")
        rot = _read_vtransf(z, int(bv.shape[0]))
        pc = z.get("scan_pc")
        _check_array(pc, path, "scan_pc", (None, 3), "n", "(S, 3)")
        n_s = int(pc.shape[0])
        nrm = z.get("scan_n")
        _check_array(nrm, path, "scan_n", (n_s, 3), "n", f"({n_s}, 3) (same rows as scan_pc)")
        name = z.get_str("scan_name", default=path.stem)
    if n_s == 0:
        raise FreeclothError(f"{path}: scan_pc: no points")
    for field, a in (("body_verts", bv), ("scan_pc", pc), ("scan_n", nrm)):
        _check_finite(a, path, field)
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
    with _Npz(path) as z:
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
    the smallest distance. n_vertices: the body's vertex count, checked against every vtransf.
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
    return {"frames": frames, "canonical_frame": nearest_canonical([r["canonical_distance"] for r in frames])}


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
    posed = _axes(frame.body_verts, to_freecloth_axes)
    rot = _axes_rot(frame.rotations, to_freecloth_axes)
    pts = _axes(frame.scan_points, to_freecloth_axes).astype(np.float32)
    nrm = _axes(frame.scan_normals, to_freecloth_axes).astype(np.float32)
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
    return {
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


# --------------------------------------------------------------------------------------------------------------------
# The scan mesh (real ReSynth has only points + normals)


def scan_mesh_from_points(
    points: np.ndarray,
    normals: np.ndarray,
    depth: int = 8,
    trim_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh of an oriented point cloud: pymeshlab screened Poisson, trimmed to the points.

    points, normals: (S, 3) (unit outward normals); depth: octree depth (8: ~8 mm cells on a 2 m body).
    Returns vertices (Vm, 3) float32, faces (Fm, 3) int32.

    Poisson closes every hole (garment openings, under the feet, between legs and a skirt's hem) with membranes that
    would occlude the renders: faces whose centroid is farther than `trim_distance` from every input point are
    removed, then unused vertices. Default trim_distance: max(1 cm, 6 x the median nearest-neighbour spacing of the
    points): randomly sampled scans leave gaps up to ~4 x that spacing on the true surface (measured on uniform
    sphere samples), which must not be punched out; membranes span centimetres to decimetres.
    Runs single-threaded: pymeshlab's multi-threaded Poisson is not deterministic (and no faster on 2 cores).
    """
    import pymeshlab
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise ValueError(f"scan_mesh_from_points: points/normals must be (S, 3), got {p.shape} and {n.shape}")
    if len(p) < 16 or not (np.all(np.isfinite(p)) and np.all(np.isfinite(n))):
        raise FreeclothError(f"scan mesh: need >= 16 finite oriented points, got {len(p)}")
    if not 4 <= int(depth) <= 12:
        raise ValueError(f"scan_mesh_from_points: depth must be in [4, 12], got {depth}")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=p, v_normals_matrix=n))
    try:
        ms.generate_surface_reconstruction_screened_poisson(depth=int(depth), preclean=True, threads=1)
    except pymeshlab.PyMeshLabException as e:
        raise FreeclothError(f"scan mesh: screened Poisson failed ({e})") from None
    mesh = ms.current_mesh()
    v = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    f = np.asarray(mesh.face_matrix(), dtype=np.int64)
    if len(f) == 0:
        raise FreeclothError("scan mesh: screened Poisson returned no triangles")
    tree = cKDTree(p)
    if trim_distance is None:
        spacing = float(np.median(tree.query(p, k=2)[0][:, 1]))
        trim_distance = max(0.01, 6.0 * spacing)
    dist, _ = tree.query(v[f].mean(axis=1), k=1)
    f = f[dist <= float(trim_distance)]
    if len(f) == 0:
        raise FreeclothError("scan mesh: no triangle within the trim distance of the points")
    used, inverse = np.unique(f.reshape(-1), return_inverse=True)
    return v[used].astype(np.float32), inverse.reshape(-1, 3).astype(np.int32)


# --------------------------------------------------------------------------------------------------------------------
# FreeCloth's cut_map.pkl


_PICKLE_ALLOWED: frozenset[tuple[str, str]] = frozenset(
    {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),
        ("collections", "OrderedDict"),
    }
)


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Resolves only numpy's array/scalar reconstruction (and the codecs/OrderedDict helpers pickles of them use)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _PICKLE_ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        return super().find_class(module, name)


def load_cut_map(path: Path | str, subject: str, n_points: int | None = None) -> np.ndarray:
    """FreeCloth's clothing-cut map for one subject: ``{subject: (N,) labels}`` -> (N,) uint8 in {0, 1, 2}
    (0 unclothed, 1 deformed, 2 generated), ordered as the UV assets' valid pixels (pixel-major).

    Read only when the manifest names the file (resynth.cut_map), with a numpy-only unpickler: a pickle that names
    any other callable is refused. n_points: the body's point count (47,911); a mismatch is an error.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = _NumpyOnlyUnpickler(fh, encoding="latin1").load()
    except FileNotFoundError:
        raise FreeclothError(f"{path}: file not found (resynth.cut_map)") from None
    except pickle.UnpicklingError as e:
        raise FreeclothError(f"{path}: not a plain numpy pickle ({e})") from None
    except (EOFError, ValueError, TypeError, AttributeError, ImportError, IndexError, KeyError) as e:
        raise FreeclothError(f"{path}: unreadable pickle ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise FreeclothError(f"{path}: expected a dict subject -> labels, got {type(data).__name__}")
    if subject not in data:
        known = ", ".join(sorted(str(k) for k in data)[:8]) or "none"
        raise FreeclothError(f"{path}: {subject}: subject not in the cut map (has {known})")
    try:
        raw = np.asarray(data[subject])
    except (ValueError, TypeError):
        raise FreeclothError(f"{path}: {subject}: labels are not an array") from None
    raw = raw.reshape(-1) if raw.ndim == 2 and 1 in raw.shape else raw
    expected = f"({n_points},)" if n_points is not None else "(N,)"
    if raw.ndim != 1 or not np.issubdtype(raw.dtype, np.number) or (n_points is not None and len(raw) != n_points):
        raise FreeclothError(f"{path}: {subject}: expected {expected} labels, got {raw.dtype} {raw.shape}")
    if not np.all(np.isin(raw, (0, 1, 2))):
        raise FreeclothError(f"{path}: {subject}: labels must be 0, 1 or 2")
    return raw.astype(np.uint8)
