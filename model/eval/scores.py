"""Per-frame prediction and scoring of an evaluation (`model.eval.protocol` runs the loop): the FPS-reduced
prediction, CD / NML against the GT scan (whole, per branch, per cut-map region), normal-map MSE of the point renders
(and against the ray-cast GT mesh), Inception features for FID, and the averages over frames in the paper's units.
The metrics themselves are `model.eval.metrics`; what each one means is in the `model.eval.protocol` docstring.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.eval.cameras import Camera
from model.eval.metrics import InceptionFID, cloud_metrics, fid_from_features, fps_reduce, normal_map_mse
from model.eval.protocols import Protocol
from model.eval.render import RenderResult, render_mesh_normals, render_points
from model.net.freecloth import BRANCH_NAMES, FreeCloth

__all__ = [
    "BACKGROUND",
    "SCAN_LABELS",
    "UNKNOWN_LABEL",
    "Prediction",
    "aggregate_rows",
    "cloud_scores",
    "image_features",
    "inception",
    "mean",
    "mesh_view_scores",
    "part_scores",
    "point_scores",
    "predict_frame",
    "protocol_terms",
    "reduce_prediction",
    "render_pair",
    "view_scores",
    "view_stats",
    "with_units",
]

SCAN_LABELS: dict[int, str] = {0: "skin", 1: "near-body garment", 2: "loose garment"}
UNKNOWN_LABEL = 255
BACKGROUND = (255, 255, 255)


# ------------------------------------------------------------------------------------------------------ prediction


@dataclass
class Prediction:
    """One frame's evaluated prediction: points, normals (n, 3) float32; branch, region (n,) int64; counts before
    FPS (M)."""

    points: np.ndarray
    normals: np.ndarray
    branch: np.ndarray
    region: np.ndarray
    n_output: int


def predict_frame(
    model: FreeCloth, verts: torch.Tensor, transform: torch.Tensor, n_eval: int, region_full: torch.Tensor
) -> tuple[Prediction, float, float]:
    """Predict one frame and FPS-reduce it to `n_eval` points → (prediction, predict seconds, FPS seconds).

    verts (V, 3), transform (V, 3, 4); region_full (M,) int64: cut-map region of every output point."""
    t0 = time.perf_counter()
    out = model.predict(verts[None], transform[None])
    t1 = time.perf_counter()
    pred = reduce_prediction(out.points[0], out.normals[0], out.branch, region_full, n_eval)
    return pred, t1 - t0, time.perf_counter() - t1


def reduce_prediction(
    points: torch.Tensor, normals: torch.Tensor, branch: torch.Tensor, region_full: torch.Tensor, n_eval: int
) -> Prediction:
    """The evaluated cloud of one frame's merged output: normals normalised, FPS-reduced to `n_eval` points (start 0;
    a cloud of ≤ n_eval points is kept whole, `metrics.fps_reduce`). points, normals (M, 3); branch, region_full (M,)
    int64 → `Prediction` with (n, 3) / (n,) numpy arrays, n = min(n_eval, M)."""
    pts = points.float()
    nrm = torch.nn.functional.normalize(normals.float(), dim=-1)
    m = pts.shape[0]
    p, nr, idx = fps_reduce(pts, nrm, n=min(n_eval, m), start=0)
    assert nr is not None
    idx_cpu = idx.cpu()
    return Prediction(
        points=p.cpu().numpy().astype(np.float32),
        normals=nr.cpu().numpy().astype(np.float32),
        branch=branch.cpu()[idx_cpu].numpy().astype(np.int64),
        region=region_full.cpu()[idx_cpu].numpy().astype(np.int64),
        n_output=int(m),
    )


# ------------------------------------------------------------------------------------------------------ point clouds


def cloud_scores(pp: np.ndarray, pn: np.ndarray, gp: np.ndarray, gn: np.ndarray) -> dict[str, float]:
    """Every point-cloud term of both protocols (`metrics.cloud_metrics`: m2s_point, m2s_plane, s2m, nml_mean,
    nml_sum) of one predicted cloud against one GT cloud (all (·, 3)), plus n_pred, n_gt."""
    return {**cloud_metrics(pp, pn, gp, gn), "n_pred": len(pp), "n_gt": len(gp)}


def protocol_terms(raw: dict[str, float], proto: Protocol) -> dict[str, float]:
    """The protocol's CD terms (m²) and NML from `cloud_scores` terms: cd = cd_pred_to_gt + cd_gt_to_pred, nml."""
    m2s = raw["m2s_plane"] if proto.chamfer_m2s == "plane" else raw["m2s_point"]
    nml = raw["nml_mean"] if proto.nml_reduction == "mean" else raw["nml_sum"]
    return {
        "cd": m2s + raw["s2m"],
        "cd_pred_to_gt": m2s,
        "cd_gt_to_pred": raw["s2m"],
        "nml": nml,
        "n_pred": raw["n_pred"],
        "n_gt": raw["n_gt"],
    }


