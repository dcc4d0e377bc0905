"""Where the untrained generator puts its points (issue 21 §3): the official `anchor: box` (absolute coordinates in a
tanh box, a blob around the origin) against `anchor: body` (offsets from loose-region body points), on a subject's
training frames: the loose-region distances the evaluation reports (generated points → the scan's loose cloth and
back, mean squared, 1e-4 m²) and the generated cloud's mean and per-axis spread, averaged over model seeds.

Run: .venv/bin/python benchmarks/generator_init.py [--subject sim-longdress] [--generated-points 4096] [--frames 4]
     [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from model.net import ops
from model.net.freecloth import FreeCloth
from model.net.subject import SubjectConstants
from model.train.config import TrainConfig
from model.train.data import FrameDataset, collate
from pipeline.labels import LABEL_LOOSE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", default="sim-longdress")
    ap.add_argument("--generated-points", type=int, default=4096)
    ap.add_argument("--frames", type=int, default=4, help="the first N training frames")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--cache-dir", default=os.environ.get("FREECLOTH_CACHE", "~/.cache/freecloth"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache
    from pipeline.subject import find_subject

    res = PIPELINE.run(find_subject(args.subject), Cache(Path(args.cache_dir).expanduser()), ["shards"], workers=2)
    shards = Path(res["shards"].artifact.path)
    consts = SubjectConstants.load(shards)
    ds = FrameDataset(shards, "train", {"verts": ("xyz", "transform"), "scan": ("xyz", "label")})
    batch = collate([ds[i] for i in range(min(args.frames, len(ds)))])
    loose = batch["scan_label"] == LABEL_LOOSE  # (B, S)
    print(f"{args.subject}: N_g {args.generated_points}, {loose.shape[0]} training frames, seeds {args.seeds}")
    for anchor in ("box", "body"):
        rows = []
        for seed in args.seeds:
            cfg = TrainConfig.from_preset("tiny").with_overrides(
                {"generated_points": args.generated_points, "model": {"generator": {"anchor": anchor}}},
                source="generator_init",
            )
            torch.manual_seed(seed)
            model = FreeCloth(cfg.get_model_config(), consts).eval()
            with torch.no_grad():
                gen = model(batch["verts_xyz"], batch["verts_transform"]).generated  # (B, N_g, 3)
            p2g, g2p = [], []
            for b in range(gen.shape[0]):
                cloth = batch["scan_xyz"][b][loose[b]][None]
                p2g.append(float(ops.nearest_neighbor(gen[b : b + 1], cloth)[0].mean()))
                g2p.append(float(ops.nearest_neighbor(cloth, gen[b : b + 1])[0].mean()))
            flat = gen.reshape(-1, 3).numpy()
            rows.append((np.mean(p2g) * 1e4, np.mean(g2p) * 1e4, flat.mean(0), flat.std(0)))
        p2g_m = np.mean([r[0] for r in rows])
        g2p_m = np.mean([r[1] for r in rows])
        mean = np.mean([r[2] for r in rows], axis=0)
        std = np.mean([r[3] for r in rows], axis=0)
        print(
            f"  anchor {anchor:4s}: generated → loose cloth {p2g_m:7.1f}, loose cloth → generated {g2p_m:7.1f} "
            f"(1e-4 m², mean over seeds); cloud mean ({', '.join(f'{v:+.3f}' for v in mean)}) m, per-axis std "
            f"({', '.join(f'{v:.3f}' for v in std)}) m"
        )


if __name__ == "__main__":
    main()
