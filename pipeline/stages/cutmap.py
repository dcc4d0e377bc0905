"""The ``cutmap`` stage: the garment-specific clothing-cut map (paper supp., "Garment-specific Clothing-cut Map").

Every body point (the UV-sampled points of the body artifact) gets one label:

- ``UNCLOTHED`` (0): head, hands and feet by part, plus exposed skin: body points whose outward normal meets the scan
  within `CutmapParams.skin_distance` (bare legs below the hem, bare arms);
- ``GENERATED`` (2): body points under the loose garment. Two tests, unioned: (a) as in the paper, the nearest
  rendered scan point of a body point (over the hit points of both views) lies in a loose mask; (b) a visual-hull
  test that also covers what front/back views never see (the inner legs): the point projects into the loose mask in
  BOTH views and its depth lies between the front and the back loose surface. Then a closing over the posed body
  points (dilate, erode, majority vote within a radius) fills pinholes, and only torso and leg parts may be generated;
- ``DEFORMED`` (1): the rest (under the near-body garment).

All geometry happens on the posed, near-canonical frame that was rendered. Pure functions over arrays; the DAG stage
stores `cutmap_arrays`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pipeline.body.geometry import OrthoCamera, barycentric_interpolate, normalize, vertex_normals
from pipeline.body.parts import UNCLOTHED_PARTS
from pipeline.engine.cache import StageContext
from pipeline.errors import FreeclothError
from pipeline.io import save_npz, save_png
from pipeline.labels import DEFORMED, GENERATED, LABEL_NAMES, LABEL_RGB, NO_LABEL, UNCLOTHED
from pipeline.params import CutmapParams

NO_POINT = NO_LABEL  # UV label image value of pixels without a body point
LABEL_COLORS = np.array(LABEL_RGB, dtype=np.uint8)


# --------------------------------------------------------------------------------------------------------------------
# Helpers


def posed_body_points(body: Mapping[str, np.ndarray], posed_vertices: np.ndarray) -> np.ndarray:
    """Body points on a posed body: (V, 3) posed vertices -> (N, 3) float32 (barycentric interpolation)."""
    return barycentric_interpolate(
        np.asarray(posed_vertices, dtype=np.float32), body["faces"], body["bp_face"], body["bp_bary"]
    ).astype(np.float32)


def _project(camera: OrthoCamera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points (N, 3) -> (rows (N,) int64, cols (N,) int64, inside (N,) bool) of the pixels they fall in."""
    rc = camera.project(points)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < camera.height) & (rc[:, 1] >= 0) & (rc[:, 1] < camera.width)
    return np.clip(rc[:, 0], 0, camera.height - 1), np.clip(rc[:, 1], 0, camera.width - 1), inside


def visual_hull_test(
    points: np.ndarray,
    views: Mapping[str, Mapping[str, Any]],
    masks: Mapping[str, np.ndarray],
    tolerance: float = 0.01,
) -> np.ndarray:
    """Which points lie inside the loose garment's front/back visual hull.

    points: (N, 3); views: `render.render_views` output with 'front' and 'back' (point (H, W, 3), camera); masks:
    {view: (H, W) bool loose mask}. A point is inside when its pixel is loose in both views and its y lies between the
    front loose surface's y and the back loose surface's y (each widened by `tolerance` metres). Returns (N,) bool.
    """
    for name in ("front", "back"):
        if name not in views or name not in masks:
            raise FreeclothError(f"cutmap: views/masks: the visual-hull test needs a '{name}' view and mask")
    p = np.asarray(points, dtype=np.float64)
    inside = np.ones(len(p), dtype=bool)
    bounds = {}
    for name in ("front", "back"):
        cam: OrthoCamera = views[name]["camera"]
        r, c, ok = _project(cam, p)
        m = np.asarray(masks[name], dtype=bool) & np.asarray(views[name]["hit"], dtype=bool)
        inside &= ok & m[r, c]
        bounds[name] = np.asarray(views[name]["point"], dtype=np.float64)[r, c, 1]
    y = p[:, 1]
    inside &= (y >= bounds["front"] - tolerance) & (y <= bounds["back"] + tolerance)
    return inside


