"""Loader benchmark on equal work: the official FreeCloth ReSynth loader vs ours, both ending with the SAME tensors at
the model's input, timed per batch from the sampler to those tensors on the training device.

Model input, both sides (B = batch, V body vertices, N = unclothed + deformed body points, L = 2048, S scan points):
body_verts (B, V, 3), transf (B, N, 3, 3) per-point LBS rotation, body_pc (B, N, 9) [posed xyz, canonical xyz,
canonical normal], gen_cond_pc (B, 4, L, 9) [canonical xyz, posed xyz, posed normal] on the 4 leg parts, clothed_pc
and clothed_nml (B, S, 3); float32, on --device. The benchmark checks keys, shapes, dtypes and devices, and the values
of every deterministic tensor, before timing (the official leg points are random per item; ours come from the
shards' pool of pre-sampled sets, one drawn per item, as training draws them).

Sides (same frames of a demo subject's `shards` artifact, built first if missing; same batch sampler):
- official: one uncompressed npz per frame holding only what the official dataset reads (body_verts, vtransf (V, 3, 3),
  scan_pc, scan_n); in the Dataset's __getitem__ the per-item work of AlvinYH/FreeCloth lib/dataset/resynth.py +
  lib/utils/sample.py (facts from its public code, re-written in torch without pytorch3d): posed and canonical
  body points and face normals from (face id, barycentrics) over the whole mesh, per-point transforms as the
  barycentric blend of vtransf, and 4 x 2048 leg points re-sampled area-weighted on the posed and canonical part
  meshes; then the DataLoader's stacking. It is not charged for the per-subject constants the official item also
  returns and collates (cano_verts, body_bary, body_tris, default_mask) nor for pytorch3d's Meshes objects.
- ours (bones): what `freecloth train` reads (`train_columns`: bones + scan; shard schema 3, one float32 column per
  vector component), collated; then in the main process, on the device, the work the model does there
  (model/train/data.py skin_vertices with the training loop's weights: sparse CSR on the CPU, dense on a GPU;
  model/net/surface.py blend_transforms, FreeCloth.condition of the `--preset`
  model config, default official) plus building body_pc. skin_vertices and the blends keep a vertex-major memory
  order, so ours' body_verts and transf are strided views (printed below), as training hands them to the model; the
  official ones are contiguous. Neither side computes per-point translations (the model places a deformed point at
  posed + R r, as the official one does).
- ours (ReSynth path): no bones, as for a ReSynth subject: the per-vertex table (xyz + transform) + scan are read,
  no skinning, the rest as above.
Configurations: DataLoader workers 0 and 2; without and with a per-process cache of decoded frames (`--cache`), which
BOTH sides then get (ours: FrameDataset(cache_mb); official: a dict of the arrays np.load decoded). First epoch = a
fresh DataLoader (worker start-up included); steady = the later epochs (persistent workers). Page cache warm for all.
Ratios are official time / our time for the same configuration, on wall time per batch and on CPU time per frame
(all processes: on a shared machine wall times follow its load, printed; CPU time much less; the gc.collect() that
shuts persistent workers down is not charged to either side). Then a profile of where each side's CPU time goes.

Run: .venv/bin/python benchmarks/loader.py [--subject demo-skirt] [--epochs 4] [--threads 1] [--no-cache]
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler

from model.net.config import model_config
from model.net.freecloth import FreeCloth, SubjectConstants
from model.net.surface import blend_transforms
from model.train.data import (
    TRAIN_COLUMNS,
    FrameDataset,
    ShardReader,
    collate,
    device_skin_weights,
    skin_vertices,
    train_columns,
)
from pipeline.body.parts import LEG_PARTS, face_parts
from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache
from pipeline.io import load_npz
from pipeline.subject import find_subject

KEYS = ("body_verts", "transf", "body_pc", "gen_cond_pc", "clothed_pc", "clothed_nml")
LEG_SAMPLES = 2048
EPS = 2.220446049250313e-16  # sys.float_info.epsilon, the official normal clamp

# ------------------------------------------------------------------------------------------------------- official


def _face_normals(tri: torch.Tensor) -> torch.Tensor:
    """(F, 3, 3) triangles -> (F, 3) unit (v1 - v0) x (v2 - v1), clamped as the official sampler does."""
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], dim=1)
    return n / n.norm(dim=1, keepdim=True).clamp(min=EPS)


def _points_with_bary(verts: torch.Tensor, faces: torch.Tensor, face_id: torch.Tensor, bary: torch.Tensor):
    """Points at (face id, barycentrics) and their face normals, from all faces of the mesh (as the official does)."""
    tri = verts[faces]
    return (tri[face_id] * bary[:, :, None]).sum(dim=1), _face_normals(tri)[face_id]


def _dual_sample(verts: torch.Tensor, cano: torch.Tensor, faces: torch.Tensor, n: int):
    """n area-weighted random points on a part mesh, posed and canonical (posed normals; canonical normals are
    computed and dropped, as the official does) -> canonical xyz, posed xyz, posed normal, each (n, 3)."""
    tri = verts[faces]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1).norm(dim=1) / 2
    fid = area.multinomial(n, replacement=True)
    u, v = torch.rand(2, n)
    su = u.sqrt()
    w = torch.stack([1 - su, su * (1 - v), su * v], dim=1)
    posed = (tri[fid] * w[:, :, None]).sum(dim=1)
    posed_n = _face_normals(tri)[fid]
    ctri = cano[faces]
    cano_p = (ctri[fid] * w[:, :, None]).sum(dim=1)
    _ = _face_normals(ctri)[fid]
    return cano_p, posed, posed_n


class OfficialReSynth(Dataset):
    """One npz per frame + the official per-item work in __getitem__ (see the module docstring)."""

    def __init__(self, files: list[Path], sub: dict[str, np.ndarray], cache: bool = False):
        self.files, self.cache = files, cache
        self._cache: dict[int, dict[str, np.ndarray]] = {}
        self._pid = os.getpid()
        self.faces = torch.from_numpy(sub["faces"].astype(np.int64))
        self.cano = torch.from_numpy(sub["canonical_vertices"])
        cut = sub["cutmap"]
        self.bary = {k: torch.from_numpy(sub["bp_bary"][cut == k]) for k in (0, 1)}
        self.face_id = {k: torch.from_numpy(sub["bp_face"][cut == k].astype(np.int64)) for k in (0, 1)}
        fp = face_parts(sub["vertex_parts"], sub["faces"])
        self.part_faces = [np.flatnonzero(fp == int(p)) for p in LEG_PARTS]

    def __len__(self) -> int:
        return len(self.files)

    def _load(self, i: int) -> dict[str, np.ndarray]:
        if self._pid != os.getpid():
            self._cache, self._pid = {}, os.getpid()
        if i in self._cache:
            return self._cache[i]
        with np.load(self.files[i]) as z:
            out = {k: z[k] for k in ("body_verts", "vtransf", "scan_pc", "scan_n")}
        if self.cache:
            self._cache[i] = out
        return out

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        dd = self._load(i)
        body_verts = torch.tensor(dd["body_verts"]).float()
        bary = torch.cat([self.bary[0], self.bary[1]])
        face_id = torch.cat([self.face_id[0], self.face_id[1]])
        posed_pc, _ = _points_with_bary(body_verts, self.faces, face_id, bary)
        cano_pc, cano_nml = _points_with_bary(self.cano, self.faces, face_id, bary)
        body_pc = torch.cat([posed_pc, cano_pc, cano_nml], dim=-1)
        tris = self.faces[face_id]
        vtransf = torch.tensor(dd["vtransf"]).float()
        transf = torch.einsum("pijk,pi->pjk", vtransf[tris], bary)
        cond = []
        for pf in self.part_faces:
            c, p, n = _dual_sample(body_verts, self.cano, self.faces[pf], LEG_SAMPLES)
            cond.append(torch.cat([c, p, n], dim=-1))
        return {
            "body_verts": body_verts,
            "transf": transf,
            "body_pc": body_pc,
            "gen_cond_pc": torch.stack(cond),
            "clothed_pc": torch.tensor(dd["scan_pc"]).float(),
            "clothed_nml": torch.tensor(dd["scan_n"]).float(),
        }


def official_collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def write_official(root: Path, shards: Path) -> list[Path]:
    """One uncompressed npz per train frame (as ReSynth ships them) with only the keys the official dataset reads."""
    full = ShardReader(shards, "train", TRAIN_COLUMNS)
    files = []
    for i in range(len(full)):
        f = full.read(i)
        p = root / f"frame_{i:04d}.npz"
        np.savez(
            p,
            body_verts=f["verts_xyz"],
            vtransf=np.ascontiguousarray(f["verts_transform"][:, :, :3]),
            scan_pc=f["scan_xyz"],
            scan_n=f["scan_normal"],
        )
        files.append(p)
    return files


# ------------------------------------------------------------------------------------------------------------ ours


class OursToDevice:
    """The main-process half of our loader: the collated batch -> the model-input tensors on `device`, with the
    functions the model and the training loop use. `parts` accumulates seconds per piece when profiling."""

    def __init__(self, shards: Path, model: FreeCloth, n_bones: int, device: torch.device):
        sub = load_npz(shards / "subject.npz")
        self.model, self.device = model, device
        weights = device_skin_weights(sub["skin_indices"], sub["skin_weights"], n_bones, device)  # as training
        self.skin = (weights, torch.from_numpy(sub["canonical_vertices"]).to(device))
        self.body_const = torch.cat([model.body_canonical, model.body_normal], dim=-1)  # body_pc's constant (N, 6)
        self.parts: dict[str, float] | None = None

    def _tick(self, name: str, t0: float) -> float:
        t = time.process_time()
        if self.parts is not None:
            self.parts[name] = self.parts.get(name, 0.0) + t - t0
        return t

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        dev, m = self.device, self.model
        t = time.process_time()
        if "bones" in batch:
            bones = batch["bones"].to(dev, non_blocking=True)
            verts, transforms = skin_vertices(bones, *self.skin)
            t = self._tick("skin_vertices", t)
        else:
            verts = batch["verts_xyz"].to(dev, non_blocking=True)
            transforms = batch["verts_transform"].to(dev, non_blocking=True)
        posed, rot = blend_transforms(verts, transforms, m.body_corners, m.body_bary)
        t = self._tick("blend_transforms", t)
        b, n = posed.shape[:2]
        body_pc = posed.new_empty(b, n, 9)  # two copies in place, no expanded constant concatenated
        body_pc[..., :3] = posed
        body_pc[..., 3:] = self.body_const
        t = self._tick("body_pc", t)
        n_sets = int(getattr(m, "n_condition_sets", 1))  # a pool of leg sample sets: one drawn per item, as training
        cond = m.condition(verts, torch.randint(0, n_sets, (b,), device=dev)) if n_sets > 1 else m.condition(verts)
        t = self._tick("condition", t)
        return {
            "body_verts": verts,
            "transf": rot,
            "body_pc": body_pc,
            "gen_cond_pc": cond,
            "clothed_pc": batch["scan_xyz"].to(dev, non_blocking=True),
            "clothed_nml": batch["scan_normal"].to(dev, non_blocking=True),
        }


def resynth_path(root: Path, cache_mb: float = 0.0) -> FrameDataset:
    """Our dataset as for a ReSynth subject: the per-vertex table + scan, and no bones (a ReSynth shard has none)."""
    ds = FrameDataset(root, "train", TRAIN_COLUMNS, cache_mb)
    ds.reader.bones = None
    return ds


# ------------------------------------------------------------------------------------------------------- measuring


def loader_for(ds: Dataset, collate_fn: Callable, workers: int, seed: int, batch: int, pin: bool) -> DataLoader:
    """The same shuffled, drop-last batch sampler (the official loader's) for every side."""
    sampler = BatchSampler(RandomSampler(ds, generator=torch.Generator().manual_seed(seed)), batch, drop_last=True)
    return DataLoader(
        ds,
        batch_sampler=sampler,
        collate_fn=collate_fn,
        num_workers=workers,
        persistent_workers=workers > 0,
        pin_memory=pin,
    )


def cpu_seconds() -> float:
    """CPU time of this process plus its finished children (the DataLoader workers, once shut down)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + r.ru_utime + r.ru_stime


@dataclass
class Side:
    """One loader: its dataset, collate, and the main-process step to the model input."""

    name: str
    make_dataset: Callable[[], Dataset]  # a fresh one per run: every run starts with an empty frame cache
    collate: Callable
    to_input: Callable[[dict[str, torch.Tensor]], dict[str, torch.Tensor]]


@dataclass
class Timing:
    """first: mean wall s/batch of the first epoch (DataLoader + worker start-up included); steady: median wall
    s/batch of the later epochs; cpu: CPU s per frame over all epochs, all processes (load-independent);
    cpu_steady: the same over the later epochs only (workers read from /proc while they run: a long training run,
    where the workers' start-up is paid once)."""

    first: float
    steady: float
    cpu: float
    cpu_steady: float

    def best(self, other: Timing | None) -> Timing:
        if other is None:
            return self
        pairs = zip(
            (self.first, self.steady, self.cpu, self.cpu_steady),
            (other.first, other.steady, other.cpu, other.cpu_steady),
            strict=True,
        )
        return Timing(*(min(a, b) for a, b in pairs))


def worker_cpu_seconds(dl: DataLoader) -> float:
    """CPU time so far of a DataLoader's live worker processes (utime + stime from /proc/<pid>/stat)."""
    it = getattr(dl, "_iterator", None)
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for w in getattr(it, "_workers", []) if it is not None else []:
        with open(f"/proc/{w.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime (fields 14, 15 of proc(5))
    return total


def time_side(side: Side, workers: int, epochs: int, batch: int, pin: bool) -> Timing:
    """Per batch: from asking the loader for it to its model-input tensors being ready on the device."""
    per_epoch: list[list[float]] = []
    gc.collect()  # the previous run's garbage is not collected inside this one
    c0 = cpu_seconds()
    t0 = time.perf_counter()
    dl = loader_for(side.make_dataset(), side.collate, workers, 0, batch, pin)
    frames = 0
    steady0, steady_frames = 0.0, 0
    for e in range(epochs):
        if e == 1:  # the first epoch's end: worker start-up and the first reads are behind
            steady0, steady_frames = time.process_time() + worker_cpu_seconds(dl), frames
        per: list[float] = []
        for b in dl:
            x = side.to_input(b)
            _ = float(x["clothed_pc"][0, 0, 0])  # materialised (and synchronised on cuda)
            frames += x["clothed_pc"].shape[0]
            t = time.perf_counter()
            per.append(t - t0)
            t0 = t
        per_epoch.append(per)
        t0 = time.perf_counter()
    steady = (time.process_time() + worker_cpu_seconds(dl) - steady0) / max(frames - steady_frames, 1)
    del dl, b
    g0 = time.process_time()
    gc.collect()  # shuts the persistent workers down, so their CPU time is counted ...
    g = time.process_time() - g0  # ... but the heap walk itself (~0.1 s, the whole process's heap) is not loading
    cpu = (cpu_seconds() - c0 - g) / frames
    later = [x for e in per_epoch[1:] for x in e]
    wall_steady = float(np.median(later)) if later else float("nan")
    return Timing(float(np.mean(per_epoch[0])), wall_steady, cpu, steady if later else float("nan"))


def check_equal(official: dict[str, torch.Tensor], ours: dict[str, torch.Tensor], name: str) -> None:
    """Same keys, shapes, dtypes, devices; deterministic values equal. Raises SystemExit otherwise."""
    if set(official) != set(ours):
        raise SystemExit(f"model inputs differ in keys: official {sorted(official)}, ours {sorted(ours)}")
    for k in KEYS:
        a, b = official[k], ours[k]
        if a.shape != b.shape or a.dtype != b.dtype or a.device != b.device:
            raise SystemExit(f"{k}: official {a.dtype} {tuple(a.shape)} {a.device}, ours {b.dtype} {tuple(b.shape)}")
    cmp = {
        "body_verts": (official["body_verts"], ours["body_verts"]),
        "transf": (official["transf"], ours["transf"]),
        "body_pc posed+canonical xyz": (official["body_pc"][..., :6], ours["body_pc"][..., :6]),
        "clothed_pc/nml": (torch.cat([official[k] for k in KEYS[4:]]), torch.cat([ours[k] for k in KEYS[4:]])),
    }
    worst = {k: float((a - b).abs().max()) for k, (a, b) in cmp.items()}
    shapes = ", ".join(f"{k} {tuple(official[k].shape)}" for k in KEYS)
    print(f"model input, official and {name}: {shapes}, float32 on {official['body_verts'].device}")
    print("  max |official - ours|: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    if max(worst.values()) > 1e-4:
        raise SystemExit(f"official and {name} do not deliver the same model input")
    strided = [k for k in KEYS if not ours[k].is_contiguous()]
    print(f"  {name}: strided views (not contiguous): {', '.join(strided) or 'none'}")
    normals = float((official["body_pc"][..., 6:] - ours["body_pc"][..., 6:]).abs().max())
    kind = "the same face normals" if normals < 1e-4 else "different normals (this preset's body normals)"
    print(f"  body_pc canonical normals: {kind}, max diff {normals:.1e}")


def profile_official(ds: OfficialReSynth, n: int) -> dict[str, float]:
    """CPU ms per frame of each piece of the official item (workers 0)."""
    parts: dict[str, float] = {}

    def tick(name: str, t0: float) -> float:
        t = time.process_time()
        parts[name] = parts.get(name, 0.0) + (t - t0) * 1e3 / n
        return t

    for i in range(n):
        t = time.process_time()
        dd = ds._load(i % len(ds))
        body_verts = torch.tensor(dd["body_verts"]).float()
        vtransf = torch.tensor(dd["vtransf"]).float()
        scan = torch.tensor(dd["scan_pc"]).float(), torch.tensor(dd["scan_n"]).float()
        t = tick("np.load + tensors", t)
        bary = torch.cat([ds.bary[0], ds.bary[1]])
        face_id = torch.cat([ds.face_id[0], ds.face_id[1]])
        posed_pc, _ = _points_with_bary(body_verts, ds.faces, face_id, bary)
        cano_pc, cano_nml = _points_with_bary(ds.cano, ds.faces, face_id, bary)
        torch.cat([posed_pc, cano_pc, cano_nml], dim=-1)
        t = tick("body points + normals", t)
        torch.einsum("pijk,pi->pjk", vtransf[ds.faces[face_id]], bary)
        t = tick("point transforms", t)
        for pf in ds.part_faces:
            torch.cat(_dual_sample(body_verts, ds.cano, ds.faces[pf], LEG_SAMPLES), dim=-1)
        tick("leg points (4 x 2048)", t)
        del scan
    return parts


def print_rows(timings: dict[str, Timing], workers: int, batch: int) -> None:
    ref = timings["official"]
    for name, t in timings.items():
        ratio = ""
        if name != "official":
            ratio = f"  | official/ours: first {ref.first / t.first:5.2f}x steady {ref.steady / t.steady:5.2f}x"
            ratio += f" CPU {ref.cpu / t.cpu:5.2f}x (steady {ref.cpu_steady / t.cpu_steady:5.2f}x)"
        print(
            f"  workers {workers}  {name:22s}: first {t.first * 1e3:6.1f}  steady {t.steady * 1e3:6.1f} "
            f"({batch / t.steady:5.1f} frames/s)  CPU {t.cpu * 1e3:5.1f} (steady {t.cpu_steady * 1e3:4.1f}) "
            f"ms/frame{ratio}"
        )


def profile(official: OfficialReSynth, sides: dict[str, tuple[FrameDataset, OursToDevice]], batch: int) -> None:
    """Where the time goes, workers 0, no cache: CPU ms per frame of each piece (process time: load-independent)."""
    n = 2 * batch
    parts = profile_official(official, n)
    print("  official: " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()) + f" (sum {sum(parts.values()):.1f})")
    for name, (ds, ours) in sides.items():
        ours.parts = {}
        t_read = t_coll = 0.0
        for s in range(0, n, batch):
            t = time.process_time()
            items = [ds[i % len(ds)] for i in range(s, s + batch)]
            t_read += time.process_time() - t
            t = time.process_time()
            b = collate(items)
            t_coll += time.process_time() - t
            ours(b)
        prof = {"shard read": t_read, "collate": t_coll, **ours.parts}
        total = sum(prof.values()) * 1e3 / n
        print(f"  {name}: " + ", ".join(f"{k} {v * 1e3 / n:.1f}" for k, v in prof.items()) + f" (sum {total:.1f})")
        ours.parts = None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--epochs", type=int, default=4, help="epochs per configuration: the first + steady ones")
    ap.add_argument("--rounds", type=int, default=1, help="repeat every configuration, keep the best of each figure")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the main process (both sides)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workers", nargs="+", type=int, default=[0, 2])
    ap.add_argument("--preset", default="official", help="model config whose condition / normals ours computes")
    ap.add_argument("--no-cache", action="store_true", help="skip the runs with a decoded-frame cache on both sides")
    ap.add_argument("--cache-dir", default=os.environ.get("FREECLOTH_CACHE", "~/.cache/freecloth"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    res = PIPELINE.run(find_subject(args.subject), Cache(Path(args.cache_dir).expanduser()), ["shards"], workers=2)
    root = res["shards"].artifact.path
    sub = load_npz(root / "subject.npz")
    t0 = time.perf_counter()
    model = FreeCloth(model_config(args.preset), SubjectConstants.from_arrays(sub, str(root))).to(device)
    t_model = time.perf_counter() - t0
    cols = train_columns(root)
    bones_ds = FrameDataset(root, "train", cols)
    bones = bones_ds.reader.bones
    ours = OursToDevice(root, model, bones.shape[1] if bones is not None else 0, device)
    load = os.getloadavg()
    print(
        f"subject {args.subject}: {len(bones_ds)} train frames, batch {args.batch} (drop last), V={model.n_vertices}, "
        f"N={model.n_unclothed + model.n_deformed} body points; torch {torch.__version__}, {args.threads} main-process "
        f"thread(s), 1 per worker; device {device}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on "
        f"{os.cpu_count()} cores (wall times under load are noisy; CPU ms/frame is not)"
    )
    print(f"set-up once per run, not timed below: our model constants + topology {t_model:.2f} s")
    pin = device.type == "cuda"
    with tempfile.TemporaryDirectory() as tmp:
        files = write_official(Path(tmp), root)
        mb_npz = sum(p.stat().st_size for p in files) / len(files) / 1e6
        mb = {
            t: sum(p.stat().st_size for p in (root / "train").glob(f"{t}-*.parquet")) / len(files) / 1e6
            for t in ("scan", "verts")
        }
        print(
            f"on disk per frame: official npz {mb_npz:.2f} MB; ours scan {mb['scan']:.2f} MB + bones "
            f"{0 if bones is None else bones[0].nbytes} B (ReSynth path: + verts {mb['verts']:.2f} MB)"
        )
        official = OfficialReSynth(files, sub)
        idx = list(range(args.batch))
        ref = official_collate([official[i] for i in idx])
        check_equal(ref, ours(collate([bones_ds[i] for i in idx])), "ours (bones)")
        check_equal(ref, ours(collate([resynth_path(root)[i] for i in idx])), "ours (ReSynth path)")
        n_sets = int(getattr(model, "n_condition_sets", 1))
        ours_legs = f"draws one of {n_sets} pre-sampled leg sets per item" if n_sets > 1 else "uses one fixed leg set"
        normals = getattr(model.config, "condition_normals", "vertex")
        print(f"gen_cond_pc: official re-samples random leg points per item; ours {ours_legs} ({normals} normals)")
        for ds in (official, bones_ds, resynth_path(root)):  # page cache warm for every reader
            for i in range(len(ds)):
                ds[i]
        for cached in (False,) if args.no_cache else (False, True):
            cache_mb = 4096 if cached else 0
            sides = [
                Side("official", lambda c=cached: OfficialReSynth(files, sub, c), official_collate, _to(device)),
                Side("ours (bones)", lambda c=cache_mb: FrameDataset(root, "train", cols, c), collate, ours),
                Side("ours (ReSynth path)", lambda c=cache_mb: resynth_path(root, c), collate, ours),
            ]
            tag = "decoded-frame cache on BOTH sides" if cached else "no cache on either side"
            print(
                f"\n[{tag}] wall ms per batch of {args.batch}; CPU ms per frame over all {args.epochs} epochs "
                "(steady: the epochs after the first, worker start-up excluded)"
            )
            for workers in args.workers:
                timings: dict[str, Timing] = {}
                for _ in range(args.rounds):
                    for side in sides:
                        timings[side.name] = time_side(side, workers, args.epochs, args.batch, pin).best(
                            timings.get(side.name)
                        )
                print_rows(timings, workers, args.batch)
        print(f"\nprofile, workers 0, no cache, CPU ms per frame (load average now {os.getloadavg()[0]:.2f}):")
        sides_p = {"ours (bones)": (bones_ds, ours), "ours (ReSynth path)": (resynth_path(root), ours)}
        profile(official, sides_p, args.batch)


def _to(device: torch.device) -> Callable[[dict[str, torch.Tensor]], dict[str, torch.Tensor]]:
    """The official side's step to the model input: the collated tensors moved to the device (no-op on CPU)."""
    return lambda b: {k: v.to(device, non_blocking=True) for k, v in b.items()}


if __name__ == "__main__":
    main()
