"""Surface reconstruction of oriented point clouds (screened Poisson through pymeshlab), trimmed to the points."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np

from pipeline.errors import FreeclothError


@contextlib.contextmanager
def _one_openmp_thread() -> Iterator[None]:
    """The process's OpenMP default at one thread meanwhile (through torch, which shares the loaded libgomp).

    pymeshlab's Poisson runs some OpenMP loops with the process default whatever its `threads` parameter, and libgomp's
    thread pool does not survive fork: in a forked worker whose parent had run an OpenMP region (torch on 2 threads)
    such a loop waits forever for the parent's threads. One thread also keeps the reconstruction deterministic.
    """
    try:
        import torch
    except ImportError:  # no torch: nothing else of ours starts an OpenMP pool
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def scan_mesh_from_points(
    points: np.ndarray,
    normals: np.ndarray,
    depth: int = 8,
    trim_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh of an oriented point cloud: pymeshlab screened Poisson, trimmed to the points.

    points, normals: (S, 3) (unit outward normals); depth: octree depth (8: ~8 mm cells on a 2 m body).
    Returns vertices (Vm, 3) float32, faces (Fm, 3) int32.

    Poisson closes every hole (garment openings, under the feet, between legs and a skirt's hem) with membranes that
    would occlude the renders: faces whose centroid is farther than `trim_distance` from every input point are
    removed, then unused vertices. Default trim_distance: max(1 cm, 6 x the median nearest-neighbour spacing of the
    points): randomly sampled scans leave gaps up to ~4 x that spacing on the true surface (measured on uniform
    sphere samples), which must not be punched out; membranes span centimetres to decimetres.
    Runs single-threaded: pymeshlab's multi-threaded Poisson is not deterministic (and no faster on 2 cores).
    """
    import pymeshlab
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise ValueError(f"scan_mesh_from_points: points/normals must be (S, 3), got {p.shape} and {n.shape}")
    if len(p) < 16 or not (np.all(np.isfinite(p)) and np.all(np.isfinite(n))):
        raise FreeclothError(f"scan mesh: need >= 16 finite oriented points, got {len(p)}")
    if not 4 <= int(depth) <= 12:
        raise ValueError(f"scan_mesh_from_points: depth must be in [4, 12], got {depth}")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=p, v_normals_matrix=n))
    try:
        with _one_openmp_thread():
            ms.generate_surface_reconstruction_screened_poisson(depth=int(depth), preclean=True, threads=1)
    except pymeshlab.PyMeshLabException as e:
        raise FreeclothError(f"scan mesh: screened Poisson failed ({e})") from None
    mesh = ms.current_mesh()
    v = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    f = np.asarray(mesh.face_matrix(), dtype=np.int64)
    if len(f) == 0:
        raise FreeclothError("scan mesh: screened Poisson returned no triangles")
    tree = cKDTree(p)
    if trim_distance is None:
        spacing = float(np.median(tree.query(p, k=2)[0][:, 1]))
        trim_distance = max(0.01, 6.0 * spacing)
    dist, _ = tree.query(v[f].mean(axis=1), k=1)
    f = f[dist <= float(trim_distance)]
    if len(f) == 0:
        raise FreeclothError("scan mesh: no triangle within the trim distance of the points")
    used, inverse = np.unique(f.reshape(-1), return_inverse=True)
    return v[used].astype(np.float32), inverse.reshape(-1, 3).astype(np.int32)
