"""FreeCloth training losses and their weights, in the two forms the presets pin (`model.train.config.LossConfig`).

Official = the released code (lib/freecloth_model.py, lib/model/losses.py), paper = the paper's equations:
- Chamfer: scan-to-model is the squared distance from each GT point to its nearest predicted point, averaged over GT
  points; model-to-scan is, per predicted point, the squared distance along the normal of its nearest GT point
  ("plane", official, after POP) or the squared distance to it ("point", the paper's Eq. L_cd), averaged over
  predicted points; summed, then averaged over the batch.
- Normal: L1 between each predicted normal and the normal of its nearest GT point, averaged over the points and the
  3 components ("mean", official) or the per-point L1 norm averaged over points ("sum", the paper's ‖·‖₁);
  bidirectional (official config) averages it with the GT → prediction term.
- Residual: official — mean over the unclothed + deformed points and the 3 components of the posed displacement
  R_i r_c (zero on unclothed points; the generated region is not in the mean); paper — mean over the deformed points
  of ‖r_c‖² (canonical).
- Code: official — mean(local codes²) + mean(global code²) (over components); paper — mean over the deformed points
  of ‖z_i^g‖² (the barycentrically interpolated local code) + ‖h^g‖².
- Collision (generated points, sdf < 0 inside the body): official — Σ over the points deeper than `threshold` inside
  of −sdf, divided by the batch size; paper — mean over B · N_g of max(ε − sdf, 0) with ε = `threshold` (the paper
  does not state ε; the official threshold is used).

`compute_losses` gathers the unweighted terms of one training step from a model output; `LossWeights.total` weighs
them (`WEIGHTED_TERMS`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import Tensor

from model.net import ops

if TYPE_CHECKING:  # model.train.config imports LossWeights from here
    from model.net.freecloth import FreeCloth, FreeClothOutput
    from model.train.config import LossConfig

SDFFunction = Callable[[Tensor], Tensor]
Form = Literal["official", "paper"]


@dataclass(frozen=True)
class LossWeights:
    """Loss weights of the official config; the normal loss is nearly off (`normal_warmup`) before
    `normal_start_epoch`."""

    chamfer: float = 1e4
    normal: float = 1.0
    normal_warmup: float = 1e-6
    normal_start_epoch: int = 400
    residual: float = 1e4
    code: float = 1.0
    collision: float = 0.025

    def normal_weight(self, epoch: int) -> float:
        """Weight of the normal loss at (0-based) `epoch`."""
        return self.normal_warmup if epoch < self.normal_start_epoch else self.normal

    def weights(self, epoch: int) -> dict[str, float]:
        """All weights at `epoch`, keyed like the loss terms: chamfer, normal, residual, code, collision."""
        return {
            "chamfer": self.chamfer,
            "normal": self.normal_weight(epoch),
            "residual": self.residual,
            "code": self.code,
            "collision": self.collision,
        }

    def total(self, terms: Mapping[str, Tensor], epoch: int) -> Tensor:
        """Weighted sum of the given terms (a subset of the keys of `weights`); an unknown key raises KeyError."""
        w = self.weights(epoch)
        unknown = sorted(set(terms) - set(w))
        if unknown:
            raise KeyError(f"no weight for loss term(s) {unknown}")
        if not terms:
            raise ValueError("no loss terms given")
        return torch.stack([w[k] * v for k, v in terms.items()]).sum()


@dataclass
class ReconstructionLosses:
    """Per-batch-element terms (B,) and their batch means (scalars)."""

    m2s: Tensor
    s2m: Tensor
    normal: Tensor
    match: ops.ChamferMatch

    @property
    def chamfer(self) -> Tensor:
        """Scalar: mean over the batch of m2s + s2m."""
        return (self.m2s + self.s2m).mean()

    @property
    def normal_loss(self) -> Tensor:
        """Scalar: mean over the batch of the normal term."""
        return self.normal.mean()


def point_sqdist(pred_xyz: Tensor, gt_xyz: Tensor, idx: Tensor) -> Tensor:
    """Squared distance of each predicted point to its matched GT point: pred (B, N, 3), gt (B, M, 3), idx (B, N)
    → (B, N)."""
    return (ops.gather_points(gt_xyz, idx) - pred_xyz).square().sum(-1)


def point_to_plane_sqdist(pred_xyz: Tensor, gt_xyz: Tensor, gt_normals: Tensor, idx: Tensor) -> Tensor:
    """Squared distance of each predicted point to the tangent plane of its matched GT point.

    pred_xyz: (B, N, 3); gt_xyz, gt_normals: (B, M, 3) (unit normals); idx: (B, N) index into GT. Returns (B, N).
    """
    diff = ops.gather_points(gt_xyz, idx) - pred_xyz
    return (diff * ops.gather_points(gt_normals, idx)).sum(-1).square()


def normal_l1(
    pred_normals: Tensor, target_normals: Tensor, idx: Tensor, reduction: Literal["mean", "sum"] = "mean"
) -> Tensor:
    """L1 between predicted normals and the matched target normals, averaged over points: per point the mean of the
    3 components ("mean", official) or their sum ("sum", the paper's ‖·‖₁, 3× larger).

    pred_normals: (B, N, 3); target_normals: (B, M, 3); idx: (B, N) into target. Returns (B,).
    """
    l1 = (pred_normals - ops.gather_points(target_normals, idx)).abs()
    if reduction == "mean":
        return l1.mean(dim=(-1, -2))
    if reduction == "sum":
        return l1.sum(-1).mean(-1)
    raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")


def reconstruction_losses(
    pred_xyz: Tensor,
    pred_normals: Tensor,
    gt_xyz: Tensor,
    gt_normals: Tensor,
    bidirectional_normal: bool = False,
    match: ops.ChamferMatch | None = None,
    m2s: Literal["plane", "point"] = "plane",
    normal_reduction: Literal["mean", "sum"] = "mean",
) -> ReconstructionLosses:
    """Chamfer (m2s point-to-plane or point-to-point, + squared s2m) and normal L1 with one nearest-neighbour search.

    pred_xyz, pred_normals: (B, N, 3); gt_xyz, gt_normals: (B, M, 3). With `bidirectional_normal` the normal term is
    the mean of pred→GT and GT→pred L1 (the official config). `match` reuses a `ops.chamfer_match(pred, gt)` result.
    Returns per-batch terms (B,) in a `ReconstructionLosses` (`.chamfer`, `.normal_loss` give the scalars).
    """
    if match is None:
        match = ops.chamfer_match(pred_xyz, gt_xyz)
    if m2s == "plane":
        m2s_t = point_to_plane_sqdist(pred_xyz, gt_xyz, gt_normals, match.idx_ab).mean(-1)
    elif m2s == "point":
        m2s_t = match.sqdist_ab.mean(-1)
    else:
        raise ValueError(f"m2s must be 'plane' or 'point', got {m2s!r}")
    s2m = match.sqdist_ba.mean(-1)
    normal = normal_l1(pred_normals, gt_normals, match.idx_ab, normal_reduction)
    if bidirectional_normal:
        normal = 0.5 * (normal + normal_l1(gt_normals, pred_normals, match.idx_ba, normal_reduction))
    return ReconstructionLosses(m2s=m2s_t, s2m=s2m, normal=normal, match=match)


def chamfer_loss(pred_xyz: Tensor, gt_xyz: Tensor, gt_normals: Tensor) -> Tensor:
    """Scalar Chamfer loss: batch mean of point-to-plane m2s + squared s2m. pred (B, N, 3); gt, normals (B, M, 3)."""
    match = ops.chamfer_match(pred_xyz, gt_xyz)
    m2s = point_to_plane_sqdist(pred_xyz, gt_xyz, gt_normals, match.idx_ab).mean(-1)
    return (m2s + match.sqdist_ba.mean(-1)).mean()


def residual_loss(residual: Tensor, form: Form = "official") -> Tensor:
    """Scalar residual regulariser. official: mean of the squared components of `residual` (B, Q, 3) — the posed
    displacements of the unclothed + deformed points, zero on unclothed ones; paper: mean over points of the squared
    norm of `residual` (B, Q, 3) — the canonical residuals of the deformed points."""
    if form == "official":
        return residual.square().mean()
    if form == "paper":
        return residual.square().sum(-1).mean()
    raise ValueError(f"residual form must be 'official' or 'paper', got {form!r}")


def code_loss(local_codes: Tensor, global_code: Tensor, form: Form = "official") -> Tensor:
    """Scalar code regulariser. official: mean(local_codes²) + mean(global_code²), local_codes (…, V, C) the
    per-vertex codes; paper: mean over points of ‖local_codes‖² + ‖global_code‖², local_codes (…, Q, C) the codes
    interpolated at the deformed points. global_code: (…, C)."""
    if form == "official":
        return local_codes.square().mean() + global_code.square().mean()
    if form == "paper":
        return local_codes.square().sum(-1).mean() + global_code.square().sum(-1).mean()
    raise ValueError(f"code form must be 'official' or 'paper', got {form!r}")


def collision_loss(
    points: Tensor, sdf: Tensor | SDFFunction, threshold: float = 0.005, form: Form = "official"
) -> Tensor:
    """Scalar collision loss of generated points against the posed body.

    points: (B, N, 3); sdf: their signed distances (B, N) (negative inside), or a callable mapping (B, N, 3) →
    (B, N) (or (B, N, 1)). official: Σ −sdf over the points with sdf < −threshold (deeper than `threshold` inside),
    divided by B — zero for points less deep, a jump of `threshold` at that depth; paper: mean over the B · N points
    of max(threshold − sdf, 0), a margin of `threshold` outside the body.
    """
    values = sdf(points) if callable(sdf) else sdf
    if values.dim() == 3 and values.shape[-1] == 1:
        values = values[..., 0]
    if values.shape != points.shape[:-1]:
        raise ValueError(f"sdf: expected {tuple(points.shape[:-1])}, got {tuple(values.shape)}")
    if form == "official":
        return torch.where(values < -threshold, -values, torch.zeros_like(values)).sum() / points.shape[0]
    if form == "paper":
        return torch.relu(threshold - values).mean()
    raise ValueError(f"collision form must be 'official' or 'paper', got {form!r}")


def compute_losses(
    model: FreeCloth,
    out: FreeClothOutput,
    scan_xyz: torch.Tensor,
    scan_normal: torch.Tensor,
    cfg: LossConfig,
    body_sdf: Any | None = None,
) -> dict[str, torch.Tensor]:
    """Unweighted loss terms (scalars) in the forms of `cfg`: chamfer, normal, residual, code, collision (when the
    model generates and `body_sdf` — a callable (B, N_g, 3) → (B, N_g) signed distance, negative inside — is given),
    plus the detached diagnostics m2s and s2m. scan_xyz, scan_normal: (B, S, 3)."""
    with torch.autocast(device_type=out.points.device.type, enabled=False):
        rec = reconstruction_losses(
            out.points.float(),
            out.normals.float(),
            scan_xyz.float(),
            scan_normal.float(),
            cfg.bidirectional_normal,
            m2s=cfg.chamfer_m2s,
            normal_reduction=cfg.normal_reduction,
        )
        if cfg.residual_form == "official":
            residual = residual_loss(out.displacement.float(), "official")
        else:
            residual = residual_loss(out.residuals[:, model.idx_deformed].float(), "paper")
        local = model.local_codes if cfg.code_form == "official" else model.interpolated_local_codes()
        terms = {
            "chamfer": rec.chamfer,
            "normal": rec.normal_loss,
            "residual": residual,
            "code": code_loss(local, model.global_code, cfg.code_form),
        }
        if body_sdf is not None and out.generated.shape[1] > 0:
            terms["collision"] = collision_loss(
                out.generated.float(), body_sdf, threshold=cfg.collision_threshold, form=cfg.collision_form
            )
        terms["m2s"] = rec.m2s.mean().detach()
        terms["s2m"] = rec.s2m.mean().detach()
    return terms


WEIGHTED_TERMS = ("chamfer", "normal", "residual", "code", "collision")
