"""The SAM path of the DAG on real subjects, with the tiny test ONNX models (issue 12, item 6).

SAM weights cannot be had here, so this runs the `segment` stage's SAM backend with the tiny encoder / decoder the
tests build (tests/test_sam.py: the official exports' input/output names, ranks and dtypes; the decoder's mask is a
known function of the prompts: discs around the positive points, cut by the negative ones). What it shows is that the
whole SAM path (normal maps -> SAM image contract -> automatic prompts from the geometric prior -> prompt rounds ->
masks -> back-projection -> cut map) runs on a subject's welded scans and what it costs; its IoUs are those of a
disc-painting decoder, NOT of SAM. The geometric backend's figures are printed beside them (same frames, same DAG).

Run: .venv/bin/python benchmarks/sam_path.py [--subjects sim-skirt,sim-longdress]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", default="sim-skirt,sim-longdress")
    args = ap.parse_args()
    from pipeline.body.anny import default_cache_dir
    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache
    from pipeline.subject import find_subject, resolve_segment

    cache = Cache(default_cache_dir())
    print("backend: 'sam' = the tiny test decoder (disc masks around the prompts), not SAM; 'geometric' = the default")
    print(f"{'subject':16s} {'backend':9s} {'mask front':>10s} {'mask back':>9s} {'gen IoU':>8s} {'def IoU':>8s} "
          f"{'unc IoU':>8s} {'segment s':>9s}")  # fmt: skip
    from test_sam import export_tiny_sam

    with tempfile.TemporaryDirectory(prefix="freecloth-sam-") as tmp:
        enc, dec = export_tiny_sam(Path(tmp))
        for sid in args.subjects.split(","):
            for backend in ("geometric", "sam"):
                subj = resolve_segment(find_subject(sid), backend, enc if backend == "sam" else None,
                                       dec if backend == "sam" else None)  # fmt: skip
                t0 = time.perf_counter()
                res = PIPELINE.run(subj, cache, ["cutmap"], workers=2)
                wall = time.perf_counter() - t0
                seg = res["segment"].artifact.manifest.get("stats", {})
                acc = res["cutmap"].artifact.manifest.get("stats", {}).get("accuracy", {})
                miou = seg.get("mask_iou", {})
                secs = res["segment"].seconds if res["segment"].status == "ran" else float("nan")
                print(
                    f"{sid:16s} {backend:9s} {miou.get('front', float('nan')):10.4f} "
                    f"{miou.get('back', float('nan')):9.4f} {acc.get('iou_generated', float('nan')):8.4f} "
                    f"{acc.get('iou_deformed', float('nan')):8.4f} {acc.get('iou_unclothed', float('nan')):8.4f} "
                    f"{secs:9.1f}   (DAG {wall:.1f} s, {res['segment'].status})",
                    flush=True,
                )


if __name__ == "__main__":
    main()
