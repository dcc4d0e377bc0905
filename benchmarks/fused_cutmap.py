"""Cut maps on exact vs fused (capture-like) scans of every demo garment, with one set of default parameters.

For each demo manifest (procedural garments) the script builds the cut-map frame (the rest pose: the canonical frame of
every demo manifest) twice — `exact` (separate meshes) and `fused` (capture-like: one welded screened-Poisson surface
with noise and scanner holes, see pipeline/sources/demo/capture.py) — then runs render -> segment (geometric) ->
cutmap exactly as the DAG stages do, with the manifest's render resolution and the default segment/cutmap params,
and prints mask IoU per view and cut-map IoU per label against the ground truth (which the segmenter never reads), and
whether the goal of issue 12 holds on fused scans (generated IoU >= 0.95 and deformed IoU >= 0.90). `--pose SEQ:I`
takes frame I of the manifest's sequence SEQ instead of the rest pose (the same check on a posed, swinging frame).

    .venv/bin/python benchmarks/fused_cutmap.py [--subjects demo-skirt,demo-dress,demo-longdress] [--modes exact,fused]
        [--resolution N] [--png DIR] [--pose walk:9]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from pipeline.body.anny import default_cache_dir
from pipeline.body.arrays import build_body_arrays
from pipeline.body.model import load_body_model
from pipeline.io import save_png
from pipeline.params import ScanSpec
from pipeline.sources.demo.scan import build_frame
from pipeline.stages.cutmap import CutmapParams, compute_cutmap, cutmap_accuracy
from pipeline.stages.cutmap_viz import cutmap_viz
from pipeline.stages.render import render_views
from pipeline.stages.segment import GeometricParams, GeometricSegmenter, gt_loose_masks, mask_iou
from pipeline.subject import find_subject

GOAL_GENERATED, GOAL_DEFORMED = 0.95, 0.90  # issue 12, on fused scans with one set of default parameters


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", default="demo-skirt,demo-dress,demo-longdress")
    ap.add_argument("--modes", default="exact,fused")
    ap.add_argument("--resolution", type=int, default=0, help="render side (default: the manifest's)")
    ap.add_argument("--png", type=Path, default=None, help="write cut-map previews here")
    ap.add_argument("--scan", default="{}", help="ScanSpec overrides for the fused mode (JSON)")
    ap.add_argument("--geometric", default="{}", help="GeometricParams overrides (JSON)")
    ap.add_argument("--cutmap", default="{}", help="CutmapParams overrides (JSON)")
    ap.add_argument("--frames", type=Path, default=None, help="reuse/cache built frames in this folder")
    ap.add_argument("--pose", default="rest", help="'rest' or SEQ:I, frame I of the manifest's sequence SEQ")
    args = ap.parse_args()
    geometric = GeometricParams.model_validate(json.loads(args.geometric))
    print(
        f"cut-map frame = {args.pose}; geometric segmenter, GeometricParams {json.loads(args.geometric) or 'default'}, "
        f"CutmapParams {json.loads(args.cutmap) or 'default'}; goal (fused): gen IoU >= {GOAL_GENERATED}, "
        f"def IoU >= {GOAL_DEFORMED}"
    )
    print(
        f"{'subject':16s} {'scan':6s} {'mask front':>10s} {'mask back':>9s} {'gen IoU':>8s} {'def IoU':>8s} "
        f"{'unc IoU':>8s} {'acc':>6s} {'scan faces':>10s} {'t_scan':>7s} {'t_cut':>6s} {'goal':>4s}"
    )
    misses: list[str] = []
    models: dict[str, object] = {}
    for sid in args.subjects.split(","):
        subj = find_subject(sid)
        key = subj.body.model_dump_json()
        if key not in models:
            models[key] = load_body_model(
                subj.body.model, subj.body.phenotype.model_dump(), cache_dir=default_cache_dir()
            )
        model = models[key]
        body = build_body_arrays(model, resolution=subj.body.uv_resolution)  # type: ignore[arg-type]
        spec = subj.garment_spec()
        res = args.resolution or subj.stages.render.resolution
        for mode in args.modes.split(","):
            scan = ScanSpec.model_validate({**subj.frames.scan.model_dump(), **json.loads(args.scan), "mode": mode})
            t0 = time.perf_counter()
            tag = "" if args.pose == "rest" else "-" + args.pose.replace(":", "")
            cached = args.frames / f"{sid}{tag}-{mode}.npz" if args.frames is not None else None
            if cached is not None and cached.is_file():
                frame = dict(np.load(cached))
            else:
                pose, seed = _pose(model, subj, args.pose)
                frame = build_frame(model, body, pose, spec, subj.frames.scan_points, seed, scan)
                if cached is not None:
                    cached.parent.mkdir(parents=True, exist_ok=True)
                    np.savez(cached, **frame)
            t1 = time.perf_counter()
            views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=res)
            seg = GeometricSegmenter(geometric)
            masks = seg.segment(views, frame, body)
            gt = gt_loose_masks(views, frame["scan_face_label"])
            result = compute_cutmap(views, masks, frame, body, CutmapParams.model_validate(json.loads(args.cutmap)))
            acc = cutmap_accuracy(result["labels"], frame["bp_gt_label"])
            t2 = time.perf_counter()
            met = acc["iou_generated"] >= GOAL_GENERATED and acc["iou_deformed"] >= GOAL_DEFORMED
            if mode == "fused" and not met:
                misses.append(sid)
            print(
                f"{sid:16s} {mode:6s} {mask_iou(masks['front'], gt['front']):10.4f} "
                f"{mask_iou(masks['back'], gt['back']):9.4f} {acc['iou_generated']:8.4f} {acc['iou_deformed']:8.4f} "
                f"{acc['iou_unclothed']:8.4f} {acc['accuracy']:6.4f} {len(frame['scan_faces']):10d} "
                f"{t1 - t0:6.1f}s {t2 - t1:5.1f}s {('met' if met else 'MISS') if mode == 'fused' else '-':>4s}",
                flush=True,
            )
            if args.png is not None:
                args.png.mkdir(parents=True, exist_ok=True)
                title = f"{sid} {mode} gen {acc['iou_generated']:.3f} def {acc['iou_deformed']:.3f}"
                img = cutmap_viz(views, masks, result, body, frame["posed_vertices"], title=title)
                save_png(args.png / f"{sid}-{mode}.png", img)
                np.savez_compressed(
                    args.png / f"{sid}-{mode}.npz",
                    **{k: frame[k] for k in ("posed_vertices", "scan_vertices", "scan_faces", "scan_face_label")},
                    bp_gt_label=frame["bp_gt_label"],
                )
    if "fused" in args.modes.split(","):
        print("goal on fused scans: " + (f"missed on {', '.join(misses)}" if misses else "met on every subject"))


def _pose(model: object, subj: object, which: str) -> tuple[np.ndarray, int]:
    """The pose vector and frame seed of `which`: 'rest', or 'SEQ:I' (frame I of the manifest's sequence SEQ)."""
    from pipeline.sources.demo.poses import sequence_poses

    if which == "rest":
        return model.rest_pose(), 0  # type: ignore[attr-defined]
    name, _, idx = which.partition(":")
    seqs = {s.name: s for s in subj.frames.sequences}  # type: ignore[attr-defined]
    if name not in seqs or not idx.isdigit():
        raise SystemExit(f"--pose: '{which}' is not rest or SEQ:I with SEQ one of {', '.join(seqs)}")
    poses = sequence_poses(model, seqs[name], subj.garment_spec())  # type: ignore[arg-type, attr-defined]
    if int(idx) >= len(poses):
        raise SystemExit(f"--pose: sequence '{name}' has {len(poses)} frames")
    return poses[int(idx)], int(idx)


if __name__ == "__main__":
    main()