def _knn(tree: cKDTree, points: np.ndarray, radius: float, k: int) -> np.ndarray:
    """(N, k) int64 indices of up to k neighbours within `radius` (the point itself included), -1 padding."""
    dist, idx = tree.query(points, k=min(k, tree.n), distance_upper_bound=radius, workers=2)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(points), -1)
    idx[~np.isfinite(np.asarray(dist).reshape(idx.shape))] = -1
    return idx


def _neighbour_stats(values: np.ndarray, nbrs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(any, mean) of boolean `values` (N,) over the valid entries of `nbrs` (N, k) -> (N,) bool, (N,) float64."""
    valid = nbrs >= 0
    v = np.asarray(values, dtype=bool)[np.maximum(nbrs, 0)] & valid
    cnt = np.maximum(valid.sum(axis=1), 1)
    return v.any(axis=1), v.sum(axis=1) / cnt


def close_labels(
    points: np.ndarray,
    selected: np.ndarray,
    closing_radius: float,
    vote_radius: float,
    allowed: np.ndarray,
    k: int = 48,
) -> np.ndarray:
    """Morphological closing of a point selection on a surface point cloud, then a majority vote.

    points: (N, 3); selected: (N,) bool; allowed: (N,) bool, points that may be selected at all. Dilation selects
    every point with a selected point among its (up to k) neighbours within `closing_radius`, erosion keeps the
    dilated points whose whole neighbourhood is dilated, then each point takes the majority of its neighbours within
    `vote_radius`. Returns (N,) bool (a subset of `allowed`).
    """
    allowed = np.asarray(allowed, dtype=bool)
    sel = np.asarray(selected, dtype=bool) & allowed
    if not sel.any():
        return sel
    p = np.asarray(points, dtype=np.float64)
    tree = cKDTree(p)
    if closing_radius > 0:
        nb = _knn(tree, p, closing_radius, k)
        dil = _neighbour_stats(sel, nb)[0] & allowed
        ero = _neighbour_stats(dil, nb)[1] >= 1.0 - 1e-9
        sel = (dil & ero & allowed) | sel
    if vote_radius > 0:
        nb = _knn(tree, p, vote_radius, k)
        sel = (_neighbour_stats(sel, nb)[1] > 0.5) & allowed
    return sel


def skin_along_normals(
    points: np.ndarray,
    normals: np.ndarray,
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    tolerance: float = 0.003,
) -> np.ndarray:
    """Which body points show as skin: the scan surface met along the point's outward normal is the body itself.

    points, normals: (N, 3) posed body points and unit outward normals; scan mesh (Vs, 3) / (Fs, 3). A ray starts
    `tolerance` inside the body and runs along the normal; the point is skin when the first scan hit lies within
    `tolerance` of the point (i.e. closer than 2 x tolerance from the ray's start). Unlike a nearest-surface test
    this keeps body points right under the edge of a near-body garment (neckline, sleeve, hem of a top) as covered.
    Returns (N,) bool.
    """
    from pipeline.body.geometry import RayCaster

    p = np.asarray(points, dtype=np.float64)
    n = normalize(np.asarray(normals, dtype=np.float64))
    caster = RayCaster(scan_vertices, scan_faces)
    face, bary = caster.cast_rays(p - tolerance * n, n)
    hit = face >= 0
    t = np.full(len(p), np.inf)
    if hit.any():
        tri = caster.vertices[caster.faces[face[hit]]]
        q = np.einsum("kj,kjd->kd", bary[hit].astype(np.float64), tri)
        t[hit] = np.linalg.norm(q - (p[hit] - tolerance * n[hit]), axis=1)
    return t <= 2.0 * tolerance


# --------------------------------------------------------------------------------------------------------------------
# The cut map


def compute_cutmap(
    views: Mapping[str, Mapping[str, Any]],
    masks: Mapping[str, np.ndarray],
    frame: Mapping[str, np.ndarray],
    body: Mapping[str, np.ndarray],
    params: CutmapParams | None = None,
    uv_resolution: int | None = None,
) -> dict[str, np.ndarray]:
    """Label every body point unclothed (0) / deformed (1) / generated (2).

    views: `render.render_views` of the frame's scan (front and back); masks: {view: (H, W) bool loose mask};
    frame: posed_vertices (V, 3), scan_vertices (Vs, 3), scan_faces (Fs, 3) (GT labels are never read);
    body: the body artifact (faces, vertex_parts, bp_face, bp_bary, bp_pixel, bp_part); uv_resolution: side of the
    body's UV raster (default: 256 when every bp_pixel fits, else the next power of two).

    Returns {labels (N,) uint8; face_labels (F,) uint8 (majority of the face's points; faces without a point: the
    label of the nearest body point on the posed body, unclothed parts forced); uv_labels (R, R) uint8 (R the UV
    resolution, NO_POINT where no point); counts (3,) int64 points per label; generated_nn (N,) bool,
    generated_hull (N,) bool, skin (N,) bool (the evidence before the closing)}.
    """
    prm = params or CutmapParams()
    posed = np.asarray(frame["posed_vertices"], dtype=np.float32)
    faces = np.asarray(body["faces"])
    bp_part = np.asarray(body["bp_part"]).astype(np.int64)
    n = len(bp_part)
    pts = posed_body_points(body, posed)

    # (a) nearest rendered scan point of every body point, loose or not (the paper's NN assignment).
    cloud, loose = [], []
    for name, view in views.items():
        hit = np.asarray(view["hit"], dtype=bool)
        if name not in masks:
            raise FreeclothError(f"cutmap: masks: no mask for view '{name}'")
        m = np.asarray(masks[name], dtype=bool)
        if m.shape != hit.shape:
            raise FreeclothError(f"cutmap: masks: '{name}' mask is {m.shape}, view is {hit.shape}")
        cloud.append(np.asarray(view["point"], dtype=np.float32)[hit])
        loose.append(m[hit])
    cloud_pts = np.concatenate(cloud)
    cloud_loose = np.concatenate(loose)
    gen_nn = np.zeros(n, dtype=bool)
    if len(cloud_pts) and cloud_loose.any():
        dist, nn = cKDTree(cloud_pts, balanced_tree=False, compact_nodes=False).query(
            pts, k=1, distance_upper_bound=prm.nn_max_distance, workers=2
        )
        ok = np.isfinite(dist)
        gen_nn[ok] = cloud_loose[nn[ok]]

    # (b) visual hull of the loose masks (covers the inner legs).
    gen_hull = (
        visual_hull_test(pts, views, masks, prm.hull_tolerance)
        if "front" in views and "back" in views
        else np.zeros(n, dtype=bool)
    )

    allowed = np.isin(bp_part, np.asarray(prm.loose_parts, dtype=np.int64))
    generated = (gen_nn | gen_hull) & allowed
    if prm.closing:
        generated = close_labels(pts, generated, prm.closing_radius, prm.vote_radius, allowed)

    vn = vertex_normals(posed, faces)
    nrm = barycentric_interpolate(vn, faces, body["bp_face"], body["bp_bary"])
    skin = skin_along_normals(pts, nrm, frame["scan_vertices"], frame["scan_faces"], prm.skin_distance)
    unclothed_part = np.isin(bp_part, np.asarray(sorted(int(p) for p in UNCLOTHED_PARTS), dtype=np.int64))

    labels = np.full(n, DEFORMED, dtype=np.uint8)
    labels[skin & ~generated] = UNCLOTHED
    labels[generated] = GENERATED
    labels[unclothed_part] = UNCLOTHED

    face_labels = face_labels_from_points(labels, body["bp_face"], faces, np.asarray(body["vertex_parts"]), posed, pts)
    return {
        "labels": labels,
        "face_labels": face_labels,
        "uv_labels": uv_label_image(labels, body["bp_pixel"], uv_resolution or _uv_resolution(body["bp_pixel"])),
        "counts": np.bincount(labels, minlength=3).astype(np.int64),
        "generated_nn": gen_nn,
        "generated_hull": gen_hull,
        "skin": skin,
    }


def face_labels_from_points(
    labels: np.ndarray,
    bp_face: np.ndarray,
    faces: np.ndarray,
    vertex_parts: np.ndarray,
    vertices: np.ndarray,
    points: np.ndarray,
) -> np.ndarray:
    """Per-face labels: the majority label of the face's body points (ties: the higher label); faces without points
    take the label of the body point nearest their centroid, and faces whose corners are mostly unclothed parts are
    unclothed. labels: (N,) uint8; bp_face: (N,) int; faces: (F, 3); vertex_parts: (V,); vertices: (V, 3) and
    points: (N, 3) in the same (posed) space. Returns (F,) uint8."""
    f = np.asarray(faces, dtype=np.int64)
    nf = len(f)
    counts = np.zeros((nf, 3), dtype=np.int64)
    np.add.at(counts, (np.asarray(bp_face, dtype=np.int64), np.asarray(labels, dtype=np.int64)), 1)
    has = counts.sum(axis=1) > 0
    out = (2 - np.argmax(counts[:, ::-1], axis=1)).astype(np.uint8)
    empty = np.nonzero(~has)[0]
    if len(empty) and len(points):
        cent = np.asarray(vertices, dtype=np.float64)[f[empty]].mean(axis=1)
        _, nn = cKDTree(np.asarray(points, dtype=np.float64)).query(cent, k=1, workers=2)
        out[empty] = np.asarray(labels)[nn]
    unclothed_codes = np.asarray(sorted(int(p) for p in UNCLOTHED_PARTS))
    corner_unclothed = np.isin(np.asarray(vertex_parts)[f], unclothed_codes).sum(axis=1) >= 2
    out[~has & corner_unclothed] = UNCLOTHED
    return out


def _uv_resolution(bp_pixel: np.ndarray) -> int:
    """256 when every pixel fits, else the next power of two above the largest pixel index."""
    top = int(np.max(bp_pixel)) + 1 if len(bp_pixel) else 1
    return 256 if top <= 256 else 1 << (top - 1).bit_length()


def uv_label_image(labels: np.ndarray, bp_pixel: np.ndarray, resolution: int = 256) -> np.ndarray:
    """labels: (N,) uint8, bp_pixel: (N, 2) int (row, col) -> (resolution, resolution) uint8, NO_POINT elsewhere."""
    img = np.full((resolution, resolution), NO_POINT, dtype=np.uint8)
    px = np.asarray(bp_pixel, dtype=np.int64)
    if len(px) and (px.min() < 0 or px.max() >= resolution):
        raise FreeclothError(f"cutmap: bp_pixel: pixel outside the {resolution}x{resolution} UV raster")
    img[px[:, 0], px[:, 1]] = np.asarray(labels, dtype=np.uint8)
    return img


def cutmap_accuracy(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Agreement of two cut maps over body points. pred, gt: (N,) labels 0/1/2 -> {iou_unclothed, iou_deformed,
    iou_generated, accuracy} (an IoU is 1.0 when the label is absent from both)."""
    p = np.asarray(pred).astype(np.int64).reshape(-1)
    g = np.asarray(gt).astype(np.int64).reshape(-1)
    if p.shape != g.shape:
        raise FreeclothError(f"cutmap: accuracy: pred has {p.size} labels, gt {g.size}")
    out: dict[str, float] = {}
    for lab, name in enumerate(LABEL_NAMES):
        inter = np.sum((p == lab) & (g == lab))
        union = np.sum((p == lab) | (g == lab))
        out[f"iou_{name}"] = float(inter / union) if union else 1.0
    out["accuracy"] = float(np.mean(p == g)) if p.size else 1.0
    return out


def cutmap_arrays(result: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What the cutmap artifact stores (for `pipeline.io.save_npz`): labels, face_labels, uv_labels, counts."""
    return {k: np.asarray(result[k]) for k in ("labels", "face_labels", "uv_labels", "counts")}


# ----------------------------------------------------------------------------------------------------------- cutmap


def run_cutmap(ctx: StageContext) -> dict[str, Any]:
    from pipeline.stages.body import load_body
    from pipeline.stages.cutmap import compute_cutmap, cutmap_accuracy, cutmap_arrays
    from pipeline.stages.cutmap_viz import cutmap_viz
    from pipeline.stages.frames import frames_index
    from pipeline.stages.render import canonical_frame, load_views
    from pipeline.stages.segment import load_masks

    body = load_body(ctx.inputs["body"])
    fid, frame = canonical_frame(ctx.inputs["frames"])
    views = load_views(ctx.inputs["render"])
    masks = load_masks(ctx.inputs["segment"])
    result = compute_cutmap(views, masks, frame, body, ctx.params.cutmap)
    ours = result["labels"]
    gt = frame["bp_gt_label"]
    source = getattr(ctx.params, "source", None)  # ReSynth: 'ours' | 'official' (stages.cutmap.source); demo: None
    extra: dict[str, np.ndarray] = {}
    if source is not None:  # ReSynth: FreeCloth's cut_map.pkl (when found) is read here, not by the frames stage
        choice, official = _resynth_cut_map(ctx, len(body["bp_face"]))
        if official is not None:
            gt = extra["official_labels"] = official  # the shards' gt_label column
    if source == "official":  # FreeCloth's cut_map.pkl is the artifact's cut map; ours is only scored against it
        result = _official_result(gt, body, frame["posed_vertices"], result["uv_labels"].shape[0])
    save_npz(ctx.out_dir / "cutmap.npz", **cutmap_arrays(result), **extra)
    labels = result["labels"]
    stats: dict[str, Any] = {"frame": fid, "counts": {str(k): int((labels == k).sum()) for k in (0, 1, 2)}}
    if np.all(gt != 255):
        stats["accuracy"] = {k: round(float(v), 4) for k, v in cutmap_accuracy(ours, gt).items()}
    if source is not None:
        frame_file = frames_index(ctx.inputs["frames"])["frames"][fid].get("file")
        backend = ctx.inputs["segment"].manifest["params"]["backend"]
        stats.update(
            source=source,
            source_why=choice.why,
            cut_map_file=str(choice.cut_map) if choice.cut_map is not None else None,
            frame_file=frame_file,
        )
        made = (
            f"FreeCloth's labels from {choice.cut_map}"
            if source == "official"
            else f"computed by freecloth from the {backend} segment masks"
        )
        notes = [
            f"cut map: {source}, {made} ({choice.why}) [stages.cutmap.source]",
            f"cut-map frame: {fid} ({frame_file}, the nearest-canonical train frame)",
        ]
        if "accuracy" in stats:
            a = stats["accuracy"]
            notes.append(
                "ours vs official: IoU "
                + ", ".join(f"{n} {a[f'iou_{n}']:.3f}" for n in LABEL_NAMES)
                + f", accuracy {a['accuracy']:.3f}"
            )
        if source == "official":
            stats["ours_counts"] = {str(k): int((ours == k).sum()) for k in (0, 1, 2)}
        stats["notes"] = notes
    title = f"{ctx.subject.id}  frame {fid}  " + (
        f"IoU generated {stats['accuracy']['iou_generated']:.3f}" if "accuracy" in stats else ""
    )
    save_png(ctx.out_dir / "cutmap.png", cutmap_viz(views, masks, result, body, frame["posed_vertices"], title=title))
    return stats


def _resynth_cut_map(ctx: StageContext, n_points: int) -> tuple[Any, np.ndarray | None]:
    """(how the source was chosen, FreeCloth's labels (N,) uint8 or None when no cut_map.pkl is found). The file must
    still be the one the key was made from (its sha256 is in the params)."""
    from pipeline.engine.filehash import file_sha
    from pipeline.sources.resynth.cutmap import load_cut_map
    from pipeline.sources.resynth.layout import resynth_cutmap_choice

    choice = resynth_cutmap_choice(ctx.subject)
    if choice.cut_map is None:
        return choice, None
    if file_sha(choice.cut_map) != ctx.params.cut_map_sha256:
        raise FreeclothError(f"{choice.cut_map}: changed while freecloth was running: run the command again")
    return choice, load_cut_map(choice.cut_map, ctx.subject.resynth.subject, n_points)


def _official_result(
    labels: np.ndarray, body: Mapping[str, np.ndarray], posed_vertices: np.ndarray, resolution: int
) -> dict[str, np.ndarray]:
    """The cutmap arrays of given labels (FreeCloth's cut map): labels (N,) uint8 in {0, 1, 2} -> {labels,
    face_labels, uv_labels, counts} as `compute_cutmap` returns them."""
    lab = np.asarray(labels, dtype=np.uint8)
    pts = posed_body_points(body, posed_vertices)
    faces = np.asarray(body["faces"])
    face_labels = face_labels_from_points(
        lab, body["bp_face"], faces, np.asarray(body["vertex_parts"]), posed_vertices, pts
    )
    return {
        "labels": lab,
        "face_labels": face_labels,
        "uv_labels": uv_label_image(lab, body["bp_pixel"], resolution),
        "counts": np.bincount(lab, minlength=3).astype(np.int64),
    }
