"""The hybrid FreeCloth model: unclothed + LBS-deformed + free-form generated points, merged (paper Sec. 3).

Per frame the model sees only the posed body — its vertices `verts_xyz` (B, V, 3) and per-vertex LBS transforms
`verts_transform` (B, V, 3, 4) (posed = T @ [canonical, 1]) — and the per-subject constants of the ``shards``
artifact (`SubjectConstants`: canonical body, UV body points, cut map, leg condition ids). Everything per body point
is computed on the model's device from those:

* posed body points p_i = Σ_k b_ik v_{s_ik} (barycentric blend of the posed vertices: exactly on the posed mesh);
* per-point transforms T_i = [R_i | t_i] with R_i = Σ_k b_ik R_{s_ik} (the barycentric blend of the vertex LBS
  transforms) and t_i = p_i − R_i p_c, i.e. the blended translation corrected by its second-order term so that
  T_i p_c = p_i (the same correction as `pipeline.body.points.point_transforms(..., canonical_vertices)`); hence
  x_d = T_i (p_c + r_c) = p_i + R_i r_c, as POP/FreeCloth apply residuals.

Branches, in output order (`branch` codes):

0. **unclothed** (cut map 0): the posed body points themselves, normals R_i n_c normalised; no residual.
1. **deformed** (cut map 1; also 2 with ``deform_only``): local pose codes from the PointNet++ local encoder on the
   canonical vertices (posed xyz as features; grouping computed once per subject), garment codes (per-vertex 64-d
   local + a 64-d global, auto-decoded, N(0, 0.01)), both barycentrically interpolated to the points; the POP
   decoder predicts r_c (scaled by `ModelConfig.residual_scale`) and n_c; x = T_i (p_c + r_c), n = normalise(R_i n_c).
2. **generated** (cut map 2, absent with ``deform_only``): the part-aware folding generator, straight in posed space.
   Its condition is the 4 leg parts' points bp[leg_ids] with features [canonical xyz, posed xyz, posed normal], where
   the posed positions and normals come from the posed *mesh* (barycentric positions, interpolated area-weighted
   vertex normals) — never from the LBS transforms, so the generated points do not depend on `verts_transform`.

Flip augmentation (`flip`, per batch element): the condition is mirrored (x ↦ −x of canonical xyz, posed xyz and
posed normal) *and its left/right parts are swapped* (slot "upper leg L" receives the mirrored right upper leg, which
now lies at +x like a left leg), the generator runs on this mirrored-world body, and x is negated back on its output
points and normals. Without the swap the part encoder would see a "left" leg at −x, a body no unflipped frame ever
shows; with it, a flipped frame is a plausible frame of the mirrored person and the generator's part → primitive
assignment keeps its meaning. The grouping of the part encoder needs no recomputation: FPS, ball query and three-NN
depend on pairwise distances only, which a reflection preserves, so the mirrored right leg (point order kept) reuses
the right leg's stored grouping (relative xyz negated in x when the encoder uses it).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.net import ops
from model.net.config import ModelConfig, count_parameters
from model.net.decoder import PoseDecoder
from model.net.encoders import PartPoseEncoder, PointNet2LocalEncoder, PointNet2Topology
from model.net.generator import FoldingGenerator
from pipeline.body.parts import LEG_PARTS, Part
from pipeline.errors import ArtifactError

UNCLOTHED, DEFORMED, GENERATED = 0, 1, 2
BRANCH_NAMES = {UNCLOTHED: "unclothed", DEFORMED: "deformed", GENERATED: "generated"}

SUBJECT_KEYS: dict[str, tuple[type, int]] = {
    # name: (numpy kind, ndim)
    "canonical_vertices": (np.floating, 2),  # (V, 3)
    "faces": (np.integer, 2),  # (F, 3)
    "bp_face": (np.integer, 1),  # (N,)
    "bp_bary": (np.floating, 2),  # (N, 3)
    "bp_canonical": (np.floating, 2),  # (N, 3)
    "bp_normal": (np.floating, 2),  # (N, 3)
    "cutmap": (np.integer, 1),  # (N,)
    "leg_ids": (np.integer, 2),  # (4, L)
}


def _mirror_part(part: Part) -> Part:
    name = part.name
    if name.endswith("_L"):
        return Part[name[:-2] + "_R"]
    if name.endswith("_R"):
        return Part[name[:-2] + "_L"]
    return part


# Slot permutation of the flip: flipped slot p holds the mirror of part FLIP_SWAP[p] (LEG_PARTS order).
FLIP_SWAP: tuple[int, ...] = tuple(LEG_PARTS.index(_mirror_part(p)) for p in LEG_PARTS)


@dataclass(frozen=True)
class SubjectConstants:
    """The per-subject arrays of a ``shards`` artifact's ``subject.npz`` the model needs, as tensors.

    canonical_vertices (V, 3) float32; faces (F, 3) int64; bp_face (N,) int64; bp_bary (N, 3) float32;
    bp_canonical (N, 3) float32; bp_normal (N, 3) float32 (canonical unit normals); cutmap (N,) int64 (0 unclothed,
    1 deformed, 2 generated); leg_ids (4, L) int64 indices into the body points (LEG_PARTS order).
    """

    canonical_vertices: Tensor
    faces: Tensor
    bp_face: Tensor
    bp_bary: Tensor
    bp_canonical: Tensor
    bp_normal: Tensor
    cutmap: Tensor
    leg_ids: Tensor

    @property
    def n_vertices(self) -> int:
        return int(self.canonical_vertices.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.bp_face.shape[0])

    def counts(self) -> dict[str, int]:
        """Body points per cut-map label: {"unclothed": …, "deformed": …, "generated": …}."""
        return {name: int((self.cutmap == code).sum()) for code, name in BRANCH_NAMES.items()}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], source: str = "subject arrays") -> SubjectConstants:
        """From numpy arrays / tensors keyed like ``subject.npz``; missing or malformed keys raise `ArtifactError`
        naming `source` and the key."""
        out: dict[str, Tensor] = {}
        for key, (kind, ndim) in SUBJECT_KEYS.items():
            if key not in arrays:
                raise ArtifactError(f"{source}: missing array '{key}'")
            a = arrays[key]
            a = a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a)
            if a.ndim != ndim or not np.issubdtype(a.dtype, kind):
                raise ArtifactError(f"{source}: {key}: expected {ndim}-d {kind.__name__}, got {a.dtype} {a.shape}")
            t = torch.from_numpy(np.ascontiguousarray(a))
            out[key] = t.long() if np.issubdtype(a.dtype, np.integer) else t.float()
        consts = cls(**out)
        consts.check(source)
        return consts

    @classmethod
    def load(cls, shards_dir: Path | str) -> SubjectConstants:
        """Read ``<shards_dir>/subject.npz``."""
        from model.train.data import load_subject_constants

        path = Path(shards_dir) / "subject.npz"
        return cls.from_arrays(load_subject_constants(shards_dir), source=str(path))

    def check(self, source: str = "subject arrays") -> None:
        """Consistency of shapes and index ranges; `ArtifactError` naming `source` and the field."""
        v, n, f = self.n_vertices, self.n_points, int(self.faces.shape[0])
        problems = []
        for key in ("canonical_vertices", "bp_bary", "bp_canonical", "bp_normal"):
            if getattr(self, key).shape[-1] != 3:
                problems.append(f"{key}: last dimension must be 3")
        for key in ("bp_bary", "bp_canonical", "bp_normal", "cutmap"):
            if getattr(self, key).shape[0] != n:
                problems.append(f"{key}: {getattr(self, key).shape[0]} rows, bp_face has {n}")
        if self.faces.shape[-1] != 3 or int(self.faces.min()) < 0 or int(self.faces.max()) >= v:
            problems.append(f"faces: must be (F, 3) indices into {v} vertices")
        if n and (int(self.bp_face.min()) < 0 or int(self.bp_face.max()) >= f):
            problems.append(f"bp_face: indices must be in [0, {f})")
        if n and (int(self.cutmap.min()) < 0 or int(self.cutmap.max()) > 2):
            problems.append("cutmap: labels must be 0, 1 or 2")
        if self.leg_ids.shape[0] != len(LEG_PARTS) or (
            self.leg_ids.numel() and (int(self.leg_ids.min()) < 0 or int(self.leg_ids.max()) >= n)
        ):
            problems.append(f"leg_ids: must be ({len(LEG_PARTS)}, L) indices into {n} body points")
        if problems:
            raise ArtifactError(f"{source}: " + "; ".join(problems))


@dataclass
class FreeClothOutput:
    """Output of `FreeCloth.forward` / `predict`.

    points, normals: (B, M, 3) float32 in posed space (unit normals), M = N_u + N_d + N_g in branch order
      (after `predict(n_points=n)`: M = n, FPS-selected).
    branch: (M,) int64 branch code of each point (0 unclothed, 1 deformed, 2 generated); (B, n) after FPS.
    residuals: (B, N, 3) float32 scaled canonical residuals r_c per body point (0 where not predicted: unclothed and,
      with the generator, generated-region points).
    generated: (B, N_g, 3) the generator's points (a view of the tail of `points`; N_g = 0 with deform_only).
    """

    points: Tensor
    normals: Tensor
    branch: Tensor
    residuals: Tensor
    generated: Tensor

    def branch_points(self, code: int) -> Tensor:
        """Points of one branch: (B, M_code, 3) (forward outputs only: needs a shared (M,) branch)."""
        if self.branch.dim() != 1:
            raise ValueError("branch_points needs the unsampled output (branch of shape (M,))")
        return self.points[:, self.branch == code]


# ------------------------------------------------------------------------------------------------ geometry helpers


def bary_interpolate(values: Tensor, corners: Tensor, bary: Tensor) -> Tensor:
    """Barycentric blend of per-vertex values: values (B, V, C), corners (Q, 3) int64 vertex ids, bary (Q, 3)
    → (B, Q, C) = Σ_k bary[:, k] · values[:, corners[:, k]]. Differentiable w.r.t. values."""
    out = values.index_select(1, corners[:, 0]) * bary[:, 0:1].to(values.dtype)
    for k in (1, 2):
        out = out + values.index_select(1, corners[:, k]) * bary[:, k : k + 1].to(values.dtype)
    return out


def point_transforms(
    verts_xyz: Tensor, verts_transform: Tensor, corners: Tensor, bary: Tensor, canonical: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-point LBS transforms of surface points, corrected so that they map the canonical points onto the mesh.

    verts_xyz (B, V, 3); verts_transform (B, V, 3, 4) (or (B, V, 4, 4)); corners (Q, 3) int64; bary (Q, 3);
    canonical (Q, 3) the canonical points p_c = Σ b_k v^c_k. Returns (posed (B, Q, 3) = Σ b_k v_k,
    rotation R (B, Q, 3, 3) = Σ b_k R_k, translation t (B, Q, 3) = posed − R p_c), so that R p_c + t = posed.
    """
    b, v = verts_transform.shape[:2]
    posed = bary_interpolate(verts_xyz, corners, bary)
    rot = bary_interpolate(verts_transform[..., :3, :3].reshape(b, v, 9), corners, bary).reshape(b, -1, 3, 3)
    trans = posed - torch.einsum("bqij,qj->bqi", rot, canonical.to(rot.dtype))
    return posed, rot, trans


