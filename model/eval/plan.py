"""What an evaluation covers, fixed before its first frame: the run (`load_run` locates a run's checkpoint and its
shards artifact, falling back to the cache's latest shards of the same cut map when the recorded path is gone), the
split and frames, the data convention (`up_axis_of`), the protocols (`model.eval.protocols`) and their cameras (the
official pinhole, or our fit `camera_kind`: one extent for all frames, each frame centred on its GT bounding box) and
splat radii, the FID network and what gets exported — an `EvalPlan` (`make_plan`), which
`model.eval.protocol.evaluate_run` runs. `eval_dir` is where the evaluation of a split goes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from model.eval.cameras import Camera, OrthographicCamera, PinholeCamera, view_rotation
from model.eval.metrics import InceptionFID, locate_fid_weights
from model.eval.protocols import PAPER, Protocol
from model.eval.render import auto_point_radius
from model.eval.scores import inception
from model.net.freecloth import GENERATED, FreeCloth, SubjectConstants
from model.train.checkpoints import CHECKPOINT, load_checkpoint, load_model
from model.train.config import resolve_device
from model.train.data import FrameDataset
from pipeline.errors import FreeclothError
from pipeline.io import read_json
from pipeline.readers import shards_source, source_camera

__all__ = [
    "SPLITS",
    "EvalPlan",
    "RunInfo",
    "check_split",
    "eval_dir",
    "load_run",
    "make_plan",
    "pick_frames",
    "up_axis_of",
]

SPLITS: tuple[str, ...] = ("train", "test")


@dataclass(frozen=True)
class RunInfo:
    """A training run located on disk: its checkpoint, shards artifact and what it is.

    variant: "hybrid" or "deform-only"; step/epoch: where the checkpoint stands; config: the stored `TrainConfig` dump.
    """

    run_dir: Path
    checkpoint: Path
    shards: Path
    subject: str
    variant: str
    preset: str
    step: int
    epoch: int
    config: dict[str, Any] = field(repr=False)


def eval_dir(run_dir: Path | str, split: str) -> Path:
    """``<run_dir>/eval-<split>``."""
    return Path(run_dir) / f"eval-{split}"


def check_split(split: str) -> None:
    """Raise a one-line `FreeclothError` for a split other than `SPLITS`."""
    if split not in SPLITS:
        raise FreeclothError(f"--split: unknown split '{split}' (known: {', '.join(SPLITS)})")


def load_run(run_dir: Path | str, shards_dir: Path | str | None = None, cache: Any | None = None) -> RunInfo:
    """Locate a run: `run_dir` must hold ``last.pt``; the shards artifact is `shards_dir`, else the checkpoint's, else
    (when that path is gone) the cache's latest ``shards`` of the run's subject with the same cut map.
    Every problem raises a one-line `FreeclothError` naming the path."""
    run = Path(run_dir)
    if not run.exists():
        raise FreeclothError(f"{run}: run directory not found")
    if not run.is_dir():
        raise FreeclothError(f"{run}: not a directory (expected a training run directory)")
    ckpt_path = run / CHECKPOINT
    if not ckpt_path.is_file():
        raise FreeclothError(f"{ckpt_path}: checkpoint not found (train the run first: freecloth train SUBJECT)")
    ckpt = load_checkpoint(ckpt_path)
    cfg = dict(ckpt.get("config") or {})
    subject = ckpt.get("subject")
    shards: Path | None = Path(shards_dir) if shards_dir is not None else None
    if shards is None:
        stored = Path(str(ckpt.get("shards", "")))
        if (stored / "subject.npz").is_file():
            shards = stored
        elif cache is not None and subject:
            key = cache.ref(str(subject), "shards")
            art = cache.get("shards", key) if key else None
            if (
                art is not None
                and (art.path / "subject.json").is_file()
                and read_json(art.path / "subject.json").get("cutmap_key") == ckpt.get("cutmap_key")
            ):
                shards = art.path
        if shards is None:
            raise FreeclothError(
                f"{ckpt_path}: shards artifact {stored} not found (preprocess the subject again: "
                f"freecloth preprocess subject {subject or 'SUBJECT'})"
            )
    if not (shards / "subject.npz").is_file():
        raise FreeclothError(f"{shards}: not a shards artifact (no subject.npz)")
    if not subject and (shards / "subject.json").is_file():
        subject = read_json(shards / "subject.json").get("subject")
    return RunInfo(
        run_dir=run,
        checkpoint=ckpt_path,
        shards=shards,
        subject=str(subject or "?"),
        variant="deform-only" if cfg.get("deform_only") else "hybrid",
        preset=str(cfg.get("preset", "?")),
        step=int(ckpt.get("step", 0)),
        epoch=int(ckpt.get("epoch", 0)),
        config=cfg,
    )


def up_axis_of(canonical_vertices: np.ndarray | torch.Tensor) -> Literal["y", "z"]:
    """The vertical axis of a body in its rest pose: "z" (anny) when its z extent exceeds its y extent, else "y"
    (SMPL-X / ReSynth). canonical_vertices: (V, 3)."""
    v = (
        canonical_vertices.detach().cpu().numpy()
        if isinstance(canonical_vertices, torch.Tensor)
        else canonical_vertices
    )
    ext = np.ptp(np.asarray(v, np.float64), axis=0)
    return "z" if ext[2] > ext[1] else "y"


def camera_kind(up_axis: Literal["y", "z"], source: str | None) -> str:
    """The renders' camera: "pinhole" (the official ReSynth camera, REFERENCE §3) for ReSynth, else "orthographic".

    The ReSynth loader maps SMPL-X axes to Z up ((x, y, z) -> (x, -z, y)); the pinhole camera's canonical rotation for
    up_axis "z" is exactly its inverse, so the renders are the official camera's on the original coordinates and
    MSE / FID compare with the paper. source: `pipeline.readers.shards_source` (None when the frames artifact is
    not in the cache: then Y-up data alone is taken for ReSynth).
    """
    return "pinhole" if source_camera(source) == "pinhole" or up_axis == "y" else "orthographic"


# ----------------------------------------------------------------------------------------------------------- set-up


@dataclass
class EvalPlan:
    """What one evaluation holds fixed: the run, model, frames, the protocols (the first is the primary: its CD / NML
    forms also score the branches and regions), framing (one extent, a centre per frame, one splat radius per
    protocol), the FID network and what gets exported. `resolution`, `radius` are the primary's; `cam_kind` is our
    fit (`camera_kind`), which the protocols with camera "fit" use."""

    info: RunInfo
    split: str
    views: list[str]
    resolution: int
    dev: torch.device
    model: FreeCloth
    n_eval: int  # points each prediction is FPS-reduced to (the subject's body points)
    region_full: torch.Tensor  # (M,) int64 cut-map region of every output point
    up_axis: Literal["y", "z"]
    cam_kind: str  # "orthographic" (anny, Z up) | "pinhole" (ReSynth: Y up, or Z up from the loader: `camera_kind`)
    ds: FrameDataset
    indices: list[int]  # dataset indices evaluated
    frame_ids: list[int]
    out: Path
    extent: float = 0.0
    centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radius: float = 0.0
    net: InceptionFID | None = None
    fid_note: str | None = None
    mesh_loader: Any | None = None
    picture_set: set[int] = field(default_factory=set)
    mesh: bool = False
    poisson_depth: int = 8

    protocols: list[Protocol] = field(default_factory=lambda: [PAPER])
    radii: dict[str, float] = field(default_factory=dict)

    @property
    def primary(self) -> Protocol:
        return self.protocols[0]

    def cam_kind_of(self, proto: Protocol) -> str:
        """ "pinhole" (the official camera, or our fit for ReSynth) or "orthographic" (our fit for anny data)."""
        return "pinhole" if proto.camera == "official" else self.cam_kind

    def camera(self, k: int, proto: Protocol | None = None) -> Camera:
        """The camera of the k-th evaluated frame under `proto` (default the primary; orthographic: centred on the
        frame's GT bounding box)."""
        proto = proto or self.primary
        if self.cam_kind_of(proto) == "pinhole":
            return PinholeCamera.resynth(proto.resolution, up_axis=self.up_axis)
        return OrthographicCamera.create(
            center=tuple(float(c) for c in self.centres[k]),
            extent=self.extent,
            resolution=proto.resolution,
            up_axis=self.up_axis,
        )


def _check_views(views: Sequence[str]) -> list[str]:
    out = list(views)
    if not out:
        raise FreeclothError("--views: no views given")
    for v in out:
        try:
            view_rotation(v)
        except ValueError as e:
            raise FreeclothError(f"--views: {e}") from None
    return out


def _select_frames(frames: int | Sequence[int] | None, n_all: int, split: str, shards: Path) -> list[int]:
    """Dataset indices of `frames` (None: all; an int: the first N; else the indices, range-checked)."""
    if frames is None:
        indices = list(range(n_all))
    elif isinstance(frames, int):
        if frames < 1:
            raise FreeclothError(f"--frames: must be >= 1, got {frames}")
        indices = list(range(min(frames, n_all)))
    else:
        indices = [int(i) for i in frames]
        bad = [i for i in indices if not 0 <= i < n_all]
        if bad:
            raise FreeclothError(f"--frames: indices {bad} out of range for {n_all} '{split}' frames")
    if not indices:
        raise FreeclothError(f"{shards}: the '{split}' split has no frames")
    return indices


def _output_regions(model: FreeCloth, consts: SubjectConstants, dev: torch.device) -> torch.Tensor:
    """(M,) int64 cut-map region of every output point: unclothed and deformed points by their body point's region,
    generated points `GENERATED`."""
    cut = consts.cutmap.to(dev)
    return torch.cat(
        [cut[model.idx_unclothed], cut[model.idx_deformed], torch.full((model.n_generated,), GENERATED, device=dev)]
    ).long()


def _frame_the_scans(plan: EvalPlan) -> None:
    """One extent for all frames (1.1 × the largest GT bounding-box side), each frame centred on its GT bounding box;
    each protocol's splat radius: fixed, or "auto" from the first GT frame (front view)."""
    ds, indices = plan.ds, plan.indices
    lo = np.stack([ds.reader.read(i)["scan_xyz"].min(0) for i in indices])
    hi = np.stack([ds.reader.read(i)["scan_xyz"].max(0) for i in indices])
    plan.extent = float(1.1 * np.max(hi - lo))
    plan.centres = (lo + hi) / 2.0
    first = np.array(ds[indices[0]]["scan_xyz"], np.float32)
    for proto in plan.protocols:
        fixed = proto.splat != "auto"
        plan.radii[proto.name] = float(proto.splat) if fixed else auto_point_radius(first, plan.camera(0, proto))
    plan.radius = plan.radii[plan.primary.name]


def _fid_network(
    fid: bool, fid_weights: Path | str | None, dev: torch.device
) -> tuple[InceptionFID | None, str | None]:
    """(the Inception network, None), or (None, why FID is skipped)."""
    if not fid:
        return None, "FID skipped: disabled"
    try:
        return inception(Path(fid_weights) if fid_weights else locate_fid_weights(), dev), None
    except FreeclothError as e:
        return None, f"FID skipped: {e}"


def make_plan(
    run_dir: Path | str,
    split: str,
    frames: int | Sequence[int] | None,
    views: Sequence[str],
    protocols: Sequence[Protocol],
    out_dir: Path | str | None,
    shards_dir: Path | str | None,
    cache: Any | None,
    device: str,
    fid: bool,
    fid_weights: Path | str | None,
) -> EvalPlan:
    """Check the arguments, load the run's model and the split, frame the scans and set up FID (see
    `model.eval.protocol.evaluate_run` for the arguments; `protocols` with their render settings applied)."""
    check_split(split)
    info = load_run(run_dir, shards_dir, cache)
    if not (info.shards / split / "frames.parquet").is_file():
        raise FreeclothError(f"{info.shards}: the shards have no '{split}' split")
    views = _check_views(views)
    if not protocols:
        raise FreeclothError("--protocol: no protocol given")
    dev = resolve_device(device)
    model = load_model(info.run_dir, info.shards, device=str(dev))
    consts = SubjectConstants.load(info.shards)
    up_axis = up_axis_of(consts.canonical_vertices)
    ds = FrameDataset(info.shards, split, {"verts": ("xyz", "transform"), "scan": ("xyz", "normal", "label")})
    indices = _select_frames(frames, len(ds), split, info.shards)
    out = Path(out_dir) if out_dir is not None else eval_dir(info.run_dir, split)
    out.mkdir(parents=True, exist_ok=True)
    plan = EvalPlan(
        info=info,
        split=split,
        views=views,
        resolution=protocols[0].resolution,
        dev=dev,
        model=model,
        n_eval=consts.n_points,
        region_full=_output_regions(model, consts, dev),
        up_axis=up_axis,
        cam_kind=camera_kind(up_axis, shards_source(info.shards)),
        ds=ds,
        indices=indices,
        frame_ids=[int(ds.reader.frame_ids[i]) for i in indices],
        out=out,
        protocols=list(protocols),
    )
    _frame_the_scans(plan)
    plan.net, plan.fid_note = _fid_network(fid, fid_weights, dev)
    return plan


def pick_frames(n: int, k: int) -> list[int]:
    """Up to k dataset indices spread evenly over n frames (first and last included)."""
    if n == 0 or k <= 0:
        return []
    return sorted({round(float(x)) for x in np.linspace(0, n - 1, min(k, n))})
