"""The posed body surface in torch, for `model.net.freecloth`: barycentric blends of per-vertex values, per-point LBS
transforms corrected onto the posed mesh, applying them to points and normals, and area-weighted vertex normals of a
batch of meshes (the numpy counterparts live in `pipeline.body.geometry` / `pipeline.body.points`). All batched over a
leading B and differentiable.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "apply_transform",
    "bary_interpolate",
    "blend_corners",
    "blend_transforms",
    "corner_values",
    "mesh_vertex_normals",
    "point_transforms",
    "rotate_normals",
]


def corner_values(values: Tensor, corners: Tensor) -> Tensor:
    """The per-vertex values at each point's three corners, with a different point set per batch item: values
    (B, V, C), corners (B, Q, 3) int64 vertex ids → (3, B, Q, C), corner k's values contiguous in [k]. One
    index_select over the vertex-major (V·B, C) rows (no copy for a (B, V, C) view of (V, B, C) storage, as
    `model.train.data.skin_vertices` gives), cheaper on CPU than gathers along dim 1 of a strided (B, V, C) tensor.
    Differentiable w.r.t. values."""
    b, v, c = values.shape
    rows = values.transpose(0, 1).reshape(v * b, c)
    item = torch.arange(b, device=corners.device).view(1, b, 1)
    idx = corners.permute(2, 0, 1) * b + item  # (3, B, Q)
    return rows.index_select(0, idx.reshape(-1)).view(3, *corners.shape[:2], c)


def blend_corners(tri: Tensor, bary: Tensor) -> Tensor:
    """Σ_k bary[..., k] · tri[k]: tri (3, B, Q, C) from `corner_values`, bary (B, Q, 3) → (B, Q, C)."""
    w = bary.to(tri.dtype)
    return (tri[0] * w[..., 0:1]).addcmul_(tri[1], w[..., 1:2]).addcmul_(tri[2], w[..., 2:3])


def bary_interpolate(values: Tensor, corners: Tensor, bary: Tensor) -> Tensor:
    """Barycentric blend of per-vertex values: values (B, V, C), corners (Q, 3) int64 vertex ids, bary (Q, 3)
    → (B, Q, C) = Σ_k bary[:, k] · values[:, corners[:, k]] (may be a non-contiguous view). Differentiable w.r.t.
    values. Per-item points: corners and bary (B, Q, 3) → the blend of `corner_values`.

    On CPU it is one sparse (Q, V) x (V, B·C) product on the vertex-major values (free for a (B, V, C) view of
    (V, B, C) storage, as `model.train.data.skin_vertices` gives; else one transpose copy), because three gathers
    along dim 1 of a (B, V, C) tensor are slow there: scipy's CSR product when no gradient is asked for (faster than
    torch's on one core; benchmarks/loader.py times what uses it), torch's sparse CSR one when it is. Elsewhere, and
    for reduced precision, the gathers."""
    b, v, c = values.shape
    if corners.dim() == 3:
        return blend_corners(corner_values(values, corners), bary)
    # traced (ONNX export): the gathers, which a graph can hold (scipy's product would be folded into a constant)
    if values.device.type == "cpu" and values.dtype in (torch.float32, torch.float64) and not torch.jit.is_tracing():
        q = corners.shape[0]
        dense = values.transpose(0, 1).reshape(v, b * c)
        if not (torch.is_grad_enabled() and values.requires_grad):
            w = bary.detach().reshape(-1).to(values.dtype).numpy()
            blend = scipy.sparse.csr_matrix((w, corners.reshape(-1).numpy(), np.arange(0, 3 * q + 1, 3)), shape=(q, v))
            return torch.from_numpy(blend @ dense.numpy()).view(q, b, c).transpose(0, 1)
        with warnings.catch_warnings():  # torch flags its CSR layout "beta"; CSR @ dense (+ its backward) is exact
            warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta", UserWarning)
            blend = torch.sparse_csr_tensor(
                torch.arange(0, 3 * q + 1, 3, device=values.device),
                corners.reshape(-1),
                bary.reshape(-1).to(values.dtype),
                (q, v),
                check_invariants=False,
            )
        return (blend @ dense).view(q, b, c).transpose(0, 1)
    out = values.index_select(1, corners[:, 0]) * bary[:, 0:1].to(values.dtype)
    for k in (1, 2):
        out = out + values.index_select(1, corners[:, k]) * bary[:, k : k + 1].to(values.dtype)
    return out


def blend_transforms(
    verts_xyz: Tensor, verts_transform: Tensor, corners: Tensor, bary: Tensor
) -> tuple[Tensor, Tensor]:
    """Posed surface points and their blended LBS rotations: verts_xyz (B, V, 3); verts_transform (B, V, 3, 4) (or
    (B, V, 4, 4)); corners (Q, 3) int64; bary (Q, 3) → (posed (B, Q, 3) = Σ b_k v_k, R (B, Q, 3, 3) = Σ b_k R_k).
    What the model needs: a canonical offset r lands at posed + R r (`point_transforms` gives the equivalent T_i)."""
    b, v = verts_transform.shape[:2]
    posed = bary_interpolate(verts_xyz, corners, bary)
    # all 12 channels, then R sliced: a free view of (B, V, 3, 4) in either memory order; picking the 9 rotation
    # channels first costs a copy and saved nothing on batch-major input (measured)
    rows = verts_transform[..., :3, :].reshape(b, v, 12)
    rot = bary_interpolate(rows, corners, bary).view(b, -1, 3, 4)[..., :3]
    return posed, rot


def point_transforms(
    verts_xyz: Tensor, verts_transform: Tensor, corners: Tensor, bary: Tensor, canonical: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-point LBS transforms of surface points, corrected so that they map the canonical points onto the mesh.

    As `blend_transforms`, plus canonical (Q, 3) the canonical points p_c = Σ b_k v^c_k. Returns (posed (B, Q, 3),
    rotation R (B, Q, 3, 3), translation t (B, Q, 3) = posed − R p_c), so that R p_c + t = posed.
    """
    posed, rot = blend_transforms(verts_xyz, verts_transform, corners, bary)
    return posed, rot, _translation(rot, posed, canonical)


