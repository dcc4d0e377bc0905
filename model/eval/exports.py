"""What an evaluation writes besides its metrics: binary PLY point clouds (and meshes), screened-Poisson meshes of the
predictions, and the side-by-side PNG of a frame (GT points | prediction by branch | prediction normals).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from model.eval.render import RenderResult
from model.eval.scores import BACKGROUND, Prediction
from model.net.freecloth import DEFORMED, GENERATED, UNCLOTHED
from pipeline.io import atomic_write_bytes, save_png

__all__ = [
    "BRANCH_COLORS",
    "label_image",
    "ply_bytes",
    "save_frame_picture",
    "save_poisson_mesh",
    "save_prediction_ply",
    "shade_branches",
    "write_ply",
]

BRANCH_COLORS: dict[int, tuple[int, int, int]] = {
    UNCLOTHED: (240, 200, 40),  # yellow
    DEFORMED: (60, 110, 220),  # blue
    GENERATED: (70, 180, 80),  # green
}


# ------------------------------------------------------------------------------------------------------------ PLY


def ply_bytes(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    scalars: Mapping[str, np.ndarray] | None = None,
    comment: str = "freecloth",
) -> bytes:
    """A binary little-endian PLY.

    points: (N, 3) → float x y z; normals: (N, 3) → float nx ny nz; colors: (N, 3) uint8 → uchar red green blue;
    scalars: name → (N,) per-vertex values, stored as uchar (uint8), int (int32) or float (anything else);
    faces: (F, 3) int → `list uchar int vertex_indices`. Deterministic bytes for the same inputs.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"ply: points must be (N, 3), got {p.shape}")
    n = len(p)
    cols: list[tuple[str, str, np.ndarray]] = [(c, "<f4", p[:, j]) for j, c in enumerate("xyz")]
    if normals is not None:
        nr = np.asarray(normals)
        if nr.shape != p.shape:
            raise ValueError(f"ply: normals {nr.shape} must match points {p.shape}")
        cols += [(c, "<f4", nr[:, j]) for j, c in enumerate(("nx", "ny", "nz"))]
    if colors is not None:
        cl = np.asarray(colors)
        if cl.shape != p.shape or cl.dtype != np.uint8:
            raise ValueError(f"ply: colors must be (N, 3) uint8, got {cl.dtype} {cl.shape}")
        cols += [(c, "u1", cl[:, j]) for j, c in enumerate(("red", "green", "blue"))]
    for name, values in (scalars or {}).items():
        a = np.asarray(values)
        if a.shape != (n,):
            raise ValueError(f"ply: scalar '{name}' must be ({n},), got {a.shape}")
        kind = "u1" if a.dtype == np.uint8 else "<i4" if np.issubdtype(a.dtype, np.integer) else "<f4"
        cols.append((name, kind, a))
    ply_type = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0", f"comment {comment}", f"element vertex {n}"]
    header += [f"property {ply_type[k]} {name}" for name, k, _ in cols]
    vert = np.empty(n, dtype=[(name, k) for name, k, _ in cols])
    for name, _, a in cols:
        vert[name] = a
    body = vert.tobytes()
    if faces is not None:
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"ply: faces must be (F, 3), got {f.shape}")
        if len(f) and (int(f.min()) < 0 or int(f.max()) >= n):
            raise ValueError(f"ply: face indices must be in [0, {n})")
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
        fa = np.empty(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        fa["n"] = 3
        fa["v"] = f
        body += fa.tobytes()
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + body


def write_ply(path: Path | str, points: np.ndarray, normals: np.ndarray | None = None, **kwargs: Any) -> Path:
    """Atomically write `ply_bytes(points, normals, **kwargs)` to `path` (see `ply_bytes` for the arrays)."""
    path = Path(path)
    atomic_write_bytes(path, ply_bytes(points, normals, **kwargs))
    return path


# ------------------------------------------------------------------------------------------------------- pictures


def shade_branches(res: RenderResult) -> np.ndarray:
    """(H, W, 3) uint8: branch colours (res.colors = per-pixel branch, -1 empty) shaded by the view-facing normal."""
    assert res.colors is not None
    lab = res.colors.cpu().numpy().astype(np.int64)
    nz = np.clip(res.normal[..., 2].cpu().numpy(), 0.0, 1.0)
    shade = 0.45 + 0.55 * nz
    img = np.full((*lab.shape, 3), BACKGROUND, np.float64)
    for code, rgb in BRANCH_COLORS.items():
        sel = lab == code
        img[sel] = np.asarray(rgb, np.float64) * shade[sel, None]
    return np.clip(np.floor(img + 0.5), 0, 255).astype(np.uint8)


def label_image(img: np.ndarray, text: str) -> np.ndarray:
    """A copy of the (H, W, 3) uint8 image `img` with `text` written in its top-left corner (OpenCV, black)."""
    import cv2

    out = np.ascontiguousarray(img.copy())
    scale = max(0.4, img.shape[0] / 1024)
    cv2.putText(out, text, (8, int(24 * scale + 8)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def save_frame_picture(
    path: Path, gt_rgb: np.ndarray, pred_render: RenderResult, pred_rgb: np.ndarray, view: str, variant: str
) -> Path:
    """Write the side-by-side PNG of one view: GT points | prediction by branch | prediction normals.

    gt_rgb, pred_rgb: (H, W, 3) uint8 normal colours of that view; pred_render: its single-view render (per-pixel
    branch in `colors`)."""
    panels = [
        label_image(gt_rgb, f"GT scan points ({view})"),
        label_image(shade_branches(pred_render), f"{variant}: branches"),
        label_image(pred_rgb, f"{variant}: normals"),
    ]
    save_png(path, np.concatenate(panels, axis=1))
    return path


def save_prediction_ply(path: Path, pred: Prediction, comment: str) -> Path:
    """The evaluated cloud as a binary PLY: xyz, normals, branch colour and branch id (uchar)."""
    colors = np.asarray([BRANCH_COLORS[int(b)] for b in range(3)], np.uint8)[pred.branch]
    return write_ply(
        path,
        pred.points,
        pred.normals,
        colors=colors,
        scalars={"branch": pred.branch.astype(np.uint8)},
        comment=comment,
    )


def save_poisson_mesh(path: Path, pred: Prediction, depth: int) -> Path:
    """Screened-Poisson mesh (octree `depth`) of the evaluated cloud as a binary PLY."""
    from pipeline.body.reconstruct import scan_mesh_from_points

    mv, mf = scan_mesh_from_points(pred.points, pred.normals, depth=depth)
    return write_ply(path, mv, faces=mf)
