"""The view's data model (no server, no GUI): layers, their colours and layouts, the frames of one split read on
demand (`ViewData`) and what TARGET names (`resolve_target`). ``commands.view`` is the command, ``commands.viewer``
the viser GUI and the HTML export over it."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from pipeline.errors import FreeclothError
from pipeline.readers import LABEL_COLORS, shards_meta

LAYERS: tuple[str, ...] = ("scan", "body", "prediction")
LAYER_TITLES = {"scan": "GT scan", "body": "body points (cut map)", "prediction": "prediction (branches)"}
COLOR_MODES: tuple[str, ...] = ("labels", "normals")
LAYOUTS: tuple[str, ...] = ("side-by-side", "overlay")
UNKNOWN_COLOR = np.array([150, 150, 150], np.uint8)  # scan label 255 (ReSynth: unknown)
LEGENDS = {
    "scan": ("skin", "near-body garment", "loose garment"),
    "body": ("unclothed", "deformed", "generated"),
    "prediction": ("unclothed", "deformed", "generated"),
}


@dataclass(frozen=True)
class Layer:
    """One layer of one frame: points, normals (n, 3) float32; labels (n,) uint8 (palette index; >= 3: unknown)."""

    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray


# ------------------------------------------------------------------------------------------------ pure functions


def label_colors(labels: np.ndarray, palette: np.ndarray = LABEL_COLORS) -> np.ndarray:
    """labels (n,) int → (n, 3) uint8 palette colours; labels outside the palette get `UNKNOWN_COLOR`."""
    lab = np.asarray(labels).astype(np.int64)
    known = (lab >= 0) & (lab < len(palette))
    out = np.empty((len(lab), 3), np.uint8)
    out[known] = palette[lab[known]]
    out[~known] = UNKNOWN_COLOR
    return out


def normal_colors(normals: np.ndarray) -> np.ndarray:
    """normals (n, 3) unit → (n, 3) uint8 RGB = round(255 (n + 1) / 2), clipped."""
    n = np.asarray(normals, np.float32)
    return np.clip(np.rint((n + 1.0) * 127.5), 0, 255).astype(np.uint8)


def layer_colors(layer: Layer, mode: str) -> np.ndarray:
    """(n, 3) uint8 colours of `layer` in colour mode "labels" or "normals"."""
    if mode == "labels":
        return label_colors(layer.labels)
    if mode == "normals":
        return normal_colors(layer.normals)
    raise FreeclothError(f"--colors: unknown colour mode '{mode}' (known: {', '.join(COLOR_MODES)})")


def column_spacing(points: np.ndarray, up_axis: str) -> float:
    """Distance between side-by-side columns: 1.15 × the larger horizontal extent of `points` (n, 3) (x and the depth
    axis, so a turned body still fits), at least 0.3 m."""
    depth = 1 if up_axis == "z" else 2
    ext = np.ptp(np.asarray(points, np.float64)[:, [0, depth]], axis=0)
    return float(max(1.15 * ext.max(), 0.3))


def layer_offsets(visible: Sequence[str], layout: str, spacing: float) -> dict[str, np.ndarray]:
    """(3,) float32 translation of each visible layer: "overlay" → all zero; "side-by-side" → one column per layer
    along +x, in the given order, centred on the data (column k of n at (k - (n - 1) / 2) × spacing)."""
    if layout not in LAYOUTS:
        raise FreeclothError(f"--layout: unknown layout '{layout}' (known: {', '.join(LAYOUTS)})")
    n = len(visible)
    out = {}
    for k, name in enumerate(visible):
        x = (k - (n - 1) / 2.0) * spacing if layout == "side-by-side" else 0.0
        out[name] = np.array([x, 0.0, 0.0], np.float32)
    return out


def sequence_span(sequences: Sequence[str], i: int) -> tuple[int, int]:
    """[start, stop) of the run of consecutive frames around index `i` that share its sequence name."""
    start, stop = i, i + 1
    while start > 0 and sequences[start - 1] == sequences[i]:
        start -= 1
    while stop < len(sequences) and sequences[stop] == sequences[i]:
        stop += 1
    return start, stop


def next_in_sequence(sequences: Sequence[str], i: int) -> int:
    """The index after `i` in its sequence, wrapping to the sequence's first frame (what "play" steps to)."""
    start, stop = sequence_span(sequences, i)
    return i + 1 if i + 1 < stop else start


# ----------------------------------------------------------------------------------------------------- the data


def model_api() -> SimpleNamespace:
    """The names the viewer takes from `model`, imported in this one place (lazily: torch loads only when a view is
    opened): the shard reader, the subject constants, the rest-pose up axis, and a run's checkpoint and model."""
    from model.eval.plan import load_run, up_axis_of
    from model.train.checkpoints import CHECKPOINT, load_model
    from model.train.data import ShardReader, load_subject_constants

    return SimpleNamespace(
        CHECKPOINT=CHECKPOINT,
        ShardReader=ShardReader,
        load_model=load_model,
        load_run=load_run,
        load_subject_constants=load_subject_constants,
        up_axis_of=up_axis_of,
    )


