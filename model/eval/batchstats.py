"""Train-mode vs eval-mode predictions of a trained run on its own training frames.

A BatchNorm normalises with the batch's statistics in training and with running statistics in evaluation. Over many
points (every per-point layer of the model) the two agree once the running statistics have settled; over the few items
of a batch (the part encoder's pooled global code, `part_encoder.global_norm: batch`) they need not: at batch 2 each
channel becomes ±1 in training. `train_eval_gap` measures what that does to the output: the same trained weights
predict batches of the run's own batch size in train mode (batch statistics, no gradients, running statistics left
untouched) and in eval mode, and both are scored against the scans by the symmetric squared Chamfer distance.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import torch

from model.net import ops
from model.train.checkpoints import CHECKPOINT, build_model, load_checkpoint, save_checkpoint
from model.train.config import TrainConfig
from model.train.data import FrameDataset, collate

__all__ = ["settle_running_stats", "settled_checkpoint", "train_eval_gap"]


@torch.no_grad()
def settle_running_stats(model: torch.nn.Module, batches: list[dict[str, torch.Tensor]]) -> None:
    """Replace every BatchNorm's running statistics by their cumulative average over `batches` (train-mode forward
    passes, momentum None), so evaluation sees the statistics of these batches however short the training was."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None
    was = model.training
    model.train()
    for b in batches:
        model(b["verts_xyz"], b["verts_transform"])
    model.train(was)
    for m, mom in zip(norms, saved, strict=True):
        m.momentum = mom


@torch.no_grad()
def settled_checkpoint(run_dir: Path | str, out_dir: Path | str) -> dict[str, Any]:
    """Write ``out_dir/last.pt``: the run's checkpoint with every BatchNorm's running statistics replaced by their
    average over one pass of its training frames in batches of its own batch size (`settle_running_stats`; the
    weights are the trained ones, untouched), so it evaluates (`freecloth eval`, `evaluate_run`) like the run with
    statistics that belong to its final weights instead of a momentum average over the last steps of training.
    Returns {"frames", "batches", "batch_size"} of the pass."""
    ckpt = load_checkpoint(Path(run_dir) / CHECKPOINT)
    cfg = TrainConfig.model_validate(ckpt["config"])
    model = build_model(cfg, ckpt["shards"], "cpu")
    model.load_state_dict(ckpt["model"])
    bsz = int(cfg.batch_size)
    ds = FrameDataset(ckpt["shards"], "train", {"verts": ("xyz", "transform")})
    data = [collate([ds[i] for i in range(s, s + bsz)]) for s in range(0, len(ds) - bsz + 1, bsz)]
    settle_running_stats(model, data)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out / CHECKPOINT, {**ckpt, "model": model.state_dict()})
    return {"frames": len(data) * bsz, "batches": len(data), "batch_size": bsz}


@torch.no_grad()
def train_eval_gap(
    run_dir: Path | str, batches: int = 2, batch_size: int | None = None, settle: bool = False, split: str = "train"
) -> dict[str, Any]:
    """Predict `batches` batches of the run's `split` frames (frames 0, 1, …; `batch_size` default: the run's) in
    train and in eval mode, without flips, condition set 0, and score both against the scans. `settle`: the running
    statistics are first recomputed on these batches (`settle_running_stats`), so what is left of the gap is the batch
    statistics themselves, not their lag behind the weights.

    Returns {"batch_size", "frames", "cd_train", "cd_eval" (whole cloud, mean over frames, 1e-4 m²),
    "gen_train", "gen_eval" (generated points → scan, one-sided mean squared distance, 1e-4 m²; None without a
    generator), "gen_shift" (mean distance between the two modes' generated points, mm)}."""
    ckpt = load_checkpoint(Path(run_dir) / CHECKPOINT)
    cfg = TrainConfig.model_validate(ckpt["config"])
    model = build_model(cfg, ckpt["shards"], "cpu")
    model.load_state_dict(ckpt["model"])
    bsz = int(batch_size or cfg.batch_size)
    ds = FrameDataset(ckpt["shards"], split, {"verts": ("xyz", "transform"), "scan": ("xyz", "normal")})
    n = min(len(ds), batches * bsz)
    sums = {"cd_train": 0.0, "cd_eval": 0.0, "gen_train": 0.0, "gen_eval": 0.0, "gen_shift": 0.0}
    frames = 0
    data = [collate([ds[i] for i in range(s, s + bsz)]) for s in range(0, n - bsz + 1, bsz)]
    if settle:
        settle_running_stats(model, data)
    for b in data:
        outs = {}
        for mode in ("train", "eval"):
            m = copy.deepcopy(model)  # train mode would move the running statistics: never on the real weights
            m.train(mode == "train")
            outs[mode] = m(b["verts_xyz"], b["verts_transform"])
            sums[f"cd_{mode}"] += float(ops.chamfer_distance(outs[mode].points, b["scan_xyz"]).sum())
            if outs[mode].generated.shape[1]:
                d, _ = ops.nearest_neighbor(outs[mode].generated, b["scan_xyz"])
                sums[f"gen_{mode}"] += float(d.mean(-1).sum())
        if outs["train"].generated.shape[1]:
            shift = (outs["train"].generated - outs["eval"].generated).norm(dim=-1).mean(-1)
            sums["gen_shift"] += float(shift.sum())
        frames += bsz
    has_gen = model.generator is not None
    res: dict[str, Any] = {"batch_size": bsz, "frames": frames}
    for k, v in sums.items():
        scale = 1e3 if k == "gen_shift" else 1e4
        res[k] = (v / max(frames, 1) * scale) if (has_gen or k.startswith("cd_")) else None
    return res
