"""Per-frame quality checks of a simulated garment (GarmentCodeData-style): penetration into the body, body-cloth
and cloth-cloth intersections, edge stretch, NaN / explosion.

Intersections are counted per cloth edge: an edge crosses a surface when the open segment meets one of its triangles
(exact segment-triangle test, Moller-Trumbore, on the candidates of warp's BVH box query); for the cloth itself the
triangles that share a vertex with the edge are skipped (they meet it at its ends by construction).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.errors import FreeclothError
from pipeline.params import SimChecks

_kernel: Any = None


def _crossing_kernel() -> Any:
    global _kernel
    if _kernel is None:
        from pipeline.body.sdf import warp_module

        wp = warp_module()

        @wp.kernel(enable_backward=False)
        def edge_crossings(
            mesh: wp.uint64,
            tri: wp.array(dtype=wp.int32),  # type: ignore[valid-type]
            pts: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            a: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            b: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            ia: wp.array(dtype=wp.int32),  # type: ignore[valid-type]
            ib: wp.array(dtype=wp.int32),  # type: ignore[valid-type]
            out: wp.array(dtype=wp.int32),  # type: ignore[valid-type]
        ):
            tid = wp.tid()
            p = a[tid]
            d = b[tid] - p
            q = wp.mesh_query_aabb(mesh, wp.min(p, b[tid]), wp.max(p, b[tid]))
            f = int(0)  # noqa: UP018, RUF046 (warp: a mutable loop variable)
            found = int(0)  # noqa: UP018, RUF046
            while wp.mesh_query_aabb_next(q, f):
                i0 = tri[3 * f]
                i1 = tri[3 * f + 1]
                i2 = tri[3 * f + 2]
                ea = ia[tid]
                eb = ib[tid]
                if i0 == ea or i1 == ea or i2 == ea or i0 == eb or i1 == eb or i2 == eb:  # noqa: SIM109 (warp)
                    continue
                v0 = pts[i0]
                e1 = pts[i1] - v0
                e2 = pts[i2] - v0
                h = wp.cross(d, e2)
                det = wp.dot(e1, h)
                if wp.abs(det) < 1.0e-14:
                    continue
                s = p - v0
                u = wp.dot(s, h) / det
                if u < 0.0 or u > 1.0:
                    continue
                qq = wp.cross(s, e1)
                v = wp.dot(d, qq) / det
                if v < 0.0 or u + v > 1.0:
                    continue
                t = wp.dot(e2, qq) / det
                if t > 1.0e-6 and t < 1.0 - 1.0e-6:
                    found = 1
                    break
            out[tid] = found

        _kernel = edge_crossings
    return _kernel


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges of a triangle mesh. faces: (F, 3) -> (E, 2) int32 (sorted pairs, sorted rows)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0).astype(np.int32)


def edge_crossings(
    seg_a: np.ndarray,
    seg_b: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    ids_a: np.ndarray | None = None,
    ids_b: np.ndarray | None = None,
) -> np.ndarray:
    """Which segments cross a triangle mesh. seg_a, seg_b: (E, 3) segment ends; vertices (V, 3), faces (F, 3);
    ids_a, ids_b: (E,) vertex ids of the ends in that mesh (triangles containing them are skipped), or None.
    -> (E,) bool."""
    from pipeline.body.sdf import warp_module

    wp = warp_module()
    kernel = _crossing_kernel()
    n = len(seg_a)
    if n == 0 or len(faces) == 0:
        return np.zeros(n, dtype=bool)
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(np.asarray(faces).reshape(-1), dtype=np.int32)
    pts = wp.array(v, dtype=wp.vec3, device="cpu")
    idx = wp.array(f, dtype=wp.int32, device="cpu")
    mesh = wp.Mesh(points=pts, indices=idx)
    none = np.full(n, -1, dtype=np.int32)
    out = wp.zeros(n, dtype=wp.int32, device="cpu")
    wp.launch(
        kernel,
        dim=n,
        inputs=[
            mesh.id,
            idx,
            pts,
            wp.array(np.ascontiguousarray(seg_a, dtype=np.float32), dtype=wp.vec3, device="cpu"),
            wp.array(np.ascontiguousarray(seg_b, dtype=np.float32), dtype=wp.vec3, device="cpu"),
            wp.array(none if ids_a is None else np.asarray(ids_a, np.int32), dtype=wp.int32, device="cpu"),
            wp.array(none if ids_b is None else np.asarray(ids_b, np.int32), dtype=wp.int32, device="cpu"),
        ],
        outputs=[out],
        device="cpu",
    )
    return out.numpy().astype(bool)


def cloth_quality(
    cloth_vertices: np.ndarray,
    cloth_faces: np.ndarray,
    rest_lengths: np.ndarray,
    edges: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    penetration_depth: float,
) -> dict[str, float | int]:
    """Quality figures of one simulated frame.

    cloth_vertices (Vc, 3), cloth_faces (Fc, 3); edges (E, 2) and rest_lengths (E,) of the cloth; body_vertices
    (V, 3), body_faces (F, 3) the posed body. Returns {finite (0/1), max_distance (m, of a cloth vertex from the
    nearest body vertex), penetrating (vertices deeper than `penetration_depth` inside the body), min_sdf (m),
    body_crossings, self_crossings (edges), stretch_p50 / p95 / p99 / max (edge length / rest - 1), vertices,
    edges}. Counts are plain ints; lengths rounded to 0.1 mm, ratios to 1e-4.
    """
    from scipy.spatial import cKDTree

    from pipeline.body.sdf import signed_distance

    q = np.asarray(cloth_vertices, dtype=np.float64)
    out: dict[str, float | int] = {"vertices": len(q), "edges": len(edges)}
    if not np.all(np.isfinite(q)):
        out.update(finite=0, max_distance=float("inf"))
        return out
    bv = np.asarray(body_vertices, dtype=np.float32)
    dist, _ = cKDTree(bv).query(q, k=1, workers=2)
    sdf, _ = signed_distance(q.astype(np.float32), bv, body_faces)
    length = np.linalg.norm(q[edges[:, 0]] - q[edges[:, 1]], axis=1)
    stretch = length / np.maximum(rest_lengths, 1e-12) - 1.0
    qa, qb = q[edges[:, 0]], q[edges[:, 1]]
    body_x = edge_crossings(qa, qb, bv, body_faces)
    self_x = edge_crossings(qa, qb, q, cloth_faces, edges[:, 0], edges[:, 1])
    p50, p95, p99 = np.percentile(stretch, [50, 95, 99])
    out.update(
        finite=1,
        max_distance=round(float(dist.max()), 4),
        penetrating=int(np.sum(sdf < -penetration_depth)),
        min_sdf=round(float(sdf.min()), 4),
        body_crossings=int(body_x.sum()),
        self_crossings=int(self_x.sum()),
        stretch_p50=round(float(p50), 4),
        stretch_p95=round(float(p95), 4),
        stretch_p99=round(float(p99), 4),
        stretch_max=round(float(stretch.max()), 4),
    )
    return out


def check_quality(quality: dict[str, float | int], bounds: SimChecks, where: str) -> None:
    """Raise FreeclothError('<where>: <figure> <value> out of bounds (<bound>)') for the first figure outside
    `bounds` (`where` names the frame)."""
    nv, ne = max(int(quality["vertices"]), 1), max(int(quality["edges"]), 1)
    if not quality["finite"]:
        raise FreeclothError(f"{where}: cloth vertices are not finite (NaN/inf: the simulation exploded)")
    tests = (
        ("max_distance", float(quality["max_distance"]), bounds.max_distance, "m from the body (explosion)"),
        ("penetrating", float(quality["penetrating"]) / nv, bounds.max_penetrating, "of the vertices"),
        ("body_crossings", float(quality["body_crossings"]) / ne, bounds.max_body_crossings, "of the edges"),
        ("self_crossings", float(quality["self_crossings"]) / ne, bounds.max_self_crossings, "of the edges"),
        ("stretch_p99", float(quality["stretch_p99"]), bounds.max_stretch_p99, ""),
    )
    for name, value, bound, unit in tests:
        if value > bound:
            raise FreeclothError(
                f"{where}: {name} {value:.4g} {unit} out of bounds (> {bound:g}; garment.sim.checks)".replace("  ", " ")
            )
