"""model.net.ops against brute-force numpy / scipy references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from model.net import ops


def _rand(b: int, n: int, c: int = 3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, c, generator=g)


def _fps_reference(points: np.ndarray, m: int, start: int) -> np.ndarray:
    p = points.astype(np.float64)
    out = [start]
    dist = np.full(len(p), np.inf)
    for _ in range(m - 1):
        dist = np.minimum(dist, ((p - p[out[-1]]) ** 2).sum(-1))
        out.append(int(np.argmax(dist)))
    return np.asarray(out)


def test_fps_matches_reference_and_is_deterministic() -> None:
    pts = _rand(3, 500)
    idx = ops.farthest_point_sample(pts, 64)
    assert idx.shape == (3, 64) and idx.dtype == torch.long
    for b in range(3):
        np.testing.assert_array_equal(idx[b].numpy(), _fps_reference(pts[b].numpy(), 64, 0))
        assert len(set(idx[b].tolist())) == 64
    assert torch.equal(idx, ops.farthest_point_sample(pts, 64))
    # a per-batch start index, and the batch elements are independent
    start = torch.tensor([5, 17, 499])
    idx2 = ops.farthest_point_sample(pts, 32, start=start)
    for b in range(3):
        np.testing.assert_array_equal(idx2[b].numpy(), _fps_reference(pts[b].numpy(), 32, int(start[b])))
    assert torch.equal(ops.farthest_point_sample(pts[1:2], 64), idx[1:2])
    # the torch loop (used off the CPU) does the same arithmetic as the CPU numpy loop
    assert torch.equal(ops._fps_torch(pts, 64, torch.zeros(3, dtype=torch.long)), idx)
    assert torch.equal(ops._fps_torch(pts, 32, start), idx2)


def test_fps_full_permutation_and_spread() -> None:
    pts = _rand(1, 200, seed=1)
    idx = ops.farthest_point_sample(pts, 200)
    assert sorted(idx[0].tolist()) == list(range(200))
    # the first samples are spread: FPS's 8 points are farther apart than 8 random ones
    sub = pts[0, ops.farthest_point_sample(pts, 8)[0]].numpy()
    d = np.linalg.norm(sub[:, None] - sub[None], axis=-1) + np.eye(8) * 9
    rand = pts[0, :8].numpy()
    dr = np.linalg.norm(rand[:, None] - rand[None], axis=-1) + np.eye(8) * 9
    assert d.min() > dr.min()
    with pytest.raises(ValueError):
        ops.farthest_point_sample(pts, 201)


def _ball_reference(centres: np.ndarray, points: np.ndarray, r: float, k: int) -> np.ndarray:
    out = np.zeros((len(centres), k), dtype=np.int64)
    for i, c in enumerate(centres.astype(np.float64)):
        hits = np.nonzero(((points.astype(np.float64) - c) ** 2).sum(-1) < r * r)[0][:k]
        if len(hits):
            out[i] = np.concatenate([hits, np.full(k - len(hits), hits[0])])
    return out


@pytest.mark.parametrize("max_elements", [ops.DEFAULT_MAX_ELEMENTS, 5000])
def test_ball_query_matches_reference(max_elements: int) -> None:
    pts = _rand(2, 400, seed=2)
    centres = ops.gather_points(pts, ops.farthest_point_sample(pts, 50))
    idx = ops.ball_query(centres, pts, 0.15, 16, max_elements=max_elements)
    assert idx.shape == (2, 50, 16)
    for b in range(2):
        ref = _ball_reference(centres[b].numpy(), pts[b].numpy(), 0.15, 16)
        np.testing.assert_array_equal(idx[b].numpy(), ref)
        # the same set as scipy's ball search (first 16 in index order)
        tree = cKDTree(pts[b].numpy())
        for i, hits in enumerate(tree.query_ball_point(centres[b].numpy(), 0.15 - 1e-9)):
            first = sorted(hits)[:16]
            assert set(idx[b, i].tolist()) == set(first)
    # every centre finds itself, neighbours lie within the radius
    grouped = ops.group_points(pts, idx)
    assert bool(((grouped - centres.unsqueeze(2)).norm(dim=-1) < 0.15).all())


def test_ball_query_padding_and_empty() -> None:
    pts = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.05, 0, 0], [5.0, 0, 0]]])
    centres = torch.tensor([[[0.0, 0, 0], [9.0, 9, 9]]])
    idx = ops.ball_query(centres, pts, 0.1, 5)
    assert idx[0, 0].tolist() == [0, 2, 0, 0, 0]
    assert idx[0, 1].tolist() == [0, 0, 0, 0, 0]  # nothing in range: index 0 (PointNet++ convention)
    assert ops.ball_query(centres, pts, 10.0, 6)[0, 0].tolist() == [0, 1, 2, 3, 0, 0]


def test_gather_and_group_broadcast_topology() -> None:
    feats = torch.arange(2 * 5 * 2, dtype=torch.float32).reshape(2, 5, 2)
    idx = torch.tensor([[[4, 0], [1, 1]]])  # (1, 2, 2) broadcast to the batch
    out = ops.group_points(feats, idx)
    assert out.shape == (2, 2, 2, 2)
    assert torch.equal(out[1, 0, 0], feats[1, 4]) and torch.equal(out[0, 1, 1], feats[0, 1])
    # a topology batch of 2 tiles over a data batch of 4: row b uses topology b % 2
    feats4 = feats.repeat(2, 1, 1)
    idx2 = torch.tensor([[0, 1], [3, 4]])
    g = ops.gather_points(feats4, idx2)
    assert torch.equal(g[2], feats4[2, [0, 1]]) and torch.equal(g[3], feats4[3, [3, 4]])
    with pytest.raises(ValueError):
        ops.gather_points(feats4, torch.zeros(3, 2, dtype=torch.long))
    # relative xyz = grouped minus centre
    xyz = _rand(1, 30, seed=3)
    centre = torch.tensor([[2, 7]])
    group = torch.tensor([[[2, 5, 9], [7, 7, 1]]])
    rel = ops.relative_xyz(xyz, centre, group)
    assert torch.allclose(rel[0, 1, 2], xyz[0, 1] - xyz[0, 7])


@pytest.mark.parametrize("backend", ["torch", "scipy", "auto"])
def test_knn_matches_brute_force(backend: str) -> None:
    q, r = _rand(2, 300, seed=4), _rand(2, 250, seed=5)
    d, i = ops.knn(q, r, 5, backend=backend, max_elements=10_000)
    assert d.shape == i.shape == (2, 300, 5)
    for b in range(2):
        full = ((q[b].double().numpy()[:, None] - r[b].double().numpy()[None]) ** 2).sum(-1)
        ref_i = np.argsort(full, axis=1)[:, :5]
        np.testing.assert_array_equal(i[b].numpy(), ref_i)
        np.testing.assert_allclose(d[b].numpy(), np.take_along_axis(full, ref_i, 1), rtol=1e-5, atol=1e-7)
    assert bool((d[..., 1:] >= d[..., :-1]).all())


def test_knn_high_dim_and_gradient() -> None:
    q = _rand(1, 40, 16, seed=6).requires_grad_(True)
    r = _rand(1, 60, 16, seed=7).requires_grad_(True)
    d, i = ops.knn(q, r, 1)  # C > 8: the torch backend
    full = torch.cdist(q.detach().double(), r.detach().double()).square()
    assert torch.equal(i[..., 0], full.argmin(-1))
    d.sum().backward()
    # d/dq Σ‖q − r_nn‖² = 2 (q − r_nn)
    assert q.grad is not None and r.grad is not None
    assert torch.allclose(q.grad, 2 * (q - r[0, i[0, :, 0]]).detach(), atol=1e-6)
    assert torch.isclose(r.grad.sum(), -q.grad.sum(), atol=1e-5)


def test_knn_is_exact_for_small_offsets_far_from_origin() -> None:
    # points 1 cm apart, 100 m from the origin: distances are recomputed exactly, not by |a|²+|b|²−2ab
    base = torch.tensor([100.0, 100.0, 100.0])
    grid = torch.stack(torch.meshgrid(torch.arange(10.0), torch.arange(10.0), indexing="ij"), -1).reshape(-1, 2)
    r = torch.cat([grid * 0.02, torch.zeros(100, 1)], -1)[None] + base
    q = r + torch.tensor([0.0, 0.0, 0.01])
    for backend in ("torch", "scipy"):
        d, i = ops.nearest_neighbor(q, r, backend=backend)  # type: ignore[arg-type]
        assert torch.equal(i[0], torch.arange(100))
        assert torch.allclose(d, torch.full_like(d, 1e-4), rtol=1e-2)


def test_three_nn_weights_and_interpolation() -> None:
    known, unknown = _rand(2, 50, seed=8), _rand(2, 80, seed=9)
    idx, w = ops.three_nn(unknown, known)
    assert idx.shape == w.shape == (2, 80, 3)
    for b in range(2):
        k, u = known[b].double().numpy(), unknown[b].double().numpy()
        dist, ref_i = cKDTree(k).query(u, k=3)
        np.testing.assert_array_equal(idx[b].numpy(), ref_i)
        ref_w = 1 / (dist + 1e-8)
        np.testing.assert_allclose(w[b].numpy(), ref_w / ref_w.sum(1, keepdims=True), rtol=1e-4)
    assert torch.allclose(w.sum(-1), torch.ones(2, 80))
    feats = _rand(2, 50, 4, seed=10)
    out = ops.three_interpolate(feats, idx, w)
    manual = sum(w[..., j : j + 1] * ops.gather_points(feats, idx[..., j]) for j in range(3))
    assert torch.allclose(out, manual)
    # interpolating at the known points themselves returns their own features
    self_idx, self_w = ops.three_nn(known, known)
    assert torch.equal(self_idx[..., 0], torch.arange(50).expand(2, 50))
    assert torch.allclose(ops.three_interpolate(feats, self_idx, self_w), feats, atol=1e-5)
    # fewer than three known points: k shrinks
    idx2, w2 = ops.three_nn(unknown, known[:, :2])
    assert idx2.shape == (2, 80, 2) and torch.allclose(w2.sum(-1), torch.ones(2, 80))


def test_chamfer_match_both_directions() -> None:
    a, b = _rand(2, 120, seed=11), _rand(2, 90, seed=12)
    m = ops.chamfer_match(a, b)
    for k in range(2):
        d_ab, i_ab = cKDTree(b[k].numpy()).query(a[k].numpy())
        d_ba, i_ba = cKDTree(a[k].numpy()).query(b[k].numpy())
        np.testing.assert_array_equal(m.idx_ab[k].numpy(), i_ab)
        np.testing.assert_array_equal(m.idx_ba[k].numpy(), i_ba)
        np.testing.assert_allclose(m.sqdist_ab[k].numpy(), d_ab**2, rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(m.sqdist_ba[k].numpy(), d_ba**2, rtol=1e-5, atol=1e-8)
    cd = ops.chamfer_distance(a, b)
    assert torch.allclose(cd, m.sqdist_ab.mean(-1) + m.sqdist_ba.mean(-1))
    assert torch.allclose(ops.chamfer_distance(a, a), torch.zeros(2))


@pytest.mark.parametrize("layout", ["batch-major", "vertex-major"])
def test_bary_interpolate_reproduces_linear_functions(layout: str) -> None:
    """model.net.surface.bary_interpolate (the one barycentric blend of the model): the CPU sparse product on either
    memory layout and the gather path (float16) against an affine field, and its gradient w.r.t. the values."""
    from model.net.surface import bary_interpolate

    verts = _rand(2, 20, seed=14)
    feats = torch.cat([verts @ torch.tensor([[1.0], [2.0], [-3.0]]) + 0.5, verts], dim=-1)  # affine in xyz
    if layout == "vertex-major":  # a (B, V, C) view of (V, B, C) storage, as model.train.data.skin_vertices gives
        feats = feats.transpose(0, 1).contiguous().transpose(0, 1)
    g = torch.Generator().manual_seed(15)
    tri = torch.randint(0, 20, (30, 3), generator=g)
    bary = torch.rand(30, 3, generator=g)
    bary = bary / bary.sum(-1, keepdim=True)
    points = (verts[:, tri] * bary[None, ..., None]).sum(-2)
    want = torch.cat([points @ torch.tensor([[1.0], [2.0], [-3.0]]) + 0.5, points], dim=-1)
    out = bary_interpolate(feats, tri, bary)
    assert out.shape == (2, 30, 4)
    assert torch.allclose(out, want, atol=1e-5)
    half = bary_interpolate(feats.half(), tri, bary)  # the gather path
    assert half.dtype == torch.float16 and torch.allclose(half.float(), want, atol=2e-2)
    x = feats.detach().requires_grad_(True)
    (bary_interpolate(x, tri, bary) * torch.arange(4.0)).sum().backward()
    grad = torch.zeros(20).index_add_(0, tri.reshape(-1), bary.reshape(-1))  # d out / d value = sum of its weights
    assert torch.allclose(x.grad, grad[None, :, None] * torch.arange(4.0), atol=1e-6)


@pytest.mark.parametrize("layout", ["batch-major", "vertex-major"])
def test_per_item_corners_match_a_loop_over_items(layout: str) -> None:
    """corner_values / bary_interpolate with a different point set per item (the generator condition's sample sets)
    against indexing each item on its own, on either memory layout, and the gradient w.r.t. the values."""
    from model.net.surface import bary_interpolate, corner_values

    feats = _rand(3, 25, seed=16)
    if layout == "vertex-major":
        feats = feats.transpose(0, 1).contiguous().transpose(0, 1)
    g = torch.Generator().manual_seed(17)
    tri = torch.randint(0, 25, (3, 40, 3), generator=g)
    bary = torch.rand(3, 40, 3, generator=g)
    corners = corner_values(feats, tri)
    assert corners.shape == (3, 3, 40, 3)
    for i in range(3):
        for k in range(3):
            assert torch.equal(corners[k, i], feats[i][tri[i, :, k]])
    want = torch.stack([sum(bary[i, :, k : k + 1] * feats[i][tri[i, :, k]] for k in range(3)) for i in range(3)])
    assert torch.allclose(bary_interpolate(feats, tri, bary), want, atol=1e-6)
    x = feats.detach().requires_grad_(True)
    bary_interpolate(x, tri, bary).sum().backward()
    grad = torch.stack([torch.zeros(25).index_add_(0, tri[i].reshape(-1), bary[i].reshape(-1)) for i in range(3)])
    assert torch.allclose(x.grad, grad[..., None].expand(-1, -1, 3), atol=1e-6)


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
def test_skinning_and_point_transforms_match_an_independent_lbs() -> None:
    """skin_vertices (dense and sparse weights) and point_transforms on a random pose against the per-vertex LBS
    transforms computed by looping over the influences and blended point by point in float64."""
    from model.net.surface import point_transforms
    from model.train.data import dense_skin_weights, skin_vertices

    g = torch.Generator().manual_seed(18)
    b, j, v, q = 2, 6, 40, 50
    skew = torch.randn(b, j, 3, 3, generator=g, dtype=torch.float64)
    rot_bones = torch.linalg.matrix_exp(skew - skew.transpose(-1, -2))  # random rotations
    bones = torch.cat([rot_bones, torch.randn(b, j, 3, 1, generator=g, dtype=torch.float64)], -1)
    idx = torch.randint(0, j, (v, 3), generator=g)  # duplicates add up, as in dense_skin_weights
    w = torch.rand(v, 3, generator=g, dtype=torch.float64)
    w = w / w.sum(1, keepdim=True)
    canon = torch.randn(v, 3, generator=g, dtype=torch.float64)
    corners = torch.randint(0, v, (q, 3), generator=g)
    bary = torch.rand(q, 3, generator=g, dtype=torch.float64)
    bary = bary / bary.sum(1, keepdim=True)
    # independent: per-vertex transforms by looping over the K influences, then per-point blends by indexing
    t_v = sum(w[:, k, None, None, None] * bones[:, idx[:, k]].transpose(0, 1) for k in range(3)).transpose(0, 1)
    x_v = (t_v[..., :3] @ canon[..., None])[..., 0] + t_v[..., 3]
    rot_want = sum(bary[:, k, None, None] * t_v[:, corners[:, k], :, :3] for k in range(3))
    posed_want = sum(bary[:, k, None] * x_v[:, corners[:, k]] for k in range(3))
    pc = sum(bary[:, k, None] * canon[corners[:, k]] for k in range(3))
    trans_want = posed_want - (rot_want @ pc[..., None])[..., 0]

    weights = dense_skin_weights(idx.numpy(), w.numpy(), j)
    bones32, canon32, bary32, pc32 = bones.float(), canon.float(), bary.float(), pc.float()
    for wts in (weights, weights.to_sparse_csr()):
        xyz, t = skin_vertices(bones32, wts, canon32)
        assert torch.allclose(xyz.double(), x_v, atol=1e-5) and torch.allclose(t.double(), t_v, atol=1e-5)
    posed, rot, trans = point_transforms(xyz, t, corners, bary32, pc32)
    assert rot.shape == (b, q, 3, 3) and trans.shape == (b, q, 3)
    assert torch.allclose(posed.double(), posed_want, atol=1e-5)
    assert torch.allclose(rot.double(), rot_want, atol=1e-5)
    assert torch.allclose(trans.double(), trans_want, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_ops_on_cuda_match_cpu() -> None:
    pts = _rand(2, 600, seed=13)
    cuda = pts.cuda()
    idx = ops.farthest_point_sample(pts, 64)
    assert torch.equal(ops.farthest_point_sample(cuda, 64).cpu(), idx)
    centres = ops.gather_points(pts, idx)
    ball = ops.ball_query(centres, pts, 0.2, 16)
    assert torch.equal(ops.ball_query(centres.cuda(), cuda, 0.2, 16).cpu(), ball)
    d, i = ops.knn(pts, pts.flip(1), 4, backend="scipy")
    d_c, i_c = ops.knn(cuda, cuda.flip(1), 4)  # auto: the torch backend on CUDA
    assert torch.equal(i_c.cpu(), i) and torch.allclose(d_c.cpu(), d, atol=1e-7)
    w_i, w = ops.three_nn(pts, centres)
    w_i_c, w_c = ops.three_nn(cuda, centres.cuda())
    assert torch.equal(w_i_c.cpu(), w_i) and torch.allclose(w_c.cpu(), w, atol=1e-5)