def apply_transform(rot: Tensor, trans: Tensor, points: Tensor) -> Tensor:
    """x = R p + t: rot (B, Q, 3, 3), trans (B, Q, 3), points (Q, 3) or (B, Q, 3) → (B, Q, 3)."""
    if points.dim() == 2:
        return torch.einsum("bqij,qj->bqi", rot, points) + trans
    return torch.einsum("bqij,bqj->bqi", rot, points) + trans


def rotate_normals(rot: Tensor, normals: Tensor) -> Tensor:
    """normalise(R n): rot (B, Q, 3, 3), normals (Q, 3) or (B, Q, 3) → (B, Q, 3) unit vectors."""
    eq = "bqij,qj->bqi" if normals.dim() == 2 else "bqij,bqj->bqi"
    return F.normalize(torch.einsum(eq, rot, normals), dim=-1)


def mesh_vertex_normals(verts_xyz: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals of a batch of meshes: verts_xyz (B, V, 3), faces (F, 3) int64 → (B, V, 3)
    (as `pipeline.body.geometry.vertex_normals`, in torch)."""
    tri = verts_xyz[:, faces]  # (B, F, 3, 3)
    n = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    acc = torch.zeros_like(verts_xyz)
    for k in range(3):
        acc = acc.index_add(1, faces[:, k], n)
    return F.normalize(acc, dim=-1)


def flip_condition(cond: Tensor, flip: Tensor | None = None) -> Tensor:
    """Mirror the generator condition in x and swap its left/right parts (see the module docstring).

    cond: (B, P, L, 9) = [canonical xyz, posed xyz, posed normal] in LEG_PARTS order; flip: (B,) bool, None = all.
    Returns (B, P, L, 9); rows with flip False are unchanged. An involution: flip_condition(flip_condition(c)) == c.
    """
    if cond.dim() != 4 or cond.shape[1] != len(FLIP_SWAP) or cond.shape[-1] != 9:
        raise ValueError(f"cond: expected (B, {len(FLIP_SWAP)}, L, 9), got {tuple(cond.shape)}")
    sign = torch.ones(9, dtype=cond.dtype, device=cond.device)
    sign[[0, 3, 6]] = -1.0
    mirrored = cond[:, list(FLIP_SWAP)] * sign
    if flip is None:
        return mirrored
    return torch.where(flip.to(cond.device).view(-1, 1, 1, 1), mirrored, cond)


def _fp32(device: torch.device) -> Any:
    """A context with autocast disabled (geometry stays float32 under AMP)."""
    return torch.autocast(device_type=device.type, enabled=False)


# ---------------------------------------------------------------------------------------------------------- model


class FreeCloth(nn.Module):
    """The hybrid FreeCloth model for one subject.

    FreeCloth(config, subject, deform_only=False): `subject` is a `SubjectConstants` (or the ``subject.npz``
    arrays); `deform_only` drops the generator and deforms the generated region too (the paper's Ours*). A cut map
    without generated points builds no generator either (`generator is None`, `n_generated == 0`).

    forward(verts_xyz (B, V, 3), verts_transform (B, V, 3, 4), flip (B,) bool | None) → `FreeClothOutput` with
    points/normals (B, N_u + N_d + N_g, 3). predict(..., n_points) runs in eval mode without gradients and FPS-reduces.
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
        buf("body_normal", consts.bp_normal[idx_b])
        self.n_unclothed, self.n_deformed = int(idx_u.numel()), int(idx_d.numel())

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
        n_gen = 0
        # a cut map without a generated region (a tight outfit) needs no generator
        if not deform_only and idx_g.numel() > 0:
            leg = consts.leg_ids  # (P, L)
            if config.part_encoder.n_parts != leg.shape[0]:
                raise ArtifactError(
                    f"leg_ids: {leg.shape[0]} parts, the part encoder expects {config.part_encoder.n_parts}"
                )
            need = config.part_encoder.sa[0].npoint
            if leg.shape[1] < need:
                raise ArtifactError(
                    f"leg_ids: {leg.shape[1]} condition points per part, model config '{config.name}' needs at "
                    f"least {need} (raise stages.shards.leg_samples)"
                )
            buf("leg_corners", corners[leg])  # (P, L, 3)
            buf("leg_bary", consts.bp_bary[leg])
            buf("leg_canonical", consts.bp_canonical[leg])  # (P, L, 3)
            self.part_encoder = PartPoseEncoder(config.part_encoder)
            self.part_encoder.build_topology(consts.bp_canonical[leg])
            self.generator = FoldingGenerator(config.generator)
            n_gen = config.generator.n_points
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
        """Scalar parameters per module: local_encoder, decoder, part_encoder, generator, garment_codes, and total
        (all of them, codes included) / networks (the four modules, the paper's 10.83 M at SMPL-X sizes)."""
        counts = {
            "local_encoder": count_parameters(self.local_encoder),
            "decoder": count_parameters(self.decoder),
            "part_encoder": count_parameters(self.part_encoder) if self.part_encoder is not None else 0,
            "generator": count_parameters(self.generator) if self.generator is not None else 0,
            "garment_codes": self.local_codes.numel() + self.global_code.numel(),
        }
        counts["networks"] = sum(counts[k] for k in ("local_encoder", "decoder", "part_encoder", "generator"))
        counts["total"] = counts["networks"] + counts["garment_codes"]
        return counts

    # ---------------------------------------------------------------------------------------------------- pieces

    def condition(self, verts_xyz: Tensor) -> Tensor:
        """Generator condition from the posed mesh only: verts_xyz (B, V, 3) → (B, P, L, 9) = [canonical xyz, posed
        xyz, posed normal] at the leg body points (no LBS transform involved)."""
        if self.part_encoder is None:
            raise RuntimeError("deform-only model has no generator condition")
        with _fp32(verts_xyz.device):
            verts = verts_xyz.float()
            b = verts.shape[0]
            p, n_leg = self.leg_canonical.shape[:2]
            corners = self.leg_corners.reshape(-1, 3)
            bary = self.leg_bary.reshape(-1, 3)
            posed = bary_interpolate(verts, corners, bary).reshape(b, p, n_leg, 3)
            vn = mesh_vertex_normals(verts, self.faces)
            normal = F.normalize(bary_interpolate(vn, corners, bary), dim=-1).reshape(b, p, n_leg, 3)
            canonical = self.leg_canonical.unsqueeze(0).expand(b, -1, -1, -1)
            return torch.cat([canonical, posed, normal], dim=-1)

    def _styles(self, cond: Tensor, flip: Tensor | None) -> Tensor:
        """Part styles (B, P, style_dim) of a condition, flipping rows where `flip` (stored grouping reused)."""
        enc = self.part_encoder
        assert enc is not None
        if flip is None or not bool(flip.any()):
            return enc(cond)
        b, p, n_leg, c = cond.shape
        cond = flip_condition(cond, flip)
        base = enc.topology.get()  # T = P
        part = torch.arange(p, device=cond.device).expand(b, p)
        flip_rows = flip.to(cond.device).view(b, 1).expand(b, p)
        rows = torch.where(flip_rows, self.flip_swap.expand(b, p), part).reshape(-1)  # (B·P,)
        sign = torch.ones(3, dtype=cond.dtype, device=cond.device)
        sign[0] = -1.0
        rel = []
        for r in base.rel_xyz:
            picked = r[rows]
            f = flip_rows.reshape(-1, *([1] * (picked.dim() - 1)))
            rel.append(torch.where(f, picked * sign, picked))

        def pick(ts: list[Tensor]) -> list[Tensor]:
            return [t[rows] if t.numel() else t for t in ts]  # interpolation entries are empty (no FP layers)

        topo = PointNet2Topology(
            centre_idx=pick(base.centre_idx),
            cumulative_idx=pick(base.cumulative_idx),
            group_idx=pick(base.group_idx),
            rel_xyz=rel,
            interp_idx=pick(base.interp_idx),
            interp_weight=pick(base.interp_weight),
        )
        feats = enc.part_net(cond.reshape(b * p, n_leg, c)[..., 3:9], topo)  # (B·P, npoint, part_dim)
        parts = feats.amax(dim=1).reshape(b, p, -1)
        glob = enc.encode_global(cond)
        return torch.cat([parts, glob.unsqueeze(1).expand(-1, p, -1)], dim=-1)

    def generate(self, cond: Tensor, flip: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Free-form points from a condition: cond (B, P, L, 9), flip (B,) bool | None → (xyz (B, N_g, 3), normal
        (B, N_g, 3)) in posed space; flipped rows are generated for the mirrored body and mirrored back."""
        if self.generator is None:
            raise RuntimeError("deform-only model has no generator")
        xyz, normal = self.generator(self._styles(cond, flip))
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

    def forward(self, verts_xyz: Tensor, verts_transform: Tensor, flip: Tensor | None = None) -> FreeClothOutput:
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
            posed, rot, trans = point_transforms(
                verts, verts_transform.float(), self.body_corners, self.body_bary, self.body_canonical
            )
        nu = self.n_unclothed
        # pose codes per vertex → deformed points (networks: may run under autocast)
        pose_codes = self.local_encoder(verts)  # (B, V, pose_dim)
        corners_d, bary_d = self.body_corners[nu:], self.body_bary[nu:]
        z_pose = bary_interpolate(pose_codes, corners_d, bary_d)
        z_garment = bary_interpolate(self.local_codes.unsqueeze(0), corners_d, bary_d)
        canon_d, normal_d = self.body_canonical[nu:], self.body_normal[nu:]
        res_raw, nrm_raw = self.decoder(
            z_pose, canon_d.unsqueeze(0), normal_d.unsqueeze(0), z_garment, self.global_code.unsqueeze(0)
        )
        with _fp32(device):
            r_c = self.config.residual_scale * res_raw.float()  # (B, N_d, 3) canonical, metres
            rot_u, rot_d = rot[:, :nu], rot[:, nu:]
            x_u = posed[:, :nu]
            n_u = rotate_normals(rot_u, self.body_normal[:nu])
            x_d = apply_transform(rot_d, trans[:, nu:], canon_d.unsqueeze(0) + r_c)
            n_d = rotate_normals(rot_d, nrm_raw.float())
            residuals = torch.zeros(b, self.n_body_points, 3, device=device, dtype=r_c.dtype)
            residuals = residuals.index_copy(1, self.idx_deformed, r_c)
        pts, nrms = [x_u, x_d], [n_u, n_d]
        if self.generator is not None:
            x_g, n_g = self.generate(self.condition(verts), flip)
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
        )

    @torch.no_grad()
    def predict(self, verts_xyz: Tensor, verts_transform: Tensor, n_points: int | None = None) -> FreeClothOutput:
        """Evaluation: eval mode, no gradients, no flip; with `n_points` the merged cloud is farthest-point sampled to
        that many points per frame (start index 0; the paper's N = 47,911). points/normals (B, n, 3), branch (B, n)."""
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
        )
