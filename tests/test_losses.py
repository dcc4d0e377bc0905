"""model.train.losses on inputs with known values."""

from __future__ import annotations

import math

import pytest
import torch

from model.net import ops
from model.train.losses import (
    LossWeights,
    chamfer_loss,
    code_loss,
    collision_loss,
    normal_l1,
    reconstruction_losses,
    residual_loss,
)


def _plane(spacing: float = 0.02, n: int = 12, z: float = 0.0) -> torch.Tensor:
    """(1, n², 3) regular grid on the plane at height z."""
    ax = torch.arange(n, dtype=torch.float32) * spacing
    u, v = torch.meshgrid(ax, ax, indexing="ij")
    return torch.stack([u, v, torch.full_like(u, z)], dim=-1).reshape(1, -1, 3)


def _up(points: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(points) + torch.tensor([0.0, 0.0, 1.0])


def test_chamfer_two_planes_one_centimetre_apart() -> None:
    gt = _plane()
    pred = _plane(z=0.01)
    # both directions: every point's nearest neighbour is straight across, 1 cm away
    loss = chamfer_loss(pred, gt, _up(gt))
    assert math.isclose(float(loss), 2 * 0.01**2, rel_tol=1e-4)
    rec = reconstruction_losses(pred, _up(pred), gt, _up(gt))
    assert torch.allclose(rec.m2s, torch.tensor([1e-4]), rtol=1e-4)
    assert torch.allclose(rec.s2m, torch.tensor([1e-4]), rtol=1e-4)
    assert math.isclose(float(rec.chamfer), float(loss), rel_tol=1e-6)
    assert float(rec.normal_loss) == 0.0


def test_model_to_scan_is_point_to_plane() -> None:
    gt = _plane()
    # a tangential slide of 3 mm costs nothing model-to-scan but counts scan-to-model (squared)
    pred = gt + torch.tensor([0.003, 0.0, 0.0])
    rec = reconstruction_losses(pred, _up(pred), gt, _up(gt))
    assert float(rec.m2s) < 1e-12
    assert math.isclose(float(rec.s2m), 0.003**2, rel_tol=1e-3)
    # a tilted GT normal projects the 1 cm gap: (0.01 · cos 60°)²
    pred_up = _plane(z=0.01)
    tilted = torch.zeros_like(gt) + torch.tensor([math.sin(math.pi / 3), 0.0, math.cos(math.pi / 3)])
    rec2 = reconstruction_losses(pred_up, _up(pred_up), gt, tilted)
    assert math.isclose(float(rec2.m2s), (0.01 * 0.5) ** 2, rel_tol=1e-3)


def test_chamfer_batches_and_gradients() -> None:
    gt = torch.cat([_plane(), _plane(z=0.5)])
    pred = torch.cat([_plane(z=0.01), _plane(z=0.52)]).requires_grad_(True)
    rec = reconstruction_losses(pred, _up(pred), gt, _up(gt))
    assert torch.allclose(rec.m2s, torch.tensor([1e-4, 4e-4]), rtol=1e-3)
    assert math.isclose(rec.chamfer.item(), (2e-4 + 8e-4) / 2, rel_tol=1e-3)
    rec.chamfer.backward()
    # d/dz of the batch-mean Chamfer for batch 0: (2·0.01 (m2s) + 2·0.01 (s2m)) / N / B
    n = pred.shape[1]
    assert pred.grad is not None
    assert torch.allclose(pred.grad[0, :, 2], torch.full((n,), 4 * 0.01 / n / 2), rtol=1e-3)
    assert torch.allclose(pred.grad[..., :2], torch.zeros(2, n, 2), atol=1e-9)


def test_normal_loss_uses_the_nearest_gt_normal() -> None:
    gt = _plane()
    pred = _plane(z=0.01)
    flipped = -_up(pred)
    rec = reconstruction_losses(pred, flipped, gt, _up(gt))
    assert math.isclose(float(rec.normal_loss), 2.0 / 3.0, rel_tol=1e-6)  # |−1 − 1| on one of three components
    # matched per point: GT normals that differ per point are looked up through the nearest index
    gt_n = torch.nn.functional.normalize(torch.randn(gt.shape), dim=-1)
    perm = torch.randperm(pred.shape[1])
    pred_perm = pred[:, perm]
    loss = normal_l1(gt_n[:, perm], gt_n, ops.nearest_neighbor(pred_perm, gt)[1])
    assert float(loss) < 1e-7
    # bidirectional: GT→pred also counts; with a single predicted point all GT points map onto it
    one = pred[:, :1]
    rec_b = reconstruction_losses(one, _up(one), gt, gt_n, bidirectional_normal=True)
    expect = 0.5 * ((_up(one) - gt_n[:, :1]).abs().mean() + (gt_n - _up(gt)).abs().mean())
    assert math.isclose(float(rec_b.normal_loss), float(expect), rel_tol=1e-5)


def test_point_to_point_chamfer_and_summed_normal_l1_are_the_paper_forms() -> None:
    gt = _plane()
    pred = gt + torch.tensor([0.003, 0.0, 0.004])  # 5 mm off the nearest GT point, 4 mm off its plane
    plane = reconstruction_losses(pred, _up(pred), gt, _up(gt))
    point = reconstruction_losses(pred, _up(pred), gt, _up(gt), m2s="point")
    assert math.isclose(float(plane.m2s), 0.004**2, rel_tol=1e-3)
    assert math.isclose(float(point.m2s), 0.005**2, rel_tol=1e-3)
    assert torch.equal(point.s2m, plane.s2m)
    # the paper's ‖·‖₁ is the sum over the components: 3× the official mean for any error
    g = torch.Generator().manual_seed(1)
    n_pred = torch.nn.functional.normalize(torch.randn(pred.shape, generator=g), dim=-1)
    mean = reconstruction_losses(pred, n_pred, gt, _up(gt))
    summed = reconstruction_losses(pred, n_pred, gt, _up(gt), normal_reduction="sum")
    ref = (n_pred - _up(gt)).abs().sum(-1).mean()  # every prediction's nearest GT normal is +z
    assert math.isclose(float(summed.normal_loss), float(ref), rel_tol=1e-6)
    assert math.isclose(float(summed.normal_loss), 3 * float(mean.normal_loss), rel_tol=1e-6)
    with pytest.raises(ValueError, match="m2s"):
        reconstruction_losses(pred, n_pred, gt, _up(gt), m2s="plain")  # type: ignore[arg-type]


def test_residual_and_code_losses() -> None:
    residual = torch.zeros(2, 10, 3)
    residual[0, 0] = torch.tensor([0.01, 0.02, 0.02])  # ‖r‖² = 9e-4
    assert math.isclose(float(residual_loss(residual)), 9e-4 / (2 * 10 * 3), rel_tol=1e-6)
    assert math.isclose(float(residual_loss(residual, "paper")), 9e-4 / (2 * 10), rel_tol=1e-6)
    local = torch.full((1, 100, 64), 0.1)
    glob = torch.full((1, 64), 0.2)
    assert math.isclose(float(code_loss(local, glob)), 0.01 + 0.04, rel_tol=1e-5)
    # paper: squared norms (64 components) instead of mean squares
    assert math.isclose(float(code_loss(local, glob, "paper")), 64 * 0.01 + 64 * 0.04, rel_tol=1e-5)
    with pytest.raises(ValueError, match="residual form"):
        residual_loss(residual, "ours")  # type: ignore[arg-type]


def _sphere_sdf(points: torch.Tensor, radius: float = 0.1) -> torch.Tensor:
    return points.norm(dim=-1) - radius


_PTS = torch.tensor(
    [
        [[0.0, 0.0, 0.0], [0.102, 0.0, 0.0], [0.2, 0.0, 0.0]],  # sdf −0.1, +0.002, +0.1
        [[0.0, 0.097, 0.0], [0.0, 0.0, 0.5], [0.0, 0.09, 0.0]],  # sdf −0.003, +0.4, −0.01
    ]
)


def test_official_collision_counts_only_points_deeper_than_the_threshold() -> None:
    # official: Σ −sdf over sdf < −0.005, / B: the −0.003 point (inside, but shallow) and the outside ones are free
    expected = (0.1 + 0.01) / 2
    for sdf in (_sphere_sdf, _sphere_sdf(_PTS), _sphere_sdf(_PTS)[..., None]):
        assert math.isclose(float(collision_loss(_PTS, sdf)), expected, rel_tol=1e-5)
    assert math.isclose(float(collision_loss(_PTS, _sphere_sdf, threshold=0.0)), (0.1 + 0.003 + 0.01) / 2, rel_tol=1e-5)
    # gradient: only the deep points, pushed outwards (−∇sdf); the shallow inside point gets none
    p = _PTS.clone().requires_grad_(True)
    collision_loss(p, _sphere_sdf).backward()
    assert p.grad is not None
    assert float(p.grad[1, 2, 1]) < 0 and float(p.grad[0, 0].abs().sum()) == 0.0  # sdf = −r at the centre: ∇ is 0/0
    assert float(p.grad[1, 0].abs().sum()) == 0.0 and float(p.grad[0, 1].abs().sum()) == 0.0
    with pytest.raises(ValueError, match="sdf"):
        collision_loss(_PTS, _sphere_sdf(_PTS)[:, :2])


def test_paper_collision_is_a_mean_margin_outside_the_body() -> None:
    # paper: mean over all B · N_g points of max(ε − sdf, 0), ε = 5 mm
    eps = 0.005
    per_point = [0.105, 0.003, 0.0, 0.008, 0.0, 0.015]
    expected = sum(per_point) / 6
    assert math.isclose(float(collision_loss(_PTS, _sphere_sdf, form="paper")), expected, rel_tol=1e-5)
    assert math.isclose(float(collision_loss(_PTS, _sphere_sdf, threshold=eps, form="paper")), expected, rel_tol=1e-5)
    # a point 2 mm outside is still pushed out (inside the margin); one 1 dm outside is not
    p = _PTS.clone().requires_grad_(True)
    collision_loss(p, _sphere_sdf, form="paper").backward()
    assert p.grad is not None and float(p.grad[0, 1, 0]) < 0 and float(p.grad[0, 2].abs().sum()) == 0.0


def test_loss_weights_schedule_and_total() -> None:
    w = LossWeights()
    assert (w.chamfer, w.residual, w.code, w.collision) == (1e4, 1e4, 1.0, 0.025)
    assert w.normal_weight(0) == 1e-6 and w.normal_weight(399) == 1e-6
    assert w.normal_weight(400) == 1.0 and w.normal_weight(999) == 1.0
    terms = {"chamfer": torch.tensor(2e-4), "normal": torch.tensor(0.5), "collision": torch.tensor(4.0)}
    assert math.isclose(float(w.total(terms, epoch=10)), 2.0 + 0.5e-6 + 0.1, rel_tol=1e-6)
    assert math.isclose(float(w.total(terms, epoch=500)), 2.0 + 0.5 + 0.1, rel_tol=1e-6)
    with pytest.raises(KeyError, match="repulsion"):
        w.total({"repulsion": torch.tensor(1.0)}, epoch=0)
