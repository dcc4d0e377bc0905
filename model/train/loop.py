"""Training FreeCloth on one subject's ``shards`` artifact: config, loss, loop, checkpoints, exact resume.

`TrainConfig` (pydantic, unknown fields rejected) holds everything a run depends on; the presets are `paper`
(REFERENCE §1: Adam, lr 3e-4 for the deformer — local encoder + pose decoder — and 5e-4 for the generator — part
encoder + folding generator — and the garment codes, batch 8, 1000 epochs, gradient-norm clip 0.1, flip p = 0.5, the
official loss weights with the normal loss at 1e-6 until epoch 400) and `tiny` (small model, a few epochs, CPU).

Loss per step (weights from `model.train.losses.LossWeights`): Chamfer (point-to-plane model→scan + squared scan→model)
on the merged point cloud, normal L1 to the nearest GT normal, residual L2 (the scaled canonical residuals, zero outside
the deformed region), code L2 (local + global garment codes) and, when the generator exists, the collision loss of the
generated points against the posed body mesh (`pipeline.body.sdf.BodySDF` on verts_xyz + faces, margin 0.005 m).

Flip augmentation: each training frame is flipped with probability `flip_prob` — only the generator's input and output
(see `model.net.freecloth`): the condition is mirrored in x with left/right leg parts swapped, the garment is generated
for that mirrored body and mirrored back, so the GT is unchanged.

Determinism and exact resume: the data order of epoch e is `np.random.default_rng((seed, e)).permutation(n)` and
the flips of global step s are drawn from `np.random.default_rng((seed, 1, s))` — both are functions of the step, not
of a running stream. A checkpoint (``last.pt``, written atomically every `checkpoint_every` steps and at the end)
holds model, optimiser and AMP-scaler states, epoch, position in the epoch, global step, the config, the cut-map
artifact key and the torch/numpy/python RNG states (plus the epoch's data order). Resuming restores all of it, so on
CPU N epochs straight and k + resume + (N − k) give the same weights (tested to 1e-6). Resume refuses a checkpoint
whose cut-map key differs from the shards' (`subject.json`), or whose config differs in anything but
`RESUME_MUTABLE` fields.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from torch.utils.data import DataLoader, Sampler

from model.net.config import ModelConfig, model_config
from model.net.freecloth import FreeCloth, FreeClothOutput, SubjectConstants
from model.train.data import (
    FrameDataset,
    collate,
    dense_skin_weights,
    load_subject_constants,
    skin_vertices,
    train_columns,
)
from model.train.losses import LossWeights, code_loss, collision_loss, reconstruction_losses, residual_loss
from pipeline.engine.io import read_json, write_json
from pipeline.errors import ArtifactError, FreeclothError

CHECKPOINT = "last.pt"
METRICS = "metrics.jsonl"
RUN_CONFIG = "config.json"
CHECKPOINT_FORMAT = 1
ABLATIONS = ("deform-only",)
# Fields a resumed run may change: they do not alter the computation.
RESUME_MUTABLE = frozenset({"epochs", "num_workers", "device", "checkpoint_every", "log_every", "data_cache_mb"})


# ---------------------------------------------------------------------------------------------------------- config


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class LossConfig(_Strict):
    """Loss weights (official FreeCloth config) and the collision margin."""

    chamfer: float = Field(1e4, ge=0)
    normal: float = Field(1.0, ge=0)
    normal_warmup: float = Field(1e-6, ge=0)
    normal_start_epoch: int = Field(400, ge=0)
    residual: float = Field(1e4, ge=0)
    code: float = Field(1.0, ge=0)
    collision: float = Field(0.025, ge=0)
    collision_margin: float = Field(0.005, ge=0)
    bidirectional_normal: bool = False

    def weights(self) -> LossWeights:
        return LossWeights(
            chamfer=self.chamfer,
            normal=self.normal,
            normal_warmup=self.normal_warmup,
            normal_start_epoch=self.normal_start_epoch,
            residual=self.residual,
            code=self.code,
            collision=self.collision,
        )


class TrainConfig(_Strict):
    """Everything a training run depends on. Build with `TrainConfig.from_preset(name)` (+ `with_overrides`).

    `model` holds overrides of the preset's `ModelConfig` fields as a nested dict (e.g.
    ``{"generator": {"grid": [64, 64]}}``); `get_model_config()` applies them.
    """

    preset: Literal["paper", "tiny"] = "paper"
    model: dict[str, Any] = Field(default_factory=dict)
    deform_only: bool = False
    epochs: int = Field(1000, ge=1)
    batch_size: int = Field(8, ge=1)
    lr_deformer: float = Field(3e-4, gt=0)
    lr_generator: float = Field(5e-4, gt=0)
    lr_codes: float = Field(5e-4, gt=0)
    grad_clip: float | None = Field(0.1, gt=0)
    flip_prob: float = Field(0.5, ge=0, le=1)
    loss: LossConfig = Field(default_factory=LossConfig)
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = True  # CUDA only; geometry and losses stay float32
    amp_dtype: Literal["float16", "bfloat16"] = "float16"
    num_workers: int = Field(0, ge=0)
    # decoded frames kept per loader process (LRU): epochs after the first skip the Parquet decode (50x faster reads
    # in benchmarks/loader.py); it changes no result, only speed
    data_cache_mb: float = Field(4096, ge=0)
    checkpoint_every: int = Field(1000, ge=0)  # steps; 0 = only at the end
    log_every: int = Field(10, ge=1)  # steps between metrics.jsonl rows

    @classmethod
    def from_preset(cls, name: str) -> TrainConfig:
        """`paper` (REFERENCE §1) or `tiny` (CPU tests); an unknown name raises `FreeclothError`."""
        if name == "paper":
            return cls()
        if name == "tiny":
            return cls(
                preset="tiny",
                epochs=6,
                batch_size=2,
                lr_deformer=2e-3,
                lr_generator=3e-3,
                lr_codes=3e-3,
                loss=LossConfig(normal_start_epoch=3),
                checkpoint_every=50,
                log_every=1,
            )
        raise FreeclothError(f"unknown preset '{name}' (known: paper, tiny)")

    def with_overrides(self, overrides: Mapping[str, Any], source: str = "config") -> TrainConfig:
        """A copy with fields replaced (nested dicts merge into `loss` and `model`); errors → `FreeclothError`
        naming `source` and the field."""
        data = self.model_dump()
        for key, value in overrides.items():
            if key in ("loss", "model") and isinstance(value, Mapping) and isinstance(data.get(key), dict):
                data[key] = _deep_merge(data[key], value)
            else:
                data[key] = value
        try:
            cfg = TrainConfig.model_validate(data)
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(p) for p in err["loc"])
            raise FreeclothError(f"{source}: {loc}: {err['msg']}") from None
        try:
            cfg.get_model_config()
        except FreeclothError as e:
            raise FreeclothError(f"{source}: model: {e}") from None
        return cfg

    def get_model_config(self) -> ModelConfig:
        """The preset's `ModelConfig` with the `model` overrides applied (validated)."""
        base = model_config(self.preset)
        if not self.model:
            return base
        return ModelConfig.from_dict(_deep_merge(base.to_dict(), self.model))

    @property
    def run_name(self) -> str:
        """`<preset>[-deform-only]`."""
        return self.preset + ("-deform-only" if self.deform_only else "")


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_config_file(path: Path | str) -> dict[str, Any]:
    """Read a YAML or JSON file of config overrides (a mapping); errors name the file."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise FreeclothError(f"{p}: config file not found") from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as e:  # yaml/json syntax errors
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise FreeclothError(f"{p}: not valid {'JSON' if p.suffix.lower() == '.json' else 'YAML'} ({msg})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise FreeclothError(f"{p}: expected a mapping of config fields, got {type(data).__name__}")
    return data


def resolve_device(name: str) -> torch.device:
    """auto → cuda if available else cpu; cuda without a GPU raises `FreeclothError`."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise FreeclothError("device 'cuda' requested but torch sees no CUDA GPU (use --device cpu or auto)")
    if name not in ("cpu", "cuda"):
        raise FreeclothError(f"unknown device '{name}' (auto, cpu, cuda)")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA) RNGs."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ------------------------------------------------------------------------------------------------------------ data


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The frame order of `epoch`: (n,) int64 permutation, a function of (seed, epoch) only."""
    return np.random.default_rng((seed, epoch)).permutation(n).astype(np.int64)


def epoch_batches(order: np.ndarray, batch_size: int, min_batch: int = 1) -> list[list[int]]:
    """Split an epoch order into batches of `batch_size`; a last batch smaller than `min_batch` joins the previous
    one (BatchNorm over the batch needs ≥ 2 frames)."""
    idx = [int(i) for i in order]
    batches = [idx[s : s + batch_size] for s in range(0, len(idx), batch_size)]
    if len(batches) > 1 and len(batches[-1]) < min_batch:
        batches[-2].extend(batches.pop())
    return batches


def step_flips(seed: int, step: int, batch: int, prob: float) -> torch.Tensor:
    """Flip decisions of one global step: (batch,) bool, a function of (seed, step) only."""
    return torch.from_numpy(np.random.default_rng((seed, 1, step)).random(batch) < prob)


class EpochBatchSampler(Sampler[list[int]]):
    """Yields the batches of the current epoch from a start position (set by the loop; iterated in the main process,
    so persistent DataLoader workers see each epoch's order)."""

    def __init__(self) -> None:
        self.batches: list[list[int]] = []
        self.start = 0

    def set(self, batches: list[list[int]], start: int = 0) -> None:
        self.batches, self.start = batches, start

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.batches[self.start :]

    def __len__(self) -> int:
        return len(self.batches) - self.start


# ------------------------------------------------------------------------------------------------------------ loss


def compute_losses(
    model: FreeCloth,
    out: FreeClothOutput,
    scan_xyz: torch.Tensor,
    scan_normal: torch.Tensor,
    cfg: LossConfig,
    body_sdf: Any | None = None,
) -> dict[str, torch.Tensor]:
    """Unweighted loss terms (scalars): chamfer, normal, residual, code, collision (when the model generates and
    `body_sdf` — a callable (B, N_g, 3) → (B, N_g) signed distance, negative inside — is given), plus the
    detached diagnostics m2s and s2m. scan_xyz, scan_normal: (B, S, 3)."""
    with torch.autocast(device_type=out.points.device.type, enabled=False):
        rec = reconstruction_losses(
            out.points.float(), out.normals.float(), scan_xyz.float(), scan_normal.float(), cfg.bidirectional_normal
        )
        terms = {
            "chamfer": rec.chamfer,
            "normal": rec.normal_loss,
            "residual": residual_loss(out.residuals),
            "code": code_loss(model.local_codes, model.global_code),
        }
        if body_sdf is not None and out.generated.shape[1] > 0:
            terms["collision"] = collision_loss(out.generated.float(), body_sdf, eps=cfg.collision_margin)
        terms["m2s"] = rec.m2s.mean().detach()
        terms["s2m"] = rec.s2m.mean().detach()
    return terms


WEIGHTED_TERMS = ("chamfer", "normal", "residual", "code", "collision")


# ----------------------------------------------------------------------------------------------------- checkpoints


def _rng_state() -> dict[str, Any]:
    kind, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # type: ignore[misc]
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(np.asarray(keys, np.int64)), "pos": int(pos)},
        "numpy_gauss": [int(has_gauss), float(cached)],
        "python": _py_state_to_list(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _py_state_to_list(state: tuple[Any, ...]) -> list[Any]:
    version, internal, gauss = state
    return [int(version), [int(x) for x in internal], gauss]


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    has_gauss, cached = state["numpy_gauss"]
    np.random.set_state(
        (np_state["kind"], np_state["keys"].numpy().astype(np.uint32), np_state["pos"], int(has_gauss), float(cached))
    )
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path, payload: Mapping[str, Any]) -> None:
    """Atomic torch.save (temp file + rename)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(dict(payload), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path | str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by `train` (weights_only: tensors and plain containers only)."""
    p = Path(path)
    if not p.is_file():
        raise FreeclothError(f"{p}: checkpoint not found")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:
        raise FreeclothError(f"{p}: unreadable checkpoint ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise FreeclothError(f"{p}: not a freecloth checkpoint (format {CHECKPOINT_FORMAT})")
    return ckpt


def cutmap_key(shards_dir: Path | str) -> str:
    """The cut-map artifact key recorded in ``<shards_dir>/subject.json``."""
    p = Path(shards_dir) / "subject.json"
    if not p.is_file():
        raise ArtifactError(f"{p}: file missing")
    meta = read_json(p)
    if "cutmap_key" not in meta:
        raise ArtifactError(f"{p}: cutmap_key: missing")
    return str(meta["cutmap_key"])


def build_model(cfg: TrainConfig, shards_dir: Path | str, device: torch.device | str = "cpu") -> FreeCloth:
    """The model of a config for a shards artifact, initialised from `cfg.seed` (the same weights every time)."""
    consts = SubjectConstants.load(shards_dir)
    seed_everything(cfg.seed)
    return FreeCloth(cfg.get_model_config(), consts, deform_only=cfg.deform_only).to(device)


def load_model(run_dir: Path | str, shards_dir: Path | str | None = None, device: str = "cpu") -> FreeCloth:
    """A trained model from a run directory's last checkpoint (shards from the checkpoint unless given), eval mode."""
    ckpt = load_checkpoint(Path(run_dir) / CHECKPOINT, map_location=device)
    cfg = TrainConfig.model_validate(ckpt["config"])
    model = build_model(cfg, shards_dir or ckpt["shards"], device)
    model.load_state_dict(ckpt["model"])
    return model.eval()


# ------------------------------------------------------------------------------------------------------------ loop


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
    shards_dir, run_dir = Path(shards_dir), Path(run_dir)
    device = resolve_device(cfg.device)
    key = cutmap_key(shards_dir)
    ckpt_path, metrics_path = run_dir / CHECKPOINT, run_dir / METRICS
    ckpt: dict[str, Any] | None = None
    if resume:
        if not ckpt_path.is_file():
            raise FreeclothError(f"{run_dir}: nothing to resume (no {CHECKPOINT}); train without --resume first")
        ckpt = load_checkpoint(ckpt_path)
        if ckpt["cutmap_key"] != key:
            raise FreeclothError(
                f"{ckpt_path}: trained with cut map {ckpt['cutmap_key'][:12]}, the shards now use {key[:12]}: "
                "start a new run (another --run-dir) instead of resuming"
            )
        stored = TrainConfig.model_validate(ckpt["config"])
        changed = sorted(
            k for k in TrainConfig.model_fields if k not in RESUME_MUTABLE and getattr(stored, k) != getattr(cfg, k)
        )
        if changed:
            raise FreeclothError(f"{ckpt_path}: cannot resume with a different config: {', '.join(changed)}")
    run_dir.mkdir(parents=True, exist_ok=True)

    columns = train_columns(shards_dir)
    dataset = FrameDataset(shards_dir, "train", columns, cache_mb=cfg.data_cache_mb)
    skin: tuple[torch.Tensor, torch.Tensor] | None = None
    if "verts" not in columns:  # vertices are skinned from the per-frame bones on the training device
        sub = load_subject_constants(shards_dir)
        n_bones = dataset.reader.bones.shape[1] if dataset.reader.bones is not None else 0
        skin = (
            dense_skin_weights(sub["skin_indices"], sub["skin_weights"], n_bones).to(device),
            torch.from_numpy(sub["canonical_vertices"]).to(device),
        )
    n_frames = len(dataset)
    model = build_model(cfg, shards_dir, device)
    needs_pair = model.generator is not None  # the part encoder's global PointNet has BatchNorm over the batch
    if needs_pair and n_frames < 2:
        raise FreeclothError(f"{shards_dir}: train split has {n_frames} frame(s); training needs at least 2")
    if needs_pair and cfg.batch_size < 2:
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
    weights = cfg.loss.weights()
    faces = model.faces.cpu().numpy()
    body_sdf: Any | None = None
    if model.generator is not None:
        from pipeline.body.sdf import BodySDF

    epoch, batch_pos, step = 0, 0, 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scaler.load_state_dict(ckpt["scaler"])
        epoch, batch_pos, step = int(ckpt["epoch"]), int(ckpt["batch_in_epoch"]), int(ckpt["step"])
        _set_rng_state(ckpt["rng"])
        _truncate_metrics(metrics_path, step)
    else:
        metrics_path.write_text("")
    write_json(
        run_dir / RUN_CONFIG,
        {
            "config": cfg.model_dump(mode="json"),
            "model_config": cfg.get_model_config().to_dict(),
            "subject": subject,
            "shards": str(shards_dir),
            "cutmap_key": key,
            "parameters": model.parameter_counts(),
            "branches": model.branch_counts(),
        },
    )

    sampler = EpochBatchSampler()
    loader = DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=cfg.num_workers,
        persistent_workers=cfg.num_workers > 0,
        pin_memory=device.type == "cuda",
    )
    min_batch = 2 if needs_pair else 1
    steps_per_epoch = len(epoch_batches(np.arange(n_frames), cfg.batch_size, min_batch))
    result = TrainResult(run_dir, ckpt_path, metrics_path, step, epoch)

    def checkpoint(epoch_now: int, pos: int, order: np.ndarray) -> None:
        if pos >= steps_per_epoch:
            epoch_now, pos = epoch_now + 1, 0
            order = epoch_order(n_frames, cfg.seed, epoch_now)
        save_checkpoint(
            ckpt_path,
            {
                "format": CHECKPOINT_FORMAT,
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scaler": scaler.state_dict(),
                "epoch": epoch_now,
                "batch_in_epoch": pos,
                "step": step,
                "config": cfg.model_dump(mode="json"),
                "model_config": cfg.get_model_config().to_dict(),
                "subject": subject,
                "shards": str(shards_dir),
                "cutmap_key": key,
                "rng": _rng_state(),
                "data_order": torch.from_numpy(order),
            },
        )

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    total_steps = cfg.epochs * steps_per_epoch
    progress = Progress(
        TextColumn("ep {task.fields[epoch]}"),
        BarColumn(bar_width=16),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}  {task.fields[terms]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=console is None,
    )
    with progress:
        task = progress.add_task(
            "train", total=total_steps, completed=min(step, total_steps), epoch=epoch, loss="-", terms=""
        )
        last_saved = step
        while epoch < cfg.epochs:
            order = epoch_order(n_frames, cfg.seed, epoch)
            if ckpt is not None and int(ckpt["epoch"]) == epoch:
                stored_order = ckpt["data_order"].numpy()
                if not np.array_equal(stored_order, order):
                    raise FreeclothError(f"{ckpt_path}: stored data order differs from the seed's: corrupt checkpoint")
            batches = epoch_batches(order, cfg.batch_size, min_batch)
            sampler.set(batches, batch_pos)
            model.train()
            epoch_sum, epoch_n = 0.0, 0
            for batch in loader:
                t0 = time.perf_counter()
                if skin is not None:
                    verts, transforms = skin_vertices(batch["bones"].to(device, non_blocking=True), *skin)
                else:
                    verts = batch["verts_xyz"].to(device, non_blocking=True)
                    transforms = batch["verts_transform"].to(device, non_blocking=True)
                scan_xyz = batch["scan_xyz"].to(device, non_blocking=True)
                scan_normal = batch["scan_normal"].to(device, non_blocking=True)
                b = verts.shape[0]
                flip = step_flips(cfg.seed, step, b, cfg.flip_prob).to(device) if needs_pair else None
                if needs_pair:
                    v_np = verts.detach().cpu().numpy()
                    if body_sdf is None:
                        body_sdf = BodySDF(v_np, faces)
                    else:
                        body_sdf.set_vertices(v_np)
                with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=use_amp):
                    out = model(verts, transforms, flip)
                terms = compute_losses(model, out, scan_xyz, scan_normal, cfg.loss, body_sdf)
                loss = weights.total({k: v for k, v in terms.items() if k in WEIGHTED_TERMS}, epoch)
                if not torch.isfinite(loss):
                    raise FreeclothError(f"{run_dir}: loss is {float(loss)} at step {step} (epoch {epoch}): diverged")
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                grad_norm = float("nan")
                if cfg.grad_clip is not None:
                    scaler.unscale_(optimizer)
                    grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
                scaler.step(optimizer)
                scaler.update()
                step += 1
                batch_pos += 1
                loss_value = float(loss.detach())
                values = {k: float(v.detach()) for k, v in terms.items()}
                epoch_sum += loss_value * b
                epoch_n += b
                result.losses.append(loss_value)
                if step % cfg.log_every == 0:
                    row = {
                        "kind": "step",
                        "step": step,
                        "epoch": epoch,
                        "loss": loss_value,
                        **values,
                        "normal_weight": weights.normal_weight(epoch),
                        "grad_norm": finite_or_none(grad_norm),
                        "frames": [int(f) for f in batch["frame"]],
                        "flips": int(flip.sum()) if flip is not None else 0,
                        "seconds": time.perf_counter() - t0,
                    }
                    with metrics_path.open("a") as fh:
                        fh.write(json.dumps(row) + "\n")
                progress.update(task, advance=1, epoch=epoch, loss=f"{loss_value:.3e}", terms=_format_terms(values))
                if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
                    checkpoint(epoch, batch_pos, order)
                    last_saved = step
                if stop_after is not None and step >= stop_after:
                    break
            stopped = stop_after is not None and step >= stop_after
            if stopped and batch_pos < len(batches):  # stopped inside the epoch: the final checkpoint records where
                break
            if epoch_n:
                mean = epoch_sum / epoch_n
                result.epoch_losses.append(mean)
                with metrics_path.open("a") as fh:
                    fh.write(json.dumps({"kind": "epoch", "step": step, "epoch": epoch, "loss_mean": mean}) + "\n")
            epoch += 1
            batch_pos = 0
            ckpt = None
            if stopped:
                break
        if step != last_saved or not ckpt_path.is_file():
            checkpoint(epoch, batch_pos, epoch_order(n_frames, cfg.seed, epoch))
    result.step, result.epoch = step, epoch
    result.seconds = time.perf_counter() - t_start
    if console is not None:
        final = f"{result.losses[-1]:.4e}" if result.losses else "n/a"
        console.print(f"trained to step {step} (epoch {epoch}/{cfg.epochs}), last loss {final}; {ckpt_path}")
    return result


def finite_or_none(x: float) -> float | None:
    """JSON-friendly float (NaN/inf → None)."""
    return x if math.isfinite(x) else None
