"""POP-style pose decoder D: per-point residual and normal in the canonical frame.

Eight 1×1-conv layers (written as per-point Linear layers; BatchNorm statistics over all points of the batch, as a
Conv1d + BatchNorm1d computes them), Softplus activations. Layers 1–4 are shared, layer 5 takes cat(input, layer-4
output) (the DeepSDF-style skip), then two branches of layers 6–8: one predicts the residual (3), the other the normal
(3). The caller zeroes residuals where needed, scales them, and applies the LBS transform (x_d = T_i (p_c + r_c));
normals come out unnormalised, to be rotated and normalised by the caller.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.net.config import DecoderConfig


class _Dense(nn.Module):
    """Linear + BatchNorm1d (+ Softplus) over the last dimension of (..., in_ch)."""

    def __init__(self, in_ch: int, out_ch: int, activate: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(in_ch, out_ch)
        self.norm: nn.Module = nn.BatchNorm1d(out_ch) if activate else nn.Identity()
        self.act: nn.Module = nn.Softplus() if activate else nn.Identity()
        self.out_ch = out_ch

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-1]
        y = self.act(self.norm(self.linear(x.reshape(-1, x.shape[-1]))))
        return y.reshape(*lead, self.out_ch)


class PoseDecoder(nn.Module):
    """POP shape decoder.

    forward(pose_code (B, N, pose_dim), canonical_xyz (B, N, 3), canonical_normal (B, N, 3),
            local_code (B, N, code_dim), global_code (B, code_dim))
      → (residual (B, N, 3), normal (B, N, 3)), both in the canonical frame; the input is their concatenation,
        cfg.in_dim = pose_dim + 3 + 3 + 2·code_dim channels (262 for the paper).
    """

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        h, d = cfg.hidden, cfg.in_dim
        self.shared = nn.ModuleList([_Dense(d, h), _Dense(h, h), _Dense(h, h), _Dense(h, h)])
        self.skip = _Dense(h + d, h)
        self.residual_head = nn.Sequential(_Dense(h, h), _Dense(h, h), _Dense(h, 3, activate=False))
        self.normal_head = nn.Sequential(_Dense(h, h), _Dense(h, h), _Dense(h, 3, activate=False))

    def assemble(
        self,
        pose_code: Tensor,
        canonical_xyz: Tensor,
        canonical_normal: Tensor,
        local_code: Tensor,
        global_code: Tensor,
    ) -> Tensor:
        """Concatenate the decoder input: (B, N, in_dim) in the order pose, xyz, normal, local code, global code."""
        b, n, _ = pose_code.shape
        if global_code.dim() != 2 or global_code.shape[0] not in (1, b):
            raise ValueError(f"global_code: expected ({b}, {self.cfg.code_dim}), got {tuple(global_code.shape)}")
        parts = [pose_code, canonical_xyz, canonical_normal, local_code, global_code[:, None].expand(b, n, -1)]
        x = torch.cat([p.expand(b, n, -1) for p in parts], dim=-1)
        if x.shape[-1] != self.cfg.in_dim:
            raise ValueError(f"decoder input has {x.shape[-1]} channels, config expects {self.cfg.in_dim}")
        return x

    def decode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x: (B, N, in_dim) assembled input → (residual (B, N, 3), normal (B, N, 3))."""
        h = x
        for layer in self.shared:
            h = layer(h)
        h = self.skip(torch.cat([x, h], dim=-1))
        return self.residual_head(h), self.normal_head(h)

    def forward(
        self,
        pose_code: Tensor,
        canonical_xyz: Tensor,
        canonical_normal: Tensor,
        local_code: Tensor,
        global_code: Tensor,
    ) -> tuple[Tensor, Tensor]:
        return self.decode(self.assemble(pose_code, canonical_xyz, canonical_normal, local_code, global_code))
