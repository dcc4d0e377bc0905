"""Evaluation of a trained run on a split: CD / NML on FPS-reduced predictions, normal-map MSE and FID on point renders,
per view and per branch; side-by-side pictures, PLY point clouds and (optionally) screened-Poisson meshes.

This module runs the loop (`evaluate_run`) and assembles ``metrics.json``; what it is fixed to before the first frame
(run, frames, cameras, FID network) is `model.eval.plan`, the per-frame prediction and scores `model.eval.scores`
(metrics in `model.eval.metrics`, renderers in `model.eval.render` / `model.eval.cameras`), the PLY / Poisson / PNG
files `model.eval.exports` and the Markdown reports `model.eval.report`.

Protocols (`model.eval.protocols`): every evaluation scores under one or more protocols — `official` (the released
test code: point-to-plane CD, NML / 3, 1024² renders with its camera, world-frame normals, 5 px squares) and `paper`
(the equations as written: squared CD both ways, NML ‖·‖₁, our framing and view-frame normals). The point-cloud
terms come from one nearest-neighbour query per direction; each protocol renders, scores MSE and FID on its own
renders. ``metrics.json`` holds every protocol under "protocols"; its top-level "overall", "views", "branches",
"regions", "render" and "fid" are the first (primary) protocol's, and the Markdown prints all side by side.
What each quantity is (the description below is the paper protocol's; the official one differs as just said):

What is measured, and how (REFERENCE §1/§3, the paper's evaluation section and its supplementary metric discussion):

* **Prediction.** `model.train.checkpoints.load_model(run_dir)` → `FreeCloth.predict` on every frame of the split
  (posed body only, batch 1, eval mode, no flip). The merged cloud (N_u + N_d + N_g points) is farthest-point sampled
  to N = the subject's number of body points (the paper's 47,911 for SMPL-X; 40,898 for anny's 256² UV raster) with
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
  one extent for all frames (1.1 × the largest GT bounding-box side); ReSynth subjects (`plan.camera_kind`) → the
  official pinhole camera `PinholeCamera.resynth(resolution)`. `mse` is the ICON/ECON normal-map MSE over *all* pixels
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

import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.eval.cameras import VIEWS
from model.eval.exports import save_frame_picture, save_poisson_mesh, save_prediction_ply
from model.eval.metrics import fid_from_features
from model.eval.plan import EvalPlan, make_plan, pick_frames
from model.eval.protocols import Protocol, parse_protocols
from model.eval.render import RenderResult
from model.eval.report import metrics_markdown
from model.eval.scores import (
    BACKGROUND,
    SCAN_LABELS,
    Prediction,
    aggregate_rows,
    image_features,
    mean,
    mesh_view_scores,
    point_scores,
    predict_frame,
    render_pair,
    view_scores,
    view_stats,
    with_units,
)
from model.net.freecloth import BRANCH_NAMES
from pipeline.io import atomic_write_text, write_json
from pipeline.progress import counted_progress
from pipeline.readers import gt_scan_mesh_loader

__all__ = ["METRICS_JSON", "METRICS_MD", "TIMINGS_JSON", "evaluate_run"]

METRICS_JSON = "metrics.json"
METRICS_MD = "metrics.md"
TIMINGS_JSON = "timings.json"
EVAL_FORMAT = 2  # 2: per-protocol results
TIMED = ("predict", "fps", "metrics", "render", "mesh_render", "fid", "pictures", "poisson")
UNITS = {
    "cd": "m²: pred→GT + GT→pred (official: point-to-plane pred→GT; paper: squared nearest distance both ways)",
    "cd_1e-4": "1e-4 m² (cd × 1e4, the paper's unit)",
    "nml": "L1 to the nearest GT normal (official: / 3, paper: ‖·‖₁)",
    "nml_1e-1": "nml × 10 (the paper's unit)",
    "mse": "normal-map MSE over all pixels (ICON/ECON), in [0, 4]",
    "mse_1e-2": "mse × 100 (the paper's unit)",
}


def evaluate_run(
    run_dir: Path | str,
    split: str = "test",
    frames: int | Sequence[int] | None = None,
    views: Sequence[str] = VIEWS,
    resolution: int | None = None,
    out_dir: Path | str | None = None,
    mesh: bool = False,
    *,
    protocols: str | Sequence[str] = ("official", "paper"),
    splat: float | str | None = None,
    splat_shape: str | None = None,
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

    frames: None (all), an int (the first N frames) or dataset indices; views: render views
    (`model.eval.cameras.VIEWS`); protocols: "official", "paper" or both (a list or "official,paper"; the first is
    the primary); resolution / splat (radius in px or "auto") / splat_shape ("disk" | "square"): render settings
    applied to every protocol (None: each protocol's own, `model.eval.protocols`); mesh: also screened-Poisson meshes
    (depth `poisson_depth`) of the pictured frames' predictions; shards_dir / cache: where to find the shards when the
    checkpoint's path is gone; device: "auto" (CUDA when available) | "cpu" | "cuda" for the model, renders and
    Inception; fid: compute FID (skipped with a note in the results when the weights are missing); fid_weights: the
    ``default_1.pt`` path (default `metrics.locate_fid_weights()`); gt_mesh: also score against the ray-cast GT scan
    mesh when available; pictures: how many frames (spread over the split) get a side-by-side PNG and a PLY; threads:
    torch intra-op threads during the evaluation (restored afterwards; default 1 — on a busy 2-core machine the
    splatting scatter, the model and Inception run several times faster single-threaded than with 2 threads; None
    keeps torch's setting); console: rich Console for progress.

    Returns the metrics dict (what ``metrics.json`` holds) plus "timings" and "files".
    """
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(max(1, int(threads)))
    try:
        t_start = time.perf_counter()
        protos = [p.with_render(resolution, splat, splat_shape) for p in parse_protocols(protocols)]
        plan = make_plan(run_dir, split, frames, views, protos, out_dir, shards_dir, cache, device, fid, fid_weights)
        plan.mesh_loader = gt_scan_mesh_loader(plan.info.shards) if gt_mesh else None
        plan.picture_set = set(pick_frames(len(plan.indices), pictures))
        plan.mesh, plan.poisson_depth = mesh, poisson_depth
        return _evaluate(plan, t_start, console)
    finally:
        torch.set_num_threads(previous)


