"""Point-cloud operators: farthest-point sampling, ball query, grouping/gather, three-NN inverse-distance
interpolation, chunked kNN and Chamfer nearest-neighbour matching (barycentric blends of per-vertex values on the body
surface: `model.net.surface.bary_interpolate`).

Everything is batched over a leading dimension B, device-agnostic (runs where its inputs live) and uses no compiled
extension: torch throughout, except two CPU-only index searches that numpy/scipy do far faster (FPS's sequential loop;
cKDTree for kNN, `backend="torch"` opts out). Index searches run without autograd; distances that callers
differentiate are recomputed exactly from the gathered points, so gradients flow to both point sets and no (N, M)
matrix is kept for backward.

Index tensors are int64. An index tensor whose batch dimension is 1 broadcasts against B (a topology computed once for
one canonical body serves every frame), and one whose batch T divides B is tiled (batch b uses topology b % T).
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

# Default bound on the number of elements of one temporary distance block: 64 MiB of float32 on CPU, 256 MiB on
# accelerators (where fewer, larger blocks avoid launch overhead). `None` arguments pick by device.
DEFAULT_MAX_ELEMENTS = 1 << 24
DEFAULT_MAX_ELEMENTS_ACCEL = 1 << 26

KnnBackend = Literal["auto", "torch", "scipy"]


def _block_elements(max_elements: int | None, device: torch.device) -> int:
    if max_elements is not None:
        return max(1, int(max_elements))
    return DEFAULT_MAX_ELEMENTS if device.type == "cpu" else DEFAULT_MAX_ELEMENTS_ACCEL


def _check_points(name: str, points: Tensor, dims: int | None = 3) -> None:
    if points.dim() != 3 or (dims is not None and points.shape[-1] != dims):
        want = f"(B, N, {dims})" if dims is not None else "(B, N, C)"
        raise ValueError(f"{name}: expected {want}, got {tuple(points.shape)}")


def match_batch(index: Tensor, batch: int) -> Tensor:
    """Make an index-like tensor's leading dimension equal `batch`.

    index: (T, ...) with T == batch, T == 1 (broadcast, no copy) or batch % T == 0 (tiled: row b is index[b % T]).
    Returns (batch, ...).
    """
    t = index.shape[0]
    if t == batch:
        return index
    if t == 1:
        return index.expand(batch, *index.shape[1:])
    if batch % t == 0:
        return index.repeat(batch // t, *([1] * (index.dim() - 1)))
    raise ValueError(f"index batch {t} does not divide data batch {batch}")


def gather_points(points: Tensor, idx: Tensor) -> Tensor:
    """Gather rows of a batched point/feature set.

    points: (B, N, C); idx: (T, *S) int64 in [0, N), T ∈ {B, 1, divisor of B} (see `match_batch`).
    Returns (B, *S, C) with out[b, s] = points[b, idx[b, s]]. Differentiable w.r.t. `points`.
    """
    if points.dim() != 3:
        raise ValueError(f"points: expected (B, N, C), got {tuple(points.shape)}")
    b, n, c = points.shape
    idx = match_batch(idx, b)
    tail = idx.shape[1:]
    # one index_select over the (B·N, C) rows: 1.1-1.7x faster than gather along dim 1, forward + backward, at the
    # PointNet++ grouping sizes (measured on CPU); the same values and gradients
    rows = idx + (torch.arange(b, device=idx.device) * n).view(b, *([1] * len(tail)))
    return points.reshape(b * n, c).index_select(0, rows.reshape(-1)).reshape(b, *tail, c)


def group_points(features: Tensor, group_idx: Tensor) -> Tensor:
    """Group features by neighbourhood indices: features (B, N, C), group_idx (T, M, K) → (B, M, K, C)."""
    return gather_points(features, group_idx)


def relative_xyz(xyz: Tensor, centre_idx: Tensor, group_idx: Tensor) -> Tensor:
    """PointNet++ relative positions: xyz (B, N, 3), centre_idx (T, M), group_idx (T, M, K) → (B', M, K, 3) =
    xyz[group] − xyz[centre], B' = max(B, T) (an index batch larger than the point batch broadcasts the points)."""
    batch = max(xyz.shape[0], centre_idx.shape[0])
    xyz = match_batch(xyz, batch)
    centres = gather_points(xyz, centre_idx)
    return gather_points(xyz, group_idx) - centres.unsqueeze(-2)


def _fps_numpy(points: np.ndarray, n_samples: int, start: int) -> np.ndarray:
    """FPS of one cloud on the CPU: points (N, 3) float → (M,) int64. Single-threaded numpy on coordinate planes with
    preallocated buffers: per step ~10 passes over N floats, no allocation, no thread hand-offs."""
    xs, ys, zs = (np.ascontiguousarray(points[:, j]) for j in range(3))
    dist = np.full(len(points), np.inf, dtype=xs.dtype)
    d = np.empty_like(dist)
    t = np.empty_like(dist)
    out = np.empty(n_samples, dtype=np.int64)
    far = start
    for i in range(n_samples):
        out[i] = far
        np.subtract(xs, xs[far], out=d)
        np.multiply(d, d, out=d)
        np.subtract(ys, ys[far], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.subtract(zs, zs[far], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.minimum(dist, d, out=dist)
        far = int(dist.argmax())
    return out


def _fps_torch(pts: Tensor, n_samples: int, far: Tensor) -> Tensor:
    """FPS on the points' device: pts (B, N, 3), far (B,) start indices → (B, M). The same float operations, in the
    same order, as `_fps_numpy` (separate multiply and add, no fused multiply-add)."""
    b, n, _ = pts.shape
    out = torch.empty(b, n_samples, dtype=torch.long, device=pts.device)
    dist = torch.full((b, n), float("inf"), dtype=pts.dtype, device=pts.device)
    rows = torch.arange(b, device=pts.device)
    xs, ys, zs = (pts[..., j].contiguous() for j in range(3))
    d = torch.empty_like(dist)
    t = torch.empty_like(dist)
    for i in range(n_samples):
        out[:, i] = far
        c = pts[rows, far]  # (B, 3)
        torch.sub(xs, c[:, 0:1], out=d)
        d.mul_(d)
        torch.sub(ys, c[:, 1:2], out=t)
        d.add_(t.mul_(t))
        torch.sub(zs, c[:, 2:3], out=t)
        d.add_(t.mul_(t))
        torch.minimum(dist, d, out=dist)
        far = dist.argmax(-1)
    return out


def farthest_point_sample(points: Tensor, n_samples: int, start: int | Tensor = 0) -> Tensor:
    """Iterative farthest-point sampling (the PointNet++ algorithm, squared Euclidean distances).

    points: (B, N, 3); n_samples: M ≤ N; start: index of the first sample, an int or (B,) int64 (default 0).
    Returns idx (B, M) int64 on the points' device: idx[:, 0] = start, then each next sample maximises the distance to
    the samples chosen so far (ties go to the lowest index). Deterministic for a given start; no autograd.
    M sequential steps of O(B·N) work: CPU tensors run a single-threaded numpy loop (about 0.1–0.2 ms per step at
    N = 64k; torch's two-thread elementwise ops are several times slower at this size, far slower on a busy machine),
    other devices a torch loop with the same arithmetic.
    """
    _check_points("points", points)
    b, n, _ = points.shape
    if not 1 <= n_samples <= n:
        raise ValueError(f"n_samples must be in [1, {n}], got {n_samples}")
    with torch.no_grad():
        pts = points.detach()
        if isinstance(start, Tensor):
            far = start.detach().to(device=pts.device, dtype=torch.long).reshape(-1).expand(b).clone()
        else:
            far = torch.full((b,), int(start), dtype=torch.long, device=pts.device)
        if bool(((far < 0) | (far >= n)).any()):
            raise ValueError(f"start index out of range [0, {n})")
        if pts.device.type == "cpu":
            arr = (pts if pts.dtype in (torch.float32, torch.float64) else pts.float()).numpy()
            starts = far.tolist()
            return torch.from_numpy(np.stack([_fps_numpy(arr[i], n_samples, starts[i]) for i in range(b)]))
        return _fps_torch(pts, n_samples, far)


def _sq_dist_exact(a: Tensor, b: Tensor) -> Tensor:
    """a: (B, n, C), b: (B, m, C) → (B, n, m) squared distances by differences (exact, memory B·n·m·C)."""
    return (a.unsqueeze(2) - b.unsqueeze(1)).square().sum(-1)


def ball_query(
    centres: Tensor,
    points: Tensor,
    radius: float,
    nsample: int,
    max_elements: int | None = None,
) -> Tensor:
    """PointNet++ ball query: for each centre the first `nsample` points (in index order) with squared distance
    < radius², padded with the first one found. A centre with no point in range gets index 0 everywhere (as the
    PointNet++ kernel does); centres taken from `points` always find themselves.

    centres: (B, M, 3); points: (B, N, 3). Returns idx (B, M, nsample) int64. No autograd; the temporary distance
    block is chunked over centres to stay within about `max_elements` elements.
    """
    _check_points("centres", centres)
    _check_points("points", points)
    if centres.shape[0] != points.shape[0]:
        raise ValueError(f"batch mismatch: centres {centres.shape[0]} vs points {points.shape[0]}")
    if nsample < 1 or radius <= 0:
        raise ValueError(f"need nsample >= 1 and radius > 0, got {nsample}, {radius}")
    b, m, _ = centres.shape
    n = points.shape[1]
    k = min(nsample, n)
    r2 = float(radius) ** 2
    chunk = max(1, _block_elements(max_elements, points.device) // max(1, b * n * 3))
    out = torch.empty(b, m, nsample, dtype=torch.long, device=points.device)
    with torch.no_grad():
        pts = points.detach()
        order = torch.arange(n, device=points.device)
        for s in range(0, m, chunk):
            d2 = _sq_dist_exact(centres[:, s : s + chunk].detach(), pts)
            cand = torch.where(d2 < r2, order, n)
            first = cand.topk(k, dim=-1, largest=False, sorted=True).values
            lead = first[..., :1]
            first = torch.where(first == n, lead, first)
            first = torch.where(first == n, 0, first)
            if k < nsample:
                first = torch.cat([first, first[..., :1].expand(-1, -1, nsample - k)], dim=-1)
            out[:, s : s + chunk] = first
    return out


def _knn_index_torch(query: Tensor, ref: Tensor, k: int, max_elements: int) -> Tensor:
    """Index-only kNN by matmul distances (centred to limit cancellation), chunked over queries. (B, N, k)."""
    b, n, _ = query.shape
    m = ref.shape[1]
    origin = ref.mean(dim=1, keepdim=True)
    q = query - origin
    r = ref - origin
    r_sq = r.square().sum(-1).unsqueeze(1)  # (B, 1, M)
    chunk = max(1, max_elements // max(1, b * m))
    out = torch.empty(b, n, k, dtype=torch.long, device=query.device)
    for s in range(0, n, chunk):
        qc = q[:, s : s + chunk]
        d2 = torch.baddbmm(r_sq, qc, r.transpose(1, 2), beta=1.0, alpha=-2.0)
        d2 = d2 + qc.square().sum(-1, keepdim=True)
        out[:, s : s + chunk] = d2.topk(k, dim=-1, largest=False, sorted=True).indices
    return out


def _knn_index_scipy(query: Tensor, ref: Tensor, k: int) -> Tensor:
    """Index-only kNN by scipy cKDTree (CPU), one tree per batch element. (B, N, k)."""
    from scipy.spatial import cKDTree

    q = query.detach().cpu().numpy().astype(np.float64)
    r = ref.detach().cpu().numpy().astype(np.float64)
    out = np.empty((q.shape[0], q.shape[1], k), dtype=np.int64)
    for i in range(q.shape[0]):
        # leafsize 64 (scipy's default: 16): 1.5-1.7x faster exact queries from points far off a sampled surface
        # (a loose scan vs a body-hugging prediction: benchmarks/train_step.py), the same neighbours up to ties
        _, idx = cKDTree(r[i], leafsize=64).query(q[i], k=k, workers=-1)
        out[i] = np.asarray(idx, dtype=np.int64).reshape(q.shape[1], k)
    return torch.from_numpy(out).to(query.device)


def knn(
    query: Tensor,
    ref: Tensor,
    k: int,
    max_elements: int | None = None,
    backend: KnnBackend = "auto",
) -> tuple[Tensor, Tensor]:
    """k nearest neighbours of each query point among the reference points.

    query: (B, N, C); ref: (B, M, C); k ≤ M. Returns (sqdist (B, N, k), idx (B, N, k) int64), sorted by increasing
    distance. The index search runs without autograd — `torch` (matmul distances chunked to about `max_elements`
    elements per block), `scipy` (cKDTree, CPU) or `auto` (scipy for CPU tensors with C ≤ 8, else torch) — then the
    squared distances are recomputed exactly from the gathered points and are differentiable w.r.t. query and ref.
    """
    _check_points("query", query, None)
    _check_points("ref", ref, None)
    if query.shape[0] != ref.shape[0] or query.shape[2] != ref.shape[2]:
        raise ValueError(f"query {tuple(query.shape)} and ref {tuple(ref.shape)} disagree in batch or channels")
    m = ref.shape[1]
    if not 1 <= k <= m:
        raise ValueError(f"k must be in [1, {m}], got {k}")
    if backend == "auto":
        backend = "scipy" if query.device.type == "cpu" and query.shape[2] <= 8 else "torch"
    with torch.no_grad():
        if backend == "scipy":
            idx = _knn_index_scipy(query, ref, k)
        elif backend == "torch":
            idx = _knn_index_torch(query.detach(), ref.detach(), k, _block_elements(max_elements, query.device))
        else:
            raise ValueError(f"unknown knn backend '{backend}'")
    neighbours = gather_points(ref, idx)  # (B, N, k, C)
    sqdist = (query.unsqueeze(2) - neighbours).square().sum(-1)
    if k > 1:  # the exact distances may reorder near-ties of the index search
        sqdist, order = sqdist.sort(dim=-1, stable=True)
        idx = idx.gather(-1, order)
    return sqdist, idx


def nearest_neighbor(
    src: Tensor, dst: Tensor, max_elements: int | None = None, backend: KnnBackend = "auto"
) -> tuple[Tensor, Tensor]:
    """Nearest point of `dst` for every point of `src`: src (B, N, C), dst (B, M, C) → (sqdist (B, N), idx (B, N))."""
    d, i = knn(src, dst, 1, max_elements=max_elements, backend=backend)
    return d[..., 0], i[..., 0]


class ChamferMatch(NamedTuple):
    """Nearest-neighbour matches both ways between a (B, N, C) and b (B, M, C).

    sqdist_ab (B, N): squared distance from each point of a to its nearest point of b, whose index is idx_ab (B, N);
    sqdist_ba (B, M), idx_ba (B, M): the same from b to a. Distances are differentiable w.r.t. both sets.
    """

    sqdist_ab: Tensor
    idx_ab: Tensor
    sqdist_ba: Tensor
    idx_ba: Tensor


def chamfer_match(a: Tensor, b: Tensor, max_elements: int | None = None, backend: KnnBackend = "auto") -> ChamferMatch:
    """Nearest neighbours in both directions (see `ChamferMatch`); a: (B, N, C), b: (B, M, C)."""
    d_ab, i_ab = nearest_neighbor(a, b, max_elements=max_elements, backend=backend)
    d_ba, i_ba = nearest_neighbor(b, a, max_elements=max_elements, backend=backend)
    return ChamferMatch(d_ab, i_ab, d_ba, i_ba)


def chamfer_distance(a: Tensor, b: Tensor, backend: KnnBackend = "auto") -> Tensor:
    """Symmetric squared Chamfer distance per batch element: mean_a min‖a−b‖² + mean_b min‖a−b‖². (B,)."""
    match = chamfer_match(a, b, backend=backend)
    return match.sqdist_ab.mean(-1) + match.sqdist_ba.mean(-1)


def three_nn(unknown: Tensor, known: Tensor, eps: float = 1e-8, backend: KnnBackend = "auto") -> tuple[Tensor, Tensor]:
    """Three-nearest-neighbour inverse-distance weights (PointNet++ feature propagation).

    unknown: (B, N, 3) points to interpolate at; known: (B, M, 3) points carrying features.
    Returns (idx (B, N, k), weight (B, N, k)) with k = min(3, M), weight ∝ 1 / (‖unknown − known[idx]‖ + eps),
    normalised to sum 1 over k. Apply with `three_interpolate`.
    """
    _check_points("unknown", unknown)
    _check_points("known", known)
    k = min(3, known.shape[1])
    sqdist, idx = knn(unknown, known, k, backend=backend)
    recip = 1.0 / (sqdist.clamp_min(0).sqrt() + eps)
    return idx, recip / recip.sum(-1, keepdim=True)


def three_interpolate(features: Tensor, idx: Tensor, weight: Tensor) -> Tensor:
    """Weighted sum of neighbour features: features (B, M, C), idx/weight (T, N, k) → (B, N, C).
    Differentiable w.r.t. features (and weight)."""
    b = features.shape[0]
    weight = match_batch(weight, b)
    return (gather_points(features, idx) * weight.unsqueeze(-1)).sum(-2)
