"""Preview PNGs for ``freecloth inspect --viz``: the picture each stage already wrote, or one made on demand.

Artifacts are immutable, so previews made on demand go to ``<cache>/previews/<stage>-<key>.png``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.engine.cache import Artifact
from pipeline.io import save_png

# the image each stage writes into its artifact
STAGE_PREVIEW = {
    "body": "parts.png",
    "frames": "contact.png",
    "render": "views.png",
    "segment": "masks.png",
    "cutmap": "cutmap.png",
}


def preview_png(art: Artifact) -> Path:
    name = STAGE_PREVIEW.get(art.stage)
    if name and (art.path / name).is_file():
        return art.path / name
    out = art.path.parents[2] / "previews" / f"{art.stage}-{art.key[:16]}.png"
    if not out.is_file():
        save_png(out, _make(art))
    return out


def _make(art: Artifact) -> np.ndarray:
    if art.stage == "shards":
        return shards_preview(art.path)
    pngs = sorted(art.path.rglob("*.png"))
    if pngs:
        from pipeline.io import load_png

        return load_png(pngs[0])
    img = np.full((64, 256, 3), 255, np.uint8)
    return img


def shards_preview(root: Path, size: int = 384) -> np.ndarray:
    """Front views of the first train and test frames' GT scan points, coloured by normal (orthographic splat)."""
    from model.train.data import ShardReader

    tiles = []
    for split in ("train", "test"):
        if not (root / split / "frames.parquet").is_file():
            continue
        r = ShardReader(root, split, {"scan": ("xyz", "normal")})
        f = r.read(0)
        tiles.append(splat_front(f["scan_xyz"], f["scan_normal"], size))
    return np.concatenate(tiles, axis=1) if tiles else np.full((size, size, 3), 255, np.uint8)


def splat_front(xyz: np.ndarray, normal: np.ndarray, size: int) -> np.ndarray:
    """xyz, normal: (M, 3) Z-up bodies facing -Y -> (size, size, 3) uint8, nearest point wins per pixel."""
    lo, hi = xyz.min(0), xyz.max(0)
    scale = (size - 8) / max(hi[0] - lo[0], hi[2] - lo[2])
    col = ((xyz[:, 0] - (lo[0] + hi[0]) / 2) * scale + size / 2).astype(int)
    row = ((hi[2] - xyz[:, 2]) * scale + 4).astype(int)
    ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    order = np.argsort(-xyz[ok, 1])  # far (large y) first, near drawn last
    img = np.full((size, size, 3), 255, np.uint8)
    r, c, n = row[ok][order], col[ok][order], normal[ok][order]
    img[r, c] = np.clip(n * 127.5 + 128, 0, 255).astype(np.uint8)
    return img
