"""Posing a fixed SMPL-X body (a trained subject's canonical body) by SMPL-X joint rotations, for animation from
AMASS-style motion (`pipeline.sources.motion.read_amass_motion`).

Linear blend skinning as SMPL-X defines it, without the shape and pose blend shapes (the subject's shape is its
canonical body; FreeCloth's inputs are the posed vertices and their LBS transforms): rest joints J = J_regressor ·
canonical (SMPL-X axes), global joint transforms G_0 = [R_0 | J_0], G_j = G_parent(j) · [R_j | J_j − J_parent(j)],
bone transforms B_j = G_j · [I | −J_j] with the root translation added, T_i = Σ_j w_ij B_j, posed_i = T_i [c_i, 1].

Axes. The canonical body of a freecloth SMPL-X subject is stored in freecloth's axes (Z up, facing -Y: c_f = A c_s,
``SMPLX_TO_FREECLOTH``). AMASS's world frame is Z up with the body facing -Y (its root orientations carry the +90°
about X that stands a Y-up SMPL-X body up), i.e. freecloth's frame: with ``world_up="z"`` the posed vertices are used
as they come and T_i is returned relative to the freecloth canonical body (R_i A^T). ``world_up="y"`` is for motion in
the SMPL-X model's own Y-up frame (as ReSynth frames are): the posed body is mapped by A, like the ReSynth loader.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.body.model import PosedBody
from pipeline.body.smplx import SMPLX_JOINTS, SMPLX_PARENTS, SMPLX_TO_FREECLOTH, smplx_model_file
from pipeline.errors import FreeclothError
from pipeline.userfiles import Npz, check_array, check_finite

__all__ = ["SMPLX_POSE_DIM", "SmplxPoser", "load_smplx_poser", "smplx_bone_transforms"]

SMPLX_POSE_DIM = 3 * SMPLX_JOINTS + 3  # 55 axis-angles (SMPL-X joint order) + root translation


def _rodrigues(rotvec: np.ndarray) -> np.ndarray:
    from pipeline.body.anny import rotvec_to_matrix

    return rotvec_to_matrix(rotvec)


def smplx_bone_transforms(
    rotvecs: np.ndarray, trans: np.ndarray, joints: np.ndarray, parents: np.ndarray
) -> np.ndarray:
    """Bone transforms rest → posed: rotvecs (B, J, 3) parent-relative axis-angles, trans (B, 3) root translation,
    joints (J, 3) rest joint positions, parents (J,) (parents precede children) → (B, J, 4, 4) float64."""
    r = _rodrigues(np.asarray(rotvecs, np.float64))  # (B, J, 3, 3)
    b, j = r.shape[:2]
    jt = np.asarray(joints, np.float64)
    local = np.zeros((b, j, 4, 4))
    local[..., :3, :3] = r
    local[..., 3, 3] = 1.0
    rel = jt - np.where(parents[:, None] >= 0, jt[np.maximum(parents, 0)], 0.0)
    local[..., :3, 3] = rel
    glob = np.empty_like(local)
    for k in range(j):
        glob[:, k] = local[:, k] if parents[k] < 0 else glob[:, parents[k]] @ local[:, k]
    bones = glob.copy()
    bones[..., :3, 3] -= np.einsum("bjik,jk->bji", glob[..., :3, :3], jt)
    bones[..., :3, 3] += np.asarray(trans, np.float64)[:, None]
    return bones


@dataclass(frozen=True)
class SmplxPoser:
    """A fixed SMPL-X body posed by `pose` / `pose_batch` (pose vector: 55 × 3 axis-angles in SMPL-X joint order,
    then the root translation, `SMPLX_POSE_DIM` = 168).

    canonical_vertices (V, 3) float32 in freecloth axes (the subject's); joints (55, 3) rest joints in SMPL-X axes;
    weights (V, 55) float32 LBS weights; parents (55,) int64; world_up: "z" (AMASS) or "y" (see the module)."""

    canonical_vertices: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    world_up: Literal["z", "y"] = "z"
    name: str = "smplx"
    pose_dim: int = SMPLX_POSE_DIM

    def pose_batch(self, poses: np.ndarray) -> PosedBody:
        """poses (B, 168) → PosedBody: vertices (B, V, 3), transforms (B, V, 4, 4) (posed = T @ [canonical, 1],
        canonical in freecloth axes), bone_transforms (B, 55, 4, 4), float32."""
        p = np.asarray(poses, np.float64)
        if p.ndim != 2 or p.shape[1] != SMPLX_POSE_DIM:
            raise FreeclothError(f"smplx: pose vectors must be (B, {SMPLX_POSE_DIM}), got {p.shape}")
        a = SMPLX_TO_FREECLOTH
        bones = smplx_bone_transforms(p[:, :-3].reshape(-1, SMPLX_JOINTS, 3), p[:, -3:], self.joints, self.parents)
        if self.world_up == "y":  # motion in the model's Y-up frame: map the posed body to freecloth axes
            bones[..., :3, :] = np.einsum("ik,bjkl->bjil", a, bones[..., :3, :])
        t = np.einsum("vj,bjkl->bvkl", self.weights.astype(np.float64), bones)  # from SMPL-X-axes canonical
        t[..., :3, :3] = t[..., :3, :3] @ a.T  # from the freecloth-axes canonical (c_s = A^T c_f)
        t[..., 3, :3], t[..., 3, 3] = 0.0, 1.0
        c = self.canonical_vertices.astype(np.float64)
        verts = np.einsum("bvij,vj->bvi", t[..., :3, :3], c) + t[..., :3, 3]
        return PosedBody(verts.astype(np.float32), t.astype(np.float32), bones.astype(np.float32))

    def pose(self, pose: np.ndarray) -> PosedBody:
        """pose (168,) → PosedBody of one frame (vertices (V, 3), transforms (V, 4, 4))."""
        out = self.pose_batch(np.asarray(pose)[None])
        assert out.bone_transforms is not None
        return PosedBody(out.vertices[0], out.transforms[0], out.bone_transforms[0])


def load_smplx_poser(
    model_path: Path | str, canonical_vertices: np.ndarray, world_up: Literal["z", "y"] = "z"
) -> SmplxPoser:
    """A `SmplxPoser` for a subject's canonical body (V, 3) (freecloth axes) from the user's SMPL-X npz: needs
    ``J_regressor`` (55, V), ``weights`` (V, 55) and, when present, ``kintree_table`` (else the standard tree).
    Errors name the file and the key."""
    path = smplx_model_file(model_path)
    canon = np.asarray(canonical_vertices, np.float64)
    n_v = len(canon)
    with Npz(path) as z:
        jr = z.get("J_regressor")
        check_array(jr, path, "J_regressor", (SMPLX_JOINTS, n_v), "n", f"({SMPLX_JOINTS}, {n_v}) (55, V)")
        w = z.get("weights")
        check_array(w, path, "weights", (n_v, SMPLX_JOINTS), "f", f"({n_v}, {SMPLX_JOINTS}) (V, 55)")
        parents = SMPLX_PARENTS.copy()
        if z.has("kintree_table"):
            k = z.get("kintree_table")
            check_array(k, path, "kintree_table", (2, SMPLX_JOINTS), "i")
            parents = k[0].astype(np.int64)
            parents[(parents < 0) | (parents >= SMPLX_JOINTS)] = -1
    check_finite(jr, path, "J_regressor")
    check_finite(w, path, "weights")
    if any(not (-1 <= parents[j] < j) for j in range(SMPLX_JOINTS)) or parents[0] != -1:
        raise FreeclothError(f"{path}: kintree_table: parents must precede their joints (root first)")
    joints = np.asarray(jr, np.float64) @ (canon @ SMPLX_TO_FREECLOTH)  # regress on the SMPL-X-axes body
    return SmplxPoser(canon.astype(np.float32), joints, np.asarray(w, np.float32), parents, world_up)
