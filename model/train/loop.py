"""The training loop of FreeCloth on one subject's ``shards`` artifact: data order, one step, one epoch, logging,
checkpoints and exact resume. The config is `model.train.config.TrainConfig`; checkpoints and the model of a run are
in `model.train.checkpoints`.

Loss per step (forms and weights: `model.train.config.LossConfig`, `model.train.losses`): Chamfer on the merged point
cloud, normal L1 to the nearest GT normal, residual L2, code L2 (local + global garment codes) and, when the generator
exists, the collision loss of the generated points against the posed body mesh (`pipeline.body.sdf.BodySDF` on
verts_xyz + faces).

Augmentation per training frame, only on the generator's input and output (`model.net.condition`): a flip with
probability `flip_prob` (`ModelConfig.flip`: the official posed-x flip or the mirror + left/right swap; the garment
is generated for the flipped body and flipped back, so the GT is unchanged) and one of the shards' condition sample
sets (`step_condition_sets`).

Determinism and exact resume: the data order, the flips and the condition sets are functions of the epoch and the
step (`model.train.schedule`, `step_condition_sets`), not of a running stream. A checkpoint (``last.pt``, written
atomically every `checkpoint_every` steps and at the end; its contents in `model.train.checkpoints`) holds everything
the loop depends on, so on CPU N epochs straight and k + resume + (N − k) give the same weights (tested to 1e-6).
Resume refuses a checkpoint whose cut-map key differs from the shards' (`subject.json`), or whose config differs in
anything but `RESUME_MUTABLE` fields (`model.train.config`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel
from torch.utils.data import DataLoader

from model.net.freecloth import FreeCloth
from model.train import distributed
from model.train.checkpoints import (
    CHECKPOINT,
    CHECKPOINT_FORMAT,
    build_model,
    cutmap_key,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from model.train.config import RESUME_MUTABLE, TrainConfig, resolve_device
from model.train.data import (
    FrameDataset,
    collate,
    device_skin_weights,
    load_subject_constants,
    skin_vertices,
    train_columns,
)
from model.train.losses import WEIGHTED_TERMS, LossWeights, compute_losses
from model.train.schedule import EpochBatchSampler, epoch_batches, epoch_order, step_flips
from pipeline.errors import FreeclothError, interrupt, interrupt_note
from pipeline.io import write_json

METRICS = "metrics.jsonl"
RUN_CONFIG = "config.json"


@dataclass
class TrainResult:
    """What a `train` call did: steps/epochs completed overall, per-step total losses of this call (`losses`), mean
    total loss per epoch completed in this call (`epoch_losses`), and where things are."""

    run_dir: Path
    checkpoint: Path
    metrics: Path
    step: int
    epoch: int
    losses: list[float] = field(default_factory=list)
    epoch_losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    epochs: int = 0  # the run's configured epochs

    def summary(self) -> str:
        """The line `freecloth train` ends with."""
        final = f"{self.losses[-1]:.4e}" if self.losses else "n/a"
        return f"trained to step {self.step} (epoch {self.epoch}/{self.epochs}), last loss {final}; {self.checkpoint}"


def _format_terms(terms: Mapping[str, float]) -> str:
    short = {"chamfer": "cd", "normal": "nml", "residual": "res", "code": "code", "collision": "col"}
    return " ".join(f"{short[k]} {terms[k]:.2e}" for k in short if k in terms)


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metrics rows written after `step` (a run that died after its last checkpoint)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if int(row.get("step", 0)) <= step:
            keep.append(line)
    path.write_text("".join(k + "\n" for k in keep))


@dataclass
class _Run:
    """What one `train` call holds fixed: the config, paths, data, model and optimisation objects."""

    cfg: TrainConfig
    shards_dir: Path
    run_dir: Path
    subject: str | None
    device: torch.device
    key: str  # cut-map artifact key of the shards
    dataset: FrameDataset
    skin: tuple[torch.Tensor, torch.Tensor] | None  # (skin weights, canonical vertices) when skinning on the device
    model: FreeCloth
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    use_amp: bool
    amp_dtype: torch.dtype
    weights: LossWeights
    faces: np.ndarray
    needs_pair: bool  # the part encoder's global PointNet has BatchNorm over the batch
    body_sdf: Any | None = None  # built on the first step of a model with a generator
    world: distributed.World = field(default_factory=distributed.World)  # torchrun: this rank (model.train.distributed)
    forward: torch.nn.Module | None = None  # what the step calls: DDP over `model` under torchrun, else `model`

    @property
    def ckpt_path(self) -> Path:
        return self.run_dir / CHECKPOINT

    @property
    def metrics_path(self) -> Path:
        return self.run_dir / METRICS

    @property
    def n_frames(self) -> int:
        return len(self.dataset)

    @property
    def min_batch(self) -> int:
        return max(2 if self.needs_pair else 1, self.world.size)  # under torchrun every rank needs a frame

    @property
    def steps_per_epoch(self) -> int:
        return len(epoch_batches(np.arange(self.n_frames), self.cfg.batch_size, self.min_batch))


class _Deferred:
    """Ctrl-C / SIGTERM during training, held until the step ends (a step cut in half leaves the weights between two
    optimiser states): the loop then checkpoints and raises it. A second signal raises at once. Main thread only
    (signal handlers cannot be set elsewhere: there the signal is not deferred)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _Deferred:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._hold)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    def _hold(self, signum: int, frame: Any) -> None:
        if self.signum is not None:  # the second one: now
            raise self.exception(signum)
        self.signum = signum

    @staticmethod
    def exception(signum: int) -> KeyboardInterrupt:
        return interrupt(signum)