def _translation(rot: Tensor, posed: Tensor, canonical: Tensor) -> Tensor:
    """t = posed - R p_c: rot (B, Q, 3, 3), posed (B, Q, 3), canonical (Q, 3) → (B, Q, 3). Three multiply-adds over
    R's columns: they keep the blends' (Q, B) memory order, where an einsum on the strided view costs about twice as
    much; the sums in place, into one buffer."""
    pc = canonical.to(rot.dtype)
    rp = rot[..., 0] * pc[:, 0:1]
    rp.addcmul_(rot[..., 1], pc[:, 1:2]).addcmul_(rot[..., 2], pc[:, 2:3])
    return posed - rp


def apply_transform(rot: Tensor, trans: Tensor, points: Tensor) -> Tensor:
    """x = R p + t: rot (B, Q, 3, 3), trans (B, Q, 3), points (Q, 3) or (B, Q, 3) → (B, Q, 3)."""
    if points.dim() == 2:
        return torch.einsum("bqij,qj->bqi", rot, points) + trans
    return torch.einsum("bqij,bqj->bqi", rot, points) + trans


def rotate_normals(rot: Tensor, normals: Tensor) -> Tensor:
    """normalise(R n): rot (B, Q, 3, 3), normals (Q, 3) or (B, Q, 3) → (B, Q, 3) unit vectors."""
    eq = "bqij,qj->bqi" if normals.dim() == 2 else "bqij,bqj->bqi"
    return F.normalize(torch.einsum(eq, rot, normals), dim=-1)


def mesh_vertex_normals(verts_xyz: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals of a batch of meshes: verts_xyz (B, V, 3), faces (F, 3) int64 → (B, V, 3)
    (as `pipeline.body.geometry.vertex_normals`, in torch)."""
    b, v, _ = verts_xyz.shape
    x = verts_xyz.transpose(0, 1).reshape(v, b * 3)  # vertex-major: gathers and scatters move whole rows
    t0, t1, t2 = (x.index_select(0, faces[:, k]).view(-1, b, 3) for k in range(3))
    n = torch.linalg.cross(t1 - t0, t2 - t0, dim=-1).reshape(-1, b * 3)
    acc = x.new_zeros(v, b * 3)
    for k in range(3):
        if torch.jit.is_tracing():  # ONNX has no index_add with repeated indices; ScatterElements(add) sums the same
            acc = acc.scatter_add(0, faces[:, k : k + 1].expand(-1, b * 3), n)
        else:
            acc = acc.index_add(0, faces[:, k], n)
    return F.normalize(acc.view(v, b, 3).transpose(0, 1), dim=-1)
