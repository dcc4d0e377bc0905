"""Animation speed: frames per second of the FreeCloth network at batch 1, torch eager vs onnxruntime (printed, never
asserted).

For each width preset (default `tiny` and `official`) the model is built as `freecloth train` builds it on a demo
subject's ``shards`` artifact (real anny sizes: 13,348 vertices, 40,898 UV body points; N_g by the garment; weights
from the preset's seed: speed does not depend on training), exported with `model.export.onnx.export_onnx` (checked
against torch on the test frames) and timed on the subject's test frames: `FreeCloth.predict` (torch, eval mode, no
gradients) and `OnnxPredictor` (onnxruntime, the CPU provider, or CUDA's when present and `--device cuda`). Each
measurement runs one warm-up frame, then `--reps` frames; the median wall time per frame is reported. Both runtimes
get the same intra-op thread count (`--threads`). `--pose` adds the body posing (`AnnyBody.pose`) that
`freecloth animate` pays per frame on top.

Run: .venv/bin/python benchmarks/animate.py [--subject demo-skirt] [--presets tiny official] [--reps 5]
     [--threads 1 2] [--device cpu|cuda] [--pose] [--profile] [--cache-dir DIR]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from model.export.onnx import OnnxPredictor, export_onnx
from model.net.freecloth import FreeCloth
from model.train.checkpoints import build_model
from model.train.config import TrainConfig
from model.train.data import FrameDataset
from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache
from pipeline.subject import find_subject


def print_profile(model: FreeCloth, frame: tuple[torch.Tensor, torch.Tensor], preset: str, top: int = 8) -> None:
    """The `top` torch operators by self CPU time in one eager frame (torch.profiler, 1 thread), as shares."""
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(1)
    with torch.no_grad(), profile(activities=[ProfilerActivity.CPU]) as prof:
        model.predict(*frame)
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in ops) or 1.0
    shares = ", ".join(f"{e.key} {100 * e.self_cpu_time_total / total:.0f} %" for e in ops[:top])
    print(f"  ({preset}, one torch frame, self CPU by operator: {shares})")


def median_seconds(fn, frames, reps: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Median (wall, process CPU) seconds of fn(verts, transform) over `reps` frames (cycling through `frames`),
    after one warm-up. On a shared machine the CPU seconds depend much less on the other jobs than the wall time."""
    fn(*frames[0])
    wall, cpu = [], []
    for k in range(reps):
        v, t = frames[k % len(frames)]
        t0, c0 = time.perf_counter(), time.process_time()
        fn(v, t)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--presets", nargs="+", default=["tiny", "official"])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--pose", action="store_true", help="also time AnnyBody.pose per frame")
    ap.add_argument("--profile", action="store_true", help="also the torch operators' shares of one eager frame")
    ap.add_argument("--cache-dir", default=os.environ.get("FREECLOTH_CACHE", "~/.cache/freecloth"))
    args = ap.parse_args()

    res = PIPELINE.run(find_subject(args.subject), Cache(Path(args.cache_dir).expanduser()), ["shards"], workers=1)
    shards = res["shards"].artifact.path
    ds = FrameDataset(shards, split="test")
    frames_np = [
        (np.array(ds[i]["verts_xyz"], np.float32), np.array(ds[i]["verts_transform"], np.float32)[:, :3])
        for i in range(min(4, len(ds)))
    ]
    dev = torch.device(args.device)
    load = os.getloadavg()[0]
    print(f"subject {args.subject}, {len(frames_np)} test frames, batch 1, device {args.device}, load {load:.1f}")
    print(f"torch {torch.__version__}, onnxruntime {__import__('onnxruntime').__version__}, {os.cpu_count()} CPUs")
    print()
    print(
        "| preset | threads | output points | torch eager: wall ms (FPS), CPU ms | onnxruntime: wall ms (FPS), CPU ms "
        "| ORT speed-up: wall, CPU | max diff m |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            cfg = TrainConfig.from_preset(preset).with_overrides({"device": args.device, "generated_points": "garment"})
            model = build_model(cfg, shards, dev).eval()
            frames_t = [(torch.from_numpy(v).to(dev)[None], torch.from_numpy(t).to(dev)[None]) for v, t in frames_np]
            check = [(i, v, t) for i, (v, t) in enumerate(frames_np)]
            path = Path(tmp) / f"{preset}.onnx"
            torch.set_num_threads(1)
            chk, _ = export_onnx(model, path, check)
            size_mb = path.stat().st_size / 1e6
            for threads in args.threads:
                torch.set_num_threads(threads)
                ort = OnnxPredictor(path, device=args.device, threads=threads)

                def eager(v: torch.Tensor, t: torch.Tensor, model: FreeCloth = model) -> None:
                    model.predict(v, t)
                    if dev.type == "cuda":
                        torch.cuda.synchronize()

                we, ce = median_seconds(eager, frames_t, args.reps)
                wo, co = median_seconds(ort, frames_np, args.reps)
                print(
                    f"| {preset} | {threads} | {model.n_output_points:,} | {1e3 * we:.0f} ({1 / we:.2f}), "
                    f"{1e3 * ce:.0f} | {1e3 * wo:.0f} ({1 / wo:.2f}), {1e3 * co:.0f} | {we / wo:.2f}x, {ce / co:.2f}x "
                    f"| {chk.max_abs_diff_points_m:.1e} |",
                    flush=True,
                )
            print(f"  ({preset}: {model.parameter_counts()['networks']:,} network parameters, ONNX {size_mb:.1f} MB)")
            if args.profile:
                print_profile(model, frames_t[0], preset)
    if args.pose:
        from pipeline.body.anny import AnnyBody

        body = AnnyBody(cache_dir=Path(args.cache_dir).expanduser())
        pose = body.rest_pose()
        t_pose, _ = median_seconds(lambda p, _: body.pose(p), [(pose, None)], args.reps)
        print(f"AnnyBody.pose: {1e3 * t_pose:.1f} ms per frame")
    print(f"load at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
