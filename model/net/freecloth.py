"""The hybrid FreeCloth model: unclothed + LBS-deformed + free-form generated points, merged (paper Sec. 3).

Per frame the model sees only the posed body — its vertices `verts_xyz` (B, V, 3) and per-vertex LBS transforms
`verts_transform` (B, V, 3, 4) (posed = T @ [canonical, 1]) — and the per-subject constants of the ``shards``
artifact (`SubjectConstants`: canonical body, UV body points, cut map, the generator's condition sample sets).
Everything per body point is computed on the model's device from those:

* posed body points p_i = Σ_k b_ik v_{s_ik} (barycentric blend of the posed vertices: exactly on the posed mesh);
* per-point transforms T_i = [R_i | t_i] with R_i = Σ_k b_ik R_{s_ik} (the barycentric blend of the vertex LBS
  transforms) and t_i = p_i − R_i p_c, i.e. the blended translation corrected by its second-order term so that
  T_i p_c = p_i (the same correction as `pipeline.body.points.point_transforms(..., canonical_vertices)`); hence
  x_d = T_i (p_c + r_c) = p_i + R_i r_c, as POP/FreeCloth apply residuals.

Branches, in output order (`branch` codes):

0. **unclothed** (cut map 0): the posed body points themselves. Normals (`ModelConfig.unclothed_normals`): "body"
   — R_i n_c normalised (the paper's "replicate"); "predicted" — the decoder also runs on these points (official:
   its residual is zeroed, its normal R_i n̂_c used).
1. **deformed** (cut map 1; also 2 with ``deform_only``): local pose codes from the PointNet++ local encoder on the
   canonical vertices (posed xyz as features; grouping computed once per subject), garment codes (per-vertex 64-d
   local + a 64-d global, auto-decoded, N(0, 0.01)), both barycentrically interpolated to the points; the POP
   decoder predicts r_c (scaled by `ModelConfig.residual_scale`) and n_c; x = T_i (p_c + r_c), n = normalise(R_i n_c).
2. **generated** (cut map 2, absent with ``deform_only``): the part-aware folding generator, straight in posed space.
   Its condition is points on the 4 leg parts with features [canonical xyz, posed xyz, posed normal] from the posed
   *mesh* (barycentric positions; face or interpolated vertex normals, `ModelConfig.condition_normals`) — never from
   the LBS transforms, so the generated points do not depend on `verts_transform`. Which points, and the flip
   augmentation (`ModelConfig.flip`): `model.net.condition`.

The canonical body-point normals n_c (decoder input, unclothed normals) are the shards' ``bp_normal``
(`body_normals="artifact"`) or each point's canonical triangle normal (`"face"`, official; the same formula as
`pipeline.body.points.point_normals(kind="face")`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model.net import ops
from model.net.condition import FLIP_SWAP, condition_rows, flip_condition, gather_condition, select_topology
from model.net.config import ModelConfig
from model.net.counts import module_counts
from model.net.decoder import PoseDecoder
from model.net.encoders import PartPoseEncoder, PointNet2LocalEncoder
from model.net.generator import FoldingGenerator, body_anchors
from model.net.subject import BRANCH_NAMES, DEFORMED, GENERATED, UNCLOTHED, SubjectConstants
from model.net.surface import bary_interpolate, blend_transforms, mesh_vertex_normals, rotate_normals
from pipeline.body.geometry import face_normals
from pipeline.errors import ArtifactError

__all__ = [
    "BRANCH_NAMES",
    "DEFORMED",
    "FLIP_SWAP",
    "GENERATED",
    "UNCLOTHED",
    "FreeCloth",
    "FreeClothOutput",
    "SubjectConstants",
    "flip_condition",
]


@dataclass
class FreeClothOutput:
    """Output of `FreeCloth.forward` / `predict`.

    points, normals: (B, M, 3) float32 in posed space (unit normals), M = N_u + N_d + N_g in branch order
      (after `predict(n_points=n)`: M = n, FPS-selected).
    branch: (M,) int64 branch code of each point (0 unclothed, 1 deformed, 2 generated); (B, n) after FPS.
    residuals: (B, N, 3) float32 scaled canonical residuals r_c per body point (0 where not predicted: unclothed and,
      with the generator, generated-region points).
    generated: (B, N_g, 3) the generator's points (a view of the tail of `points`; N_g = 0 with deform_only).
    displacement: (B, N_u + N_d, 3) posed-space displacement R_i r_c of the unclothed + deformed output points (0 on
      unclothed ones), what the official residual loss averages.
    """

    points: Tensor
    normals: Tensor
    branch: Tensor
    residuals: Tensor
    generated: Tensor
    displacement: Tensor

    def branch_points(self, code: int) -> Tensor:
        """Points of one branch: (B, M_code, 3) (forward outputs only: needs a shared (M,) branch)."""
        if self.branch.dim() != 1:
            raise ValueError("branch_points needs the unsampled output (branch of shape (M,))")
        return self.points[:, self.branch == code]


def _fp32(device: torch.device) -> Any:
    """A context with autocast disabled (geometry stays float32 under AMP)."""
    return torch.autocast(device_type=device.type, enabled=False)


# ---------------------------------------------------------------------------------------------------------- model


class FreeCloth(nn.Module):
    """The hybrid FreeCloth model for one subject.

    FreeCloth(config, subject, deform_only=False): `subject` is a `SubjectConstants` (or the ``subject.npz``
    arrays); `deform_only` drops the generator and deforms the generated region too (the paper's Ours*). A cut map
    without generated points builds no generator either (`generator is None`, `n_generated == 0`).

    forward(verts_xyz (B, V, 3), verts_transform (B, V, 3, 4), flip (B,) bool | None, cond_set (B,) int64 | None) →
    `FreeClothOutput` with points/normals (B, N_u + N_d + N_g, 3); `cond_set` picks each item's condition sample set
    (None: set 0). predict(..., n_points) runs in eval mode without gradients, set 0, and FPS-reduces.
    All geometry is float32 (autocast is disabled around it); the networks may run under autocast.
    """

    def __init__(
        self, config: ModelConfig, subject: SubjectConstants | Mapping[str, Any], deform_only: bool = False
    ) -> None:
        super().__init__()
        consts = subject if isinstance(subject, SubjectConstants) else SubjectConstants.from_arrays(subject)
        self.config = config.validate()
        self.deform_only = deform_only
        self.n_vertices, self.n_body_points = consts.n_vertices, consts.n_points
        cut = consts.cutmap.clone()
        if deform_only:
            cut[cut == GENERATED] = DEFORMED
        idx_u = torch.nonzero(cut == UNCLOTHED).flatten()
        idx_d = torch.nonzero(cut == DEFORMED).flatten()
        idx_g = torch.nonzero(cut == GENERATED).flatten()
        corners = consts.faces[consts.bp_face]  # (N, 3)
        bp_normal = consts.bp_normal
        if config.body_normals == "face":  # official: each point's canonical triangle normal
            fn = face_normals(consts.canonical_vertices.numpy(), consts.faces.numpy())
            bp_normal = torch.from_numpy(np.ascontiguousarray(fn, np.float32))[consts.bp_face]

        def buf(name: str, value: Tensor) -> None:
            self.register_buffer(name, value.contiguous(), persistent=False)

        # body branches (unclothed + deformed), in output order
        idx_b = torch.cat([idx_u, idx_d])
        buf("faces", consts.faces)
        buf("canonical_vertices", consts.canonical_vertices)
        buf("idx_unclothed", idx_u)
        buf("idx_deformed", idx_d)
        buf("idx_generated_region", idx_g)
        buf("body_corners", corners[idx_b])
        buf("body_bary", consts.bp_bary[idx_b])
        buf("body_canonical", consts.bp_canonical[idx_b])
        buf("body_normal", bp_normal[idx_b])
        self.n_unclothed, self.n_deformed = int(idx_u.numel()), int(idx_d.numel())
        # the decoder's points: from the first unclothed one when it predicts their normals (official), else deformed
        self.decode_from = 0 if config.unclothed_normals == "predicted" else self.n_unclothed

        if consts.n_vertices < config.local_encoder.sa[0].npoint:
            raise ArtifactError(
                f"canonical_vertices: {consts.n_vertices} vertices, model config '{config.name}' groups "
                f"{config.local_encoder.sa[0].npoint} centres"
            )
        self.local_encoder = PointNet2LocalEncoder(config.local_encoder)
        self.local_encoder.build_topology(consts.canonical_vertices)
        self.decoder = PoseDecoder(config.decoder)
        self.local_codes = nn.Parameter(torch.randn(consts.n_vertices, config.code_dim) * config.code_init_std)
        self.global_code = nn.Parameter(torch.randn(config.code_dim) * config.code_init_std)

        self.part_encoder: PartPoseEncoder | None = None
        self.generator: FoldingGenerator | None = None
        self.n_condition_sets = 0
        # a cut map without a generated region (a tight outfit) needs no generator
        if not deform_only and idx_g.numel() > 0:
            self._build_generator(config, consts, buf, bp_normal[idx_g])
        n_gen = config.generator.n_points if self.generator is not None else 0
        self.n_generated = n_gen
        branch = torch.cat(
            [
                torch.full((self.n_unclothed,), UNCLOTHED),
                torch.full((self.n_deformed,), DEFORMED),
                torch.full((n_gen,), GENERATED),
            ]
        ).long()
        buf("branch", branch)
        buf("flip_swap", torch.tensor(FLIP_SWAP, dtype=torch.long))

    def _build_generator(self, config: ModelConfig, consts: SubjectConstants, buf: Any, loose_normal: Tensor) -> None:
        """The part encoder (grouping of every condition sample set stored) and the folding generator (anchored on the
        generated region's canonical body points and their normals `loose_normal` (N_gr, 3) with anchor "body")."""
        face, bary = consts.condition_sets(config.condition_sampling)  # (K, P, L), (K, P, L, 3)
        k, p, n_leg = face.shape
        if config.part_encoder.n_parts != p:
            raise ArtifactError(f"condition sets: {p} parts, the part encoder expects {config.part_encoder.n_parts}")
        need = config.part_encoder.sa[0].npoint
        if n_leg < need:
            raise ArtifactError(
                f"condition sets ({config.condition_sampling}): {n_leg} points per part, model config "
                f"'{config.name}' needs at least {need} (raise stages.shards.leg_samples)"
            )
        leg_corners = consts.faces[face]  # (K, P, L, 3)
        canonical = bary_interpolate(
            consts.canonical_vertices[None], leg_corners.reshape(-1, 3), bary.reshape(-1, 3)
        ).reshape(k, p, n_leg, 3)
        buf("leg_corners", leg_corners)
        buf("leg_bary", bary)
        buf("leg_canonical", canonical)
        self.n_condition_sets = k
        self.part_encoder = PartPoseEncoder(config.part_encoder)
        self.part_encoder.build_topology(canonical.reshape(k * p, n_leg, 3))
        self.generator = FoldingGenerator(config.generator)
        if config.generator.anchor == "body":
            gen = config.generator
            ax, an = body_anchors(
                consts.bp_canonical[self.idx_generated_region],
                loose_normal,
                canonical[0],
                gen.n_primitives,
                gen.points_per_primitive,
            )
            self.generator.set_anchors(ax, an)

    # ------------------------------------------------------------------------------------------------ bookkeeping

    @property
    def n_output_points(self) -> int:
        """M = N_u + N_d + N_g."""
        return self.n_unclothed + self.n_deformed + self.n_generated

    def branch_counts(self) -> dict[str, int]:
        """Points per branch in the output."""
        return {"unclothed": self.n_unclothed, "deformed": self.n_deformed, "generated": self.n_generated}

    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by role: deformer (local encoder + decoder), generator (part encoder + generator; empty with
        deform_only), codes (local + global garment codes). Used for the per-group learning rates."""
        gen: list[nn.Parameter] = []
        if self.part_encoder is not None and self.generator is not None:
            gen = [*self.part_encoder.parameters(), *self.generator.parameters()]
        return {
            "deformer": [*self.local_encoder.parameters(), *self.decoder.parameters()],
            "generator": gen,
            "codes": [self.local_codes, self.global_code],
        }

    def parameter_counts(self) -> dict[str, int]:
        """Scalar parameters per module of this model, by `model.net.counts`' rule (its keys: the four modules,
        networks = the paper's 10.83 M at SMPL-X sizes, garment_codes, total = networks + garment_codes)."""
        n_codes = self.local_codes.numel() + self.global_code.numel()
        return module_counts(self.local_encoder, self.decoder, self.part_encoder, self.generator, n_codes)

    def interpolated_local_codes(self) -> Tensor:
        """The local garment codes z_i^g interpolated at the deformed points: (N_d, code_dim) (differentiable)."""
        nu = self.n_unclothed
        return bary_interpolate(self.local_codes.unsqueeze(0), self.body_corners[nu:], self.body_bary[nu:])[0]

    # ---------------------------------------------------------------------------------------------------- pieces

    def _sets(self, b: int, cond_set: Tensor | None, device: torch.device) -> Tensor:
        if cond_set is None:
            return torch.zeros(b, dtype=torch.long, device=device)
        sets = cond_set.to(device=device, dtype=torch.long).reshape(-1)
        if sets.shape[0] != b or (b and (int(sets.min()) < 0 or int(sets.max()) >= self.n_condition_sets)):
            raise ValueError(f"cond_set: expected ({b},) indices in [0, {self.n_condition_sets}), got {cond_set}")
        return sets

    def condition(self, verts_xyz: Tensor, cond_set: Tensor | None = None) -> Tensor:
        """Generator condition from the posed mesh only: verts_xyz (B, V, 3), cond_set (B,) sample set per item (None:
        set 0) → (B, P, L, 9) = [canonical xyz, posed xyz, posed normal] (no LBS transform involved)."""
        if self.part_encoder is None:
            raise RuntimeError("deform-only model has no generator condition")
        with _fp32(verts_xyz.device):
            verts = verts_xyz.float()
            sets = self._sets(verts.shape[0], cond_set, verts.device)
            vn = mesh_vertex_normals(verts, self.faces) if self.config.condition_normals == "vertex" else None
            return gather_condition(verts, self.leg_corners, self.leg_bary, self.leg_canonical, sets, vn)

    def _styles(self, cond: Tensor, flip: Tensor | None, sets: Tensor) -> Tensor:
        """Part styles (B, P, style_dim) of a condition of sample sets `sets` (B,), flipping rows where `flip`
        (the stored grouping of each set and part reused, `model.net.condition`)."""
        enc = self.part_encoder
        assert enc is not None
        b, p, n_leg, c = cond.shape
        mode = self.config.flip
        if flip is not None and bool(flip.any()):
            cond = flip_condition(cond, flip, mode)
        else:
            flip = None
        rows, mirrored = condition_rows(sets, flip, mode, p, self.flip_swap)
        topo = select_topology(enc.topology.get(), rows, mirrored)
        feats = enc.part_net(cond.reshape(b * p, n_leg, c)[..., 3:9], topo)  # (B·P, npoint, part_dim)
        parts = feats.amax(dim=1).reshape(b, p, -1)
        glob = enc.encode_global(cond)
        return torch.cat([parts, glob.unsqueeze(1).expand(-1, p, -1)], dim=-1)

    def generate(
        self, cond: Tensor, flip: Tensor | None = None, cond_set: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Free-form points from a condition: cond (B, P, L, 9) of the sample sets `cond_set` (B,) (None: set 0),
        flip (B,) bool | None → (xyz (B, N_g, 3), normal (B, N_g, 3)) in posed space; flipped rows are generated for
        the flipped condition and negated back in x."""
        if self.generator is None:
            raise RuntimeError("deform-only model has no generator")
        sets = self._sets(cond.shape[0], cond_set, cond.device)
        xyz, normal = self.generator(self._styles(cond, flip, sets))
        with _fp32(cond.device):
            xyz, normal = xyz.float(), normal.float()
            if flip is not None and bool(flip.any()):
                sign = torch.ones(3, device=xyz.device)
                sign[0] = -1.0
                f = flip.to(xyz.device).view(-1, 1, 1)
                xyz = torch.where(f, xyz * sign, xyz)
                normal = torch.where(f, normal * sign, normal)
        return xyz, normal

    # ---------------------------------------------------------------------------------------------------- forward

    def forward(
        self,
        verts_xyz: Tensor,
        verts_transform: Tensor,
        flip: Tensor | None = None,
        cond_set: Tensor | None = None,
    ) -> FreeClothOutput:
        ops._check_points("verts_xyz", verts_xyz)
        b, v, _ = verts_xyz.shape
        transform_ok = verts_transform.shape[:2] == (b, v) and tuple(verts_transform.shape[-2:]) in ((3, 4), (4, 4))
        if v != self.n_vertices or not transform_ok:
            raise ValueError(
                f"expected verts_xyz ({b}, {self.n_vertices}, 3) and verts_transform ({b}, {self.n_vertices}, 3, 4), "
                f"got {tuple(verts_xyz.shape)} and {tuple(verts_transform.shape)}"
            )
        device = verts_xyz.device
        with _fp32(device):
            verts = verts_xyz.float()
            posed, rot = blend_transforms(verts, verts_transform.float(), self.body_corners, self.body_bary)
        nu, s = self.n_unclothed, self.decode_from
        # pose codes per vertex → decoded points s: (the deformed ones, plus the unclothed when they are predicted)
        pose_codes = self.local_encoder(verts)  # (B, V, pose_dim)
        corners_s, bary_s = self.body_corners[s:], self.body_bary[s:]
        z_pose = bary_interpolate(pose_codes, corners_s, bary_s)
        z_garment = bary_interpolate(self.local_codes.unsqueeze(0), corners_s, bary_s)
        canon_s, normal_s = self.body_canonical[s:], self.body_normal[s:]
        res_raw, nrm_raw = self.decoder(
            z_pose, canon_s.unsqueeze(0), normal_s.unsqueeze(0), z_garment, self.global_code.unsqueeze(0)
        )
        with _fp32(device):
            r_c = self.config.residual_scale * res_raw[:, nu - s :].float()  # (B, N_d, 3) canonical, metres
            rot_u, rot_d = rot[:, :nu], rot[:, nu:]
            x_u = posed[:, :nu]
            n_u = rotate_normals(rot_u, nrm_raw[:, :nu].float() if s == 0 else self.body_normal[:nu])
            # T_i (p_c + r_c) = p_i + R_i r_c: the corrected translation t_i is never needed
            disp_d = torch.einsum("bqij,bqj->bqi", rot_d, r_c)
            x_d = posed[:, nu:] + disp_d
            n_d = rotate_normals(rot_d, nrm_raw[:, nu - s :].float())
            residuals = torch.zeros(b, self.n_body_points, 3, device=device, dtype=r_c.dtype)
            residuals = residuals.index_copy(1, self.idx_deformed, r_c)
            displacement = torch.cat([x_u.new_zeros(b, nu, 3), disp_d], dim=1)
        pts, nrms = [x_u, x_d], [n_u, n_d]
        if self.generator is not None:
            sets = self._sets(b, cond_set, device)
            x_g, n_g = self.generate(self.condition(verts, sets), flip, sets)
            pts.append(x_g)
            nrms.append(n_g)
        else:
            x_g = x_u.new_zeros(b, 0, 3)
        points, normals = torch.cat(pts, dim=1), torch.cat(nrms, dim=1)
        return FreeClothOutput(
            points=points,
            normals=normals,
            branch=self.branch,
            residuals=residuals,
            generated=points[:, points.shape[1] - x_g.shape[1] :],
            displacement=displacement,
        )

    @torch.no_grad()
    def predict(self, verts_xyz: Tensor, verts_transform: Tensor, n_points: int | None = None) -> FreeClothOutput:
        """Evaluation: eval mode, no gradients, no flip, condition set 0; with `n_points` the merged cloud is
        farthest-point sampled to that many points per frame (start index 0; the paper's N = 47,911).
        points/normals (B, n, 3), branch (B, n)."""
        was_training = self.training
        self.eval()
        try:
            out = self.forward(verts_xyz, verts_transform)
        finally:
            self.train(was_training)
        if n_points is None:
            return out
        m = out.points.shape[1]
        if not 1 <= n_points <= m:
            raise ValueError(f"n_points must be in [1, {m}], got {n_points}")
        idx = ops.farthest_point_sample(out.points, n_points)
        return FreeClothOutput(
            points=ops.gather_points(out.points, idx),
            normals=ops.gather_points(out.normals, idx),
            branch=out.branch[idx],
            residuals=out.residuals,
            generated=out.generated,
            displacement=out.displacement,
        )
