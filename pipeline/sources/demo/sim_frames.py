"""The `frames` stage's per-frame arrays for a simulated garment: the posed body, its procedural near-body top and the
simulated loose garment's vertices, scanned capture-like (``pipeline.sources.demo.capture``), with ground truth from
the simulation (body points inside the garment's closed volume are generated; it never reaches the segmenter)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.body.geometry import barycentric_interpolate
from pipeline.body.parts import UNCLOTHED_PARTS
from pipeline.params import ScanSpec
from pipeline.sources.demo.capture import Surface, fused_scan
from pipeline.sources.demo.clearance import CHECK_RADIUS, near_signed_distance
from pipeline.sources.demo.garments import GarmentSpec
from pipeline.sources.demo.rig import build_top, garment_rig
from pipeline.sources.demo.scan import (
    GT_DEFORMED,
    GT_GENERATED,
    GT_UNCLOTHED,
    LABEL_LOOSE,
    LABEL_NEAR,
    LABEL_SKIN,
)
from pipeline.sources.demo.simulate import closed_garment
from pipeline.sources.frames_contract import FRAME_KEYS, contract_frame

SIM_FRAME_KEYS: tuple[str, ...] = (*FRAME_KEYS, "garment_vertices")


def inside_volume(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which points lie inside a closed mesh (winding number of ``pipeline.body.sdf``). points (N, 3) -> (N,) bool."""
    from pipeline.body.sdf import signed_distance

    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    sdf, _ = signed_distance(np.asarray(points, np.float32), vertices, faces)
    return sdf < 0.0


def build_sim_frame(
    model: Any,
    body_point_arrays: Mapping[str, np.ndarray],
    pose_vec: np.ndarray,
    garment_vertices: np.ndarray,
    cloth_faces: np.ndarray,
    rows: int,
    cols: int,
    garment_spec: GarmentSpec,
    n_scan_points: int,
    seed: int,
    scan_spec: ScanSpec,
) -> dict[str, np.ndarray]:
    """Everything the `frames` stage stores for one frame of a simulated garment (pure: the same inputs give identical
    arrays). garment_vertices: (R * C, 3) the simulated grid (row 0 = waist); cloth_faces (Fc, 3) its triangles.

    Returns SIM_FRAME_KEYS: FRAME_KEYS as ``pipeline.sources.demo.scan.build_frame`` (the scan fused; clearance = the
    smallest signed distance of a cloth vertex to the body, m) plus garment_vertices (R * C, 3) float32.
    """
    pose = np.asarray(pose_vec, dtype=np.float32)
    posed = model.pose(pose)
    verts = np.asarray(posed.vertices, dtype=np.float32)
    faces = np.asarray(body_point_arrays["faces"], dtype=np.int32)
    transforms = np.asarray(posed.transforms, dtype=np.float32)
    normals = np.einsum("vij,vj->vi", transforms[:, :3, :3], body_point_arrays["vertex_normals"])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    rig = garment_rig(dict(body_point_arrays))
    top = build_top(rig, verts, garment_spec, normals)
    cloth = np.asarray(garment_vertices, dtype=np.float32)
    surfaces = [
        Surface(verts, faces, LABEL_SKIN),
        Surface(top.vertices, top.faces, LABEL_NEAR),
        Surface(cloth, np.asarray(cloth_faces, np.int32), LABEL_LOOSE),
    ]
    scan = {k: v for k, v in fused_scan(surfaces, scan_spec, int(n_scan_points), seed).items() if k.startswith("scan_")}

    bp_face, bp_bary = body_point_arrays["bp_face"], body_point_arrays["bp_bary"]
    pos = barycentric_interpolate(verts, faces, bp_face, bp_bary)
    covered = np.zeros(len(faces), dtype=bool)
    covered[top.body_faces] = True
    labels = np.full(len(bp_face), GT_UNCLOTHED, dtype=np.uint8)
    labels[covered[bp_face]] = GT_DEFORMED
    cv, cf = closed_garment(cloth, rows, cols)
    labels[inside_volume(pos, cv, cf)] = GT_GENERATED
    labels[np.isin(body_point_arrays["bp_part"], [int(p) for p in UNCLOTHED_PARTS])] = GT_UNCLOTHED
    clear = float(near_signed_distance(cloth, verts, faces, CHECK_RADIUS).min())
    out = {
        "pose": pose,
        "posed_vertices": verts,
        "vertex_transforms": transforms,
        **scan,
        "bp_gt_label": labels,
        "clearance": np.array([clear], dtype=np.float32),
        "garment_vertices": cloth,
    }
    return contract_frame(out, extra={"garment_vertices": "float32"})
