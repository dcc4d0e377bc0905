"""Training-step and inference benchmark of the FreeCloth model (printed, never asserted).

Synthetic frames of anny sizes: the real anny topology (13,348 vertices), its 256² UV body points (40,898), a cut
map "head/hands/feet unclothed, upper legs generated, the rest deformed", 2,048 condition points per leg part, a few
leg-swing poses and 40,000 GT scan points sampled on the posed body. For each preset and batch size it times one
full training step — forward, losses (Chamfer, normal, residual, code, collision via BodySDF), backward, gradient
clip, Adam — and inference frames/s (`predict` at batch 1, with and without FPS to N points).

A training step at batch 1 needs BatchNorm over a batch of one in the part encoder's global PointNet head; for that
row the head's BatchNorm runs in eval mode (running statistics). The paper trains at batch 8.

Run: .venv/bin/python benchmarks/train_step.py [--presets tiny paper] [--batches 1 8] [--steps 3] [--paper-b8-steps 1]
     [--device cpu|cuda] [--no-fps]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch

from model.net.config import ModelConfig
from model.net.freecloth import FreeCloth, SubjectConstants
from model.train.loop import LossConfig, compute_losses
from pipeline.body.anny import AnnyBody, default_cache_dir
from pipeline.body.geometry import sample_surface, vertex_normals
from pipeline.body.parts import UNCLOTHED_PARTS, Part, point_parts
from pipeline.body.points import interpolate, point_normals, rasterize_uv
from pipeline.body.sdf import BodySDF
from pipeline.stages.shards import leg_condition_ids

SCAN_POINTS = 40_000
LEG_SAMPLES = 2048
N_EVAL = 47_911


def anny_subject() -> tuple[AnnyBody, dict[str, np.ndarray]]:
    body = AnnyBody(cache_dir=default_cache_dir())
    canonical = np.asarray(body.canonical_vertices, np.float32)
    faces = np.asarray(body.faces, np.int32)
    bp = rasterize_uv(body.corner_uvs, 256)
    parts = point_parts(body.vertex_parts, faces, bp.face, bp.bary)
    cut = np.ones(len(bp), np.uint8)
    cut[np.isin(parts, [int(p) for p in UNCLOTHED_PARTS])] = 0
    cut[np.isin(parts, [Part.UPPERLEG_L, Part.UPPERLEG_R])] = 2
    arrays = {
        "canonical_vertices": canonical,
        "faces": faces,
        "vertex_normals": vertex_normals(canonical, faces),
        "bp_face": bp.face,
        "bp_bary": bp.bary,
        "bp_canonical": interpolate(canonical, faces, bp).astype(np.float32),
        "bp_normal": point_normals(canonical, faces, bp),
        "bp_part": parts,
        "cutmap": cut,
        "leg_ids": leg_condition_ids(parts, LEG_SAMPLES, seed=0),
    }
    return body, arrays


def frames(body: AnnyBody, n: int) -> dict[str, torch.Tensor]:
    poses = np.stack(
        [
            body.pose_vector({"upperleg01.L": (-0.4 * np.sin(p), 0, 0), "upperleg01.R": (0.4 * np.sin(p), 0, 0)})
            for p in np.linspace(0, 2 * np.pi, n, endpoint=False)
        ]
    )
    verts, transforms = body.pose_batch(poses)
    rng = np.random.default_rng(0)
    scans = [sample_surface(v, body.faces, SCAN_POINTS, rng, smooth_normals=True) for v in verts]
    return {
        "verts_xyz": torch.from_numpy(verts),
        "verts_transform": torch.from_numpy(np.ascontiguousarray(transforms[:, :, :3])),
        "scan_xyz": torch.from_numpy(np.stack([s.points for s in scans])),
        "scan_normal": torch.from_numpy(np.stack([s.normals for s in scans])),
    }


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def train_steps(model: FreeCloth, batch: dict[str, torch.Tensor], steps: int, device: torch.device) -> list[float]:
    """Seconds of each full training step on `batch`."""
    model.train()
    b = batch["verts_xyz"].shape[0]
    if b == 1 and model.part_encoder is not None:
        model.part_encoder.global_net.head[1].eval()  # BatchNorm over a batch of one (see the module docstring)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    loss_cfg = LossConfig()
    weights = loss_cfg.weights()
    sdf = BodySDF(batch["verts_xyz"].cpu().numpy(), model.faces.cpu().numpy())
    flip = torch.zeros(b, dtype=torch.bool, device=device)
    flip[::2] = True
    times = []
    for _ in range(steps):
        sync(device)
        t0 = time.perf_counter()
        out = model(batch["verts_xyz"], batch["verts_transform"], flip)
        terms = compute_losses(model, out, batch["scan_xyz"], batch["scan_normal"], loss_cfg, sdf)
        loss = weights.total({k: v for k, v in terms.items() if k not in ("m2s", "s2m")}, 0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
        opt.step()
        sync(device)
        times.append(time.perf_counter() - t0)
    return times


def inference_fps(model: FreeCloth, batch: dict[str, torch.Tensor], n_points: int | None, reps: int) -> float:
    one = {k: v[:1] for k, v in batch.items()}
    model.predict(one["verts_xyz"], one["verts_transform"], n_points)  # warm-up
    sync(one["verts_xyz"].device)
    t0 = time.perf_counter()
    for _ in range(reps):
        model.predict(one["verts_xyz"], one["verts_transform"], n_points)
    sync(one["verts_xyz"].device)
    return reps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 8])
    ap.add_argument("--steps", type=int, default=3, help="timed steps per row (after one warm-up step)")
    ap.add_argument("--paper-b8-steps", type=int, default=1, help="timed steps for paper at batch >= 8 on CPU")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-fps", action="store_true", help="skip the FPS inference row")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    body, arrays = anny_subject()
    consts = SubjectConstants.from_arrays(arrays, "anny synthetic")
    data = {k: v.to(device) for k, v in frames(body, max(args.batches)).items()}
    print(
        f"anny sizes: V={consts.n_vertices}, N={consts.n_points} body points {consts.counts()}, "
        f"{SCAN_POINTS} scan points, {LEG_SAMPLES} per leg part; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, device {device}; set-up {time.perf_counter() - t0:.1f} s"
    )
    rows: list[dict[str, Any]] = []
    for preset in args.presets:
        cfg = ModelConfig.paper() if preset == "paper" else ModelConfig.tiny()
        t0 = time.perf_counter()
        model = FreeCloth(cfg, consts).to(device)
        build = time.perf_counter() - t0
        counts = model.parameter_counts()
        print(
            f"\n{preset}: {counts['networks'] / 1e6:.3f} M network + {counts['garment_codes'] / 1e6:.3f} M code "
            f"parameters, {model.n_output_points} output points, model build (topology) {build:.2f} s"
        )
        for b in args.batches:
            batch = {k: v[:b] for k, v in data.items()}
            timed = args.paper_b8_steps if (preset == "paper" and b >= 8 and device.type == "cpu") else args.steps
            times = train_steps(model, batch, 1 + timed, device)
            rest = times[1:] if timed else times
            step, best = float(np.median(rest)), float(np.min(rest))
            print(
                f"  train step  batch {b}: median {step:8.3f} s, min {best:8.3f} s  ({b / step:6.2f} frames/s; "
                f"first step {times[0]:.3f} s)"
            )
            rows.append({"preset": preset, "batch": b, "step_s": step})
        model.eval()
        fps_plain = inference_fps(model, data, None, reps=3 if preset == "paper" else 5)
        print(f"  inference   batch 1: {fps_plain:8.2f} frames/s (merged {model.n_output_points} points, no FPS)")
        if not args.no_fps:
            n = min(N_EVAL, model.n_output_points)
            fps_fps = inference_fps(model, data, n, reps=1)
            print(f"  inference   batch 1: {fps_fps:8.2f} frames/s (with FPS to {n} points)")


if __name__ == "__main__":
    main()
