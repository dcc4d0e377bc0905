"""Loader benchmark: our Parquet shards vs the official FreeCloth/POP layout (one npz per frame, np.load per item).

Both read the same frames of a demo subject's `shards` artifact (built first if missing), both warm in the page cache.
The npz baseline holds what a ReSynth frame file holds (body_verts, vtransf, scan_pc, scan_n, posmap256, posmap128)
and its dataset converts every array to a torch tensor per item, as the official loader does; ours reads only the
columns the model needs (TRAIN_COLUMNS) or everything (ALL), optionally with the per-worker decoded-frame cache
(steady state over epochs: the first epoch decodes, later ones do not).
Prints frames/s, MB/s, time to first batch and ratios.

Run: .venv/bin/python benchmarks/loader.py [--subject demo-skirt] [--epochs 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset

from model.data import COLUMNS, TRAIN_COLUMNS, FrameDataset, FrameStream, ShardReader, collate
from pipeline.engine import Cache
from pipeline.io import load_npz
from pipeline.stages import PIPELINE
from pipeline.subject import find_subject


class NpzPerFrame(Dataset):
    """The official access pattern: one .npz per frame, np.load + torch conversion in __getitem__."""

    def __init__(self, files: list[Path]):
        self.files = files

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        dd = np.load(self.files[i])
        return {
            "frame": i,
            "body_verts": torch.tensor(dd["body_verts"]).float(),
            "vtransf": torch.tensor(dd["vtransf"]).float(),
            "scan_pc": torch.tensor(dd["scan_pc"]).float(),
            "scan_n": torch.tensor(dd["scan_n"]).float(),
            "posmap256": torch.tensor(dd["posmap256"]).float().permute(2, 0, 1),
            "posmap128": torch.tensor(dd["posmap128"]).float().permute(2, 0, 1),
        }


def npz_collate(items: list[dict]) -> dict[str, torch.Tensor]:
    out = {k: torch.stack([it[k] for it in items]) for k in items[0] if k != "frame"}
    out["frame"] = torch.tensor([it["frame"] for it in items])
    return out


def write_official(root: Path, reader: ShardReader, bp_pixel: np.ndarray) -> list[Path]:
    files = []
    full = ShardReader(reader.root, reader.split)
    for i in range(len(full)):
        f = full.read(i)
        pm256 = np.zeros((256, 256, 3), np.float32)
        pm256[bp_pixel[:, 0], bp_pixel[:, 1]] = f["body_xyz"]
        p = root / f"frame_{i:04d}.npz"
        np.savez(  # ReSynth ships uncompressed npz
            p,
            body_verts=f["verts_xyz"],
            vtransf=f["verts_transform"][:, :, :3],
            scan_pc=f["scan_xyz"],
            scan_n=f["scan_normal"],
            posmap256=pm256,
            posmap128=pm256[::2, ::2].copy(),
            scan_name=np.array(f"frame_{i:04d}"),
        )
        files.append(p)
    return files


def measure(ds: Dataset, collate_fn, workers: int, epochs: int, batch: int = 8) -> tuple[float, float, float]:
    """(frames/s over `epochs` passes, seconds to the first batch from a cold DataLoader, MB per frame)."""
    t0 = time.perf_counter()
    shuffle = None if isinstance(ds, IterableDataset) else True
    kw = {"num_workers": workers, "collate_fn": collate_fn, "shuffle": shuffle, "persistent_workers": workers > 0}
    dl = DataLoader(ds, batch_size=batch, **kw)
    first = next(iter(dl))
    t_first = time.perf_counter() - t0
    mb = sum(v.numel() * v.element_size() for v in first.values()) / len(first["frame"]) / 1e6
    n, t0 = 0, time.perf_counter()
    for _ in range(epochs):
        for b in dl:
            n += len(b["frame"])
    return n / (time.perf_counter() - t0), t_first, mb


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--cache-dir", default=os.environ.get("FREECLOTH_CACHE", "~/.cache/freecloth"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    cache = Cache(Path(args.cache_dir).expanduser())
    res = PIPELINE.run(find_subject(args.subject), cache, ["shards"], workers=2)
    root = res["shards"].artifact.path
    sub = load_npz(root / "subject.npz")
    train = ShardReader(root, "train", TRAIN_COLUMNS)
    print(f"subject {args.subject}: {len(train)} train frames, shards {root}")
    mb_pq = sum(p.stat().st_size for p in (root / "train").glob("*.parquet")) / 1e6
    with tempfile.TemporaryDirectory() as tmp:
        files = write_official(Path(tmp), train, sub["bp_pixel"])
        mb_npz = sum(p.stat().st_size for p in files) / 1e6
        print(f"on disk: Parquet (all tables) {mb_pq:.1f} MB, official npz {mb_npz:.1f} MB")
        base = NpzPerFrame(files)
        sets = {
            "parquet TRAIN_COLUMNS": FrameDataset(root, "train", TRAIN_COLUMNS),
            "parquet ALL columns": FrameDataset(root, "train", COLUMNS),
            "parquet TRAIN + cache": FrameDataset(root, "train", TRAIN_COLUMNS, cache_mb=2048),
        }
        for ds in (base, *sets.values()):  # warm the page cache for every reader
            for i in range(len(ds)):
                ds[i]
        rows = {}
        for workers in (0, 2):
            fb, tb, mbb = measure(base, npz_collate, workers, args.epochs)
            rows[("npz", workers)] = (fb, tb)
            print(
                f"[workers {workers}] official npz         : {fb:7.1f} frames/s {fb * mbb:7.0f} MB/s  "
                f"first batch {tb * 1e3:6.0f} ms  ({mbb:.2f} MB/frame)"
            )
            for name, ds in sets.items():
                f, t, mb = measure(ds, collate, workers, args.epochs)
                print(
                    f"[workers {workers}] {name:21s}: {f:7.1f} frames/s {f * mb:7.0f} MB/s  "
                    f"first batch {t * 1e3:6.0f} ms  ({mb:.2f} MB/frame)  ratio {f / fb:5.2f}x"
                )
        st = FrameStream(root, "train", shuffle=True, seed=0, columns=TRAIN_COLUMNS)
        f, t, _ = measure(st, collate, 0, args.epochs)
        print(f"[workers 0] parquet stream (shuffled) : {f:7.1f} frames/s  ratio {f / rows[('npz', 0)][0]:5.2f}x")


if __name__ == "__main__":
    main()
