"""Loader benchmark: our Parquet shards vs the official FreeCloth/POP layout (one npz per frame, np.load per item).

Both read the same frames of a demo subject's `shards` artifact (built first if missing), both warm in the page cache.
The npz files hold what a ReSynth frame file holds (body_verts, vtransf, scan_pc, scan_n, posmap256, posmap128).
Two baselines:
- "official": np.load plus the per-item work of FreeCloth's ReSynth dataset (its public code, read for the facts):
  posed and canonical body points and face normals from (face id, barycentrics), the per-point LBS transform as the
  barycentric blend of vtransf, and 4 x 2048 condition points sampled afresh on the leg parts of the posed and
  canonical meshes; everything the model consumes for one frame.
- "np.load only": the bare file read + torch conversion (a lower bound for any npz layout).
Ours delivers the same per-frame information: "training read" is what `freecloth train` reads (the scan table plus
the in-memory per-frame bones; vertices, their transforms, body points and condition points are derived on the
device), optionally with the per-worker decoded-frame cache (steady state over epochs); "verts + scan" reads the
per-vertex table too (ReSynth subjects, which have no bones); "ALL" reads every table. Prints frames/s, first batch
and ratios.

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

from model.train.data import COLUMNS, TRAIN_COLUMNS, FrameDataset, FrameStream, ShardReader, collate, train_columns
from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache
from pipeline.engine.io import load_npz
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


class OfficialPerItem(NpzPerFrame):
    """np.load + the per-item derivations of the official ReSynth dataset (see the module docstring)."""

    def __init__(self, files: list[Path], sub: dict[str, np.ndarray], seed: int = 0):
        super().__init__(files)
        self.faces = torch.from_numpy(sub["faces"].astype(np.int64))
        self.cano = torch.from_numpy(sub["canonical_vertices"])
        keep = sub["cutmap"] < 2  # the official dataset samples the unclothed + deformed regions on the body
        self.face_id = torch.from_numpy(sub["bp_face"][keep].astype(np.int64))
        self.bary = torch.from_numpy(sub["bp_bary"][keep])
        from pipeline.body.parts import LEG_PARTS

        face_part = sub["vertex_parts"][sub["faces"]].max(axis=1)  # a face's part: any of its corners' (legs)
        self.leg_faces = [torch.from_numpy(np.flatnonzero(face_part == int(p))) for p in LEG_PARTS]
        self.gen = torch.Generator().manual_seed(seed)

    @staticmethod
    def _points(verts: torch.Tensor, faces: torch.Tensor, face_id: torch.Tensor, bary: torch.Tensor):
        tri = verts[faces[face_id]]  # (P, 3, 3)
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return torch.einsum("pk,pkc->pc", bary, tri), torch.nn.functional.normalize(n, dim=-1)

    def _sample(self, verts: torch.Tensor, faces: torch.Tensor, n: int):
        tri = verts[faces]
        area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1)
        fid = torch.multinomial(area, n, replacement=True, generator=self.gen)
        u, v = torch.rand(n, generator=self.gen), torch.rand(n, generator=self.gen)
        flip = u + v > 1
        u, v = torch.where(flip, 1 - u, u), torch.where(flip, 1 - v, v)
        return fid, torch.stack([1 - u - v, u, v], dim=1)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        dd = np.load(self.files[i])
        body_verts = torch.tensor(dd["body_verts"]).float()
        posed_pc, _ = self._points(body_verts, self.faces, self.face_id, self.bary)
        cano_pc, cano_nml = self._points(self.cano, self.faces, self.face_id, self.bary)
        vtransf = torch.tensor(dd["vtransf"]).float()
        transf = torch.einsum("pijk,pi->pjk", vtransf[self.faces[self.face_id]], self.bary)
        cond = []
        for lf in self.leg_faces:
            fid, b = self._sample(body_verts, self.faces[lf], 2048)
            p_pc, p_nml = self._points(body_verts, self.faces[lf], fid, b)
            c_pc, _ = self._points(self.cano, self.faces[lf], fid, b)
            cond.append(torch.cat([c_pc, p_pc, p_nml], dim=-1))
        return {
            "frame": i,
            "body_verts": body_verts,
            "transf": transf,
            "body_pc": torch.cat([posed_pc, cano_pc, cano_nml], dim=-1),
            "gen_cond_pc": torch.stack(cond),
            "clothed_pc": torch.tensor(dd["scan_pc"]).float(),
            "clothed_nml": torch.tensor(dd["scan_n"]).float(),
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
    train_cols = train_columns(root)
    print(f"subject {args.subject}: {len(train)} train frames, shards {root}")
    mb_pq = sum(p.stat().st_size for p in (root / "train").glob("*.parquet")) / 1e6
    with tempfile.TemporaryDirectory() as tmp:
        files = write_official(Path(tmp), train, sub["bp_pixel"])
        mb_npz = sum(p.stat().st_size for p in files) / 1e6
        print(f"on disk: Parquet (all tables) {mb_pq:.1f} MB, official npz {mb_npz:.1f} MB")
        official = OfficialPerItem(files, load_npz(root / "subject.npz"))
        base = NpzPerFrame(files)
        sets = {
            "training read": FrameDataset(root, "train", train_cols),
            "training read + cache": FrameDataset(root, "train", train_cols, cache_mb=2048),
            "verts + scan": FrameDataset(root, "train", TRAIN_COLUMNS),
            "ALL columns": FrameDataset(root, "train", COLUMNS),
        }
        for ds in (official, base, *sets.values()):  # warm the page cache for every reader
            for i in range(len(ds)):
                ds[i]
        rows = {}
        for workers in (0, 2):
            fo, to, _ = measure(official, npz_collate, workers, args.epochs)
            fb, tb, _ = measure(base, npz_collate, workers, args.epochs)
            rows[("npz", workers)] = (fo, to)
            w = f"[workers {workers}]"
            print(f"{w} official (npz + per-item work)  : {fo:7.1f} frames/s  first batch {to * 1e3:5.0f} ms")
            print(f"{w} npz np.load only               : {fb:7.1f} frames/s  first batch {tb * 1e3:5.0f} ms")
            for name, ds in sets.items():
                f, t, mb = measure(ds, collate, workers, args.epochs)
                print(
                    f"[workers {workers}] parquet {name:22s}: {f:7.1f} frames/s  first batch {t * 1e3:5.0f} ms  "
                    f"({mb:.2f} MB/frame)  vs official {f / fo:5.2f}x, vs np.load only {f / fb:5.2f}x"
                )
        st = FrameStream(root, "train", shuffle=True, seed=0, columns=train_cols)
        f, t, _ = measure(st, collate, 0, args.epochs)
        ratio = f / rows[("npz", 0)][0]
        print(f"[workers 0] parquet stream (shuffled)        : {f:7.1f} frames/s  vs official {ratio:5.2f}x")


if __name__ == "__main__":
    main()
