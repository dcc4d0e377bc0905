"""Temporal coherence of a trained run (the paper's stated limitation: frame-to-frame flicker of the generated region),
printed, never asserted.

For every pair of consecutive frames of one sequence of a split (frame ids in order, same ``sequence``), the Chamfer
distance (m², `model.eval.metrics.chamfer_distance`: squared nearest distances both ways) between the two predictions
is compared with the same distance between the two ground-truth scans, per branch: the unclothed / deformed /
generated output points (`FreeCloth.predict`, the full cloud, no FPS) against the scan points labelled skin /
near-body garment / loose garment. ratio = mean prediction CD / mean GT CD over the pairs: ≈ 1 moves like the
captured cloth; ≫ 1 in the generated branch is flicker beyond the real motion. A scan without labels (ReSynth) gets
the whole-cloud row only.

Run: .venv/bin/python benchmarks/temporal.py RUN [--split test] [--pairs N]
(e.g. a trained sim-longdress run: the simulated dress moves with the motion's history, so its scans carry real
frame-to-frame change; the procedural demos' garments are a function of the pose alone.)
"""

from __future__ import annotations

import argparse
import itertools
import os
from pathlib import Path

import numpy as np
import torch

from model.eval.metrics import chamfer_distance
from model.eval.plan import load_run
from model.net.subject import BRANCH_NAMES
from model.train.checkpoints import load_model
from model.train.data import FrameDataset

SCAN_OF_BRANCH = {0: 0, 1: 1, 2: 2}  # branch code -> scan label (0 skin, 1 near-body garment, 2 loose garment)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--pairs", type=int, default=None, help="only the first N consecutive pairs")
    args = ap.parse_args()
    torch.set_num_threads(1)
    info = load_run(args.run)
    model = load_model(info.run_dir, info.shards)
    ds = FrameDataset(info.shards, split=args.split)
    order = sorted(range(len(ds)), key=lambda i: (ds.reader.sequences[i], int(ds.reader.frame_ids[i])))
    pairs = [
        (a, b)
        for a, b in itertools.pairwise(order)
        if ds.reader.sequences[a] == ds.reader.sequences[b] and ds.reader.frame_ids[b] == ds.reader.frame_ids[a] + 1
    ][: args.pairs]
    if not pairs:
        raise SystemExit(f"{info.shards}: split {args.split} has no consecutive frames of one sequence")
    cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

    def frame(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if i not in cache:
            item = ds[i]
            v = torch.from_numpy(np.array(item["verts_xyz"], np.float32))[None]
            t = torch.from_numpy(np.array(item["verts_transform"], np.float32))[None]
            out = model.predict(v, t)
            if len(cache) > 2:  # only the current pair is needed
                cache.clear()
            cache[i] = (
                out.points[0].numpy(),
                out.branch.numpy(),
                np.array(item["scan_xyz"], np.float32),
                np.asarray(item["scan_label"]).astype(np.int64),
            )
        return cache[i]

    rows: dict[str, tuple[list[float], list[float]]] = {"all": ([], [])}
    rows.update({BRANCH_NAMES[b]: ([], []) for b in SCAN_OF_BRANCH})
    for a, b in pairs:
        pa, ba, sa, la = frame(a)
        pb, bb, sb, lb = frame(b)
        rows["all"][0].append(chamfer_distance(pa, pb))
        rows["all"][1].append(chamfer_distance(sa, sb))
        for code, label in SCAN_OF_BRANCH.items():
            qa, qb = pa[ba == code], pb[bb == code]
            ga, gb = sa[la == label], sb[lb == label]
            if min(len(qa), len(qb), len(ga), len(gb)) == 0:
                continue
            rows[BRANCH_NAMES[code]][0].append(chamfer_distance(qa, qb))
            rows[BRANCH_NAMES[code]][1].append(chamfer_distance(ga, gb))
    print(f"{info.subject} ({info.variant}, {info.preset}, step {info.step}), split {args.split}: {len(pairs)} pairs")
    print(f"load {os.getloadavg()[0]:.1f}")
    print("| branch | consecutive-prediction CD (1e-4 m²) | consecutive-GT-scan CD (1e-4 m²) | ratio |")
    print("|---|---:|---:|---:|")
    for name, (pred, gt) in rows.items():
        if not pred:
            print(f"| {name} | – | – | – |")
            continue
        p, g = 1e4 * float(np.mean(pred)), 1e4 * float(np.mean(gt))
        print(f"| {name} | {p:.3f} | {g:.3f} | {p / g if g > 0 else float('inf'):.2f} |")


if __name__ == "__main__":
    main()
