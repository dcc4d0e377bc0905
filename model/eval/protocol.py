"""Evaluation of a trained run on a split: CD / NML on FPS-reduced predictions, normal-map MSE and FID on point renders,
per view and per branch; side-by-side pictures, PLY point clouds and (optionally) screened-Poisson meshes.

What is measured, and how (REFERENCE §1/§3, the paper's evaluation section and its supplementary metric discussion):

* **Prediction.** `load_model(run_dir)` → `FreeCloth.predict` on every frame of the split (posed body only,
  batch 1, eval mode, no flip). The merged cloud (N_u + N_d + N_g points) is farthest-point sampled to N = the
  subject's number of body points (the paper's 47,911 for SMPL-X; 40,898 for anny's 256² UV raster) with
  `metrics.fps_reduce` (start 0, the same FPS `predict(n_points=N)` runs). A cloud with ≤ N points (deform-only:
  exactly N) is kept whole.
* **CD** (m², the paper's L_cd: mean squared nearest distance pred→GT + GT→pred) and **NML** (L1 to the nearest GT
  normal / 3, the POP/SkiRT/FreeCloth evaluation code) of the N points against the *full* GT scan, per frame, then
  averaged over frames. Reported also as CD × 1e4 (1e-4 m²) and NML × 10 (1e-1), the paper's units.
* **Per branch / region.** `branches`: the points of each output branch (0 unclothed, 1 deformed, 2 generated)
  against the GT scan points of the matching scan label (0 skin, 1 near-body garment, 2 loose garment) — e.g.
  generated vs `scan_label == 2`. `regions`: the same by the cut-map region a point comes from (for the hybrid model
  identical to the branches; for deform-only, region 2 is the *deformed* points of the loose region), so a hybrid and
  a deform-only run are compared on the same garment part. Skipped when the scan carries no labels (ReSynth: 255).
* **Normal maps.** Prediction and GT are both rendered as *point clouds* with the same z-buffered disk splatting
  (`model.eval.render.render_points`), the same camera and the same splat radius (auto radius of the first GT frame,
  k = 8, fixed for the whole evaluation and both clouds), normals in the view frame (OpenGL, +z to the viewer), white
  background. Camera: anny data (Z up, facing −Y) → `OrthographicCamera` centred on each frame's GT bounding box with
  one extent for all frames (1.1 × the largest GT bounding-box side); Y-up data (ReSynth) → the official pinhole
  camera `PinholeCamera.resynth(resolution)`. `mse` is the ICON/ECON normal-map MSE over *all* pixels
  (`metrics.normal_map_mse`, the paper's MSE, × 100 = 1e-2 units; it depends on how much of the image is
  background), `mse_fg` the same error over the union of the two foregrounds. When the GT scan *mesh* is available
  (demo subjects: the `frames` artifact upstream of the shards), the ray-cast mesh render is scored too: `mse_mesh`
  (prediction points vs GT mesh) and `mse_gt_points_vs_mesh` (GT points vs GT mesh: the floor that point splatting
  itself costs).
* **FID** between the prediction renders and the GT point renders (uint8 colour images, Inception-V3 pool features of
  `default_1.pt` by path), over all frames × views, and per view over the frames. The count is reported with every FID:
  with a few dozen images FID is strongly biased and noisy (the paper's sets are hundreds of images) — compare runs
  only on the same frames and views. Computed exactly in the low-rank form (`fid_from_features`), so identical sets give
  0 to rounding. Skipped with a note when the weights are missing.

Outputs in ``<run_dir>/eval-<split>/`` (or `out_dir`): ``metrics.json`` (deterministic: the same run and arguments
give the same bytes), ``metrics.md`` (Markdown tables), ``timings.json`` (wall-clock, kept apart so metrics.json stays
byte-stable), ``frame-<id>.png`` (GT | prediction by branch | prediction normals, front view), ``pred-<id>.ply``
(binary PLY: xyz, normals, branch colour, branch id), ``pred-<id>-poisson.ply`` with ``mesh=True``.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from model.eval.metrics import (
    InceptionFID,
    chamfer_terms,
    fid_from_features,
    fps_reduce,
    locate_fid_weights,
    normal_consistency,
    normal_map_mse,
)
from model.eval.render import (
    VIEWS,
    OrthographicCamera,
    PinholeCamera,
    RenderResult,
    auto_point_radius,
    render_points,
    view_rotation,
)
from model.net.freecloth import BRANCH_NAMES, DEFORMED, GENERATED, UNCLOTHED, FreeCloth, SubjectConstants
from pipeline.engine.io import atomic_write_bytes, atomic_write_text, read_json, save_png, write_json
from pipeline.errors import FreeclothError
from pipeline.readers import gt_scan_mesh_loader

__all__ = [
    "BRANCH_COLORS",
    "METRICS_JSON",
    "METRICS_MD",
    "SPLITS",
    "RunInfo",
    "compare_markdown",
    "eval_dir",
    "evaluate_run",
    "fid_from_features",
    "load_run",
    "metrics_markdown",
    "ply_bytes",
    "summary",
    "up_axis_of",
    "write_ply",
]

SPLITS: tuple[str, ...] = ("train", "test")
METRICS_JSON = "metrics.json"
METRICS_MD = "metrics.md"
TIMINGS_JSON = "timings.json"
EVAL_FORMAT = 1
BRANCH_COLORS: dict[int, tuple[int, int, int]] = {
    UNCLOTHED: (240, 200, 40),  # yellow
    DEFORMED: (60, 110, 220),  # blue
    GENERATED: (70, 180, 80),  # green
}
SCAN_LABELS: dict[int, str] = {0: "skin", 1: "near-body garment", 2: "loose garment"}
UNKNOWN_LABEL = 255
BACKGROUND = (255, 255, 255)
Camera = PinholeCamera | OrthographicCamera


# ------------------------------------------------------------------------------------------------------------ runs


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


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise FreeclothError(f"--split: unknown split '{split}' (known: {', '.join(SPLITS)})")


def load_run(run_dir: Path | str, shards_dir: Path | str | None = None, cache: Any | None = None) -> RunInfo:
    """Locate a run: `run_dir` must hold ``last.pt``; the shards artifact is `shards_dir`, else the checkpoint's, else
    (when that path is gone) the cache's latest ``shards`` of the run's subject with the same cut map.
    Every problem raises a one-line `FreeclothError` naming the path."""
    from model.train.loop import CHECKPOINT, load_checkpoint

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


# ------------------------------------------------------------------------------------------------------------ PLY


def ply_bytes(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    scalars: Mapping[str, np.ndarray] | None = None,
    comment: str = "freecloth",
) -> bytes:
    """A binary little-endian PLY.

    points: (N, 3) → float x y z; normals: (N, 3) → float nx ny nz; colors: (N, 3) uint8 → uchar red green blue;
    scalars: name → (N,) per-vertex values, stored as uchar (uint8), int (int32) or float (anything else);
    faces: (F, 3) int → `list uchar int vertex_indices`. Deterministic bytes for the same inputs.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"ply: points must be (N, 3), got {p.shape}")
    n = len(p)
    cols: list[tuple[str, str, np.ndarray]] = [(c, "<f4", p[:, j]) for j, c in enumerate("xyz")]
    if normals is not None:
        nr = np.asarray(normals)
        if nr.shape != p.shape:
            raise ValueError(f"ply: normals {nr.shape} must match points {p.shape}")
        cols += [(c, "<f4", nr[:, j]) for j, c in enumerate(("nx", "ny", "nz"))]
    if colors is not None:
        cl = np.asarray(colors)
        if cl.shape != p.shape or cl.dtype != np.uint8:
            raise ValueError(f"ply: colors must be (N, 3) uint8, got {cl.dtype} {cl.shape}")
        cols += [(c, "u1", cl[:, j]) for j, c in enumerate(("red", "green", "blue"))]
    for name, values in (scalars or {}).items():
        a = np.asarray(values)
        if a.shape != (n,):
            raise ValueError(f"ply: scalar '{name}' must be ({n},), got {a.shape}")
        kind = "u1" if a.dtype == np.uint8 else "<i4" if np.issubdtype(a.dtype, np.integer) else "<f4"
        cols.append((name, kind, a))
    ply_type = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0", f"comment {comment}", f"element vertex {n}"]
    header += [f"property {ply_type[k]} {name}" for name, k, _ in cols]
    vert = np.empty(n, dtype=[(name, k) for name, k, _ in cols])
    for name, _, a in cols:
        vert[name] = a
    body = vert.tobytes()
    if faces is not None:
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"ply: faces must be (F, 3), got {f.shape}")
        if len(f) and (int(f.min()) < 0 or int(f.max()) >= n):
            raise ValueError(f"ply: face indices must be in [0, {n})")
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
        fa = np.empty(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        fa["n"] = 3
        fa["v"] = f
        body += fa.tobytes()
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + body


def write_ply(path: Path | str, points: np.ndarray, normals: np.ndarray | None = None, **kwargs: Any) -> Path:
    """Atomically write `ply_bytes(points, normals, **kwargs)` to `path` (see `ply_bytes` for the arrays)."""
    path = Path(path)
    atomic_write_bytes(path, ply_bytes(points, normals, **kwargs))
    return path


# ------------------------------------------------------------------------------------------------------------ FID


_INCEPTION: dict[tuple[str, str], InceptionFID] = {}
_FEATURES: dict[str, np.ndarray] = {}
_FEATURE_CACHE_MAX = 4096  # images (2048 float64 each: ~64 MB)


def _inception(path: Path, device: torch.device) -> InceptionFID:
    key = (str(path), str(device))
    if key not in _INCEPTION:
        _INCEPTION[key] = InceptionFID(path, device=device, batch_size=8)
    return _INCEPTION[key]


def _image_features(net: InceptionFID, images: np.ndarray) -> tuple[np.ndarray, int]:
    """Inception features of uint8 images (B, H, W, 3) → ((B, 2048) float64, number actually computed).

    Memoised per image content within the process (the GT renders of a subject are shared by the runs compared)."""
    keys = [hashlib.sha1(np.ascontiguousarray(im).tobytes()).hexdigest() + str(im.shape) for im in images]
    todo = [i for i, k in enumerate(keys) if k not in _FEATURES]
    if todo:
        feats = net.features(images[todo])
        for i, f in zip(todo, feats, strict=True):
            if len(_FEATURES) >= _FEATURE_CACHE_MAX:
                _FEATURES.pop(next(iter(_FEATURES)))
            _FEATURES[keys[i]] = f
    return np.stack([_FEATURES[k] for k in keys]), len(todo)


# ------------------------------------------------------------------------------------------------------- per frame


@dataclass
class _Prediction:
    """One frame's evaluated prediction: points, normals (n, 3) float32; branch, region (n,) int64; counts before
    FPS (M)."""

    points: np.ndarray
    normals: np.ndarray
    branch: np.ndarray
    region: np.ndarray
    n_output: int


def _predict_frame(
    model: FreeCloth, verts: torch.Tensor, transform: torch.Tensor, n_eval: int, region_full: torch.Tensor
) -> tuple[_Prediction, float, float]:
    """Predict one frame and FPS-reduce it to `n_eval` points → (prediction, predict seconds, FPS seconds).

    verts (V, 3), transform (V, 3, 4); region_full (M,) int64: cut-map region of every output point."""
    t0 = time.perf_counter()
    out = model.predict(verts[None], transform[None])
    t1 = time.perf_counter()
    pts = out.points[0].float()
    nrm = torch.nn.functional.normalize(out.normals[0].float(), dim=-1)
    m = pts.shape[0]
    p, nr, idx = fps_reduce(pts, nrm, n=min(n_eval, m), start=0)
    assert nr is not None
    t2 = time.perf_counter()
    idx_cpu = idx.cpu()
    pred = _Prediction(
        points=p.cpu().numpy().astype(np.float32),
        normals=nr.cpu().numpy().astype(np.float32),
        branch=out.branch.cpu()[idx_cpu].numpy().astype(np.int64),
        region=region_full.cpu()[idx_cpu].numpy().astype(np.int64),
        n_output=int(m),
    )
    return pred, t1 - t0, t2 - t1


def _cloud_scores(pp: np.ndarray, pn: np.ndarray, gp: np.ndarray, gn: np.ndarray) -> dict[str, float]:
    """CD terms (m²), CD, NML of one predicted cloud against one GT cloud (all (·, 3))."""
    a, b = chamfer_terms(pp, gp)
    return {
        "cd": a + b,
        "cd_pred_to_gt": a,
        "cd_gt_to_pred": b,
        "nml": normal_consistency(pp, pn, gp, gn),
        "n_pred": len(pp),
        "n_gt": len(gp),
    }


def _part_scores(
    pred: _Prediction, gt_xyz: np.ndarray, gt_nrm: np.ndarray, gt_label: np.ndarray, by: str
) -> dict[str, dict[str, float]]:
    """Per branch (`by` = "branch") or per cut-map region (`by` = "region") scores against the GT points of the
    matching scan label; parts with no predicted or no GT points are left out."""
    codes = pred.branch if by == "branch" else pred.region
    out: dict[str, dict[str, float]] = {}
    for code, name in BRANCH_NAMES.items():
        sel_p = codes == code
        sel_g = gt_label == code
        if sel_p.any() and sel_g.any():
            out[name] = _cloud_scores(pred.points[sel_p], pred.normals[sel_p], gt_xyz[sel_g], gt_nrm[sel_g])
    return out


def _frame_camera(kind: str, up_axis: Literal["y", "z"], resolution: int, centre: np.ndarray, extent: float) -> Camera:
    if kind == "pinhole":
        return PinholeCamera.resynth(resolution, up_axis=up_axis)
    return OrthographicCamera.create(
        center=tuple(float(c) for c in centre), extent=extent, resolution=resolution, up_axis=up_axis
    )


def _shade_branches(res: RenderResult) -> np.ndarray:
    """(H, W, 3) uint8: branch colours (res.colors = per-pixel branch, -1 empty) shaded by the view-facing normal."""
    assert res.colors is not None
    lab = res.colors.cpu().numpy().astype(np.int64)
    nz = np.clip(res.normal[..., 2].cpu().numpy(), 0.0, 1.0)
    shade = 0.45 + 0.55 * nz
    img = np.full((*lab.shape, 3), BACKGROUND, np.float64)
    for code, rgb in BRANCH_COLORS.items():
        sel = lab == code
        img[sel] = np.asarray(rgb, np.float64) * shade[sel, None]
    return np.clip(np.floor(img + 0.5), 0, 255).astype(np.uint8)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(img.copy())
    scale = max(0.4, img.shape[0] / 1024)
    cv2.putText(out, text, (8, int(24 * scale + 8)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def _pick_frames(n: int, k: int) -> list[int]:
    """Up to k dataset indices spread evenly over n frames (first and last included)."""
    if n == 0 or k <= 0:
        return []
    return sorted({round(float(x)) for x in np.linspace(0, n - 1, min(k, n))})


def _mean(xs: Iterable[float | None]) -> float | None:
    vals = [float(x) for x in xs if x is not None]
    return float(np.mean(vals)) if vals else None


# ------------------------------------------------------------------------------------------------------------ main


def evaluate_run(
    run_dir: Path | str,
    split: str = "test",
    frames: int | Sequence[int] | None = None,
    views: Sequence[str] = VIEWS,
    resolution: int = 512,
    out_dir: Path | str | None = None,
    mesh: bool = False,
    *,
    shards_dir: Path | str | None = None,
    cache: Any | None = None,
    device: str = "auto",
    fid: bool = True,
    fid_weights: Path | str | None = None,
    gt_mesh: bool = True,
    pictures: int = 3,
    poisson_depth: int = 8,
    threads: int | None = 1,
    console: Any | None = None,
) -> dict[str, Any]:
    """Evaluate a training run on a split and write ``metrics.json`` / ``metrics.md`` (+ pictures, PLYs) into
    ``<run_dir>/eval-<split>/`` (or `out_dir`). See the module docstring for every metric.

    frames: None (all), an int (the first N frames) or dataset indices; views: render views (`model.eval.render.VIEWS`);
    resolution: render size in pixels (square); mesh: also screened-Poisson meshes (depth `poisson_depth`) of the
    pictured frames' predictions; shards_dir / cache: where to find the shards when the checkpoint's path is gone;
    device: "auto" (CUDA when available) | "cpu" | "cuda" for the model, renders and Inception; fid: compute FID
    (skipped with a note in the results when the weights are missing); fid_weights: the ``default_1.pt`` path
    (default `metrics.locate_fid_weights()`); gt_mesh: also score against the ray-cast GT scan mesh when available;
    pictures: how many frames (spread over the split) get a side-by-side PNG and a PLY; threads: torch intra-op
    threads during the evaluation (restored afterwards; default 1 — on a busy 2-core machine the splatting scatter,
    the model and Inception run several times faster single-threaded than with 2 threads; None keeps torch's
    setting); console: rich Console for progress.

    Returns the metrics dict (what ``metrics.json`` holds) plus "timings" and "files".
    """
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(max(1, int(threads)))
    try:
        return _evaluate(
            run_dir=run_dir,
            split=split,
            frames=frames,
            views=views,
            resolution=resolution,
            out_dir=out_dir,
            mesh=mesh,
            shards_dir=shards_dir,
            cache=cache,
            device=device,
            fid=fid,
            fid_weights=fid_weights,
            gt_mesh=gt_mesh,
            pictures=pictures,
            poisson_depth=poisson_depth,
            console=console,
        )
    finally:
        torch.set_num_threads(previous)


def _evaluate(
    run_dir: Path | str,
    split: str,
    frames: int | Sequence[int] | None,
    views: Sequence[str],
    resolution: int,
    out_dir: Path | str | None,
    mesh: bool,
    shards_dir: Path | str | None,
    cache: Any | None,
    device: str,
    fid: bool,
    fid_weights: Path | str | None,
    gt_mesh: bool,
    pictures: int,
    poisson_depth: int,
    console: Any | None,
) -> dict[str, Any]:
    """`evaluate_run` with the thread setting already applied (same arguments)."""
    from model.train.data import FrameDataset
    from model.train.loop import load_model, resolve_device

    t_start = time.perf_counter()
    _check_split(split)
    info = load_run(run_dir, shards_dir, cache)
    if not (info.shards / split / "frames.parquet").is_file():
        raise FreeclothError(f"{info.shards}: the shards have no '{split}' split")
    views = list(views)
    if not views:
        raise FreeclothError("--views: no views given")
    for v in views:
        try:
            view_rotation(v)
        except ValueError as e:
            raise FreeclothError(f"--views: {e}") from None
    if resolution < 16:
        raise FreeclothError(f"--resolution: {resolution} is too small (>= 16)")
    dev = resolve_device(device)
    model = load_model(info.run_dir, info.shards, device=str(dev))
    consts = SubjectConstants.load(info.shards)
    n_eval = consts.n_points
    cut = consts.cutmap.to(dev)
    region_full = torch.cat(
        [cut[model.idx_unclothed], cut[model.idx_deformed], torch.full((model.n_generated,), GENERATED, device=dev)]
    ).long()
    up_axis = up_axis_of(consts.canonical_vertices)
    cam_kind = "orthographic" if up_axis == "z" else "pinhole"

    ds = FrameDataset(info.shards, split, {"verts": ("xyz", "transform"), "scan": ("xyz", "normal", "label")})
    n_all = len(ds)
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
        raise FreeclothError(f"{info.shards}: the '{split}' split has no frames")
    frame_ids = [int(ds.reader.frame_ids[i]) for i in indices]
    out = Path(out_dir) if out_dir is not None else eval_dir(info.run_dir, split)
    out.mkdir(parents=True, exist_ok=True)

    # framing: one extent for all frames (from the GT scans), each frame centred on its GT bounding box
    lo = np.stack([ds.reader.read(i)["scan_xyz"].min(0) for i in indices])
    hi = np.stack([ds.reader.read(i)["scan_xyz"].max(0) for i in indices])
    extent = float(1.1 * np.max(hi - lo))
    centres = (lo + hi) / 2.0
    cam0 = _frame_camera(cam_kind, up_axis, resolution, centres[0], extent)
    radius = auto_point_radius(np.array(ds[indices[0]]["scan_xyz"], np.float32), cam0, "front")

    # FID set-up
    fid_note: str | None = None
    net: InceptionFID | None = None
    if fid:
        try:
            net = _inception(Path(fid_weights) if fid_weights else locate_fid_weights(), dev)
        except FreeclothError as e:
            fid_note = f"FID skipped: {e}"
    else:
        fid_note = "FID skipped: disabled"

    mesh_loader = gt_scan_mesh_loader(info.shards) if gt_mesh else None
    picture_set = set(_pick_frames(len(indices), pictures))
    labels_known = True
    per_frame: list[dict[str, Any]] = []
    feats_pred: dict[str, list[np.ndarray]] = {v: [] for v in views}
    feats_gt: dict[str, list[np.ndarray]] = {v: [] for v in views}
    files: dict[str, list[str]] = {"pictures": [], "ply": [], "meshes": []}
    tm = dict.fromkeys(("predict", "fps", "metrics", "render", "mesh_render", "fid", "pictures", "poisson"), 0.0)
    fid_computed = 0
    t_setup = time.perf_counter() - t_start

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn(f"[bold]eval[/bold] {info.subject} {info.variant} {split}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=console is None,
        transient=True,
    )
    with progress:
        task = progress.add_task("eval", total=len(indices))
        for k, (i, frame_id) in enumerate(zip(indices, frame_ids, strict=True)):
            item = ds[i]
            verts = torch.from_numpy(np.array(item["verts_xyz"], np.float32)).to(dev)
            transf = torch.from_numpy(np.array(item["verts_transform"], np.float32)).to(dev)
            gt_xyz = np.array(item["scan_xyz"], np.float32)  # a writable copy (Arrow buffers are read-only)
            gt_nrm = np.array(item["scan_normal"], np.float32)
            gt_lab = np.asarray(item["scan_label"]).astype(np.int64)
            pred, t_pred, t_fps = _predict_frame(model, verts, transf, n_eval, region_full)
            tm["predict"] += t_pred
            tm["fps"] += t_fps

            t0 = time.perf_counter()
            row: dict[str, Any] = {"index": i, "frame": frame_id, "n_output": pred.n_output, "n_eval": len(pred.points)}
            row.update(_cloud_scores(pred.points, pred.normals, gt_xyz, gt_nrm))
            if np.all(gt_lab == UNKNOWN_LABEL):
                labels_known = False
            else:
                row["branches"] = _part_scores(pred, gt_xyz, gt_nrm, gt_lab, "branch")
                row["regions"] = _part_scores(pred, gt_xyz, gt_nrm, gt_lab, "region")
            row["branch_counts"] = {BRANCH_NAMES[c]: int((pred.branch == c).sum()) for c in BRANCH_NAMES}
            tm["metrics"] += time.perf_counter() - t0

            t0 = time.perf_counter()
            cam = _frame_camera(cam_kind, up_axis, resolution, centres[k], extent)
            pr = render_points(
                torch.from_numpy(pred.points).to(dev),
                torch.from_numpy(pred.normals).to(dev),
                cam,
                views,
                radius=radius,
                colors=torch.from_numpy(pred.branch).to(dev),
            )
            gr = render_points(
                torch.from_numpy(gt_xyz).to(dev), torch.from_numpy(gt_nrm).to(dev), cam, views, radius=radius
            )
            pred_rgb = pr.rgb(BACKGROUND).cpu().numpy()  # (V, H, W, 3)
            gt_rgb = gr.rgb(BACKGROUND).cpu().numpy()
            row["views"] = {}
            for j, v in enumerate(views):
                union = pr.mask[j] | gr.mask[j]
                row["views"][v] = {
                    "mse": normal_map_mse(pr.normal[j], gr.normal[j], pred_fg=pr.mask[j], gt_fg=gr.mask[j]),
                    "mse_fg": normal_map_mse(pr.normal[j], gr.normal[j], union, pred_fg=pr.mask[j], gt_fg=gr.mask[j])
                    if bool(union.any())
                    else None,
                    "coverage_pred": float(pr.mask[j].float().mean()),
                    "coverage_gt": float(gr.mask[j].float().mean()),
                }
            tm["render"] += time.perf_counter() - t0

            if mesh_loader is not None:
                t0 = time.perf_counter()
                gm = mesh_loader(frame_id, gt_xyz)
                if gm is not None:
                    from model.eval.render import render_mesh_normals

                    mr = render_mesh_normals(gm[0], gm[1], cam, views)
                    for j, v in enumerate(views):
                        m_fg = mr.mask[j].to(pr.mask.device)
                        m_nrm = mr.normal[j].to(pr.normal.device)
                        row["views"][v]["mse_mesh"] = normal_map_mse(
                            pr.normal[j], m_nrm, pred_fg=pr.mask[j], gt_fg=m_fg
                        )
                        row["views"][v]["mse_gt_points_vs_mesh"] = normal_map_mse(
                            gr.normal[j], m_nrm, pred_fg=gr.mask[j], gt_fg=m_fg
                        )
                tm["mesh_render"] += time.perf_counter() - t0

            if net is not None:
                t0 = time.perf_counter()
                f_p, c_p = _image_features(net, pred_rgb)
                f_g, c_g = _image_features(net, gt_rgb)
                fid_computed += c_p + c_g
                for j, v in enumerate(views):
                    feats_pred[v].append(f_p[j])
                    feats_gt[v].append(f_g[j])
                tm["fid"] += time.perf_counter() - t0

            if k in picture_set:
                t0 = time.perf_counter()
                j = views.index("front") if "front" in views else 0
                panels = [
                    _label(gt_rgb[j], f"GT scan points ({views[j]})"),
                    _label(_shade_branches(_index_view(pr, j)), f"{info.variant}: branches"),
                    _label(pred_rgb[j], f"{info.variant}: normals"),
                ]
                png = out / f"frame-{frame_id:04d}.png"
                save_png(png, np.concatenate(panels, axis=1))
                files["pictures"].append(png.name)
                colors = np.asarray([BRANCH_COLORS[int(b)] for b in range(3)], np.uint8)[pred.branch]
                ply = write_ply(
                    out / f"pred-{frame_id:04d}.ply",
                    pred.points,
                    pred.normals,
                    colors=colors,
                    scalars={"branch": pred.branch.astype(np.uint8)},
                    comment=f"freecloth {info.subject} {info.variant} frame {frame_id} (FPS to {len(pred.points)})",
                )
                files["ply"].append(ply.name)
                tm["pictures"] += time.perf_counter() - t0
                if mesh:
                    from pipeline.body.reconstruct import scan_mesh_from_points

                    t0 = time.perf_counter()
                    mv, mf = scan_mesh_from_points(pred.points, pred.normals, depth=poisson_depth)
                    mp = write_ply(out / f"pred-{frame_id:04d}-poisson.ply", mv, faces=mf)
                    files["meshes"].append(mp.name)
                    tm["poisson"] += time.perf_counter() - t0
            per_frame.append(row)
            progress.advance(task)

    # ---------------------------------------------------------------------------------------- aggregate
    def agg(rows: list[dict[str, Any]]) -> dict[str, Any]:
        keys = ("cd", "cd_pred_to_gt", "cd_gt_to_pred", "nml")
        out_: dict[str, Any] = {k: _mean(r[k] for r in rows) for k in keys}
        out_["n_pred"] = _mean(r["n_pred"] for r in rows)
        out_["n_gt"] = _mean(r["n_gt"] for r in rows)
        out_["frames"] = len(rows)
        return _with_units(out_)

    overall = agg(per_frame)
    view_stats: dict[str, Any] = {}
    for v in views:
        s: dict[str, Any] = {}
        for key in ("mse", "mse_fg", "mse_mesh", "mse_gt_points_vs_mesh", "coverage_pred", "coverage_gt"):
            s[key] = _mean(r["views"][v].get(key) for r in per_frame)
        s["fid"], s["fid_images"] = None, len(feats_pred[v])
        if net is not None and len(feats_pred[v]) >= 2:
            s["fid"] = fid_from_features(np.stack(feats_pred[v]), np.stack(feats_gt[v]))
        view_stats[v] = _with_units(s)
    for key in ("mse", "mse_fg", "mse_mesh", "mse_gt_points_vs_mesh"):
        overall[key] = _mean(view_stats[v][key] for v in views)
    n_img = sum(len(feats_pred[v]) for v in views)
    overall["fid"] = None
    overall["fid_images"] = n_img
    if net is not None and n_img >= 2:
        overall["fid"] = fid_from_features(
            np.concatenate([np.stack(feats_pred[v]) for v in views]),
            np.concatenate([np.stack(feats_gt[v]) for v in views]),
        )
    overall = _with_units(overall)

    parts: dict[str, dict[str, Any]] = {"branches": {}, "regions": {}}
    if labels_known:
        for by in parts:
            for code, name in BRANCH_NAMES.items():
                rows = [r[by][name] for r in per_frame if name in r[by]]
                if rows:
                    parts[by][name] = {"scan_label": code, "gt": SCAN_LABELS[code], **agg(rows)}
    branch_counts = {n: _mean(r["branch_counts"][n] for r in per_frame) for n in BRANCH_NAMES.values()}

    results: dict[str, Any] = {
        "format": EVAL_FORMAT,
        "run": str(info.run_dir),
        "run_name": info.run_dir.name,
        "subject": info.subject,
        "variant": info.variant,
        "preset": info.preset,
        "step": info.step,
        "epoch": info.epoch,
        "split": split,
        "frames": frame_ids,
        "n_frames": len(frame_ids),
        "n_eval_points": n_eval,
        "n_output_points": model.n_output_points,
        "output_branches": model.branch_counts(),
        "eval_branch_counts": branch_counts,
        "overall": overall,
        "views": view_stats,
        "branches": parts["branches"],
        "regions": parts["regions"],
        "labels": "scan_label" if labels_known else "none (scan labels unknown: per-branch scores skipped)",
        "render": {
            "renderer": "model.eval.render.render_points (z-buffered disk splatting) for prediction and GT scan points",
            "gt": "GT scan points splatted with the same camera and radius"
            + ("; GT scan mesh ray-cast (mse_mesh)" if overall.get("mse_mesh") is not None else ""),
            "camera": cam_kind,
            "up_axis": up_axis,
            "resolution": resolution,
            "extent_m": extent if cam_kind == "orthographic" else None,
            "radius_px": radius,
            "normal_frame": "view",
            "background": list(BACKGROUND),
            "views": views,
        },
        "fid": {
            "weights": str(net.path) if net is not None else None,
            "images_per_set": n_img,
            "images_per_view": len(frame_ids),
            "note": fid_note
            or f"FID of {n_img} prediction vs {n_img} GT renders ({len(frame_ids)} per view): small sets are "
            "biased and noisy; compare runs only on the same frames and views",
        },
        "per_frame": per_frame,
        "units": {
            "cd": "m² (paper's L_cd: pred→GT + GT→pred mean squared nearest distance)",
            "cd_1e-4": "1e-4 m² (cd × 1e4, the paper's unit)",
            "nml": "mean L1 / 3 to the nearest GT normal",
            "nml_1e-1": "nml × 10 (the paper's unit)",
            "mse": "normal-map MSE over all pixels (ICON/ECON), in [0, 4]",
            "mse_1e-2": "mse × 100 (the paper's unit)",
        },
        "files": files,
    }
    write_json(out / METRICS_JSON, _jsonable({k: v for k, v in results.items() if k != "files"} | {"files": files}))
    atomic_write_text(out / METRICS_MD, metrics_markdown(results))
    n = len(indices)
    total = time.perf_counter() - t_start
    timings: dict[str, Any] = {
        "total_s": total,
        "setup_s": t_setup,
        "per_frame_s": (total - t_setup) / n,
        **{f"{k}_s_per_frame": v / n for k, v in tm.items()},
        "fid_images_computed": fid_computed,
        "fid_images_per_s": fid_computed / tm["fid"] if tm["fid"] > 0 and fid_computed else None,
        "pictured_frames": len(picture_set),
        "device": str(dev),
        "torch_threads": torch.get_num_threads(),
    }
    write_json(out / TIMINGS_JSON, timings)
    results["timings"] = timings
    results["out_dir"] = str(out)
    return results


def _index_view(res: RenderResult, j: int) -> RenderResult:
    """View j of a stacked (V, ...) render."""
    return RenderResult(
        normal=res.normal[j],
        depth=res.depth[j],
        index=res.index[j],
        mask=res.mask[j],
        colors=None if res.colors is None else res.colors[j],
    )


def _with_units(d: dict[str, Any]) -> dict[str, Any]:
    """Add the paper-unit copies: cd_1e-4 (× 1e4), nml_1e-1 (× 10), mse*_1e-2 (× 100) of the keys present."""
    out = dict(d)
    scale = {"cd": 1e4, "cd_pred_to_gt": 1e4, "cd_gt_to_pred": 1e4, "nml": 10.0}
    scale |= {k: 100.0 for k in ("mse", "mse_fg", "mse_mesh", "mse_gt_points_vs_mesh")}
    unit = {1e4: "1e-4", 10.0: "1e-1", 100.0: "1e-2"}
    for k, s in scale.items():
        if k in d:
            out[f"{k}_{unit[s]}"] = None if d[k] is None else d[k] * s
    return out


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        f = float(x)
        return f if math.isfinite(f) else None
    return x


# ------------------------------------------------------------------------------------------------------- reporting


def _fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def summary(results: Mapping[str, Any]) -> dict[str, float | None]:
    """The headline numbers of one evaluation, in the paper's units: MSE (1e-2), MSE over the foreground (1e-2),
    CD (1e-4 m²), NML (1e-1), FID, and CD / NML of the loose region (cut-map region 2 vs scan label 2)."""
    o = results["overall"]
    loose = results.get("regions", {}).get("generated", {})
    return {
        "MSE (1e-2)": o.get("mse_1e-2"),
        "MSE fg (1e-2)": o.get("mse_fg_1e-2"),
        "MSE vs GT mesh (1e-2)": o.get("mse_mesh_1e-2"),
        "CD (1e-4 m²)": o.get("cd_1e-4"),
        "NML (1e-1)": o.get("nml_1e-1"),
        "FID": o.get("fid"),
        "CD loose (1e-4 m²)": loose.get("cd_1e-4"),
        "NML loose (1e-1)": loose.get("nml_1e-1"),
    }


def _reduction(results: Mapping[str, Any]) -> str:
    n, m = results["n_eval_points"], results["n_output_points"]
    if m > n:
        return f"predictions FPS-reduced from {m:,} to N = {n:,} points"
    return f"predictions kept whole ({m:,} points ≤ N = {n:,}: no FPS)"


def metrics_markdown(results: Mapping[str, Any]) -> str:
    """Markdown report of one evaluation: headline table, per view, per branch and per region."""
    o = results["overall"]
    r = results["render"]
    lines = [
        f"## {results['subject']} — {results['variant']} ({results['run_name']}, preset {results['preset']}, "
        f"step {results['step']})",
        "",
        f"split `{results['split']}`, {results['n_frames']} frames; {_reduction(results)}; renders {r['resolution']}² "
        f"{r['camera']} (radius {r['radius_px']:.2f} px), views {', '.join(r['views'])}; GT = {r['gt']}.",
        "",
        "| metric | value |",
        "|---|---:|",
    ]
    fid_label = "FID" if o.get("fid") is None else f"FID ({o['fid_images']} vs {o['fid_images']} images)"
    for name, val in summary(results).items():
        lines.append(f"| {fid_label if name == 'FID' else name} | {_fmt(val)} |")
    cd_terms = f"{_fmt(o.get('cd_pred_to_gt_1e-4'))} / {_fmt(o.get('cd_gt_to_pred_1e-4'))}"
    lines.append(f"| CD pred→GT / GT→pred (1e-4 m²) | {cd_terms} |")
    if o.get("mse_gt_points_vs_mesh") is not None:
        lines.append(f"| MSE GT points vs GT mesh (1e-2, splatting floor) | {_fmt(o['mse_gt_points_vs_mesh_1e-2'])} |")
    if results["fid"].get("note") and o.get("fid") is None:
        lines += ["", str(results["fid"]["note"])]
    lines += [
        "",
        "| view | MSE (1e-2) | MSE fg (1e-2) | MSE vs GT mesh (1e-2) | FID | FID images |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for v, s in results["views"].items():
        lines.append(
            f"| {v} | {_fmt(s.get('mse_1e-2'))} | {_fmt(s.get('mse_fg_1e-2'))} | {_fmt(s.get('mse_mesh_1e-2'))} | "
            f"{_fmt(s.get('fid'), 2)} | {s.get('fid_images', 0)} vs {s.get('fid_images', 0)} |"
        )
    if results.get("branches") == results.get("regions"):  # hybrid: every point's branch is its region
        tables = [("branches", "output branch = cut-map region")]
    else:
        tables = [("branches", "output branch"), ("regions", "cut-map region")]
    for by, title in tables:
        if not results.get(by):
            continue
        lines += [
            "",
            f"| {title} | vs GT scan label | pred points | GT points | CD (1e-4 m²) | pred→GT | GT→pred | NML (1e-1) |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for name, s in results[by].items():
            lines.append(
                f"| {name} | {s['scan_label']} ({s['gt']}) | {s['n_pred']:.0f} | {s['n_gt']:.0f} | "
                f"{_fmt(s['cd_1e-4'])} | {_fmt(s['cd_pred_to_gt_1e-4'])} | {_fmt(s['cd_gt_to_pred_1e-4'])} | "
                f"{_fmt(s['nml_1e-1'])} |"
            )
    if not results.get("branches"):
        lines += ["", f"per-branch scores: {results['labels']}"]
    return "\n".join(lines) + "\n"


def compare_markdown(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    """Side-by-side Markdown table of two evaluations (e.g. hybrid vs deform-only): the headline metrics of each,
    b − a, and which is better (all metrics: lower is better)."""
    sa, sb = summary(a), summary(b)
    name_a = f"{a['variant']} ({a['run_name']})"
    name_b = f"{b['variant']} ({b['run_name']})"
    who = a["subject"] if a["subject"] == b["subject"] else f"{a['subject']} vs {b['subject']}"
    lines = [f"## {who}: {name_a} vs {name_b}, split `{a['split']}`", ""]
    if a["frames"] != b["frames"] or a["render"]["views"] != b["render"]["views"]:
        lines += ["note: the two evaluations cover different frames or views; the numbers are not comparable.", ""]
    lines += [f"| metric (lower is better) | {name_a} | {name_b} | B − A | better |", "|---|---:|---:|---:|---|"]
    for key in sa:
        va, vb = sa[key], sb[key]
        label = key
        if key == "FID":
            label = f"FID ({a['overall']['fid_images']} / {b['overall']['fid_images']} images)"
        if va is None or vb is None:
            lines.append(f"| {label} | {_fmt(va)} | {_fmt(vb)} | – | – |")
            continue
        better = (
            "=" if math.isclose(va, vb, rel_tol=1e-9, abs_tol=1e-12) else (a["variant"] if va < vb else b["variant"])
        )
        lines.append(f"| {label} | {_fmt(va)} | {_fmt(vb)} | {vb - va:+.3f} | {better} |")
    views = [v for v in a["views"] if v in b["views"]]
    if views:
        lines += ["", f"| view: MSE (1e-2) | {name_a} | {name_b} | B − A |", "|---|---:|---:|---:|"]
        for v in views:
            va, vb = a["views"][v].get("mse_1e-2"), b["views"][v].get("mse_1e-2")
            d = "–" if va is None or vb is None else f"{vb - va:+.3f}"
            lines.append(f"| {v} | {_fmt(va)} | {_fmt(vb)} | {d} |")
    return "\n".join(lines) + "\n"
