"""Preprocessing benchmark: the DAG on a demo subject in a fresh cache (anny's one-time model build excluded).

Prints per-stage cold and warm times, N_d, the T_i round-trip error on random poses, the minimum garment-body
clearance over every frame, SDF throughput (both sign modes) and the cut-map accuracy.
Run: .venv/bin/python benchmarks/preprocess.py [--subject demo-skirt] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.body.anny import AnnyBody, default_cache_dir
from pipeline.body.arrays import body_points_of, load_body_arrays
from pipeline.body.points import point_transforms
from pipeline.body.sdf import signed_distance
from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache
from pipeline.sources.demo.poses import random_poses
from pipeline.subject import find_subject


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    subject = find_subject(args.subject)
    AnnyBody(cache_dir=default_cache_dir())  # make sure the one-time model build is not part of the timing
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "cache"
        root.mkdir()
        os.symlink(default_cache_dir() / "models", root / "models")
        cache = Cache(root)
        t0 = time.perf_counter()
        cold = PIPELINE.run(subject, cache, ["shards"], workers=args.workers)
        t_cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        warm = PIPELINE.run(subject, cache, ["shards"], workers=args.workers)
        t_warm = time.perf_counter() - t0
        frames = sum(s.frames for s in subject.frames.sequences)
        print(f"subject {subject.id}: {frames} frames, {subject.frames.scan_points} scan points per frame")
        for name, r in cold.items():
            print(f"  {name:8s} cold {r.seconds:7.2f} s   warm {warm[name].status}")
        bf = cold["body"].seconds + cold["frames"].seconds
        print(
            f"body + frames cold: {bf:.2f} s ({cold['frames'].seconds / frames * 1e3:.0f} ms/frame with "
            f"{args.workers} workers); whole DAG cold {t_cold:.2f} s, warm {t_warm:.3f} s"
        )

        body = load_body_arrays(cold["body"].artifact.file("body.npz"))
        print(f"N_d (UV body points at 256^2): {len(body['bp_face'])} over {len(np.unique(body['bp_face']))} faces")
        fst = cold["frames"].artifact.manifest["stats"]
        print(f"minimum garment-body clearance over all frames: {fst['min_clearance_m'] * 1e3:.2f} mm")
        cst = cold["cutmap"].artifact.manifest["stats"]
        print(f"cut map counts {cst['counts']}, accuracy {cst.get('accuracy')}")

        model = AnnyBody(subject.body.phenotype.model_dump(), cache_dir=default_cache_dir())
        poses = random_poses(model, 8, seed=123)
        bp = body_points_of(body)
        err = 0.0
        for pose in poses:
            posed = model.pose(pose)
            t = point_transforms(posed.transforms, body["faces"], bp, canonical_vertices=body["canonical_vertices"])
            x = np.einsum("nij,nj->ni", t[:, :3, :3], body["bp_canonical"]) + t[:, :3, 3]
            bary = body["bp_bary"][:, :, None]
            want = (posed.vertices[body["faces"][body["bp_face"]]] * bary).sum(1)
            err = max(err, float(np.abs(x - want).max()))
        print(f"T_i round trip (T_i p_c vs posed body point, 8 random poses): max {err:.2e} m")

        posed = model.pose(poses[0])
        pts = np.random.default_rng(0).uniform(posed.vertices.min(0), posed.vertices.max(0), (200_000, 3))
        for sign in ("winding", "normal"):  # the default, and the pseudo-normal sign (tests/test_sdf.py)
            signed_distance(pts[:1000], posed.vertices, body["faces"], sign=sign)  # warm: kernel loaded, mesh cached
            t0 = time.perf_counter()
            signed_distance(pts.astype(np.float32), posed.vertices, body["faces"], sign=sign)
            rate = len(pts) / (time.perf_counter() - t0)
            print(f"SDF on the posed body ({len(body['faces'])} faces, sign={sign}): {rate:,.0f} points/s")


if __name__ == "__main__":
    main()
