"""The public, read-only surface of preprocessing for its consumers (``model``, ``commands``, exports).

Consumers read artifacts through these functions, never through a stage's adapter or a source module, so the
layout of an artifact can change in one place.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.errors import ArtifactError, FreeclothError
from pipeline.io import load_npz, read_json
from pipeline.labels import LABEL_NAMES, LABEL_RGB
from pipeline.sources.frames_contract import frame_path
from pipeline.stages.shards_format import (
    SCHEMA_VERSION,
    check_schema,
    open_shard,
    read_frames_index,
    read_row_group,
    values_of,
)

__all__ = [
    "LABEL_COLORS",
    "LABEL_NAMES",
    "SCHEMA_VERSION",
    "check_schema",
    "gt_scan_mesh_loader",
    "open_shard",
    "read_frames_index",
    "read_row_group",
    "shards_body_params",
    "shards_meta",
    "shards_source",
    "source_camera",
    "values_of",
]

LABEL_COLORS = np.array(LABEL_RGB, dtype=np.uint8)  # (3, 3) RGB per cut-map label, as the cut-map PNGs draw them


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


def shards_meta(shards: Path) -> dict[str, object]:
    """What a ``shards`` artifact directory holds, from its ``subject.json``: {"subject": id, "cutmap_key": key,
    "counts": {label: points}, "splits": [split names with a frames.parquet]}. A directory that is not a shards
    artifact, or whose subject.json is unreadable, is a one-line `ArtifactError` naming the file."""
    shards = Path(shards)
    meta_path = shards / "subject.json"
    if not (shards / "subject.npz").is_file() or not meta_path.is_file():
        raise ArtifactError(f"{shards}: not a shards artifact (no subject.npz / subject.json)")
    meta = read_json(meta_path)
    if not isinstance(meta, dict) or not isinstance(meta.get("subject"), str):
        raise ArtifactError(f"{meta_path}: subject: missing or not a string")
    listed = meta.get("splits", [])
    if not isinstance(listed, list):
        raise ArtifactError(f"{meta_path}: splits: not a list")
    splits = [str(s) for s in listed if (shards / str(s) / "frames.parquet").is_file()]
    return {**meta, "splits": splits}


def shards_source(shards: Path) -> str | None:
    """The source ('demo' | 'resynth') of the frames upstream of a shards artifact (the `frames` artifact's
    index.json), or None when that artifact is not next to it in the cache or does not say."""
    try:
        key = read_json(Path(shards) / "manifest.json")["inputs"]["frames"]["key"]
        index = read_json(Path(shards).parent.parent / "frames" / str(key) / "index.json")
    except (KeyError, TypeError, FreeclothError, OSError):
        return None
    src = index.get("source") if isinstance(index, dict) else None
    return str(src) if src is not None else None


def source_camera(source: str | None) -> str | None:
    """The evaluation camera of a source ('orthographic' | 'pinhole', ``pipeline.sources.registry``): None for None
    or a name no source has (an artifact of another version)."""
    from pipeline.sources.registry import SOURCES

    return SOURCES[source].eval_camera if source in SOURCES else None


def shards_body_params(shards: Path) -> dict[str, object] | None:
    """The body parameters (``body`` of the subject manifest: model, phenotype, model_path, ...) recorded by the
    ``body`` artifact upstream of a shards artifact, or None when that artifact is not next to it in the cache."""
    try:
        key = read_json(Path(shards) / "manifest.json")["inputs"]["body"]["key"]
        body = read_json(Path(shards).parent.parent / "body" / str(key) / "manifest.json")["params"]["body"]
    except (KeyError, TypeError, FreeclothError, OSError):
        return None
    return dict(body) if isinstance(body, dict) else None
