"""The public, read-only surface of preprocessing for its consumers (``model``, ``commands``, exports).

Consumers read artifacts through these functions, never through a stage's adapter or a source module, so the
layout of an artifact can change in one place.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.engine.io import load_npz, read_json
from pipeline.errors import FreeclothError
from pipeline.stages.frames import frame_path
from pipeline.stages.shards import SCHEMA_VERSION, check_schema

__all__ = ["SCHEMA_VERSION", "check_schema", "gt_scan_mesh_loader"]


def gt_scan_mesh_loader(shards: Path) -> Callable[[int, np.ndarray], tuple[np.ndarray, np.ndarray] | None] | None:
    """A loader of the GT scan mesh of a frame from the `frames` artifact upstream of `shards` (demo subjects), or
    None when that artifact is not next to it in the cache. loader(frame_id, scan_xyz (S, 3)) → (vertices (Vs, 3),
    faces (Fs, 3)) or None when the frame file is missing or its scan points differ from the shards' (stale)."""
    manifest = shards / "manifest.json"
    if not manifest.is_file():
        return None
    try:
        key = read_json(manifest)["inputs"]["frames"]["key"]
    except (KeyError, TypeError, FreeclothError):
        return None
    frames_dir = shards.parent.parent / "frames" / str(key)
    if not (frames_dir / "manifest.json").is_file():
        return None

    def load(frame_id: int, scan_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        p = frame_path(frames_dir, int(frame_id))
        if not p.is_file():
            return None
        f = load_npz(p)
        if "scan_vertices" not in f or "scan_faces" not in f or "scan_points" not in f:
            return None
        sp = f["scan_points"]
        if sp.shape != scan_xyz.shape or not np.array_equal(sp[:64], scan_xyz[:64]):
            return None
        return f["scan_vertices"], f["scan_faces"]

    return load
