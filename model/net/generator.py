"""SpareNet-style folding generator G for the loose garment, in posed space (no LBS).

K primitives (two per leg part for K = 8 and 4 parts), each folding the same regular 2-D grid in [−1, 1]² through its
own grid decoder 2 → b → b/2 → b/4 → 6. After each hidden linear layer: AdaIN (instance normalisation over the
primitive's points, then the per-channel scale and bias predicted from the part style), BatchNorm, squeeze-excitation,
ReLU. One MLP shared by all primitives maps a part's style to every AdaIN scale/bias. The 6 outputs go through tanh:
xyz = centre + scale · tanh(·) (absolute posed coordinates inside a box), normal = normalise(tanh(·)).

All K decoders run as one batched matmul per layer (weights stacked (K, out, in)); parameter counts equal K separate
decoders. Points are ordered primitive-major: point j of primitive k is output row k · grid_points + j.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.net.config import GeneratorConfig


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


class FoldingGenerator(nn.Module):
    """Folding generator.

    forward(styles (B, P, style_dim), centre (B, 3) or (3,) or None) → (xyz (B, K·G, 3), normal (B, K·G, 3)),
    G = rows · cols grid points per primitive; primitive k uses the style of part k // (K / P). `centre` defaults to
    cfg.xyz_centre; |xyz − centre| < cfg.xyz_scale per axis; normals have unit length.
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
        c = self.centre if centre is None else centre
        c = c.to(y.dtype).reshape(-1, 1, 3)
        xyz = c + self.cfg.xyz_scale * y[..., :3]
        normal = F.normalize(y[..., 3:], dim=-1)
        return xyz, normal
