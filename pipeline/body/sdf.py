"""Signed distance to a closed triangle mesh (negative inside) with warp on the CPU, and a torch autograd wrapper.

The sign comes from warp's fast winding number by default (robust where a posed body self-intersects, e.g.
touching thighs; sign="normal" is faster, for meshes that do not), the distance from warp's BVH closest-point
query. Warp meshes are cached per topology and refitted when only the vertices change, so repeated queries against
the same (or a re-posed) body do not rebuild the BVH.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Any, Literal

import numpy as np
import torch

Sign = Literal["winding", "normal"]

_wp: Any = None
_kernels: dict[str, Any] = {}
_CACHE_SIZE = 16
_mesh_cache: OrderedDict[tuple[str, int], _WarpMesh] = OrderedDict()


def warp_module() -> Any:
    """Import and initialise warp quietly (no banner), once; build the two query kernels."""
    global _wp
    if _wp is None:
        import warp as wp

        wp.config.quiet = True  # warp < 1.10; from 1.10 on the banner follows log_level
        wp.config.log_level = wp.LOG_WARNING
        _init_silently(wp)

        def make_kernel(winding: bool) -> Any:
            @wp.kernel(module="unique", enable_backward=False)
            def sdf_kernel(
                mesh: wp.uint64,
                points: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
                sdf: wp.array(dtype=float),  # type: ignore[valid-type]
                closest: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
                face: wp.array(dtype=wp.int32),  # type: ignore[valid-type]
            ):
                tid = wp.tid()
                p = points[tid]
                if wp.static(winding):
                    q = wp.mesh_query_point_sign_winding_number(mesh, p, 1.0e6, 2.0, 0.5)
                else:
                    q = wp.mesh_query_point_sign_normal(mesh, p, 1.0e6)
                if q.result:
                    c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
                    sdf[tid] = q.sign * wp.length(p - c)
                    closest[tid] = c
                    face[tid] = q.face
                else:
                    sdf[tid] = 1.0e6
                    closest[tid] = p
                    face[tid] = -1

            return sdf_kernel

        _kernels["winding"], _kernels["normal"] = make_kernel(True), make_kernel(False)
        _wp = wp
    return _wp


def sdf_kernels() -> list[Any]:
    """The two query kernels (winding-number and normal sign), built on first call."""
    warp_module()
    return [_kernels["winding"], _kernels["normal"]]


def _init_silently(wp: Any) -> None:
    """wp.init() with the native library's 'no CUDA driver' notice (written to fd 2) suppressed."""
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class _WarpMesh:
    """A warp mesh (with winding-number support) that refits in place when its vertices change."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        wp = warp_module()
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32).copy()
        self._points = wp.array(self.vertices, dtype=wp.vec3, device="cpu")
        self._indices = wp.array(self.faces.reshape(-1), dtype=wp.int32, device="cpu")
        self.mesh = wp.Mesh(points=self._points, indices=self._indices, support_winding_number=True)

    def update(self, vertices: np.ndarray) -> None:
        """vertices: (V, 3); refit the BVH (and winding-number data) if they differ from the current ones."""
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        if v.shape != self.vertices.shape:
            raise ValueError(f"vertices {v.shape} do not match the mesh's {self.vertices.shape}")
        if np.array_equal(v, self.vertices):
            return
        self.vertices = v.copy()
        self._points.numpy()[:] = self.vertices
        self.mesh.refit()

    def query(self, points: np.ndarray, sign: Sign = "winding") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points: (M, 3) -> sdf (M,) float32, closest (M, 3) float32, face (M,) int32."""
        wp = warp_module()
        p = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        m = p.shape[0]
        sdf = np.empty(m, dtype=np.float32)
        closest = np.empty((m, 3), dtype=np.float32)
        face = np.empty(m, dtype=np.int32)
        if m == 0:
            return sdf, closest, face
        wp_p = wp.array(p, dtype=wp.vec3, device="cpu")
        wp_sdf = wp.empty(m, dtype=float, device="cpu")
        wp_c = wp.empty(m, dtype=wp.vec3, device="cpu")
        wp_f = wp.empty(m, dtype=wp.int32, device="cpu")
        wp.launch(_kernels[sign], dim=m, inputs=[self.mesh.id, wp_p], outputs=[wp_sdf, wp_c, wp_f], device="cpu")
        sdf[:] = wp_sdf.numpy()
        closest[:] = wp_c.numpy()
        face[:] = wp_f.numpy()
        return sdf, closest, face


def _faces_key(faces: np.ndarray) -> str:
    f = np.ascontiguousarray(faces, dtype=np.int32)
    return hashlib.sha1(f.tobytes() + str(f.shape).encode()).hexdigest()


