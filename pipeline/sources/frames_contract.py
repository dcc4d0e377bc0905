"""The frames contract: the arrays of one frame (``frames/NNNN.npz`` of the `frames` artifact) that every source
yields, in this order and these dtypes. The stages read only these; a new source builds its frames with
`contract_frame`. Labels: ``pipeline.labels`` (a real capture's are all `NO_LABEL`)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

# name -> (dtype, shape): P pose values, V body vertices, Vs / Fs scan-mesh vertices / faces, S scan points, N body
# points.
FRAME_ARRAYS: dict[str, tuple[str, str]] = {
    "pose": ("float32", "(P,)"),
    "posed_vertices": ("float32", "(V, 3)"),
    "vertex_transforms": ("float32", "(V, 4, 4)"),
    "scan_vertices": ("float32", "(Vs, 3)"),
    "scan_faces": ("int32", "(Fs, 3)"),
    "scan_face_label": ("uint8", "(Fs,)"),
    "scan_points": ("float32", "(S, 3)"),
    "scan_normals": ("float32", "(S, 3)"),
    "scan_label": ("uint8", "(S,)"),
    "bp_gt_label": ("uint8", "(N,)"),
    "clearance": ("float32", "(1,)"),
}
FRAME_KEYS: tuple[str, ...] = tuple(FRAME_ARRAYS)


def frame_path(art_path: Path, frame_id: int) -> Path:
    """Where frame `frame_id` of a `frames` artifact at `art_path` lies."""
    return art_path / "frames" / f"{frame_id:04d}.npz"


def contract_frame(arrays: Mapping[str, Any], extra: Mapping[str, str] | None = None) -> dict[str, np.ndarray]:
    """arrays: FRAME_KEYS (and the `extra` names) -> the same, contiguous, in the contract's order and dtypes
    (`extra`: name -> dtype of a source's additional arrays, after the contract's). A missing array is a KeyError
    naming it (a source's bug, not the user's)."""
    import numpy as np

    dtypes = {**{k: v[0] for k, v in FRAME_ARRAYS.items()}, **(extra or {})}
    missing = [k for k in dtypes if k not in arrays]
    if missing:
        raise KeyError(f"frame arrays missing from the frames contract: {', '.join(missing)}")
    return {k: np.ascontiguousarray(arrays[k], dtype=dt) for k, dt in dtypes.items()}
