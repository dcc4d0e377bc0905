"""Pose encoders: the PointNet++ local pose encoder E_d and the structure-aware part pose encoder E_g.

Both group points on *canonical* coordinates, which are fixed per subject. The grouping — FPS centres, ball-query
neighbourhoods, relative canonical positions and three-NN interpolation indices/weights — is therefore computed once
(`build_topology`) and kept as buffers (saved in `state_dict`, so a checkpoint restores it bit-exactly); the forward
pass is gathers and MLPs only. Passing canonical coordinates to `forward` instead computes the grouping on the fly
(e.g. condition points resampled every frame, or several subjects in one batch) without storing it.

Layout is channel-last. A PointNet++ "shared MLP" (1×1 convolution without bias, BatchNorm, ReLU) is written as
Linear(bias=False) + BatchNorm1d over the flattened points: the same function and the same parameter count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from model.net import ops
from model.net.config import LocalEncoderConfig, PartEncoderConfig, SALayerSpec


class SharedMLP(nn.Module):
    """Per-point MLP: [Linear(bias=False), BatchNorm, ReLU] per layer, applied over the last dimension.

    x: (..., in_ch) → (..., widths[-1]); BatchNorm statistics run over all leading dimensions.
    """

    def __init__(self, in_ch: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for w in widths:
            layers += [nn.Linear(in_ch, w, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            in_ch = w
        self.net = nn.Sequential(*layers)
        self.out_ch = in_ch

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-1]
        return self.net(x.reshape(-1, x.shape[-1])).reshape(*lead, self.out_ch)


@dataclass
class PointNet2Topology:
    """Grouping of a fixed point set for a PointNet++ with L SA levels (level 0 = the input points).

    For SA level l = 1..L (list entry l − 1), with T topology batch elements:
      centre_idx[l−1]: (T, npoint_l) indices into level l−1 (FPS, start 0); cumulative_idx[l−1]: (T, npoint_l)
        the same centres as indices into level 0; group_idx[l−1]: (T, npoint_l, nsample_l) ball-query indices into
        level l−1; rel_xyz[l−1]: (T, npoint_l, nsample_l, 3) grouped minus centre coordinates.
    For FP from level l back to level l−1 (list entry l − 1): interp_idx[l−1], interp_weight[l−1]:
      (T, N_{l−1}, 3) three-NN of level l−1 points among level l points.
    """

    centre_idx: list[Tensor]
    cumulative_idx: list[Tensor]
    group_idx: list[Tensor]
    rel_xyz: list[Tensor]
    interp_idx: list[Tensor]
    interp_weight: list[Tensor]

    FIELDS = ("centre_idx", "cumulative_idx", "group_idx", "rel_xyz", "interp_idx", "interp_weight")


def compute_topology(xyz: Tensor, specs: tuple[SALayerSpec, ...], with_interp: bool = True) -> PointNet2Topology:
    """Build the PointNet++ grouping of `xyz` (T, N, 3) for the SA `specs` (see `PointNet2Topology`).

    Deterministic: FPS starts at index 0 on every level. Interpolation entries are empty when `with_interp` is False.
    """
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz: expected (T, N, 3), got {tuple(xyz.shape)}")
    with torch.no_grad():
        xyz = xyz.detach()
        topo = PointNet2Topology([], [], [], [], [], [])
        level_xyz = xyz
        cumulative: Tensor | None = None
        for spec in specs:
            n_prev = level_xyz.shape[1]
            if spec.npoint > n_prev:
                raise ValueError(f"SA level with npoint {spec.npoint} needs at least that many points, got {n_prev}")
            centre = ops.farthest_point_sample(level_xyz, spec.npoint)
            centre_xyz = ops.gather_points(level_xyz, centre)
            group = ops.ball_query(centre_xyz, level_xyz, spec.radius, spec.nsample)
            topo.centre_idx.append(centre)
            cumulative = centre if cumulative is None else cumulative.gather(1, centre)
            topo.cumulative_idx.append(cumulative)
            topo.group_idx.append(group)
            topo.rel_xyz.append(ops.gather_points(level_xyz, group) - centre_xyz.unsqueeze(-2))
            if with_interp:
                idx, weight = ops.three_nn(level_xyz, centre_xyz)
                topo.interp_idx.append(idx)
                topo.interp_weight.append(weight)
            level_xyz = centre_xyz
    return topo


class TopologyBuffers(nn.Module):
    """Holds a `PointNet2Topology` (and the canonical points it was built from) as buffers.

    Buffers start empty; `set(xyz, topo)` fills them. Loading a `state_dict` resizes them to the stored shapes, so a
    fresh module restores a saved topology exactly.
    """

    def __init__(self, n_levels: int) -> None:
        super().__init__()
        self.n_levels = n_levels
        self.register_buffer("xyz", torch.empty(0, 0, 3))
        for name in PointNet2Topology.FIELDS:
            for level in range(n_levels):
                dtype = torch.long if name.endswith("idx") else torch.float32
                self.register_buffer(f"{name}_{level}", torch.empty(0, dtype=dtype))

    @property
    def built(self) -> bool:
        xyz: Tensor = self.xyz
        return xyz.numel() > 0

    def set(self, xyz: Tensor, topo: PointNet2Topology) -> None:
        self.xyz = xyz.detach().clone()
        for name in PointNet2Topology.FIELDS:
            values = getattr(topo, name)
            for level in range(self.n_levels):
                value = values[level] if level < len(values) else torch.empty(0)
                setattr(self, f"{name}_{level}", value.detach().clone())

    def get(self) -> PointNet2Topology:
        if not self.built:
            raise RuntimeError("topology not built: call build_topology(canonical_xyz) first")
        return PointNet2Topology(
            *[[getattr(self, f"{name}_{lv}") for lv in range(self.n_levels)] for name in PointNet2Topology.FIELDS]
        )

    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        for name, buf in list(self._buffers.items()):
            key = prefix + name
            if buf is not None and key in state_dict and state_dict[key].shape != buf.shape:
                self._buffers[name] = torch.empty_like(state_dict[key], device=buf.device, dtype=buf.dtype)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )


class SetAbstraction(nn.Module):
    """One single-scale SA level on precomputed grouping: gather neighbours, optionally concatenate their relative
    canonical xyz (PointNet++ `use_xyz`), shared MLP, max-pool over the neighbourhood.

    features: (B, N_prev, C) → (B, npoint, mlp[-1]) given group_idx (T, npoint, K) and rel_xyz (T, npoint, K, 3).
    """

    def __init__(self, in_ch: int, spec: SALayerSpec, use_xyz: bool) -> None:
        super().__init__()
        self.spec = spec
        self.use_xyz = use_xyz
        self.mlp = SharedMLP(in_ch + (3 if use_xyz else 0), spec.mlp)
        self.out_ch = self.mlp.out_ch

    def forward(self, features: Tensor, group_idx: Tensor, rel_xyz: Tensor) -> Tensor:
        grouped = ops.group_points(features, group_idx)  # (B, M, K, C)
        if self.use_xyz:
            rel = ops.match_batch(rel_xyz, grouped.shape[0]).to(grouped.dtype)
            grouped = torch.cat([rel, grouped], dim=-1)
        return self.mlp(grouped).amax(dim=-2)


class FeaturePropagation(nn.Module):
    """PointNet++ FP layer: three-NN interpolate coarse features to the finer level, concatenate the finer level's
    own features (skip), shared MLP.

    coarse: (B, M, C), skip: (B, N, Cs) or None, idx/weight: (T, N, 3) → (B, N, mlp[-1]).
    """

    def __init__(self, in_ch: int, skip_ch: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.mlp = SharedMLP(in_ch + skip_ch, widths)
        self.out_ch = self.mlp.out_ch

    def forward(self, coarse: Tensor, skip: Tensor | None, idx: Tensor, weight: Tensor) -> Tensor:
        x = ops.three_interpolate(coarse, idx, weight.to(coarse.dtype))
        if skip is not None:
            x = torch.cat([x, skip], dim=-1)
        return self.mlp(x)


class PointNet2(nn.Module):
    """Single-scale PointNet++ over precomputed topology: SA levels, then (if `fp_mlps`) FP layers back to level 0.

    forward(features (B, N, in_ch), topo) → per-point features (B, N, fp_mlps[-1][-1]) with FP layers, else the
    last SA level's features (B, npoint_L, sa[-1].mlp[-1]).
    """

    def __init__(
        self,
        in_ch: int,
        sa: tuple[SALayerSpec, ...],
        fp_mlps: tuple[tuple[int, ...], ...] | None,
        use_xyz: bool,
    ) -> None:
        super().__init__()
        self.specs = sa
        self.sa = nn.ModuleList()
        widths = [in_ch]
        for spec in sa:
            layer = SetAbstraction(widths[-1], spec, use_xyz)
            self.sa.append(layer)
            widths.append(layer.out_ch)
        self.fp = nn.ModuleList()
        if fp_mlps is not None:
            if len(fp_mlps) != len(sa):
                raise ValueError("need one FP layer per SA level")
            coarse = widths[-1]
            for j, mlp in enumerate(fp_mlps):  # deepest first
                level = len(sa) - 1 - j  # target level
                layer = FeaturePropagation(coarse, widths[level], mlp)
                self.fp.append(layer)
                coarse = layer.out_ch
        self.out_ch = self.fp[-1].out_ch if fp_mlps is not None else widths[-1]

    def forward(self, features: Tensor, topo: PointNet2Topology) -> Tensor:
        levels = [features]
        for i, layer in enumerate(self.sa):
            levels.append(layer(levels[-1], topo.group_idx[i], topo.rel_xyz[i]))
        if len(self.fp) == 0:
            return levels[-1]
        x = levels[-1]
        for j, layer in enumerate(self.fp):
            level = len(self.sa) - 1 - j
            x = layer(x, levels[level], topo.interp_idx[level], topo.interp_weight[level])
        return x


class PointNet2LocalEncoder(nn.Module):
    """Local pose encoder E_d: PointNet++ on the canonical body vertices with cat(canonical xyz, posed xyz) as the
    per-point features; grouping on canonical xyz; FP layers return one code per vertex.

    build_topology(canonical_xyz (V, 3) or (T, V, 3)) once per subject; then
    forward(posed_xyz (B, V, 3)) → pose codes (B, V, cfg.out_dim) uses only gathers and MLPs.
    forward(posed_xyz, canonical_xyz (B or 1, V, 3)) groups on the given canonical points instead (not stored).
    """

    def __init__(self, cfg: LocalEncoderConfig) -> None:
        super().__init__()
        if cfg.in_features != 6:
            raise ValueError("the local encoder's features are cat(canonical xyz, posed xyz): in_features must be 6")
        self.cfg = cfg
        self.net = PointNet2(cfg.in_features, cfg.sa, cfg.fp_mlps, cfg.use_xyz)
        self.topology = TopologyBuffers(len(cfg.sa))
        self.out_dim = self.net.out_ch

    def build_topology(self, canonical_xyz: Tensor) -> None:
        """Compute and store the grouping of the canonical vertices: (V, 3) or (T, V, 3), T = 1 or one per batch."""
        xyz = canonical_xyz.unsqueeze(0) if canonical_xyz.dim() == 2 else canonical_xyz
        xyz = xyz.to(device=self.topology.xyz.device, dtype=torch.float32)
        self.topology.set(xyz, compute_topology(xyz, self.cfg.sa, with_interp=True))

    def forward(self, posed_xyz: Tensor, canonical_xyz: Tensor | None = None) -> Tensor:
        ops._check_points("posed_xyz", posed_xyz)
        if canonical_xyz is None:
            topo = self.topology.get()
            canonical: Tensor = self.topology.xyz
        else:
            canonical = canonical_xyz.unsqueeze(0) if canonical_xyz.dim() == 2 else canonical_xyz
            topo = compute_topology(canonical, self.cfg.sa, with_interp=True)
        b = posed_xyz.shape[0]
        if canonical.shape[1] != posed_xyz.shape[1]:
            raise ValueError(f"posed_xyz has {posed_xyz.shape[1]} vertices, canonical has {canonical.shape[1]}")
        canonical = ops.match_batch(canonical, b).to(posed_xyz.dtype)
        return self.net(torch.cat([canonical, posed_xyz], dim=-1), topo)


class SELayer1d(nn.Module):
    """Squeeze-and-excitation over points: x (B, N, C) · sigmoid(FC(ReLU(FC(mean_N x)))) (FCs without bias)."""

    def __init__(self, channels: int, reduction: int) -> None:
        super().__init__()
        hidden = max(1, channels // reduction)
        self.fc = nn.Sequential(
            nn.Linear(channels, hidden, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, channels, bias=False),
            nn.Sigmoid(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x * self.fc(x.mean(dim=-2)).unsqueeze(-2)


def _head_norm(kind: str, channels: int) -> nn.Module:
    """The norm of a pooled (B, C) code: BatchNorm1d over the batch, GroupNorm over channel groups (8 when C allows,
    so each group has C / 8 channels), or identity."""
    if kind == "batch":
        return nn.BatchNorm1d(channels)
    if kind == "group":
        return nn.GroupNorm(8 if channels % 8 == 0 else 1, channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"head norm must be 'batch', 'group' or 'none', got {kind!r}")


class GlobalPointNet(nn.Module):
    """Global PointNet (SpareNet's PointNetfeat): per-point Linear+BN(+SE)+ReLU for all but the last width, Linear+BN
    for the last, max-pool over points, then Linear + `head_norm` + ReLU.

    x: (B, N, in_ch) → (B, out_ch). head_norm "batch" (official) normalises each channel of the pooled code over the
    B items of the batch: in training that needs B ≥ 2, and at B = 2 every channel becomes ±1 (after the ReLU a binary
    code) while evaluation (running statistics) sees continuous values; "group" (GroupNorm over the item's own
    channels) and "none" are the same function in training and evaluation.
    """

    def __init__(
        self,
        in_ch: int,
        widths: tuple[int, ...],
        out_ch: int,
        use_se: bool,
        se_reduction: int,
        head_norm: str = "batch",
    ) -> None:
        super().__init__()
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        self.ses = nn.ModuleList()
        for i, w in enumerate(widths):
            self.linears.append(nn.Linear(in_ch, w))
            self.norms.append(nn.BatchNorm1d(w))
            last = i == len(widths) - 1
            self.ses.append(SELayer1d(w, se_reduction) if use_se and not last else nn.Identity())
            in_ch = w
        self.head = nn.Sequential(nn.Linear(in_ch, out_ch), _head_norm(head_norm, out_ch), nn.ReLU(inplace=True))
        self.out_ch = out_ch

    def forward(self, x: Tensor) -> Tensor:
        b, n, _ = x.shape
        for i, (lin, bn, se) in enumerate(zip(self.linears, self.norms, self.ses, strict=True)):
            y = bn(lin(x).reshape(b * n, -1)).reshape(b, n, -1)
            x = y if i == len(self.linears) - 1 else torch.relu(se(y))
        return self.head(x.amax(dim=1))


class PartPoseEncoder(nn.Module):
    """Structure-aware pose encoder E_g of the generator.

    Condition points per part: cond (B, P, n, 9) = [canonical xyz, posed xyz, posed normal] for the P leg parts
    (left/right upper/lower leg). One PointNet++ (weights shared by the parts, as in the official code) groups on the
    canonical xyz with the posed xyz + normal as features, and is max-pooled to one part code; a global PointNet runs on
    all P·n posed points (xyz + normal). style[b, p] = cat(part code (part_dim), global code (global_out)).

    build_topology(canonical (P, n, 3)) once if the condition points are fixed per subject; then
    forward(cond) → styles (B, P, style_dim) ignores cond[..., :3] and uses the stored grouping. Without a stored
    topology (or with recompute_topology=True) the grouping is computed from cond[..., :3] on every call.
    """

    def __init__(self, cfg: PartEncoderConfig) -> None:
        super().__init__()
        if cfg.in_features != 6:
            raise ValueError("the part encoder's features are posed xyz + posed normal: in_features must be 6")
        self.cfg = cfg
        self.part_net = PointNet2(cfg.in_features, cfg.sa, None, cfg.use_xyz)
        self.global_net = GlobalPointNet(
            cfg.in_features, cfg.global_mlp, cfg.global_out, cfg.use_se, cfg.se_reduction, cfg.global_norm
        )
        self.topology = TopologyBuffers(len(cfg.sa))
        self.style_dim = self.part_net.out_ch + self.global_net.out_ch

    def build_topology(self, canonical_xyz: Tensor) -> None:
        """Store the grouping of fixed canonical condition points: (P, n, 3) (or (S·P, n, 3) for S subjects)."""
        xyz = canonical_xyz.to(device=self.topology.xyz.device, dtype=torch.float32)
        if xyz.dim() != 3 or xyz.shape[0] % self.cfg.n_parts != 0:
            raise ValueError(f"canonical_xyz: expected ({self.cfg.n_parts}·S, n, 3), got {tuple(xyz.shape)}")
        self.topology.set(xyz, compute_topology(xyz, self.cfg.sa, with_interp=False))

    def encode_parts(self, cond: Tensor, recompute_topology: bool = False) -> Tensor:
        """cond (B, P, n, 9) → part codes (B, P, part_dim)."""
        b, p, n, c = cond.shape
        flat = cond.reshape(b * p, n, c)
        if self.topology.built and not recompute_topology:
            topo = self.topology.get()
        else:
            topo = compute_topology(flat[..., :3], self.cfg.sa, with_interp=False)
        feats = self.part_net(flat[..., 3:9], topo)  # (B·P, npoint_L, part_dim)
        return feats.amax(dim=1).reshape(b, p, -1)

    def encode_global(self, cond: Tensor) -> Tensor:
        """cond (B, P, n, 9) → global code (B, global_out) from all posed points (xyz + normal)."""
        b, p, n, _ = cond.shape
        return self.global_net(cond[..., 3:9].reshape(b, p * n, 6))

    def forward(self, cond: Tensor, recompute_topology: bool = False) -> Tensor:
        if cond.dim() != 4 or cond.shape[1] != self.cfg.n_parts or cond.shape[-1] != 9:
            raise ValueError(f"cond: expected (B, {self.cfg.n_parts}, n, 9), got {tuple(cond.shape)}")
        parts = self.encode_parts(cond, recompute_topology)
        glob = self.encode_global(cond)
        return torch.cat([parts, glob.unsqueeze(1).expand(-1, parts.shape[1], -1)], dim=-1)
