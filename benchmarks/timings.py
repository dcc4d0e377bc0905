"""Component timings that used to be printed by tests (a test asserts; figures live here): the point splatter of the
evaluation renders and the SAM path's steps with the tiny test ONNX models (tests/test_sam.py's `export_tiny_sam`:
the official exports' contract, not SAM's weights, so these time the plumbing, not SAM's networks).

Prints the median (and min) of 5 runs after one warm-up, wall time on this machine (noisy under load).
Run: .venv/bin/python benchmarks/timings.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def timed(f: Callable[[], object], n: int = 5) -> tuple[float, float]:
    """(median, min) wall ms of n calls of f, after one warm-up call."""
    f()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times)), 1e3 * min(times)


def render() -> None:
    from model.eval.cameras import PinholeCamera
    from model.eval.render import render_points

    d = torch.randn(50_000, 3, generator=torch.Generator().manual_seed(0))
    d = d / d.norm(dim=1, keepdim=True)
    cam = PinholeCamera.resynth(512)
    med, lo = timed(lambda: render_points(d * 0.5, d, cam, radius=3.0))
    print(f"render_points, 50k points on a sphere @ 512², radius 3 px: median {med:.1f} ms (min {lo:.1f} ms)")


def sam() -> None:
    from test_sam import _image, _scene, export_tiny_sam

    from pipeline.stages.sam import SamOnnx, choose_prompts, segment_with_prompts

    prior, negative = _scene()
    img = _image(*prior.shape, seed=9)
    with tempfile.TemporaryDirectory(prefix="freecloth-sam-") as tmp:
        model = SamOnnx(*export_tiny_sam(Path(tmp)), threads=2)
        emb = model.embed(img)
        pts, lbl = choose_prompts(prior, negative, seed=0)
        rows = {
            "embed": timed(lambda: model.embed(img)),
            "predict (decode + postprocess)": timed(lambda: model.predict(emb, pts, lbl)),
            "choose_prompts": timed(lambda: choose_prompts(prior, negative, seed=0)),
            "segment_with_prompts (2 rounds, cached embedding)": timed(
                lambda: segment_with_prompts(model, img, prior, negative, embedding=emb)
            ),
        }
    h, w = prior.shape
    print(f"SAM path, tiny test ONNX models, {h}x{w} image, 2 threads:")
    for name, (med, lo) in rows.items():
        print(f"  {name}: median {med:.1f} ms (min {lo:.1f} ms)")


if __name__ == "__main__":
    render()
    sam()