@dataclass
class _Position:
    """Where the loop stands: epoch, batch within it, global step, the step of the last checkpoint, and the resumed
    checkpoint while its epoch runs (its stored data order is checked against the seed's)."""

    epoch: int = 0
    batch_pos: int = 0
    step: int = 0
    last_saved: int = 0
    resumed: dict[str, Any] | None = None


def _resume_checkpoint(cfg: TrainConfig, run_dir: Path, key: str) -> dict[str, Any]:
    """The run's checkpoint, refused (`FreeclothError`) when missing, on another cut map or with a changed config."""
    ckpt_path = run_dir / CHECKPOINT
    if not ckpt_path.is_file():
        raise FreeclothError(
            f"{run_dir}: nothing to resume (no {CHECKPOINT}: the run never reached a checkpoint); train without "
            "--resume"
        )
    ckpt = load_checkpoint(ckpt_path)
    if ckpt["cutmap_key"] != key:
        raise FreeclothError(
            f"{ckpt_path}: trained with cut map {ckpt['cutmap_key'][:12]}, the shards now use {key[:12]}: "
            "start a new run (another --run-dir) instead of resuming"
        )
    stored = TrainConfig.model_validate(ckpt["config"])
    changed = sorted(
        (k for k in TrainConfig.model_fields if k not in RESUME_MUTABLE and getattr(stored, k) != getattr(cfg, k)),
        key=lambda k: (k != "preset", k),  # a preset changes many fields: name it first
    )
    if changed:
        what = ", ".join(f"{k} ({_brief(getattr(stored, k))} → {_brief(getattr(cfg, k))})" for k in changed[:4])
        more = f" and {len(changed) - 4} more" if len(changed) > 4 else ""
        raise FreeclothError(
            f"{ckpt_path}: cannot resume with a different config: {what}{more} (a resume keeps every option its "
            f"checkpoint fixes; only {', '.join(sorted(RESUME_MUTABLE))} may change)"
        )
    return ckpt


def _brief(v: Any) -> str:
    """A config value for an error line: short values whole, sections by name."""
    if isinstance(v, BaseModel | dict):
        return "changed"
    text = str(v)
    return text if len(text) <= 24 else text[:21] + "..."


