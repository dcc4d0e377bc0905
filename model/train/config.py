"""The training configuration: `TrainConfig` (everything a run depends on), `LossConfig` (loss weights and forms), the
train presets and config files. The network's own `ModelConfig` lives in `model.net.config`; `TrainConfig.model`
holds overrides of it.

Presets (`TrainConfig.from_preset`), each pinned item by item by tests/test_presets.py; `PRESET_TABLE` prints them:
- `official`: the released FreeCloth code (config/config.yaml, lib/freecloth_model.py, lib/model/losses.py): Adam,
  lr 3e-4 for the deformer (local encoder + pose decoder) and 5e-4 for the generator (part encoder + folding
  generator) and the garment codes, batch 8, 1000 epochs, gradient-norm clip 0.1, flip p = 0.5, fp32, the official
  loss forms and weights (`model.train.losses`) with the normal loss at 1e-6 until epoch 400, N_g by garment.
- `paper`: the paper's text (Sec. 3.4 and supp. "Training"): one learning rate 3e-4, λ_cd 1e4, λ_n 1 from epoch 400
  (0 before), λ_rd 2e3, λ_rg 1, λ_col 2e-2, the equations' loss forms, N_g 32,768 for long dresses / 16,384 otherwise;
  what the text leaves open (gradient clip, flip probability, collision ε) as `official`.
- `ours`: `official` with this project's normals options (`model.net.config`), measured better on demo-skirt
  (README "Presets"); AMP stays off (a flag, `amp`, not measured on a GPU here).
- `tiny`: small model, a few epochs, CPU tests.
All are pydantic models that reject unknown fields; errors are one-line `FreeclothError`s.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from model.net.config import ModelConfig, model_config
from model.train.losses import LossWeights
from pipeline.errors import FreeclothError, one_line, validation_msg
from pipeline.io import DuplicateKeyError, load_yaml

__all__ = [
    "ABLATIONS",
    "PRESET_NAMES",
    "RESUME_MUTABLE",
    "LossConfig",
    "TrainConfig",
    "batch_norm_warning",
    "generated_points_for",
    "load_config_file",
    "resolve_device",
]

ABLATIONS = ("deform-only",)
PRESET_NAMES = ("official", "paper", "ours", "tiny")
# Generated points by garment type (the paper: 32,768 for long dresses, 16,384 for skirts and other dresses).
LONG_DRESS_POINTS = 32768
DEFAULT_GENERATED_POINTS = 16384
LONG_DRESSES = frozenset({"longdress", "long-dress", "long_dress"})
SEED_MAX = 2**32 - 1  # the seeds every RNG of a run takes (numpy's legacy seed, torch, python)
# Fields a resumed run may change: they do not alter the computation.
RESUME_MUTABLE = frozenset({"epochs", "num_workers", "device", "checkpoint_every", "log_every", "data_cache_mb"})


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class LossConfig(_Strict):
    """Loss weights and forms (defaults: the official code; see `model.train.losses` for each form)."""

    chamfer: float = Field(1e4, ge=0)
    chamfer_m2s: Literal["plane", "point"] = "plane"
    normal: float = Field(1.0, ge=0)
    normal_warmup: float = Field(1e-6, ge=0)
    normal_start_epoch: int = Field(400, ge=0)
    normal_reduction: Literal["mean", "sum"] = "mean"
    bidirectional_normal: bool = True
    residual: float = Field(1e4, ge=0)
    residual_form: Literal["official", "paper"] = "official"
    code: float = Field(1.0, ge=0)
    code_form: Literal["official", "paper"] = "official"
    collision: float = Field(0.025, ge=0)
    collision_form: Literal["official", "paper"] = "official"
    collision_threshold: float = Field(0.005, ge=0)

    @classmethod
    def paper(cls) -> LossConfig:
        """The paper's equations and weights (λ_rd 2e3, λ_col 2e-2, normal loss off before epoch 400)."""
        return cls(
            chamfer_m2s="point",
            normal_warmup=0.0,
            normal_reduction="sum",
            bidirectional_normal=False,
            residual=2e3,
            residual_form="paper",
            code_form="paper",
            collision=0.02,
            collision_form="paper",
        )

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
    ``{"flip": "mirror-swap"}``); `get_model_config(garment)` applies them. `generated_points`: "garment" (N_g from the
    subject's garment type: 32,768 for long dresses, 16,384 otherwise), an int (that N_g) or None (the model
    preset's own grid, e.g. `tiny`'s); an explicit ``model.generator.grid`` override wins over it.
    """

    preset: Literal["official", "paper", "ours", "tiny"] = "official"
    model: dict[str, Any] = Field(default_factory=dict)
    generated_points: Literal["garment"] | int | None = "garment"
    deform_only: bool = False
    epochs: int = Field(1000, ge=1)
    batch_size: int = Field(8, ge=1)
    lr_deformer: float = Field(3e-4, gt=0)
    lr_generator: float = Field(5e-4, gt=0)
    lr_codes: float = Field(5e-4, gt=0)
    grad_clip: float | None = Field(0.1, gt=0)
    flip_prob: float = Field(0.5, ge=0, le=1)
    loss: LossConfig = Field(default_factory=LossConfig)
    seed: int = Field(0, ge=0, le=SEED_MAX)  # numpy's generators take no negative seed; torch none past 2**64
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = False  # mixed precision for the networks, CUDA only (geometry and losses stay float32)
    amp_dtype: Literal["float16", "bfloat16"] = "float16"
    num_workers: int = Field(0, ge=0)
    # decoded frames kept per loader process (LRU): epochs after the first skip the Parquet decode and its checks
    # (benchmarks/loader.py prints the loader with and without it); it changes no result, only speed
    data_cache_mb: float = Field(4096, ge=0)
    checkpoint_every: int = Field(1000, ge=0)  # steps; 0 = only at the end
    log_every: int = Field(10, ge=1)  # steps between metrics.jsonl rows

    @classmethod
    def from_preset(cls, name: str) -> TrainConfig:
        """`official`, `paper`, `ours` (module docstring) or `tiny` (CPU tests); an unknown name raises
        `FreeclothError`."""
        if name == "official":
            return cls()
        if name == "paper":
            return cls(preset="paper", lr_generator=3e-4, lr_codes=3e-4, loss=LossConfig.paper())
        if name == "ours":
            return cls(preset="ours")
        if name == "tiny":
            return cls(
                preset="tiny",
                generated_points=None,
                epochs=6,
                batch_size=2,
                lr_deformer=2e-3,
                lr_generator=3e-3,
                lr_codes=3e-3,
                loss=LossConfig(normal_start_epoch=3),
                checkpoint_every=50,
                log_every=1,
            )
        raise FreeclothError(f"unknown preset '{name}' (known: {', '.join(PRESET_NAMES)})")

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
            raise FreeclothError(one_line(f"{source}: {loc}: {validation_msg(dict(err))}")) from None
        try:
            cfg.get_model_config()
        except FreeclothError as e:
            raise FreeclothError(one_line(f"{source}: model: {e}")) from None
        return cfg

    def get_model_config(self, garment: str | None = None) -> ModelConfig:
        """The preset's `ModelConfig` with N_g resolved (`generated_points`; `garment` is the subject's garment type,
        e.g. "longdress", None when unknown) and the `model` overrides applied (validated)."""
        base = model_config(self.preset)
        n_gen = generated_points_for(self.generated_points, garment)
        if n_gen is not None:
            base = base.with_generated_points(n_gen)
        if not self.model:
            return base
        return ModelConfig.from_dict(_deep_merge(base.to_dict(), self.model))

    @property
    def run_name(self) -> str:
        """`<preset>[-deform-only]`."""
        return self.preset + ("-deform-only" if self.deform_only else "")


def generated_points_for(setting: str | int | None, garment: str | None) -> int | None:
    """N_g of a `TrainConfig.generated_points` setting: "garment" → 32,768 for a long dress, else 16,384; an int →
    itself; None → None (keep the model preset's grid)."""
    if setting == "garment":
        return (
            LONG_DRESS_POINTS if garment is not None and garment.lower() in LONG_DRESSES else DEFAULT_GENERATED_POINTS
        )
    return None if setting is None else int(setting)


# Below this batch the generator's batch-normalised global code makes training and evaluation different networks.
# benchmarks/batch_norm.py (demo-skirt, 240 frame visits, 2 seeds), the same weights on training frames with settled
# running statistics: eval-mode CD above train-mode CD by +63 % at batch 2, +11 % at 4, +11 % at 8 (GroupNorm: -9 %,
# -5 %, -4 %). The official code trains at 8.
BATCH_NORM_MIN_BATCH = 4


def batch_norm_warning(cfg: TrainConfig, garment: str | None = None) -> str | None:
    """One line for a run whose generator normalises its pooled global code over fewer than `BATCH_NORM_MIN_BATCH`
    items (what the layer does, what it causes, what to do); None when the batch is large enough, the run has no
    generator or the norm does not use batch statistics."""
    if cfg.deform_only or cfg.batch_size >= BATCH_NORM_MIN_BATCH:
        return None
    if cfg.get_model_config(garment).part_encoder.global_norm != "batch":
        return None
    return (
        f"batch_size {cfg.batch_size}: the generator's part encoder batch-normalises its global code over the "
        f"{cfg.batch_size} items of a batch, which makes it near-binary in training but continuous in evaluation "
        f"(train and eval predictions differ: benchmarks/batch_norm.py); use batch_size >= {BATCH_NORM_MIN_BATCH} "
        "(official: 8) or model.part_encoder.global_norm: group"
    )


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
    except IsADirectoryError:
        raise FreeclothError(f"{p}: is a folder, not a config file") from None
    except UnicodeDecodeError as e:
        raise FreeclothError(f"{p}: byte {e.start}: not UTF-8 text") from None
    except OSError as e:
        raise FreeclothError(f"{p}: unreadable ({e.strerror})") from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text, object_pairs_hook=_unique_keys)
        else:
            data = load_yaml(text)
    except DuplicateKeyError as e:
        raise FreeclothError(f"{p}: {e}") from None
    except Exception as e:  # yaml/json syntax errors
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise FreeclothError(f"{p}: not valid {'JSON' if p.suffix.lower() == '.json' else 'YAML'} ({msg})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise FreeclothError(f"{p}: expected a mapping of config fields, got {type(data).__name__}")
    return data


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [k for k, _ in pairs]
    dup = next((k for i, k in enumerate(keys) if k in keys[:i]), None)
    if dup is not None:
        raise DuplicateKeyError(f"duplicate key '{dup[:40]}'")
    return dict(pairs)


def resolve_device(name: str) -> torch.device:
    """auto → cuda if available else cpu; cuda without a GPU raises `FreeclothError`."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise FreeclothError("device 'cuda' requested but torch sees no CUDA GPU (use --device cpu or auto)")
    if name not in ("cpu", "cuda"):
        raise FreeclothError(f"unknown device '{name}' (auto, cpu, cuda)")
    return torch.device(name)
