"""Simulated garments: seconds per frame per core, quality figures, the proof of dynamics, and the cut map of the
draped (canonical) frame scanned capture-like.

For each garment type the script builds the simulated subject's cloth (the manifest's `garment.sim`, default
`SimSpec` otherwise), drapes it at the rest pose, then
  1. walks: blend from rest + warm-up cycle + one recorded cycle of `--walk-frames` frames (CPU seconds per drive
     frame = 1/fps of simulated time, measured with process_time on this one process: warp's CPU kernels use one
     thread), quality of every recorded frame (penetration, body / self crossings, stretch);
  2. dynamics: walk frame k (mid-swing) reached by walking vs reached from rest by a blend and a hold: hem RMS (a
     procedural garment gives 0: it is a function of the pose alone);
  3. the cut map of the draped rest frame, scanned fused (one welded Poisson surface): mask IoU per view, cut-map
     IoUs against the simulation's ground truth (geometric segmenter, default parameters).

    .venv/bin/python benchmarks/sim_garment.py [--garments skirt,longdress] [--walk-frames 12] [--sim '{"...": ...}']
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from pipeline.body.anny import AnnyBody, default_cache_dir
from pipeline.body.arrays import build_body_arrays
from pipeline.params import ScanSpec
from pipeline.sources.demo.cloth_checks import cloth_quality, mesh_edges
from pipeline.sources.demo.garments import GarmentSpec, garment_rig
from pipeline.sources.demo.poses import walk_cycle
from pipeline.sources.demo.sim_frames import build_sim_frame
from pipeline.sources.demo.simulate import (
    ClothSim,
    cloth_rest,
    configure_warp_cache,
    drape,
    hem_rms,
    run_drive,
    sequence_drive,
)
from pipeline.stages.cutmap import compute_cutmap, cutmap_accuracy
from pipeline.stages.render import render_views
from pipeline.stages.segment import GeometricSegmenter, gt_loose_masks, mask_iou
from pipeline.subject import find_subject


def _pose_fn(model: AnnyBody):
    def fn(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = model.pose(p)
        return r.vertices, r.transforms

    return fn


def _spec(kind: str, overrides: dict) -> tuple[GarmentSpec, ScanSpec, int, dict]:
    """The sim-<kind> manifest's garment, scan, scan points and body phenotype, else the preset with the default
    simulation on the default body."""
    try:
        subj = find_subject(f"sim-{kind}")
        spec, scan, n_scan = subj.garment_spec(), subj.frames.scan, subj.frames.scan_points
        phenotype = subj.body.phenotype.model_dump()
    except Exception:  # no manifest for this type
        spec, scan, n_scan = GarmentSpec.preset(kind).model_copy(update={"mode": "simulated"}), ScanSpec(), 40000
        phenotype = {}
    spec = spec.model_copy(update={"sim": spec.sim.model_copy(update=overrides)})
    return spec, (scan if scan.mode == "fused" else ScanSpec(mode="fused")), n_scan, phenotype


def _cutmap(model: AnnyBody, arrays: dict, rp: np.ndarray, cloth: np.ndarray, rest, spec, scan, n_scan: int) -> None:
    t = time.perf_counter()
    frame = build_sim_frame(model, arrays, rp, cloth, rest.faces, rest.rows, rest.cols, spec, n_scan, 0, scan)
    views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=1024)
    masks = GeometricSegmenter().segment(views, frame, arrays)
    gt = gt_loose_masks(views, frame["scan_face_label"])
    acc = cutmap_accuracy(compute_cutmap(views, masks, frame, arrays)["labels"], frame["bp_gt_label"])
    print(
        f"cut map (draped rest frame, fused scan, {time.perf_counter() - t:.0f} s): mask IoU front "
        f"{mask_iou(masks['front'], gt['front']):.4f} back {mask_iou(masks['back'], gt['back']):.4f}; "
        f"IoU generated {acc['iou_generated']:.4f} deformed {acc['iou_deformed']:.4f} "
        f"unclothed {acc['iou_unclothed']:.4f} accuracy {acc['accuracy']:.4f}"
    )


def _walk(model: AnnyBody, arrays: dict, sim: ClothSim, draped: tuple, rp: np.ndarray, n: int) -> None:
    rest, sim_p = sim.rest, sim.sim
    edges = mesh_edges(rest.faces)
    rest_len = np.linalg.norm(rest.vertices[edges[:, 0]] - rest.vertices[edges[:, 1]], axis=1)
    walk = walk_cycle(model, n).poses
    drive = sequence_drive("walk", walk, rp, sim_p)
    sim.set_state(*draped)
    t, steps = time.process_time(), sim.steps
    cloth = run_drive(sim, drive, _pose_fn(model))
    t, steps = time.process_time() - t, sim.steps - steps
    print(
        f"walk: {len(drive.poses)} drive frames, {steps} solver steps, {t:.1f} s cpu = "
        f"{t / steps * sim_p.substeps:.3f} s per simulated 1/{sim_p.fps:g} s ({sim_p.substeps} steps) per core"
    )
    qs = [
        cloth_quality(c, rest.faces, rest_len, edges, model.pose(p).vertices, arrays["faces"], 0.005)
        for p, c in zip(walk, cloth, strict=True)
    ]
    for key, of in (("penetrating", "vertices"), ("body_crossings", "edges"), ("self_crossings", "edges")):
        print(f"  {key}: max {max(q[key] for q in qs)} (of {qs[0][of]})")
    print(
        f"  min signed distance {min(q['min_sdf'] for q in qs) * 1000:.1f} mm; stretch p50 "
        f"{np.median([q['stretch_p50'] for q in qs]):.4f}, p99 max {max(q['stretch_p99'] for q in qs):.4f}, "
        f"max {max(q['stretch_max'] for q in qs):.4f}"
    )
    # dynamics: the same pose along two motions
    k = n // 4
    sim.set_state(*draped)
    sim.set_body(model.pose(rp).vertices)
    slow = run_drive(sim, sequence_drive("random", walk[k][None], rp, sim_p), _pose_fn(model))[0]
    print(
        f"dynamics: walk frame {k} by walking vs by blend+hold from rest: hem RMS "
        f"{hem_rms(cloth[k], slow, rest) * 1000:.1f} mm (bottom row), "
        f"{hem_rms(cloth[k], slow, rest, hem_rows=rest.rows // 3) * 1000:.1f} mm (lowest third); "
        "procedural garment: 0 by construction"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--garments", default="skirt,longdress")
    ap.add_argument("--walk-frames", type=int, default=12)
    ap.add_argument("--sim", default="{}", help="SimSpec overrides (JSON), on top of the sim-* manifest's")
    ap.add_argument("--skip-walk", action="store_true")
    args = ap.parse_args()
    configure_warp_cache(default_cache_dir())
    for kind in args.garments.split(","):
        spec, scan, n_scan, phenotype = _spec(kind, json.loads(args.sim))
        model = AnnyBody(phenotype=phenotype, cache_dir=default_cache_dir())
        arrays = build_body_arrays(model)
        rig = garment_rig(arrays)
        rp = model.rest_pose()
        posed = model.pose(rp)
        sim_p = spec.sim
        rest = cloth_rest(rig, posed.vertices, posed.transforms, spec)
        print(
            f"== {kind}: cloth {len(rest.vertices)} vertices / {len(rest.faces)} triangles ({rest.rows} x "
            f"{rest.cols}), {sim_p.substeps} steps per 1/{sim_p.fps:g} s, self-contact {sim_p.self_contact}"
        )
        t0 = time.process_time()
        sim = ClothSim(rest, posed.vertices, arrays["faces"], sim_p)
        t1 = time.process_time()
        drape(sim, posed.vertices, rest.pins(posed.transforms), sim_p.drape_s)
        t2 = time.process_time()
        n_drape = round(sim_p.drape_s * sim_p.fps)
        print(
            f"build {t1 - t0:.1f} s cpu; drape {n_drape} frames {t2 - t1:.1f} s cpu = "
            f"{(t2 - t1) / max(n_drape, 1):.3f} s per frame per core"
        )
        draped = (sim.positions, sim.velocities)
        _cutmap(model, arrays, rp, draped[0], rest, spec, scan, n_scan)
        if not args.skip_walk:
            _walk(model, arrays, sim, draped, rp, args.walk_frames)


if __name__ == "__main__":
    main()
