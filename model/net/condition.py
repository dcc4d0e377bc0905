"""The generator's condition (paper Sec. 3.3): points on the 4 leg parts with [canonical xyz, posed xyz, posed normal],
the pool of pre-sampled point sets they come from, and the flip augmentation, for `model.net.freecloth`.

Sample sets. The official code re-samples 2048 points per part on every item (area-weighted faces with replacement,
uniform barycentrics). Here the ``shards`` artifact holds a pool of K such sets drawn once (area-uniform on each
part's surface, distinct points; `pipeline.stages.shards.leg_condition_pool`) and the part encoder's grouping of
every set is computed once when the model is built; training draws one set per item (`model.train.loop`), so the
per-item variation costs only gathers. Set 0 is used at evaluation.

Flips (`ModelConfig.flip`, per batch element):
* "posed-x" (official): negate x of the posed xyz and posed normals of the condition (the canonical xyz, which only
  the grouping sees, stays), generate, negate x of the generated points and normals. Each part keeps its slot.
* "mirror-swap" (pre-issue-11, `tiny`): mirror canonical and posed xyz and normals *and* swap the left/right parts
  (slot "upper leg L" receives the mirrored right upper leg, which now lies at +x like a left leg), generate, negate
  x back. The flipped frame is then a plausible frame of the mirrored person and the generator's part → primitive
  assignment keeps its meaning. No grouping is recomputed: FPS, ball query and three-NN depend on pairwise distances
  only, which a reflection preserves, so the mirrored right leg (point order kept) reuses the right leg's stored
  grouping (relative xyz negated in x). Measured worse on NML than "posed-x" (README "Presets").
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.net.encoders import PointNet2Topology
from model.net.surface import bary_interpolate, blend_corners, corner_values
from pipeline.body.parts import LEG_PARTS, Part

__all__ = ["FLIP_SWAP", "condition_rows", "flip_condition", "gather_condition", "select_topology"]


def _mirror_part(part: Part) -> Part:
    name = part.name
    if name.endswith("_L"):
        return Part[name[:-2] + "_R"]
    if name.endswith("_R"):
        return Part[name[:-2] + "_L"]
    return part


# Slot permutation of the mirror-swap flip: flipped slot p holds the mirror of part FLIP_SWAP[p] (LEG_PARTS order).
FLIP_SWAP: tuple[int, ...] = tuple(LEG_PARTS.index(_mirror_part(p)) for p in LEG_PARTS)
_POSED_X = (3, 6)  # condition channels negated by the official flip: x of posed xyz and of posed normal
_ALL_X = (0, 3, 6)  # and by the mirror: x of canonical xyz too


def flip_condition(cond: Tensor, flip: Tensor | None = None, mode: str = "mirror-swap") -> Tensor:
    """Flip the generator condition (see the module docstring).

    cond: (B, P, L, 9) = [canonical xyz, posed xyz, posed normal] in LEG_PARTS order; flip: (B,) bool, None = all;
    mode: "mirror-swap" or "posed-x". Returns (B, P, L, 9); rows with flip False are unchanged. Both modes are
    involutions: flip_condition(flip_condition(c)) == c.
    """
    if cond.dim() != 4 or cond.shape[1] != len(FLIP_SWAP) or cond.shape[-1] != 9:
        raise ValueError(f"cond: expected (B, {len(FLIP_SWAP)}, L, 9), got {tuple(cond.shape)}")
    if mode not in ("mirror-swap", "posed-x"):
        raise ValueError(f"flip mode must be 'mirror-swap' or 'posed-x', got {mode!r}")
    sign = torch.ones(9, dtype=cond.dtype, device=cond.device)
    sign[list(_ALL_X if mode == "mirror-swap" else _POSED_X)] = -1.0
    flipped = (cond[:, list(FLIP_SWAP)] if mode == "mirror-swap" else cond) * sign
    if flip is None:
        return flipped
    return torch.where(flip.to(cond.device).view(-1, 1, 1, 1), flipped, cond)


def gather_condition(
    verts: Tensor,
    corners: Tensor,
    bary: Tensor,
    canonical: Tensor,
    sets: Tensor,
    vertex_normals: Tensor | None,
) -> Tensor:
    """The condition of a batch from the posed mesh only (no LBS transform).

    verts (B, V, 3) posed vertices; corners (K, P, L, 3) int64 vertex ids, bary (K, P, L, 3) and canonical
    (K, P, L, 3) of the K sample sets; sets (B,) int64 the set of each item; vertex_normals (B, V, 3) → normals
    interpolated from them, or None → the posed triangle's normal (official). Returns (B, P, L, 9) = [canonical xyz,
    posed xyz, posed normal].
    """
    b = verts.shape[0]
    _, p, n_leg, _ = corners.shape
    c = corners.index_select(0, sets).reshape(b, p * n_leg, 3)
    w = bary.index_select(0, sets).reshape(b, p * n_leg, 3).to(verts.dtype)
    tri = corner_values(verts, c)  # (3, B, Q, 3): the corners once, for the posed point and the face normal
    out = verts.new_empty(b, p * n_leg, 9)  # written in place: no concatenation copy
    out[..., :3] = canonical.index_select(0, sets).reshape(b, p * n_leg, 3)
    out[..., 3:6] = blend_corners(tri, w)
    if vertex_normals is not None:
        normal = bary_interpolate(vertex_normals, c, w)
    else:
        normal = torch.linalg.cross(tri[1] - tri[0], tri[2] - tri[0], dim=-1)
    # F.normalize's division, written into the slice
    out[..., 6:] = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return out.view(b, p, n_leg, 9)


def condition_rows(
    sets: Tensor, flip: Tensor | None, mode: str, n_parts: int, swap: Tensor
) -> tuple[Tensor, Tensor | None]:
    """Which stored grouping each (item, part) slot uses: rows (B·P,) int64 into the K·P stored part clouds (set ·
    P + part, the part swapped by `swap` (P,) on mirror-swap-flipped items), and the (B·P,) bool mask of slots whose
    relative xyz is mirrored (None when none is)."""
    b = sets.shape[0]
    part = torch.arange(n_parts, device=sets.device).expand(b, n_parts)
    mirrored = None
    if flip is not None and mode == "mirror-swap":
        f = flip.to(sets.device).view(b, 1).expand(b, n_parts)
        part = torch.where(f, swap.to(sets.device).expand(b, n_parts), part)
        mirrored = f.reshape(-1)
    return (sets.view(b, 1) * n_parts + part).reshape(-1), mirrored


def select_topology(base: PointNet2Topology, rows: Tensor, mirrored: Tensor | None) -> PointNet2Topology:
    """The stored grouping of the slots `rows` (B·P,), relative xyz negated in x where `mirrored` (B·P,) bool."""

    def pick(ts: list[Tensor]) -> list[Tensor]:
        return [t[rows] if t.numel() else t for t in ts]  # interpolation entries are empty (no FP layers)

    rel = pick(base.rel_xyz)
    if mirrored is not None:
        sign = torch.tensor([-1.0, 1.0, 1.0], device=rows.device)
        rel = [torch.where(mirrored.view(-1, *([1] * (r.dim() - 1))), r * sign.to(r.dtype), r) for r in rel]
    return PointNet2Topology(
        centre_idx=pick(base.centre_idx),
        cumulative_idx=pick(base.cumulative_idx),
        group_idx=pick(base.group_idx),
        rel_xyz=rel,
        interp_idx=pick(base.interp_idx),
        interp_weight=pick(base.interp_weight),
    )