def _cached_mesh(vertices: np.ndarray, faces: np.ndarray, slot: int = 0) -> _WarpMesh:
    """The cached warp mesh for this topology (and slot, for batches of bodies), refitted to `vertices`."""
    key = (_faces_key(faces), slot)
    mesh = _mesh_cache.get(key)
    if mesh is None or mesh.vertices.shape != np.shape(vertices):
        mesh = _WarpMesh(vertices, faces)
        _mesh_cache[key] = mesh
        while len(_mesh_cache) > _CACHE_SIZE:
            _mesh_cache.popitem(last=False)
    else:
        _mesh_cache.move_to_end(key)
        mesh.update(vertices)
    return mesh


def signed_distance(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, sign: Sign = "winding"
) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of query points to a closed triangle mesh, negative inside.

    points: (M, 3), vertices: (V, 3), faces: (F, 3) int -> sdf (M,) float32, closest (M, 3) float32 (the closest
    surface point). Reuses a cached warp mesh for these faces (refitted if the vertices changed).
    sign: "winding" (fast winding number: right where the posed body intersects itself) or "normal" (angle-weighted
    pseudo-normal of the closest feature: ~1.6x faster, right only for a non-self-intersecting mesh).
    """
    sdf, closest, _ = _cached_mesh(vertices, faces).query(points, sign)
    return sdf, closest


def _sdf_grad(points: np.ndarray, sdf: np.ndarray, closest: np.ndarray, face_n: np.ndarray) -> np.ndarray:
    """Gradient of the signed distance: (p - c) / sdf (unit, pointing outward), the face normal at the surface."""
    d = points - closest
    dist = np.linalg.norm(d, axis=1)
    ok = dist > 1e-7
    grad = np.where(ok[:, None], d / np.where(ok, dist, 1.0)[:, None] * np.sign(sdf)[:, None], face_n)
    return grad.astype(np.float32)


class _SDFFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, points: torch.Tensor, sdf_module: BodySDF) -> torch.Tensor:  # type: ignore[override]
        sdf, grad = sdf_module._query(points.detach())
        ctx.save_for_backward(grad.to(points.dtype))
        return sdf.to(points.dtype)

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return grad_out.unsqueeze(-1) * grad, None


class BodySDF(torch.nn.Module):
    """Signed distance to one body, or to a batch of B bodies sharing a topology, as a differentiable torch op.

    BodySDF(vertices (V, 3) or (B, V, 3), faces (F, 3))(points) -> sdf: points (M, 3) -> (M,) for one body;
    (B, M, 3) -> (B, M) for B bodies (points[b] against body b). The gradient w.r.t. the points is the unit vector
    from the closest surface point, pointing outward (sign-corrected); the body itself receives no gradient.
    `set_vertices` re-poses the body (BVH refit, no rebuild). sign: as in `signed_distance`.
    """

    def __init__(
        self, vertices: np.ndarray | torch.Tensor, faces: np.ndarray | torch.Tensor, sign: Sign = "winding"
    ) -> None:
        super().__init__()
        self.sign: Sign = sign
        self.faces = np.ascontiguousarray(_to_numpy(faces), dtype=np.int32)
        self._meshes: list[_WarpMesh] = []
        self.set_vertices(vertices)

    def set_vertices(self, vertices: np.ndarray | torch.Tensor) -> None:
        """vertices: (V, 3) or (B, V, 3); refits the cached warp meshes (rebuilds only if B or V changes)."""
        v = _to_numpy(vertices).astype(np.float32)
        self.batched = v.ndim == 3
        v = v if self.batched else v[None]
        if len(self._meshes) != v.shape[0] or self._meshes[0].vertices.shape != v.shape[1:]:
            self._meshes = [_WarpMesh(vb, self.faces) for vb in v]
        else:
            for mesh, vb in zip(self._meshes, v, strict=True):
                mesh.update(vb)

    def _query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        p = points.cpu().numpy().astype(np.float32)
        p = p if self.batched else p[None]
        if p.ndim != 3 or p.shape[0] != len(self._meshes) or p.shape[-1] != 3:
            want = "(B, M, 3)" if self.batched else "(M, 3)"
            raise ValueError(
                f"BodySDF: points must be {want} for {len(self._meshes)} bodies, got {tuple(points.shape)}"
            )
        sdf = np.empty(p.shape[:2], dtype=np.float32)
        grad = np.empty(p.shape, dtype=np.float32)
        for b, mesh in enumerate(self._meshes):
            s, c, f = mesh.query(p[b], self.sign)
            tri = mesh.vertices[self.faces[np.maximum(f, 0)]]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
            sdf[b], grad[b] = s, _sdf_grad(p[b], s, c, n)
        if not self.batched:
            sdf, grad = sdf[0], grad[0]
        return torch.from_numpy(sdf).to(points.device), torch.from_numpy(grad).to(points.device)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points: (M, 3) or (B, M, 3) float tensor -> signed distances (M,) or (B, M), differentiable in points."""
        return _SDFFunction.apply(points, self)  # type: ignore[no-any-return]


def _to_numpy(x: np.ndarray | torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
