"""Body part labels: codes, the unclothed and leg sets, per-vertex labelling and a preview PNG.

Labels come from two sources: the body model's shipped face segmentation (head, hands, feet: the unclothed parts,
kept exactly) and, everywhere else, the part of each vertex's dominant skinning bone (upper/lower legs, arms, torso).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.body.geometry import ortho_camera, ray_cast
from pipeline.body.points import rasterize_uv
from pipeline.io import save_png
from pipeline.labels import LEG_PARTS, UNCLOTHED_PARTS, Part  # noqa: F401 (the codes live in pipeline.labels)

NO_SEGMENT = 255  # face-segment code of faces the shipped segmentation leaves to the skinning ("body")

PART_COLORS: np.ndarray = np.array(
    [
        [200, 200, 200],  # TORSO
        [240, 200, 80],  # HEAD
        [230, 60, 60],  # HAND_L
        [120, 20, 20],  # HAND_R
        [60, 180, 75],  # FOOT_L
        [20, 90, 30],  # FOOT_R
        [70, 130, 230],  # UPPERLEG_L
        [20, 50, 140],  # UPPERLEG_R
        [145, 90, 220],  # LOWERLEG_L
        [75, 30, 130],  # LOWERLEG_R
        [250, 150, 50],  # ARM_L
        [160, 80, 10],  # ARM_R
    ],
    dtype=np.uint8,
)

# Clothed fallback of an unclothed part, for vertices the skinning puts there but the segmentation does not.
_CLOTHED_FALLBACK = {
    Part.HEAD: Part.TORSO,
    Part.HAND_L: Part.ARM_L,
    Part.HAND_R: Part.ARM_R,
    Part.FOOT_L: Part.LOWERLEG_L,
    Part.FOOT_R: Part.LOWERLEG_R,
}


def part_of_bone(name: str) -> Part:
    """The part an anny/MakeHuman bone moves ('upperleg02.L' -> UPPERLEG_L, 'spine03' -> TORSO, ...).

    Left is '.L' (+X). Bones that belong to no limb (root, pelvis, spine, clavicle, shoulder, breast) -> TORSO.
    """
    base, _, side = name.partition(".")
    left = side == "L"
    if base.startswith("upperleg"):
        return Part.UPPERLEG_L if left else Part.UPPERLEG_R
    if base.startswith("lowerleg"):
        return Part.LOWERLEG_L if left else Part.LOWERLEG_R
    if base.startswith(("foot", "toe")):
        return Part.FOOT_L if left else Part.FOOT_R
    if base.startswith(("upperarm", "lowerarm")):
        return Part.ARM_L if left else Part.ARM_R
    if base.startswith(("wrist", "finger", "metacarpal", "thumb")):
        return Part.HAND_L if left else Part.HAND_R
    if base.startswith(("neck", "head", "eye", "jaw", "tongue")):
        return Part.HEAD
    return Part.TORSO


def label_vertices(faces: np.ndarray, face_segments: np.ndarray, vertex_bone_parts: np.ndarray) -> np.ndarray:
    """Per-vertex part labels.

    faces: (F, 3) int; face_segments: (F,) uint8 unclothed Part code from the shipped segmentation, NO_SEGMENT
    elsewhere; vertex_bone_parts: (V,) Part code of each vertex's dominant bone -> (V,) uint8.

    A vertex takes the most common segment of its incident faces (ties go to the unclothed part, so the segment's
    boundary ring belongs to it); other vertices take their bone's part, an unclothed one being replaced by its
    clothed neighbour (a neck vertex outside the segmented head is TORSO, a wrist vertex outside the hand is ARM).
    """
    n_vert = vertex_bone_parts.shape[0]
    seg = np.asarray(face_segments).astype(np.int64)
    codes = np.where(seg == NO_SEGMENT, len(Part), seg)  # column len(Part) counts unsegmented faces
    counts = np.zeros((n_vert, len(Part) + 1), dtype=np.int64)
    for k in range(3):
        np.add.at(counts, (faces[:, k], codes), 1)
    best_seg = counts[:, : len(Part)].argmax(axis=1)
    segmented = counts[:, : len(Part)].max(axis=1) >= counts[:, len(Part)]
    segmented &= counts[:, : len(Part)].max(axis=1) > 0

    fallback = np.arange(len(Part))
    for part, clothed in _CLOTHED_FALLBACK.items():
        fallback[part] = clothed
    labels = fallback[np.asarray(vertex_bone_parts, dtype=np.int64)]
    labels = np.where(segmented, best_seg, labels)
    return labels.astype(np.uint8)


def face_parts(vertex_parts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) vertex labels, (F, 3) faces -> (F,) uint8: the majority label of each face's corners (the first
    corner's label when all three differ)."""
    c = np.asarray(vertex_parts)[faces]
    out = c[:, 0].copy()
    out = np.where(c[:, 1] == c[:, 2], c[:, 1], out)
    return out.astype(np.uint8)


