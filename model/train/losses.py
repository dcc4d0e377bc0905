"""FreeCloth training losses and their weights.

Reductions follow the official implementation, whose weights (REFERENCE §1) are calibrated to them:
- Chamfer: model-to-scan is point-to-plane — for each predicted point, the squared distance along the normal of its
  nearest GT point — averaged over predicted points; scan-to-model is the squared distance from each GT point to its
  nearest predicted point, averaged over GT points; summed, then averaged over the batch.
- Normal: L1 between each predicted normal and the normal of its nearest GT point, averaged over points *and* the 3
  components (the paper's per-point L1 norm / 3); optionally bidirectional (official config), averaging both ways.
- Residual: mean of the squared residual components (paper's mean squared norm / 3).
- Code: mean square of the local codes + mean square of the global code.
- Collision: Σ relu(eps − sdf) over generated points, divided by the batch size (sdf < 0 inside the body).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from model.net import ops

SDFFunction = Callable[[Tensor], Tensor]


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


def point_to_plane_sqdist(pred_xyz: Tensor, gt_xyz: Tensor, gt_normals: Tensor, idx: Tensor) -> Tensor:
    """Squared distance of each predicted point to the tangent plane of its matched GT point.

    pred_xyz: (B, N, 3); gt_xyz, gt_normals: (B, M, 3) (unit normals); idx: (B, N) index into GT. Returns (B, N).
    """
    diff = ops.gather_points(gt_xyz, idx) - pred_xyz
    return (diff * ops.gather_points(gt_normals, idx)).sum(-1).square()


def normal_l1(pred_normals: Tensor, target_normals: Tensor, idx: Tensor) -> Tensor:
    """Mean L1 (over points and components) between predicted normals and the matched target normals.

    pred_normals: (B, N, 3); target_normals: (B, M, 3); idx: (B, N) into target. Returns (B,).
    """
    return (pred_normals - ops.gather_points(target_normals, idx)).abs().mean(dim=(-1, -2))


def reconstruction_losses(
    pred_xyz: Tensor,
    pred_normals: Tensor,
    gt_xyz: Tensor,
    gt_normals: Tensor,
    bidirectional_normal: bool = False,
    match: ops.ChamferMatch | None = None,
) -> ReconstructionLosses:
    """Chamfer (point-to-plane m2s + squared s2m) and normal L1 with one nearest-neighbour search.

    pred_xyz, pred_normals: (B, N, 3); gt_xyz, gt_normals: (B, M, 3). With `bidirectional_normal` the normal term is
    the mean of pred→GT and GT→pred L1 (the official config). `match` reuses a `ops.chamfer_match(pred, gt)` result.
    Returns per-batch terms (B,) in a `ReconstructionLosses` (`.chamfer`, `.normal_loss` give the scalars).
    """
    if match is None:
        match = ops.chamfer_match(pred_xyz, gt_xyz)
    m2s = point_to_plane_sqdist(pred_xyz, gt_xyz, gt_normals, match.idx_ab).mean(-1)
    s2m = match.sqdist_ba.mean(-1)
    normal = normal_l1(pred_normals, gt_normals, match.idx_ab)
    if bidirectional_normal:
        normal = 0.5 * (normal + normal_l1(gt_normals, pred_normals, match.idx_ba))
    return ReconstructionLosses(m2s=m2s, s2m=s2m, normal=normal, match=match)


def chamfer_loss(pred_xyz: Tensor, gt_xyz: Tensor, gt_normals: Tensor) -> Tensor:
    """Scalar Chamfer loss: batch mean of point-to-plane m2s + squared s2m. pred (B, N, 3); gt, normals (B, M, 3)."""
    match = ops.chamfer_match(pred_xyz, gt_xyz)
    m2s = point_to_plane_sqdist(pred_xyz, gt_xyz, gt_normals, match.idx_ab).mean(-1)
    return (m2s + match.sqdist_ba.mean(-1)).mean()


def residual_loss(residual: Tensor) -> Tensor:
    """Scalar: mean of squared residual components. residual: (B, N, 3) (zeroed where not predicted)."""
    return residual.square().mean()


def code_loss(local_codes: Tensor, global_code: Tensor) -> Tensor:
    """Scalar: mean(local_codes²) + mean(global_code²). local_codes: (…, V, C); global_code: (…, C)."""
    return local_codes.square().mean() + global_code.square().mean()


def collision_loss(points: Tensor, sdf: Tensor | SDFFunction, eps: float = 0.005) -> Tensor:
    """Scalar: Σ_points relu(eps − sdf(points)) / B.

    points: (B, N, 3) generated points; sdf: their signed distances to the posed body (B, N) (negative inside), or a
    callable mapping (B, N, 3) → (B, N) (or (B, N, 1)). `eps` is the clearance in metres below which points are
    penalised linearly.
    """
    values = sdf(points) if callable(sdf) else sdf
    if values.dim() == 3 and values.shape[-1] == 1:
        values = values[..., 0]
    if values.shape != points.shape[:-1]:
        raise ValueError(f"sdf: expected {tuple(points.shape[:-1])}, got {tuple(values.shape)}")
    return torch.relu(eps - values).sum() / points.shape[0]
