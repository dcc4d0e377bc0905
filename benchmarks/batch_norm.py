"""The generator's batch-normalised global code against the batch size: how far train-mode and eval-mode predictions
of the same trained hybrid drift apart (printed, never asserted; `freecloth train` warns below the batch this
measures as safe, `model.train.config.BATCH_NORM_MIN_BATCH`).

For each batch size and `part_encoder.global_norm` (batch: official; group: GroupNorm over the item's channels) a tiny
hybrid trains on the subject for the same number of frame visits (steps = visits / batch), then
`model.eval.batchstats.train_eval_gap` predicts training frames in batches of that size in train mode (batch
statistics) and eval mode (running statistics): whole-cloud CD of both against the scans and the mean distance
between the two modes' generated points; the same after the running statistics are recomputed on those batches
(settled: what remains is the batch statistics themselves, not their lag behind the weights); and the eval-mode CD on
held-out test frames (what a user of the trained run gets).

Run: .venv/bin/python benchmarks/batch_norm.py [--subject demo-skirt] [--batches 2 4 8] [--norms batch group]
     [--visits 240] [--generated-points 4096] [--seeds 0] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from model.eval.batchstats import train_eval_gap
from model.train.config import TrainConfig
from model.train.loop import train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--batches", nargs="+", type=int, default=[2, 4, 8])
    ap.add_argument("--norms", nargs="+", default=["batch", "group"])
    ap.add_argument("--visits", type=int, default=240, help="frame visits per run (steps = visits / batch)")
    ap.add_argument("--generated-points", type=int, default=4096)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache-dir", default=os.environ.get("FREECLOTH_CACHE", "~/.cache/freecloth"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache
    from pipeline.subject import find_subject

    res = PIPELINE.run(find_subject(args.subject), Cache(Path(args.cache_dir).expanduser()), ["shards"], workers=2)
    shards = Path(res["shards"].artifact.path)
    print(f"subject {args.subject}, tiny widths, N_g {args.generated_points}, {args.visits} frame visits per run, "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    print(
        "| batch | global_norm | seed | steps | CD train | CD eval | shift (mm) | settled: CD train | CD eval | "
        "shift (mm) | test: CD eval | gen CD eval |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for batch in args.batches:
        for norm in args.norms:
            for seed in args.seeds:
                cfg = TrainConfig.from_preset("tiny").with_overrides(
                    {
                        "device": "cpu",
                        "epochs": 100000,
                        "batch_size": batch,
                        "checkpoint_every": 0,
                        "log_every": 50,
                        "seed": seed,
                        "generated_points": args.generated_points,
                        "loss": {"normal_start_epoch": 1},
                        "model": {"flip": "posed-x", "part_encoder": {"global_norm": norm}},
                    },
                    "benchmark",
                )
                steps = max(1, args.visits // batch)
                with tempfile.TemporaryDirectory() as tmp:
                    t0 = time.process_time()
                    train(cfg, shards, Path(tmp) / "run", stop_after=steps)
                    n = max(1, 16 // batch)
                    g = train_eval_gap(Path(tmp) / "run", batches=n)
                    s = train_eval_gap(Path(tmp) / "run", batches=n, settle=True)
                    t = train_eval_gap(Path(tmp) / "run", batches=n, split="test")
                    cpu = time.process_time() - t0
                print(
                    f"| {batch} | {norm} | {seed} | {steps} | {g['cd_train']:.3f} | {g['cd_eval']:.3f} | "
                    f"{g['gen_shift']:.1f} | {s['cd_train']:.3f} | {s['cd_eval']:.3f} | {s['gen_shift']:.1f} | "
                    f"{t['cd_eval']:.3f} | {t['gen_eval']:.3f} |  ({cpu:.0f} s CPU)",
                    flush=True,
                )
    print(
        "CD in 1e-4 m² (symmetric squared, whole cloud; gen: generated points → scan, one-sided), shift: mean distance "
        "between the two modes' generated points; settled: running statistics recomputed on the same batches first "
        "(what is left is the batch statistics, not their lag); test: held-out frames, eval mode, what a user gets"
    )


if __name__ == "__main__":
    main()
