"""Loader benchmark: our Parquet shards vs the official layout (one npz per frame, np.load per item).

Same frames, same arrays, both warm in the page cache. Prints frames/s, MB/s, time to first batch and the ratios.
Run: .venv/bin/python benchmarks/loader.py [--frames 64] [--real SHARDS_ARTIFACT_DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from model.data import FrameDataset, FrameStream, collate
from pipeline.shards import write_split

# sizes of an anny demo subject: body points, vertices, scan points
N, V, S, P = 45_000, 13_348, 40_000, 315


def synth_frame(i: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    base = rng.normal(size=(N, 3)).astype(np.float32)
    t = np.tile(np.eye(4, dtype=np.float32), (N, 1, 1))
    t[:, :3, 3] = base * 0.01
    tv = np.tile(np.eye(4, dtype=np.float32), (V, 1, 1))
    return {
        "pose": rng.normal(size=P).astype(np.float32),
        "body_xyz": base,
        "body_normal": rng.normal(size=(N, 3)).astype(np.float32),
        "body_transform": t,
        "body_gt_label": rng.integers(0, 3, N).astype(np.uint8),
        "verts_xyz": rng.normal(size=(V, 3)).astype(np.float32),
        "verts_transform": tv,
        "scan_xyz": rng.normal(size=(S, 3)).astype(np.float32),
        "scan_normal": rng.normal(size=(S, 3)).astype(np.float32),
        "scan_label": rng.integers(0, 3, S).astype(np.uint8),
    }


class NpzPerFrame(Dataset):
    """The official FreeCloth/POP access pattern: one .npz per frame, np.load in __getitem__."""

    def __init__(self, files: list[Path]):
        self.files = files

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        z = np.load(self.files[i])
        out = {k: z[k] for k in z.files}
        out["body_transform"] = out["body_transform"][:, :3]
        out["verts_transform"] = out["verts_transform"][:, :3]
        out["frame"] = i
        return out


def measure(ds: Dataset, workers: int, batch: int = 8, epochs: int = 2) -> tuple[float, float]:
    """(frames/s over `epochs` full passes, seconds to the first batch)."""
    dl = DataLoader(ds, batch_size=batch, num_workers=workers, collate_fn=collate, persistent_workers=False)
    t0 = time.perf_counter()
    it = iter(dl)
    next(it)
    first = time.perf_counter() - t0
    n = 0
    t0 = time.perf_counter()
    for _ in range(epochs):
        for b in dl:
            n += len(b["frame"])
    return n / (time.perf_counter() - t0), first


def dir_mb(p: Path, pattern: str) -> float:
    return sum(f.stat().st_size for f in p.rglob(pattern)) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        recs = [{"id": i, "sequence": "synth"} for i in range(args.frames)]
        frames = {i: synth_frame(i) for i in range(args.frames)}
        t0 = time.perf_counter()
        write_split(root / "shards", "train", "bench", recs, lambda r: frames[r["id"]], frames_per_shard=32)
        t_write = time.perf_counter() - t0
        npz_dir = root / "npz"
        npz_dir.mkdir()
        files = []
        for i, f in frames.items():
            p = npz_dir / f"frame_{i:04d}.npz"
            np.savez(p, **f)  # POP/FreeCloth ship uncompressed npz
            files.append(p)
        mb_pq, mb_npz = dir_mb(root / "shards", "*.parquet"), dir_mb(npz_dir, "*.npz")
        per_frame_mb = sum(a.nbytes for a in frames[0].values()) / 1e6
        print(f"frames: {args.frames}; decoded size per frame {per_frame_mb:.1f} MB")
        print(f"shards written in {t_write:.2f} s: {mb_pq:.1f} MB Parquet vs {mb_npz:.1f} MB npz")
        ours = FrameDataset(root / "shards", "train")
        base = NpzPerFrame(files)
        for ds in (ours, base):  # warm the page cache for both
            for i in range(len(ds)):
                ds[i]
        # raw item access (what a worker does per item)
        for name, ds in (("parquet", ours), ("npz", base)):
            t0 = time.perf_counter()
            for i in range(len(ds)):
                ds[i]
            dt = (time.perf_counter() - t0) / len(ds)
            print(f"item access {name:8s}: {dt * 1e3:7.2f} ms/frame ({per_frame_mb / dt:8.0f} MB/s)")
        rows = []
        for workers in (0, 2):
            fo, firsto = measure(ours, workers)
            fb, firstb = measure(base, workers)
            rows.append((workers, fo, fb, firsto, firstb))
            print(
                f"DataLoader batch 8, workers {workers}: parquet {fo:7.1f} frames/s ({fo * per_frame_mb:6.0f} MB/s), "
                f"npz {fb:7.1f} frames/s ({fb * per_frame_mb:6.0f} MB/s), ratio {fo / fb:5.2f}x; "
                f"first batch {firsto * 1e3:.0f} ms vs {firstb * 1e3:.0f} ms"
            )
        st = FrameStream(root / "shards", "train", shuffle=True, seed=0)
        fs, _ = measure(st, 0)
        print(f"iterable (shuffled) workers 0: {fs:.1f} frames/s")


if __name__ == "__main__":
    main()