# -------------------------------------------------------------------------------------------------------- per frame


@dataclass
class _Tally:
    """What the frames accumulate: their rows, Inception features per protocol and view, files written, seconds per
    part."""

    views: list[str]
    protocols: list[str]
    per_frame: list[dict[str, Any]] = field(default_factory=list)
    feats_pred: dict[str, dict[str, list[np.ndarray]]] = field(default_factory=dict)
    feats_gt: dict[str, dict[str, list[np.ndarray]]] = field(default_factory=dict)
    files: dict[str, list[str]] = field(default_factory=lambda: {"pictures": [], "ply": [], "meshes": []})
    tm: dict[str, float] = field(default_factory=lambda: dict.fromkeys(TIMED, 0.0))
    fid_computed: int = 0
    labels_known: bool = True

    def __post_init__(self) -> None:
        self.feats_pred = {p: {v: [] for v in self.views} for p in self.protocols}
        self.feats_gt = {p: {v: [] for v in self.views} for p in self.protocols}

    @contextmanager
    def timed(self, key: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.tm[key] += time.perf_counter() - t0


def _evaluate_frame(plan: EvalPlan, tally: _Tally, k: int, i: int, frame_id: int) -> None:
    """Predict, score, render, (mesh-)compare, featurise and (when pictured) export the k-th frame (dataset index i)."""
    dev, views = plan.dev, plan.views
    item = plan.ds[i]
    verts = torch.from_numpy(np.array(item["verts_xyz"], np.float32)).to(dev)
    transf = torch.from_numpy(np.array(item["verts_transform"], np.float32)).to(dev)
    gt_xyz = np.array(item["scan_xyz"], np.float32)  # a writable copy (Arrow buffers are read-only)
    gt_nrm = np.array(item["scan_normal"], np.float32)
    gt_lab = np.asarray(item["scan_label"]).astype(np.int64)
    pred, t_pred, t_fps = predict_frame(plan.model, verts, transf, plan.n_eval, plan.region_full)
    tally.tm["predict"] += t_pred
    tally.tm["fps"] += t_fps

    with tally.timed("metrics"):
        row, labelled = point_scores(i, frame_id, pred, gt_xyz, gt_nrm, gt_lab, plan.protocols)
        tally.labels_known &= labelled

    row["protocol_views"] = {}
    gm = None
    primary: tuple[RenderResult, np.ndarray, np.ndarray] | None = None
    for proto in plan.protocols:
        with tally.timed("render"):
            cam = plan.camera(k, proto)
            pr, gr = render_pair(pred, gt_xyz, gt_nrm, cam, views, plan.radii[proto.name], dev, proto)
            pred_rgb = pr.rgb(BACKGROUND).cpu().numpy()  # (V, H, W, 3)
            gt_rgb = gr.rgb(BACKGROUND).cpu().numpy()
            row["protocol_views"][proto.name] = view_scores(pr, gr, views)
        if plan.mesh_loader is not None:
            with tally.timed("mesh_render"):
                gm = plan.mesh_loader(frame_id, gt_xyz) if gm is None else gm
                if gm is not None:
                    mesh_view_scores(gm, cam, views, pr, gr, row["protocol_views"][proto.name], proto.normal_frame)
        if plan.net is not None:
            with tally.timed("fid"):
                f_p, c_p = image_features(plan.net, pred_rgb)
                f_g, c_g = image_features(plan.net, gt_rgb)
                tally.fid_computed += c_p + c_g
                for j, v in enumerate(views):
                    tally.feats_pred[proto.name][v].append(f_p[j])
                    tally.feats_gt[proto.name][v].append(f_g[j])
        if primary is None:
            primary = (pr, pred_rgb, gt_rgb)
    assert primary is not None
    row["views"] = row["protocol_views"][plan.primary.name]
    pr, pred_rgb, gt_rgb = primary

    if k in plan.picture_set:
        _export_frame(plan, tally, frame_id, pred, pr, pred_rgb, gt_rgb)
    tally.per_frame.append(row)


def _export_frame(
    plan: EvalPlan,
    tally: _Tally,
    frame_id: int,
    pred: Prediction,
    pr: RenderResult,
    pred_rgb: np.ndarray,
    gt_rgb: np.ndarray,
) -> None:
    """The side-by-side PNG (front view when rendered), the PLY and, with `mesh`, the Poisson mesh of one frame."""
    info, out = plan.info, plan.out
    with tally.timed("pictures"):
        j = plan.views.index("front") if "front" in plan.views else 0
        png = out / f"frame-{frame_id:04d}.png"
        save_frame_picture(png, gt_rgb[j], _index_view(pr, j), pred_rgb[j], plan.views[j], info.variant)
        tally.files["pictures"].append(png.name)
        comment = f"freecloth {info.subject} {info.variant} frame {frame_id} (FPS to {len(pred.points)})"
        ply = save_prediction_ply(out / f"pred-{frame_id:04d}.ply", pred, comment)
        tally.files["ply"].append(ply.name)
    if plan.mesh:
        with tally.timed("poisson"):
            mp = save_poisson_mesh(out / f"pred-{frame_id:04d}-poisson.ply", pred, plan.poisson_depth)
            tally.files["meshes"].append(mp.name)


def _index_view(res: RenderResult, j: int) -> RenderResult:
    """View j of a stacked (V, ...) render."""
    return RenderResult(
        normal=res.normal[j],
        depth=res.depth[j],
        index=res.index[j],
        mask=res.mask[j],
        colors=None if res.colors is None else res.colors[j],
    )


# ---------------------------------------------------------------------------------------------------------- results


def _evaluate(plan: EvalPlan, t_start: float, console: Any | None) -> dict[str, Any]:
    """Run the frames with a progress bar, aggregate, write ``metrics.json``, ``metrics.md`` and ``timings.json``."""

    tally = _Tally(plan.views, [p.name for p in plan.protocols])
    t_setup = time.perf_counter() - t_start
    progress = counted_progress(f"[bold]eval[/bold] {plan.info.subject} {plan.info.variant} {plan.split}", console)
    with progress:
        task = progress.add_task("eval", total=len(plan.indices))
        for k, (i, frame_id) in enumerate(zip(plan.indices, plan.frame_ids, strict=True)):
            _evaluate_frame(plan, tally, k, i, frame_id)
            progress.advance(task)

    results = _results(plan, tally)
    write_json(plan.out / METRICS_JSON, _jsonable(results))
    atomic_write_text(plan.out / METRICS_MD, metrics_markdown(results))
    timings = _timings(plan, tally, time.perf_counter() - t_start, t_setup)
    write_json(plan.out / TIMINGS_JSON, timings)
    results["timings"] = timings
    results["out_dir"] = str(plan.out)
    return results


def _overall(plan: EvalPlan, tally: _Tally, proto: Protocol, views_stats: dict[str, Any]) -> dict[str, Any]:
    """One protocol's point scores over all frames, normal-map scores averaged over the views, FID over all frames ×
    views."""
    overall = aggregate_rows([r["raw"] for r in tally.per_frame], proto)
    views = plan.views
    for key in ("mse", "mse_fg", "mse_mesh", "mse_gt_points_vs_mesh"):
        overall[key] = mean(views_stats[v][key] for v in views)
    feats_p, feats_g = tally.feats_pred[proto.name], tally.feats_gt[proto.name]
    n_img = sum(len(feats_p[v]) for v in views)
    overall["fid"] = None
    overall["fid_images"] = n_img
    if plan.net is not None and n_img >= 2:
        overall["fid"] = fid_from_features(
            np.concatenate([np.stack(feats_p[v]) for v in views]),
            np.concatenate([np.stack(feats_g[v]) for v in views]),
        )
    return with_units(overall)


def _parts(tally: _Tally, proto: Protocol) -> dict[str, dict[str, Any]]:
    """Per branch and per region scores (in `proto`'s forms) averaged over the frames that have them (empty when
    labels are unknown)."""
    parts: dict[str, dict[str, Any]] = {"branches": {}, "regions": {}}
    if tally.labels_known:
        for by in parts:
            for code, name in BRANCH_NAMES.items():
                rows = [r[f"raw_{by}"][name] for r in tally.per_frame if name in r[f"raw_{by}"]]
                if rows:
                    parts[by][name] = {"scan_label": code, "gt": SCAN_LABELS[code], **aggregate_rows(rows, proto)}
    return parts


def _protocol_results(plan: EvalPlan, tally: _Tally, proto: Protocol) -> dict[str, Any]:
    """One protocol's section of ``metrics.json``: overall, views, branches, regions, render, fid."""
    rows = [{"views": r["protocol_views"][proto.name]} for r in tally.per_frame]
    feats_p, feats_g = tally.feats_pred[proto.name], tally.feats_gt[proto.name]
    views_stats = {v: view_stats(v, rows, feats_p[v], feats_g[v], plan.net is not None) for v in plan.views}
    overall = _overall(plan, tally, proto, views_stats)
    return {
        "description": proto.describe(),
        "overall": overall,
        "views": views_stats,
        **_parts(tally, proto),
        "render": _render_section(plan, proto, mesh_scored=overall.get("mse_mesh") is not None),
        "fid": _fid_section(plan, overall["fid_images"]),
    }


def _results(plan: EvalPlan, tally: _Tally) -> dict[str, Any]:
    """The metrics dict of ``metrics.json`` (plus "files")."""
    info, model = plan.info, plan.model
    protos = {p.name: _protocol_results(plan, tally, p) for p in plan.protocols}
    first = protos[plan.primary.name]
    for row in tally.per_frame:  # the per-frame protocol terms are in the rows; the raw ones are enough once
        row.pop("raw_branches", None)
        row.pop("raw_regions", None)
    return {
        "format": EVAL_FORMAT,
        "run": str(info.run_dir),
        "run_name": info.run_dir.name,
        "subject": info.subject,
        "variant": info.variant,
        "preset": info.preset,
        "step": info.step,
        "epoch": info.epoch,
        "split": plan.split,
        "frames": plan.frame_ids,
        "n_frames": len(plan.frame_ids),
        "n_eval_points": plan.n_eval,
        "n_output_points": model.n_output_points,
        "output_branches": model.branch_counts(),
        "eval_branch_counts": {n: mean(r["branch_counts"][n] for r in tally.per_frame) for n in BRANCH_NAMES.values()},
        "primary_protocol": plan.primary.name,
        "protocols": protos,
        "overall": first["overall"],
        "views": first["views"],
        "branches": first["branches"],
        "regions": first["regions"],
        "labels": "scan_label" if tally.labels_known else "none (scan labels unknown: per-branch scores skipped)",
        "render": first["render"],
        "fid": first["fid"],
        "per_frame": tally.per_frame,
        "units": UNITS,
        "files": tally.files,
    }


def _render_section(plan: EvalPlan, proto: Protocol, mesh_scored: bool) -> dict[str, Any]:
    """How one protocol's normal maps were made (its "render" entry of ``metrics.json``)."""
    kind = plan.cam_kind_of(proto)
    return {
        "renderer": "model.eval.render.render_points (z-buffered splatting) for prediction and GT scan points",
        "gt": "GT scan points splatted with the same camera and radius"
        + ("; GT scan mesh ray-cast (mse_mesh)" if mesh_scored else ""),
        "camera": kind if proto.camera == "fit" else "pinhole (official)",
        "up_axis": plan.up_axis,
        "resolution": proto.resolution,
        "extent_m": plan.extent if kind == "orthographic" else None,
        "radius_px": plan.radii[proto.name],
        "splat_shape": proto.splat_shape,
        "normal_frame": proto.normal_frame,
        "background": list(BACKGROUND),
        "views": plan.views,
    }


def _fid_section(plan: EvalPlan, n_img: int) -> dict[str, Any]:
    """What the FID was computed on (the "fid" entry of ``metrics.json``)."""
    n_frames = len(plan.frame_ids)
    return {
        "weights": str(plan.net.path) if plan.net is not None else None,
        "images_per_set": n_img,
        "images_per_view": n_frames,
        "note": plan.fid_note
        or f"FID of {n_img} prediction vs {n_img} GT renders ({n_frames} per view): small sets are "
        "biased and noisy; compare runs only on the same frames and views",
    }


def _timings(plan: EvalPlan, tally: _Tally, total: float, t_setup: float) -> dict[str, Any]:
    """Wall-clock seconds (``timings.json``, kept apart so ``metrics.json`` stays byte-stable)."""
    n = len(plan.indices)
    tm = tally.tm
    return {
        "total_s": total,
        "setup_s": t_setup,
        "per_frame_s": (total - t_setup) / n,
        **{f"{k}_s_per_frame": v / n for k, v in tm.items()},
        "fid_images_computed": tally.fid_computed,
        "fid_images_per_s": tally.fid_computed / tm["fid"] if tm["fid"] > 0 and tally.fid_computed else None,
        "pictured_frames": len(plan.picture_set),
        "device": str(plan.dev),
        "torch_threads": torch.get_num_threads(),
    }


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