def part_scores(
    pred: Prediction, gt_xyz: np.ndarray, gt_nrm: np.ndarray, gt_label: np.ndarray, by: str
) -> dict[str, dict[str, float]]:
    """Per branch (`by` = "branch") or per cut-map region (`by` = "region") `cloud_scores` against the GT points of
    the matching scan label; parts with no predicted or no GT points are left out."""
    codes = pred.branch if by == "branch" else pred.region
    out: dict[str, dict[str, float]] = {}
    for code, name in BRANCH_NAMES.items():
        sel_p = codes == code
        sel_g = gt_label == code
        if sel_p.any() and sel_g.any():
            out[name] = cloud_scores(pred.points[sel_p], pred.normals[sel_p], gt_xyz[sel_g], gt_nrm[sel_g])
    return out


def point_scores(
    index: int,
    frame_id: int,
    pred: Prediction,
    gt_xyz: np.ndarray,
    gt_nrm: np.ndarray,
    gt_lab: np.ndarray,
    protocols: Sequence[Protocol],
) -> tuple[dict[str, Any], bool]:
    """One frame's row of point-cloud scores → (row, whether the scan carries labels). gt_xyz, gt_nrm: (S, 3)
    float32; gt_lab: (S,) int64. The row holds the raw terms (`raw`, and `raw_branches` / `raw_regions` when the
    scan is labelled), each protocol's CD / NML (`protocols`), and the primary protocol's (protocols[0]) at the top
    level and in `branches` / `regions`."""
    row: dict[str, Any] = {"index": index, "frame": frame_id, "n_output": pred.n_output, "n_eval": len(pred.points)}
    raw = cloud_scores(pred.points, pred.normals, gt_xyz, gt_nrm)
    row["raw"] = raw
    row["protocols"] = {p.name: protocol_terms(raw, p) for p in protocols}
    row.update(row["protocols"][protocols[0].name])
    labelled = not np.all(gt_lab == UNKNOWN_LABEL)
    if labelled:
        for by, key in (("branch", "branches"), ("region", "regions")):
            parts = part_scores(pred, gt_xyz, gt_nrm, gt_lab, by)
            row[f"raw_{key}"] = parts
            row[key] = {name: protocol_terms(t, protocols[0]) for name, t in parts.items()}
    row["branch_counts"] = {BRANCH_NAMES[c]: int((pred.branch == c).sum()) for c in BRANCH_NAMES}
    return row, labelled


# ------------------------------------------------------------------------------------------------------ normal maps


def render_pair(
    pred: Prediction,
    gt_xyz: np.ndarray,
    gt_nrm: np.ndarray,
    cam: Camera,
    views: Sequence[str],
    radius: float,
    dev: torch.device,
    proto: Protocol | None = None,
) -> tuple[RenderResult, RenderResult]:
    """Prediction (with per-pixel branch in `colors`) and GT points splatted with the same camera, radius, splat
    shape and normal frame (`proto`'s; None: disks, view frame) → (pred render, GT render), each stacked
    (V, H, W, ...)."""
    kw: dict[str, Any] = {"radius": radius}
    if proto is not None:
        kw.update(shape=proto.splat_shape, normal_frame=proto.normal_frame)
    pr = render_points(
        torch.from_numpy(pred.points).to(dev),
        torch.from_numpy(pred.normals).to(dev),
        cam,
        views,
        colors=torch.from_numpy(pred.branch).to(dev),
        **kw,
    )
    gr = render_points(torch.from_numpy(gt_xyz).to(dev), torch.from_numpy(gt_nrm).to(dev), cam, views, **kw)
    return pr, gr


