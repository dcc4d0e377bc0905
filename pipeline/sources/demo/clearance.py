"""Fast near-surface signed distance for the garments' clearance checks: a capped warp BVH query (far points exit
early), refined by the exact winding-number signed distance of ``pipeline.body.sdf`` where a decision is made."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

CHECK_RADIUS = 0.02  # clearance checks read distances up to this (m); farther points read CHECK_RADIUS

_wp: Any = None
_near_kernel: Any = None
_near_cache: OrderedDict[str, Any] = OrderedDict()


def _warp_near() -> Any:
    """warp (quiet) and an unsigned closest-point kernel with a distance cap (far points exit the BVH early)."""
    global _wp, _near_kernel
    if _wp is None:
        from pipeline.body.sdf import warp_module

        wp = warp_module()  # imported and initialised quietly, once, by the SDF module

        @wp.kernel
        def near_kernel(
            mesh: wp.uint64,
            points: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            max_dist: float,
            dist: wp.array(dtype=float),  # type: ignore[valid-type]
        ):
            tid = wp.tid()
            p = points[tid]
            q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
            if q.result:
                dist[tid] = q.sign * wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
            else:
                dist[tid] = max_dist

        _wp, _near_kernel = wp, near_kernel
    return _wp


def load_kernels(status: Callable[[str], None] | None = None, quiet_s: float = 1.0) -> None:
    """Load the frames' warp kernels (this module's and `pipeline.body.sdf`'s) in this process now, compiling them on
    a machine's first run (~20 s of CPU): called before a fork pool starts, its workers inherit them instead of each
    compiling its own copy on first use. `status` gets a line when loading takes longer than `quiet_s` (compiling)."""
    import threading

    from pipeline.body.sdf import sdf_kernels

    wp = _warp_near()
    modules = list({id(k.module): k.module for k in (_near_kernel, *sdf_kernels())}.values())
    done, failed = threading.Event(), []

    def load() -> None:
        try:
            for m in modules:
                wp.load_module(m, device="cpu")
        except BaseException as e:  # re-raised in the caller
            failed.append(e)
        finally:
            done.set()

    worker = threading.Thread(target=load, name="warp-kernels", daemon=True)
    worker.start()
    if not done.wait(quiet_s) and status is not None:
        status("compiling warp's distance kernels (once per machine, ~20 s)")
    worker.join()
    if failed:
        raise failed[0]


def signed_distance_capped(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cap: float) -> np.ndarray:
    """Signed distance to a closed triangle mesh (negative inside), capped: points (N, 3), vertices (V, 3), faces
    (F, 3) -> (N,) float32, `cap` for points farther than `cap`. Fast (the BVH query stops at the cap); the sign is
    warp's angle-weighted pseudo-normal test, exact for a closed mesh away from self-intersections."""
    wp = _warp_near()
    f = np.ascontiguousarray(faces, dtype=np.int32)
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    key = hashlib.sha1(f.tobytes()).hexdigest() + str(v.shape)
    entry = _near_cache.get(key)
    if entry is None:
        pts_arr = wp.array(v, dtype=wp.vec3, device="cpu")
        idx_arr = wp.array(f.reshape(-1), dtype=wp.int32, device="cpu")
        entry = [wp.Mesh(points=pts_arr, indices=idx_arr), pts_arr, idx_arr, v.copy()]
        _near_cache[key] = entry
        while len(_near_cache) > 8:
            _near_cache.popitem(last=False)
    elif not np.array_equal(entry[3], v):
        entry[1].numpy()[:] = v
        entry[0].refit()
        entry[3] = v.copy()
    p = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0, np.float32)
    out = wp.empty(len(p), dtype=float, device="cpu")
    pts = wp.array(p, dtype=wp.vec3, device="cpu")
    wp.launch(_near_kernel, dim=len(p), inputs=[entry[0].id, pts, float(cap)], outputs=[out], device="cpu")
    return out.numpy().astype(np.float32)


def near_signed_distance(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, radius: float, exact_below: float = 0.01
) -> np.ndarray:
    """Signed distance (negative inside) for clearance checks: `radius` for points farther than `radius` from the
    mesh, the pseudo-normal signed distance below it, and the exact winding-number signed distance of
    ``pipeline.body.sdf`` wherever it is below `exact_below` (where a clearance decision is made).
    points: (N, 3), vertices: (V, 3), faces: (F, 3) -> (N,) float32."""
    from pipeline.body.sdf import signed_distance

    d = signed_distance_capped(points, vertices, faces, radius)
    near = d < exact_below
    if near.any():
        s, _ = signed_distance(np.asarray(points, np.float32)[near], vertices, faces)
        d[near] = s
    return d