def point_parts(vertex_parts: np.ndarray, faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Labels of surface points: the label of the corner with the largest barycentric (nearest-vertex rule).

    vertex_parts: (V,), faces: (F, 3), face: (N,), bary: (N, 3) -> (N,) uint8.
    """
    corner = np.argmax(bary, axis=1)
    return np.asarray(vertex_parts)[faces[face, corner]].astype(np.uint8)


def parts_image(
    vertices: np.ndarray,
    faces: np.ndarray,
    corner_uvs: np.ndarray,
    vertex_parts: np.ndarray,
    size: int = 512,
) -> np.ndarray:
    """An RGB preview of the labels: [UV layout | front view | back view] plus a colour legend.

    vertices: (V, 3), faces: (F, 3), corner_uvs: (F, 3, 2), vertex_parts: (V,) -> (size + legend, 3 * size, 3) uint8.
    """
    import cv2

    uv = np.full((size, size, 3), 255, dtype=np.uint8)
    bp = rasterize_uv(corner_uvs, size)
    uv[bp.pixel[:, 0], bp.pixel[:, 1]] = PART_COLORS[point_parts(vertex_parts, faces, bp.face, bp.bary)]

    views = []
    lo, hi = np.min(vertices, axis=0), np.max(vertices, axis=0)
    for view in ("front", "back"):
        cam = ortho_camera(lo, hi, view, size, size, pad=0.03)
        hits = ray_cast(vertices, faces, cam)
        img = np.full((size, size, 3), 255, dtype=np.uint8)
        m = hits.mask
        col = PART_COLORS[point_parts(vertex_parts, faces, hits.face[m], hits.bary[m])].astype(np.float32)
        shade = 0.35 + 0.65 * np.abs(hits.normal[m][:, 1:2])
        img[m] = np.clip(col * shade, 0, 255).astype(np.uint8)
        views.append(img)

    legend_h = 24 * ((len(Part) + 3) // 4)
    legend = np.full((legend_h, 3 * size, 3), 255, dtype=np.uint8)
    for i, part in enumerate(Part):
        x, y = (i % 4) * (3 * size // 4) + 8, (i // 4) * 24 + 4
        legend[y : y + 16, x : x + 16] = PART_COLORS[part]
        cv2.putText(legend, part.name, (x + 22, y + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([np.concatenate([uv, *views], axis=1), legend], axis=0)


def parts_png(
    path: Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    corner_uvs: np.ndarray,
    vertex_parts: np.ndarray,
    size: int = 512,
) -> None:
    """Write `parts_image(...)` as a PNG (atomic, deterministic)."""
    save_png(Path(path), parts_image(vertices, faces, corner_uvs, vertex_parts, size))


def part_names(codes: Sequence[int]) -> list[str]:
    """Part codes -> names."""
    return [Part(int(c)).name for c in codes]