def _device_skinning(
    shards_dir: Path, columns: Mapping[str, Any], dataset: FrameDataset, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(skin weights (V, J): `device_skin_weights`, canonical vertices (V, 3)) on `device` when the shards store bones
    instead of vertices (the vertices are then skinned from the per-frame bones on the training device), else None."""
    if "verts" in columns:
        return None
    sub = load_subject_constants(shards_dir)
    n_bones = dataset.reader.bones.shape[1] if dataset.reader.bones is not None else 0
    return (
        device_skin_weights(sub["skin_indices"], sub["skin_weights"], n_bones, device),
        torch.from_numpy(sub["canonical_vertices"]).to(device),
    )


def _setup(cfg: TrainConfig, shards_dir: Path, run_dir: Path, resume: bool, subject: str | None) -> tuple[_Run, Any]:
    """Check the arguments, build data, model, optimiser and AMP scaler → (run, the checkpoint to resume or None)."""
    world = distributed.current()
    device = world.device(resolve_device(cfg.device))
    if world.size > cfg.batch_size:
        raise FreeclothError(f"batch_size: {cfg.batch_size} is smaller than the {world.size} torchrun processes")
    key = cutmap_key(shards_dir)
    ckpt = _resume_checkpoint(cfg, run_dir, key) if resume else None
    run_dir.mkdir(parents=True, exist_ok=True)

    columns = train_columns(shards_dir)
    dataset = FrameDataset(shards_dir, "train", columns, cache_mb=cfg.data_cache_mb)
    skin = _device_skinning(shards_dir, columns, dataset, device)
    n_frames = len(dataset)
    model = build_model(cfg, shards_dir, device)
    needs_pair = model.generator is not None
    if needs_pair and n_frames < 2:
        raise FreeclothError(f"{shards_dir}: train split has {n_frames} frame(s); training needs at least 2")
    if needs_pair and cfg.batch_size < 2 and model.config.part_encoder.global_norm == "batch":
        raise FreeclothError(
            f"batch_size: {cfg.batch_size} is too small: the part encoder's global PointNet normalises over the batch "
            "(use >= 2, or --ablation deform-only)"
        )
    groups = model.module_groups()
    lrs = {"deformer": cfg.lr_deformer, "generator": cfg.lr_generator, "codes": cfg.lr_codes}
    optimizer = torch.optim.Adam([{"params": groups[k], "lr": lrs[k], "name": k} for k in lrs if groups[k]])
    use_amp = cfg.amp and device.type == "cuda"
    amp_dtype = torch.float16 if cfg.amp_dtype == "float16" else torch.bfloat16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp_dtype == torch.float16)
    run = _Run(
        cfg, shards_dir, run_dir, subject, device, key, dataset, skin, model, optimizer, scaler, use_amp, amp_dtype,
        weights=cfg.loss.weights(), faces=model.faces.cpu().numpy(), needs_pair=needs_pair,
    )  # fmt: skip
    run.world, run.forward = world, distributed.wrap(model, world, device)
    return run, ckpt


def _restore(run: _Run, ckpt: Mapping[str, Any] | None) -> _Position:
    """Load a resumed checkpoint's states and RNGs (dropping metrics rows after it), or start ``metrics.jsonl``
    afresh; then write ``config.json``. Returns the loop's starting position."""
    pos = _Position()
    if ckpt is not None:
        run.model.load_state_dict(ckpt["model"])
        run.optimizer.load_state_dict(ckpt["optimizer"])
        run.scaler.load_state_dict(ckpt["scaler"])
        pos = _Position(int(ckpt["epoch"]), int(ckpt["batch_in_epoch"]), int(ckpt["step"]), resumed=dict(ckpt))
        pair = 2 if run.needs_pair else 1  # another world size may batch the epoch's tail otherwise: same frames done
        pos.batch_pos = run.world.resume_batch(
            pos.batch_pos, int(ckpt.get("world_size", 1)), run.n_frames, run.cfg.batch_size, pair, run.ckpt_path
        )
        set_rng_state(ckpt["rng"])
        if run.world.main:
            _truncate_metrics(run.metrics_path, pos.step)
    elif run.world.main:
        run.metrics_path.write_text("")
    pos.last_saved = pos.step
    if not run.world.main:  # rank 0 writes the run's files
        return pos
    cfg = run.cfg
    write_json(
        run.run_dir / RUN_CONFIG,
        {
            "config": cfg.model_dump(mode="json"),
            "model_config": run.model.config.to_dict(),
            "subject": run.subject,
            "shards": str(run.shards_dir),
            "cutmap_key": run.key,
            "parameters": run.model.parameter_counts(),
            "branches": run.model.branch_counts(),
        },
    )
    return pos


def _save(run: _Run, pos: _Position, epoch: int, batch_pos: int, order: np.ndarray) -> None:
    """Write ``last.pt`` at (`epoch`, `batch_pos`) with the current step and RNG states; a position at the end of an
    epoch is recorded as the start of the next one (with that epoch's data order). Under torchrun: rank 0 only."""
    if not run.world.main:
        pos.last_saved = pos.step
        return
    if batch_pos >= run.steps_per_epoch:
        epoch, batch_pos = epoch + 1, 0
        order = epoch_order(run.n_frames, run.cfg.seed, epoch)
    cfg = run.cfg
    save_checkpoint(
        run.ckpt_path,
        {
            "format": CHECKPOINT_FORMAT,
            "model": run.model.state_dict(),
            "optimizer": run.optimizer.state_dict(),
            "scaler": run.scaler.state_dict(),
            "epoch": epoch,
            "batch_in_epoch": batch_pos,
            "step": pos.step,
            "config": cfg.model_dump(mode="json"),
            "model_config": run.model.config.to_dict(),
            "subject": run.subject,
            "shards": str(run.shards_dir),
            "cutmap_key": run.key,
            "rng": rng_state(),
            "data_order": torch.from_numpy(order),
            "world_size": run.world.size,
        },
    )
    pos.last_saved = pos.step


def data_loader(run: _Run) -> tuple[DataLoader, EpochBatchSampler]:
    """The training DataLoader over `run.dataset` and its batch sampler (the caller sets each epoch's batches):
    `num_workers` of the config, persistent workers, pinned memory on CUDA (benchmarks/train_step.py times this one)."""
    sampler = EpochBatchSampler()
    loader = DataLoader(
        run.dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=run.cfg.num_workers,
        persistent_workers=run.cfg.num_workers > 0,
        pin_memory=run.device.type == "cuda",
    )
    return loader, sampler


def _progress(console: Any | None) -> Any:
    """The rich progress bar of a run (disabled without a console)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("ep {task.fields[epoch]}"),
        BarColumn(bar_width=16),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}  {task.fields[terms]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=console is None,
    )


@dataclass
class _StepOutput:
    """One optimisation step: total loss, the unweighted terms, gradient norm (NaN without clipping), flips, batch."""

    loss: float
    terms: dict[str, float]
    grad_norm: float
    flip: torch.Tensor | None
    batch_size: int


def _train_step(run: _Run, batch: Mapping[str, Any], step: int, epoch: int, global_b: int = 0) -> _StepOutput:
    """Forward, losses, backward (AMP-scaled, gradient-clipped) and one optimiser step on a collated batch (under
    torchrun: this rank's share of a global batch of `global_b` frames; losses and flips returned are global)."""
    cfg, device, model = run.cfg, run.device, run.model
    if run.skin is not None:
        verts, transforms = skin_vertices(batch["bones"].to(device, non_blocking=True), *run.skin)
    else:
        verts = batch["verts_xyz"].to(device, non_blocking=True)
        transforms = batch["verts_transform"].to(device, non_blocking=True)
    scan_xyz = batch["scan_xyz"].to(device, non_blocking=True)
    scan_normal = batch["scan_normal"].to(device, non_blocking=True)
    b = verts.shape[0]
    gb, share = global_b or b, run.world.share  # the step's draws are for the global batch; this rank takes its share
    flips = step_flips(cfg.seed, step, gb, cfg.flip_prob) if run.needs_pair else None
    flip = flips[share].to(device) if flips is not None else None
    n_sets = model.n_condition_sets
    cond_set = step_condition_sets(cfg.seed, step, gb, n_sets)[share].to(device) if flips is not None else None
    if run.needs_pair:
        v_np = verts.detach().cpu().numpy()
        if run.body_sdf is None:
            from pipeline.body.sdf import BodySDF

            run.body_sdf = BodySDF(v_np, run.faces)
        else:
            run.body_sdf.set_vertices(v_np)
    with torch.autocast(device_type=device.type, dtype=run.amp_dtype, enabled=run.use_amp):
        out = (run.forward or model)(verts, transforms, flip, cond_set)
    terms = compute_losses(model, out, scan_xyz, scan_normal, cfg.loss, run.body_sdf)
    loss = run.weights.total({k: v for k, v in terms.items() if k in WEIGHTED_TERMS}, epoch)
    values = run.world.mean({"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()}}, b, gb)
    if not math.isfinite(values["loss"]):  # the global loss: every rank stops together
        raise FreeclothError(f"{run.run_dir}: loss is {values['loss']} at step {step} (epoch {epoch}): diverged")
    run.optimizer.zero_grad(set_to_none=True)
    run.scaler.scale(loss * run.world.loss_scale(b, gb)).backward()
    grad_norm = float("nan")
    if cfg.grad_clip is not None:
        run.scaler.unscale_(run.optimizer)
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
    run.scaler.step(run.optimizer)
    run.scaler.update()
    total = values.pop("loss")
    return _StepOutput(total, values, grad_norm, flips, gb)


def step_condition_sets(seed: int, step: int, batch: int, n_sets: int) -> torch.Tensor:
    """The generator's condition sample set of each item of global step `step`: (batch,) int64 in [0, n_sets), a
    function of (seed, step) only (resume-exact, like the flips); the official code draws fresh points per item."""
    return torch.from_numpy(np.random.default_rng((seed, 2, step)).integers(0, max(n_sets, 1), batch))


def _log_step(run: _Run, pos: _Position, s: _StepOutput, frames: Any, seconds: float) -> None:
    """Append one ``kind: step`` row to ``metrics.jsonl``."""
    row = {
        "kind": "step",
        "step": pos.step,
        "epoch": pos.epoch,
        "loss": s.loss,
        **s.terms,
        "normal_weight": run.weights.normal_weight(pos.epoch),
        "grad_norm": finite_or_none(s.grad_norm),
        "frames": [int(f) for f in frames],
        "flips": int(s.flip.sum()) if s.flip is not None else 0,
        "seconds": seconds,
    }
    with run.metrics_path.open("a") as fh:
        fh.write(json.dumps(row) + "\n")


def _run_epoch(
    run: _Run,
    loader: DataLoader,
    sampler: EpochBatchSampler,
    pos: _Position,
    result: TrainResult,
    progress: Any,
    task: Any,
    stop_after: int | None,
    deferred: _Deferred | None = None,
) -> bool:
    """Run the rest of epoch `pos.epoch` from `pos.batch_pos`, logging and checkpointing as configured; advance `pos`.
    Returns True when training stops here (`stop_after` reached). A signal `deferred` holds: checkpoint, raise."""
    cfg = run.cfg
    order = epoch_order(run.n_frames, cfg.seed, pos.epoch)
    resumed_here = pos.resumed is not None and int(pos.resumed["epoch"]) == pos.epoch
    if resumed_here and not np.array_equal(pos.resumed["data_order"].numpy(), order):  # type: ignore[index]
        raise FreeclothError(f"{run.ckpt_path}: stored data order differs from the seed's: corrupt checkpoint")
    batches = epoch_batches(order, cfg.batch_size, run.min_batch)
    sampler.set(run.world.local_batches(batches), pos.batch_pos)  # under torchrun: this rank's frames of each batch
    run.model.train()
    epoch_sum, epoch_n = 0.0, 0
    for batch in loader:
        t0 = time.perf_counter()
        frames = run.dataset.reader.frame_ids[batches[pos.batch_pos]]  # the global batch's frame ids
        s = _train_step(run, batch, pos.step, pos.epoch, len(frames))
        pos.step += 1
        pos.batch_pos += 1
        epoch_sum += s.loss * s.batch_size
        epoch_n += s.batch_size
        result.losses.append(s.loss)
        if pos.step % cfg.log_every == 0 and run.world.main:
            _log_step(run, pos, s, frames, time.perf_counter() - t0)
        progress.update(task, advance=1, epoch=pos.epoch, loss=f"{s.loss:.3e}", terms=_format_terms(s.terms))
        if cfg.checkpoint_every and pos.step % cfg.checkpoint_every == 0:
            _save(run, pos, pos.epoch, pos.batch_pos, order)
        if deferred is not None and deferred.signum is not None:
            _interrupted(run, pos, deferred.signum, order)
        if stop_after is not None and pos.step >= stop_after:
            break
    stopped = stop_after is not None and pos.step >= stop_after
    if stopped and pos.batch_pos < len(batches):  # stopped inside the epoch: the final checkpoint records where
        return True
    if epoch_n:
        mean = epoch_sum / epoch_n
        result.epoch_losses.append(mean)
        if run.world.main:
            with run.metrics_path.open("a") as fh:
                fh.write(json.dumps({"kind": "epoch", "step": pos.step, "epoch": pos.epoch, "loss_mean": mean}) + "\n")
    pos.epoch += 1
    pos.batch_pos = 0
    pos.resumed = None
    return stopped


def train(
    cfg: TrainConfig,
    shards_dir: Path | str,
    run_dir: Path | str,
    resume: bool = False,
    console: Any | None = None,
    subject: str | None = None,
    stop_after: int | None = None,
) -> TrainResult:
    """Train (or resume) a run in `run_dir` on the ``shards`` artifact `shards_dir`.

    Writes ``config.json``, ``metrics.jsonl`` (one JSON row per `log_every` steps and one per epoch) and ``last.pt``.
    `console`: a rich Console for the progress bar (None: silent). `stop_after`: stop (with a checkpoint) once the
    global step reaches this value, e.g. to time-box a run; resuming continues exactly. Returns a `TrainResult`.
    """
    t_start = time.perf_counter()
    run, ckpt = _setup(cfg, Path(shards_dir), Path(run_dir), resume, subject)
    with _Deferred() as deferred:  # from the first file written on: an interrupt checkpoints (resume continues)
        pos = _restore(run, ckpt)
        loader, sampler = data_loader(run)
        result = TrainResult(run.run_dir, run.ckpt_path, run.metrics_path, pos.step, pos.epoch)
        total_steps = cfg.epochs * run.steps_per_epoch
        progress = _progress(console)
        with progress:
            task = progress.add_task(
                "train", total=total_steps, completed=min(pos.step, total_steps), epoch=pos.epoch, loss="-", terms=""
            )
            while pos.epoch < cfg.epochs:
                if deferred.signum is not None:
                    _interrupted(run, pos, deferred.signum, epoch_order(run.n_frames, cfg.seed, pos.epoch))
                if _run_epoch(run, loader, sampler, pos, result, progress, task, stop_after, deferred):
                    break
            if pos.step != pos.last_saved or not run.ckpt_path.is_file():
                _save(run, pos, pos.epoch, pos.batch_pos, epoch_order(run.n_frames, cfg.seed, pos.epoch))
    result.step, result.epoch, result.epochs = pos.step, pos.epoch, cfg.epochs
    result.seconds = time.perf_counter() - t_start
    if console is not None:
        console.print(result.summary())
    return result


def _interrupted(run: _Run, pos: _Position, signum: int, order: np.ndarray) -> None:
    """Checkpoint where the loop stands (a step boundary) and raise the held signal, saying what was kept."""
    if pos.step != pos.last_saved or not run.ckpt_path.is_file():
        _save(run, pos, pos.epoch, pos.batch_pos, order)
    exc = _Deferred.exception(signum)
    interrupt_note(
        exc,
        what=f"training in {run.run_dir} at step {pos.step} (epoch {pos.epoch}/{run.cfg.epochs})",
        kept=f"{run.ckpt_path} at step {pos.step}, {run.metrics_path.name} up to it",
        # `next`: the command that called train fills in the exact one
    )
    raise exc


def finite_or_none(x: float) -> float | None:
    """JSON-friendly float (NaN/inf → None)."""
    return x if math.isfinite(x) else None