class ViewData:
    """Every split of one shards artifact as layers per frame; with `run`, the run's model predicts each frame.

    read(split, i) → {layer: Layer} for the layers in `layers`. Thread-safe; keeps the last `cache_frames` frames."""

    def __init__(self, shards: Path | str, run: Path | str | None = None, cache_frames: int = 32) -> None:
        m = model_api()

        self.shards = Path(shards)
        self.run = Path(run) if run is not None else None
        meta = shards_meta(self.shards)
        self.subject = str(meta["subject"])
        self.splits: list[str] = list(meta["splits"])  # type: ignore[call-overload]
        if not self.splits:
            raise FreeclothError(f"{self.shards}: the shards hold no split with frames")
        consts = m.load_subject_constants(self.shards)
        self.cutmap = np.asarray(consts["cutmap"]).astype(np.uint8)
        self.up_axis: str = m.up_axis_of(np.asarray(consts["canonical_vertices"]))
        self.model: Any = None
        if self.run is not None:
            self.model = m.load_model(self.run, self.shards, device="cpu")
        self.layers: tuple[str, ...] = LAYERS if self.model is not None else LAYERS[:2]
        columns: dict[str, tuple[str, ...]] = {"body": ("xyz", "normal"), "scan": ("xyz", "normal", "label")}
        if self.model is not None:
            columns["verts"] = ("xyz", "transform")
        self._readers = {s: m.ShardReader(self.shards, s, columns) for s in self.splits}
        self._lock = threading.Lock()
        self._cache: OrderedDict[tuple[str, int], dict[str, Layer]] = OrderedDict()
        self._cache_frames = cache_frames

    def check_split(self, split: str) -> str:
        if split not in self.splits:
            raise FreeclothError(f"--split: '{split}' not in {self.shards} (has: {', '.join(self.splits)})")
        return split

    def frame_ids(self, split: str) -> list[int]:
        return [int(f) for f in self._readers[self.check_split(split)].frame_ids]

    def sequences(self, split: str) -> list[str]:
        return list(self._readers[self.check_split(split)].sequences)

    def __len__(self) -> int:
        return sum(len(r) for r in self._readers.values())

    def read(self, split: str, i: int) -> dict[str, Layer]:
        key = (self.check_split(split), int(i))
        with self._lock:  # one reader and one model: serialise, and serve repeats from the cache
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            out = self._read(*key)
            self._cache[key] = out
            while len(self._cache) > self._cache_frames:
                self._cache.popitem(last=False)
            return out

    def _read(self, split: str, i: int) -> dict[str, Layer]:
        reader = self._readers[split]
        if not 0 <= i < len(reader):
            raise FreeclothError(f"--frame: index {i} out of range for {len(reader)} '{split}' frames")
        item = reader.read(i)
        out = {
            "scan": Layer(
                np.asarray(item["scan_xyz"], np.float32),
                np.asarray(item["scan_normal"], np.float32),
                np.asarray(item["scan_label"], np.uint8),
            ),
            "body": Layer(
                np.asarray(item["body_xyz"], np.float32), np.asarray(item["body_normal"], np.float32), self.cutmap
            ),
        }
        if self.model is not None:
            out["prediction"] = self._predict(item)
        return out

    def _predict(self, item: dict[str, Any]) -> Layer:
        import torch

        verts = torch.from_numpy(np.array(item["verts_xyz"], np.float32))[None]
        transform = torch.from_numpy(np.array(item["verts_transform"], np.float32))[None]
        with torch.no_grad():
            pred = self.model.predict(verts, transform)
        normals = torch.nn.functional.normalize(pred.normals[0].float(), dim=-1)
        return Layer(
            pred.points[0].float().cpu().numpy(),
            normals.cpu().numpy(),
            pred.branch.cpu().numpy().astype(np.uint8),
        )


# ------------------------------------------------------------------------------------------------------ command


def resolve_target(
    target: str, cache: Any | None, run_dag: Callable[..., dict[str, Any]] | None
) -> tuple[Path, Path | None]:
    """TARGET → (shards artifact directory, run directory or None); see the module docstring."""
    p = Path(target)
    if p.is_dir():
        m = model_api()
        if (p / m.CHECKPOINT).is_file():
            return m.load_run(p, cache=cache).shards, p
        if (p / "subject.npz").is_file():
            return p, None
        raise FreeclothError(f"{p}: neither a training run (no {m.CHECKPOINT}) nor a shards artifact (no subject.npz)")
    if p.suffix not in ("", ".yaml", ".yml") or ("/" in target and not p.exists()):
        raise FreeclothError(f"{p}: not found (expected a run directory, a shards artifact or a subject)")
    if run_dag is None:
        raise FreeclothError("view: no preprocessing runner given")
    dag = run_dag(target, ["shards"])
    return Path(dag["results"]["shards"].artifact.path), None