def view_scores(pr: RenderResult, gr: RenderResult, views: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per view: normal-map MSE over all pixels and over the union of the foregrounds, and both coverages."""
    out: dict[str, dict[str, Any]] = {}
    for j, v in enumerate(views):
        union = pr.mask[j] | gr.mask[j]
        out[v] = {
            "mse": normal_map_mse(pr.normal[j], gr.normal[j], pred_fg=pr.mask[j], gt_fg=gr.mask[j]),
            "mse_fg": normal_map_mse(pr.normal[j], gr.normal[j], union, pred_fg=pr.mask[j], gt_fg=gr.mask[j])
            if bool(union.any())
            else None,
            "coverage_pred": float(pr.mask[j].float().mean()),
            "coverage_gt": float(gr.mask[j].float().mean()),
        }
    return out


def mesh_view_scores(
    gt_mesh: tuple[np.ndarray, np.ndarray],
    cam: Camera,
    views: Sequence[str],
    pr: RenderResult,
    gr: RenderResult,
    rows: dict[str, dict[str, Any]],
    normal_frame: str = "view",
) -> None:
    """Add `mse_mesh` (prediction points vs the ray-cast GT mesh) and `mse_gt_points_vs_mesh` (GT points vs GT mesh)
    to each view's row of `rows`. gt_mesh: (vertices (V, 3), faces (F, 3)); normal_frame: the point renders'."""
    mr = render_mesh_normals(gt_mesh[0], gt_mesh[1], cam, views, normal_frame=normal_frame)  # type: ignore[arg-type]
    for j, v in enumerate(views):
        m_fg = mr.mask[j].to(pr.mask.device)
        m_nrm = mr.normal[j].to(pr.normal.device)
        rows[v]["mse_mesh"] = normal_map_mse(pr.normal[j], m_nrm, pred_fg=pr.mask[j], gt_fg=m_fg)
        rows[v]["mse_gt_points_vs_mesh"] = normal_map_mse(gr.normal[j], m_nrm, pred_fg=gr.mask[j], gt_fg=m_fg)


# ------------------------------------------------------------------------------------------------------------ FID


_INCEPTION: dict[tuple[str, str], InceptionFID] = {}
_FEATURES: dict[str, np.ndarray] = {}
_FEATURE_CACHE_MAX = 4096  # images (2048 float64 each: ~64 MB)


def inception(path: Path, device: torch.device) -> InceptionFID:
    """The Inception-V3 FID network of the weights `path` on `device`, built once per process."""
    key = (str(path), str(device))
    if key not in _INCEPTION:
        _INCEPTION[key] = InceptionFID(path, device=device, batch_size=8)
    return _INCEPTION[key]


def image_features(net: InceptionFID, images: np.ndarray) -> tuple[np.ndarray, int]:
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


# ------------------------------------------------------------------------------------------------------- averages


def mean(xs: Iterable[float | None]) -> float | None:
    """Mean of the values that are not None (None when there are none)."""
    vals = [float(x) for x in xs if x is not None]
    return float(np.mean(vals)) if vals else None


def with_units(d: dict[str, Any]) -> dict[str, Any]:
    """Add the paper-unit copies: cd_1e-4 (× 1e4), nml_1e-1 (× 10), mse*_1e-2 (× 100) of the keys present."""
    out = dict(d)
    scale = {"cd": 1e4, "cd_pred_to_gt": 1e4, "cd_gt_to_pred": 1e4, "nml": 10.0}
    scale |= {k: 100.0 for k in ("mse", "mse_fg", "mse_mesh", "mse_gt_points_vs_mesh")}
    unit = {1e4: "1e-4", 10.0: "1e-1", 100.0: "1e-2"}
    for k, s in scale.items():
        if k in d:
            out[f"{k}_{unit[s]}"] = None if d[k] is None else d[k] * s
    return out


def aggregate_rows(rows: list[dict[str, Any]], proto: Protocol | None = None) -> dict[str, Any]:
    """Point-cloud scores averaged over frame rows (cd terms, nml, point counts, frame count), with units. rows:
    `protocol_terms` dicts, or with `proto` the raw `cloud_scores` terms (mapped to that protocol first)."""
    if proto is not None:
        rows = [protocol_terms(r, proto) for r in rows]
    keys = ("cd", "cd_pred_to_gt", "cd_gt_to_pred", "nml")
    out: dict[str, Any] = {k: mean(r[k] for r in rows) for k in keys}
    out["n_pred"] = mean(r["n_pred"] for r in rows)
    out["n_gt"] = mean(r["n_gt"] for r in rows)
    out["frames"] = len(rows)
    return with_units(out)


def view_stats(
    view: str, per_frame: list[dict[str, Any]], feats_pred: list[np.ndarray], feats_gt: list[np.ndarray], fid: bool
) -> dict[str, Any]:
    """One view's normal-map scores averaged over the frames, and its FID over the frames (when `fid` and ≥ 2
    images), with units."""
    s: dict[str, Any] = {}
    for key in ("mse", "mse_fg", "mse_mesh", "mse_gt_points_vs_mesh", "coverage_pred", "coverage_gt"):
        s[key] = mean(r["views"][view].get(key) for r in per_frame)
    s["fid"], s["fid_images"] = None, len(feats_pred)
    if fid and len(feats_pred) >= 2:
        s["fid"] = fid_from_features(np.stack(feats_pred), np.stack(feats_gt))
    return with_units(s)
