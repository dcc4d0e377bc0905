"""The generator's condition: per-item variation from a pool of pre-grouped sample sets vs re-grouping every item.

On a demo subject's ``shards`` artifact (built first if missing) with the official part-encoder sizes (4 parts x 2048
points, SA 512/128/32/8), each side turns a batch of posed bodies into part styles (B, 4, 512), forward + backward:
  fixed     one condition set for every item (`condition_sampling: first`): stored grouping
  pool      one of the shards' K sets per item (`pool`, what training does): stored grouping of all K sets, gathered
  regroup   one of the same K sets per item, its grouping (FPS + ball query) computed in the step, as a loader that
            re-samples points per item (the official code) must
All three end with the same kind of tensor from the same point sets; `pool` and `regroup` from identical sets, so their
styles agree (printed). Also prints the model build time (grouping of 1 vs K sets) and the sets' statistics: distinct
points per part and the area-uniformity χ² (9 dof) of the pool vs the legacy UV index set.

Run: .venv/bin/python benchmarks/condition_pool.py [--subject demo-skirt] [--batch 4] [--repeats 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from model.net.config import ModelConfig
from model.net.freecloth import FreeCloth, SubjectConstants
from pipeline.body.geometry import face_areas
from pipeline.body.parts import LEG_PARTS


def _chi2(faces: np.ndarray, all_faces: np.ndarray, vparts: np.ndarray, area: np.ndarray, part: int) -> float:
    """χ² of the points on the part's interior triangles over 10 equal-area bins of them (9 dof; mean 9 if uniform)."""
    inner = np.flatnonzero((vparts[all_faces] == part).all(1))
    cum = np.cumsum(area[inner]) / area[inner].sum()
    edges = inner[np.searchsorted(cum, np.linspace(0, 1, 11)[1:-1])]
    counts = np.bincount(np.searchsorted(edges, faces[np.isin(faces, inner)], side="right"), minlength=10)
    return float(((counts - counts.mean()) ** 2 / counts.mean()).sum())


def _time(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from fidelity import cache_root, shards_of

    from pipeline.engine.cache import Cache
    from pipeline.io import load_npz

    shards = shards_of(args.subject, Cache(cache_root()))
    consts = SubjectConstants.load(shards)
    sub = load_npz(Path(shards) / "subject.npz")
    f, vp = sub["faces"], sub["vertex_parts"]
    area = face_areas(sub["canonical_vertices"], f)
    print(f"{args.subject}: shards {Path(shards).name[:12]}, torch threads {args.threads}, batch {args.batch}")
    for j, part in enumerate(LEG_PARTS):
        legacy = sub["leg_ids"][j]
        pool = sub["leg_pool_face"][:, j]
        chi_pool = np.mean([_chi2(pool[k], f, vp, area, int(part)) for k in range(len(pool))])
        chi_uv = _chi2(sub["bp_face"][legacy], f, vp, area, int(part))
        print(
            f"  {part.name:10s} distinct: legacy UV {len(np.unique(legacy)) / len(legacy):6.1%}, pool 100.0% | "
            f"area-uniformity χ²(9): legacy UV {chi_uv:6.1f}, pool {chi_pool:5.1f} (mean of {len(pool)} sets)"
        )

    base = ModelConfig.official()
    models = {}
    for name, sampling in (("fixed", "first"), ("pool", "pool")):
        t = time.perf_counter()
        models[name] = FreeCloth(base.replace(condition_sampling=sampling), consts).train()
        print(f"build ({name}: {models[name].n_condition_sets} set(s) grouped): {time.perf_counter() - t:.2f} s")
    pool = models["pool"]
    k = pool.n_condition_sets
    from model.train.data import FrameDataset, collate

    ds = FrameDataset(shards, "train", {"verts": ("xyz",), "scan": ("xyz",)})
    verts = collate([ds[i % len(ds)] for i in range(args.batch)])["verts_xyz"]
    sets = torch.from_numpy(np.random.default_rng(0).integers(0, k, args.batch))
    enc = pool.part_encoder
    assert enc is not None

    def styles(model: FreeCloth, s: torch.Tensor | None, regroup: bool = False) -> torch.Tensor:
        cond = model.condition(verts, s)
        if regroup:
            return model.part_encoder(cond, recompute_topology=True)  # type: ignore[misc]
        return model._styles(cond, None, model._sets(len(verts), s, verts.device))

    def step(model: FreeCloth, s: torch.Tensor | None, regroup: bool = False) -> None:
        model.zero_grad(set_to_none=True)
        styles(model, s, regroup).square().mean().backward()

    with torch.no_grad():
        gap = float((styles(pool, sets) - styles(pool, sets, regroup=True)).abs().max())
    print(f"pool vs regroup styles, same sets: max |diff| {gap:.2e}")
    t_fixed = _time(lambda: step(models["fixed"], None), args.repeats)
    t_pool = _time(lambda: step(pool, sets), args.repeats)
    t_regroup = _time(lambda: step(pool, sets, regroup=True), args.repeats)
    print(f"part styles, forward + backward, per batch of {args.batch} (mean of {args.repeats}):")
    print(f"  fixed   {t_fixed * 1e3:8.1f} ms  one stored set")
    print(f"  pool    {t_pool * 1e3:8.1f} ms  one of {k} stored sets per item ({t_pool / t_fixed:.2f}x fixed)")
    print(f"  regroup {t_regroup * 1e3:8.1f} ms  grouping recomputed per item ({t_regroup / t_pool:.2f}x pool)")


if __name__ == "__main__":
    main()
