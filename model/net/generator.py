"""SpareNet-style folding generator G for the loose garment, in posed space (no LBS).

K primitives (two per leg part for K = 8 and 4 parts), each folding the same regular 2-D grid in [−1, 1]² through its
own grid decoder 2 → b → b/2 → b/4 → 6. After each hidden linear layer: AdaIN (instance normalisation over the
primitive's points, then the per-channel scale and bias predicted from the part style), BatchNorm, squeeze-excitation,
ReLU. One MLP shared by all primitives maps a part's style to every AdaIN scale/bias. The 6 outputs go through tanh:
xyz = centre + scale · tanh(·) (absolute posed coordinates inside a box), normal = normalise(tanh(·)); with
``anchor="body"`` the tanh terms are offsets from fixed body points and normals instead (`body_anchors`).

All K decoders run as one batched matmul per layer (weights stacked (K, out, in)); parameter counts equal K separate
decoders. Points are ordered primitive-major: point j of primitive k is output row k · grid_points + j.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import Tensor, nn

from model.net.config import GeneratorConfig
from model.net.ops import farthest_point_sample


def make_grid(rows: int, cols: int) -> Tensor:
    """Regular grid over [−1, 1]²: (rows · cols, 2) float32, row-major (u = row / (rows − 1), v = col / (cols − 1))."""
    u = torch.linspace(-1.0, 1.0, rows)
    v = torch.linspace(-1.0, 1.0, cols)
    return torch.stack(torch.meshgrid(u, v, indexing="ij"), dim=-1).reshape(-1, 2)


class GroupedLinear(nn.Module):
    """K independent per-point linear layers (K grouped 1×1 convolutions): x (B, K, in, N) → (B, K, out, N)."""

    def __init__(self, groups: int, in_ch: int, out_ch: int, bias: bool = True) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(groups, out_ch, in_ch))
        self.bias = nn.Parameter(torch.empty(groups, out_ch, 1)) if bias else None
        bound = 1.0 / math.sqrt(in_ch)  # the nn.Linear / nn.Conv1d default init
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        y = torch.matmul(self.weight, x)
        return y + self.bias if self.bias is not None else y


class GroupedBatchNorm(nn.Module):
    """BatchNorm per (group, channel) over batch and points: x (B, K, C, N) → same shape."""

    def __init__(self, groups: int, channels: int) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(groups * channels)

    def forward(self, x: Tensor) -> Tensor:
        b, k, c, n = x.shape
        return self.norm(x.reshape(b, k * c, n)).reshape(b, k, c, n)


class GroupedSE(nn.Module):
    """Squeeze-excitation per group: x (B, K, C, N) · sigmoid(FC(ReLU(FC(mean_N x)))), FCs bias-free per group."""

    def __init__(self, groups: int, channels: int, reduction: int) -> None:
        super().__init__()
        hidden = max(1, channels // reduction)
        self.fc1 = GroupedLinear(groups, channels, hidden, bias=False)
        self.fc2 = GroupedLinear(groups, hidden, channels, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        s = x.mean(dim=-1, keepdim=True)  # (B, K, C, 1)
        return x * torch.sigmoid(self.fc2(torch.relu(self.fc1(s))))


def adain(x: Tensor, scale: Tensor, bias: Tensor, eps: float = 1e-5) -> Tensor:
    """Adaptive instance norm: x (B, K, C, N) normalised over N per (b, k, c) (biased variance), then · scale + bias;
    scale, bias: (B, K, C)."""
    var, mean = torch.var_mean(x, dim=-1, correction=0, keepdim=True)
    return (x - mean) * torch.rsqrt(var + eps) * scale.unsqueeze(-1) + bias.unsqueeze(-1)


def body_anchors(
    xyz: Tensor, normal: Tensor, part_xyz: Tensor, n_primitives: int, per_primitive: int
) -> tuple[Tensor, Tensor]:
    """The generator's fixed anchors for ``anchor="body"``: xyz, normal (M, 3) candidate body points (the canonical
    loose-region points), part_xyz (P, L, 3) canonical points of each condition part → (K·G, 3) xyz and normals in
    output order (row k·G + j = point j of primitive k; K = n_primitives, G = per_primitive).

    K·G candidates in farthest-point order (start 0), or when K·G ≥ M all of them repeated; each anchor goes to its
    nearest part (distance to the part's closest point) that still has room, the most clear-cut first, so every part
    drives K/P primitives of G points as `FoldingGenerator.primitive_part` expects; a part's anchors are dealt
    round-robin over its primitives so each primitive spans the part's region. Deterministic."""
    m, n, p = xyz.shape[0], n_primitives * per_primitive, part_xyz.shape[0]
    if m == 0 or n_primitives % p:
        raise ValueError(f"body anchors: {m} candidate points, {n_primitives} primitives over {p} parts")
    # every candidate (UV order, which is spatially coherent) when they are too few, else a farthest-point subset
    order = farthest_point_sample(xyz[None].float(), n)[0] if n < m else torch.arange(m)
    pick = order[torch.arange(n) % order.numel()]
    a_xyz, a_nrm = xyz[pick].float(), normal[pick].float()
    query = a_xyz.double().numpy()
    d_part = torch.from_numpy(
        np.stack([cKDTree(part.double().numpy()).query(query)[0] for part in part_xyz], axis=1)
    )  # (N, P)
    ranked = torch.sort(d_part, dim=1, stable=True)
    margin = ranked.values[:, 1] - ranked.values[:, 0] if p > 1 else torch.zeros(n)
    room = [n // p] * p
    members: list[list[int]] = [[] for _ in range(p)]
    prefs = ranked.indices.tolist()
    for i in torch.sort(-margin, stable=True).indices.tolist():
        part = next(q for q in prefs[i] if room[q] > 0)
        room[part] -= 1
        members[part].append(i)
    per_part = n_primitives // p
    rows = torch.empty(n, dtype=torch.long)
    for part, idx in enumerate(members):
        ids = torch.tensor(sorted(idx))  # back in farthest-point order
        rank = torch.arange(ids.numel())
        rows[(part * per_part + rank % per_part) * per_primitive + rank // per_part] = ids
    return a_xyz[rows], a_nrm[rows]


class FoldingGenerator(nn.Module):
    """Folding generator.

    forward(styles (B, P, style_dim), centre (B, 3) or (3,) or None) → (xyz (B, K·G, 3), normal (B, K·G, 3)),
    G = rows · cols grid points per primitive; primitive k uses the style of part k // (K / P). `centre` defaults to
    cfg.xyz_centre; |xyz − centre| < cfg.xyz_scale per axis; normals have unit length. With cfg.anchor "body",
    `set_anchors` must be called before forward, and |xyz − anchor| < cfg.xyz_scale instead (`centre` is ignored).
    """

    def __init__(self, cfg: GeneratorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        k, b = cfg.n_primitives, cfg.bottleneck
        self.widths = (b, b // 2, b // 4)
        self.register_buffer("grid", make_grid(*cfg.grid), persistent=False)
        self.register_buffer("centre", torch.tensor(cfg.xyz_centre, dtype=torch.float32), persistent=False)
        self.n_adain = 2 * sum(self.widths)
        self.style_mlp = nn.Sequential(
            nn.Linear(cfg.style_dim, cfg.mlp_hidden), nn.ReLU(inplace=True), nn.Linear(cfg.mlp_hidden, self.n_adain)
        )
        ins = (2, *self.widths[:-1])
        self.linears = nn.ModuleList([GroupedLinear(k, i, o) for i, o in zip(ins, self.widths, strict=True)])
        self.norms = nn.ModuleList([GroupedBatchNorm(k, w) for w in self.widths])
        self.ses = nn.ModuleList(
            [GroupedSE(k, w, cfg.se_reduction) if cfg.use_se else nn.Identity() for w in self.widths]
        )
        self.out = GroupedLinear(k, self.widths[-1], 6)
        if cfg.anchor == "body":
            # zero output layer: the untrained cloud is exactly the anchors (its weights still get gradients)
            nn.init.zeros_(self.out.weight)
            assert self.out.bias is not None
            nn.init.zeros_(self.out.bias)
            # not persistent: rebuilt from the subject's arrays with the model, so checkpoints keep their keys
            self.register_buffer("anchor_xyz", torch.full((cfg.n_points, 3), float("nan")), persistent=False)
            self.register_buffer("anchor_normal", torch.full((cfg.n_points, 3), float("nan")), persistent=False)

    def set_anchors(self, xyz: Tensor, normal: Tensor) -> None:
        """xyz, normal (K·G, 3) in output order (`body_anchors`); only for cfg.anchor "body"."""
        if self.cfg.anchor != "body":
            raise ValueError(f"generator anchor is {self.cfg.anchor!r}, not 'body'")
        if xyz.shape != (self.n_points, 3) or normal.shape != (self.n_points, 3):
            raise ValueError(f"anchors: expected ({self.n_points}, 3), got {tuple(xyz.shape)}, {tuple(normal.shape)}")
        self.anchor_xyz.copy_(xyz)
        self.anchor_normal.copy_(F.normalize(normal.float(), dim=-1))

    @property
    def n_points(self) -> int:
        return self.cfg.n_points

    def primitive_part(self, n_parts: int) -> Tensor:
        """(K,) int64: the part whose style drives each primitive."""
        k = self.cfg.n_primitives
        if k % n_parts != 0:
            raise ValueError(f"{k} primitives cannot be split evenly over {n_parts} parts")
        return torch.arange(k, device=self.grid.device) // (k // n_parts)

    def forward(self, styles: Tensor, centre: Tensor | None = None) -> tuple[Tensor, Tensor]:
        if styles.dim() != 3 or styles.shape[-1] != self.cfg.style_dim:
            raise ValueError(f"styles: expected (B, P, {self.cfg.style_dim}), got {tuple(styles.shape)}")
        bsz, n_parts, _ = styles.shape
        k = self.cfg.n_primitives
        params = self.style_mlp(styles)[:, self.primitive_part(n_parts)]  # (B, K, n_adain)
        grid: Tensor = self.grid
        x = grid.to(styles.dtype).t().expand(bsz, k, -1, -1)  # (B, K, 2, G)
        offset = 0
        for lin, bn, se, w in zip(self.linears, self.norms, self.ses, self.widths, strict=True):
            bias = params[..., offset : offset + w]
            scale = params[..., offset + w : offset + 2 * w]
            offset += 2 * w
            x = torch.relu(se(bn(adain(lin(x), scale, bias))))
        y = torch.tanh(self.out(x)).transpose(-1, -2).reshape(bsz, -1, 6)  # (B, K·G, 6)
        if self.cfg.anchor == "body":
            xyz = self.anchor_xyz.to(y.dtype) + self.cfg.xyz_scale * y[..., :3]
            return xyz, F.normalize(self.anchor_normal.to(y.dtype) + y[..., 3:], dim=-1)
        c = self.centre if centre is None else centre
        c = c.to(y.dtype).reshape(-1, 1, 3)
        xyz = c + self.cfg.xyz_scale * y[..., :3]
        normal = F.normalize(y[..., 3:], dim=-1)
        return xyz, normal
