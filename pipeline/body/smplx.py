"""The SMPL-X body layer: a minimal reader of the user's SMPL-X model file (no ``smplx`` package), its joint ->
part table, the axis map to freecloth's Z-up frame and FreeCloth's per-subject OBJ canonical bodies.

SMPL-X/ReSynth data is Y up with the body facing +Z (left at +X); freecloth's bodies are Z up, facing -Y, left at
+X (``pipeline.body.model``). ``SMPLX_TO_FREECLOTH`` maps (x, y, z) -> (x, -z, y), a proper rotation; every
rotation R becomes A R A^T.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.body.parts import Part
from pipeline.errors import FreeclothError
from pipeline.userfiles import Npz, check_array, check_finite

SMPLX_MODEL_FILE = "SMPLX_NEUTRAL.npz"


SMPLX_JOINTS = 55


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
# REFERENCE section 2 names hands/feet as dominant joint in [7, 8, 10, 11, 20, 21] after SkiRT's merge (below); the
# finger rows 25-54 only matter for the 'dominant' rule, where a finger joint can win the 55-way argmax.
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

# The SMPL-X kinematic tree (parent of each of the 55 joints; the model file's kintree_table row 0 when it has one):
# body 0-21, jaw 22 and eyes 23/24 under the head 15, 15 left-hand finger joints (3 per finger) under the left wrist
# 20, 15 right-hand ones under the right wrist 21.
SMPLX_PARENTS: np.ndarray = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15]
    + [j for w in (20, 21) for b in range(5) for j in (w, 25 + 15 * (w - 20) + 3 * b, 26 + 15 * (w - 20) + 3 * b)],
    dtype=np.int64,
)
# SkiRT's rule (``get_body_lbsw``): only the body joints 0-21 count; every joint above 21 gives its weight to its
# nearest ancestor among them (fingers -> wrist, jaw/eyes -> head) before the argmax.
BODY_JOINTS = 22
PartRule = Literal["skirt", "dominant"]
PART_RULES: tuple[str, ...] = ("skirt", "dominant")


def axes_points(points: np.ndarray, to_freecloth_axes: bool) -> np.ndarray:
    """(..., 3) float -> (..., 3) float64, mapped by SMPLX_TO_FREECLOTH when asked."""
    p = np.asarray(points, dtype=np.float64)
    return p @ SMPLX_TO_FREECLOTH.T if to_freecloth_axes else p


def axes_rotations(rotations: np.ndarray, to_freecloth_axes: bool) -> np.ndarray:
    """(..., 3, 3) float -> (..., 3, 3) float64: A R A^T when asked."""
    r = np.asarray(rotations, dtype=np.float64)
    return SMPLX_TO_FREECLOTH @ r @ SMPLX_TO_FREECLOTH.T if to_freecloth_axes else r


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

    def vertex_parts(self, rule: PartRule = "skirt") -> np.ndarray:
        """(V,) uint8 part codes (pipeline.body.parts.Part) by `rule` (see `smplx_vertex_parts`), with the file's
        kinematic tree when it has one."""
        return smplx_vertex_parts(self.weights, rule, self.parents)


def body_joint_ancestors(parents: np.ndarray | None = None, n_body: int = BODY_JOINTS) -> np.ndarray:
    """(J,) int64: each joint itself when < n_body, else its nearest ancestor below n_body (walking `parents`,
    default ``SMPLX_PARENTS``). A chain that never reaches a body joint is a ValueError."""
    par = SMPLX_PARENTS if parents is None else np.asarray(parents, dtype=np.int64)
    out = np.arange(len(par), dtype=np.int64)
    for j in range(n_body, len(par)):
        a, steps = j, 0
        while a >= n_body:
            a, steps = int(par[a]), steps + 1
            if a < 0 or steps > len(par):
                raise ValueError(f"body_joint_ancestors: joint {j} has no ancestor among joints 0-{n_body - 1}")
        out[j] = a
    return out


def merged_body_weights(weights: np.ndarray, parents: np.ndarray | None = None) -> np.ndarray:
    """SkiRT's merge: (V, 55) LBS weights -> (V, 22) float64, each joint above 21 added to its body ancestor."""
    w = np.asarray(weights, dtype=np.float64)
    anc = body_joint_ancestors(parents)
    out = np.zeros((w.shape[0], BODY_JOINTS))
    np.add.at(out.T, anc, w.T)
    return out


def smplx_vertex_parts(weights: np.ndarray, rule: PartRule = "skirt", parents: np.ndarray | None = None) -> np.ndarray:
    """weights: (V, 55) SMPL-X LBS weights -> (V,) uint8 Part code of each vertex.

    rule 'skirt' (the official one: SkiRT's hand/feet rule that FreeCloth's unclothed region follows): merge the
    weights of joints 22-54 into their ancestor among joints 0-21 (``merged_body_weights``; `parents` default
    ``SMPLX_PARENTS``), then the argmax; hands/feet are the dominant joints [7, 8, 10, 11, 20, 21].
    rule 'dominant' (ours before): the argmax over all 55 joints, finger joints then mapped to the hands, jaw/eyes
    to the head. Both map the winning joint through the table above ``SMPLX_JOINT_PARTS`` (head 12, 15; upper legs
    1/2; lower legs 4/5; arms 16/18, 17/19; feet 7/10, 8/11; hands 20/21; torso otherwise). They differ where the
    small finger (or jaw) weights together outweigh a forearm (or neck/spine) joint, or split a wrist's lead.
    """
    w = np.asarray(weights)
    if w.ndim != 2 or w.shape[1] != SMPLX_JOINTS:
        raise ValueError(f"smplx_vertex_parts: weights must be (V, {SMPLX_JOINTS}), got {w.shape}")
    if rule == "skirt":
        return SMPLX_JOINT_PARTS[np.argmax(merged_body_weights(w, parents), axis=1)]
    if rule == "dominant":
        return SMPLX_JOINT_PARTS[np.argmax(w, axis=1)]
    raise ValueError(f"smplx_vertex_parts: rule must be one of {PART_RULES}, got {rule!r}")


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
    with Npz(path) as z:
        v = z.get("v_template")
        check_array(v, path, "v_template", (None, 3), "f", "(V, 3) e.g. (10475, 3)")
        n_v = int(v.shape[0])
        f = z.get("f")
        check_array(f, path, "f", (None, 3), "i", "(F, 3) e.g. (20908, 3)")
        w = z.get("weights")
        check_array(w, path, "weights", (n_v, SMPLX_JOINTS), "f", f"({n_v}, {SMPLX_JOINTS}) (V, 55)")
        parents = None
        if z.has("kintree_table"):
            k = z.get("kintree_table")
            check_array(k, path, "kintree_table", (2, SMPLX_JOINTS), "i")
            parents = k[0].astype(np.int64)
            parents[(parents < 0) | (parents >= SMPLX_JOINTS)] = -1  # the root is stored as uint32 max
        corner_uvs = None
        if z.has("vt") and z.has("ft"):
            vt, ft = z.get("vt"), z.get("ft")
            check_array(vt, path, "vt", (None, 2), "f")
            check_array(ft, path, "ft", (len(f), 3), "i", f"({len(f)}, 3) (F, 3)")
            if ft.min() < 0 or ft.max() >= len(vt):
                raise FreeclothError(f"{path}: ft: index outside the {len(vt)} rows of vt")
            corner_uvs = vt.astype(np.float32)[ft.astype(np.int64)]
    check_finite(v, path, "v_template")
    check_finite(w, path, "weights")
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
    check_finite(v, path, "vertices")
    return v.astype(np.float32)
