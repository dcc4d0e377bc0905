"""Checkpoints of a training run: the atomic ``last.pt`` (save / load), the RNG states it carries, the cut-map key
that guards a resume, and building / loading the model of a run.

A checkpoint (written by `model.train.loop.train` every `checkpoint_every` steps and at the end) holds model,
optimiser and AMP-scaler states, epoch, position in the epoch, global step, the config, the cut-map artifact key and
the torch/numpy/python RNG states (plus the epoch's data order). It is read back with ``weights_only=True``: tensors
and plain containers only.
"""

from __future__ import annotations

import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.net.freecloth import FreeCloth, SubjectConstants
from model.train.config import TrainConfig
from pipeline.errors import ArtifactError, FreeclothError
from pipeline.io import read_json

__all__ = [
    "CHECKPOINT",
    "CHECKPOINT_FORMAT",
    "build_model",
    "cutmap_key",
    "garment_of",
    "load_checkpoint",
    "load_model",
    "rng_state",
    "save_checkpoint",
    "seed_everything",
    "set_rng_state",
]

CHECKPOINT = "last.pt"
CHECKPOINT_FORMAT = 1


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA) RNGs."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """The torch, numpy and python (and, when initialised, CUDA) RNG states as tensors and plain containers."""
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


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the RNG states captured by `rng_state`."""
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
        # torch's first sentence says what failed; the rest (up to 400 characters of advice on weights_only) does not
        first = (str(e).strip().splitlines() or [""])[0].split(". ")[0]
        first = first if len(first) <= 100 else first[:97] + "..."
        raise FreeclothError(f"{p}: unreadable checkpoint ({type(e).__name__}: {first})") from None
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


def garment_of(shards_dir: Path | str) -> str | None:
    """The subject's garment type recorded in ``<shards_dir>/subject.json`` (None when unknown)."""
    p = Path(shards_dir) / "subject.json"
    garment = read_json(p).get("garment") if p.is_file() else None
    return None if garment is None else str(garment)


def build_model(cfg: TrainConfig, shards_dir: Path | str, device: torch.device | str = "cpu") -> FreeCloth:
    """The model of a config for a shards artifact (N_g by the subject's garment when `cfg.generated_points` is
    "garment"), initialised from `cfg.seed` (the same weights every time)."""
    consts = SubjectConstants.load(shards_dir)
    seed_everything(cfg.seed)
    return FreeCloth(cfg.get_model_config(garment_of(shards_dir)), consts, deform_only=cfg.deform_only).to(device)


def load_model(run_dir: Path | str, shards_dir: Path | str | None = None, device: str = "cpu") -> FreeCloth:
    """A trained model from a run directory's last checkpoint (shards from the checkpoint unless given), eval mode."""
    ckpt = load_checkpoint(Path(run_dir) / CHECKPOINT, map_location=device)
    cfg = TrainConfig.model_validate(ckpt["config"])
    model = build_model(cfg, shards_dir or ckpt["shards"], device)
    model.load_state_dict(ckpt["model"])
    return model.eval()
