"""The run functions of the DAG's stages: thin adapters from artifacts on disk to the pure functions of each stage
module (``body``, ``poses``/``garments``/``scan``, ``render``, ``segment``, ``cutmap``, ``shards``) and back.

Imported only when a stage actually executes (see ``pipeline.stages``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .engine import Artifact, StageContext
from .io import load_npz, read_json, save_npz, save_png, write_json

# ------------------------------------------------------------------------------------------------------------ body


def body_model_for(ctx_or_params: Any, cache_root: Path) -> Any:
    from .bodymodel import load_body_model

    b = ctx_or_params.body
    return load_body_model(b.model, b.phenotype.model_dump(), cache_dir=cache_root, model_path=b.model_path)


def run_body(ctx: StageContext) -> dict[str, Any]:
    from .body import build_body_arrays
    from .parts import parts_png

    p = ctx.params
    if p.source == "resynth":
        from .resynth import resynth_body_arrays

        arrays = resynth_body_arrays(
            p.resynth.root, p.resynth.subject, p.resynth.uv_assets, p.body.model_path, resolution=p.body.uv_resolution
        )
    else:
        arrays = build_body_arrays(body_model_for(p, ctx.cache.root), resolution=p.body.uv_resolution)
    save_npz(ctx.out_dir / "body.npz", **arrays)
    parts_png(
        ctx.out_dir / "parts.png",
        arrays["canonical_vertices"],
        arrays["faces"],
        arrays["corner_uvs"],
        arrays["vertex_parts"],
    )
    return {
        "vertices": len(arrays["canonical_vertices"]),
        "faces": len(arrays["faces"]),
        "body_points": len(arrays["bp_face"]),
        "faces_with_points": len(np.unique(arrays["bp_face"])),
    }


def load_body(art: Artifact) -> dict[str, np.ndarray]:
    from .body import load_body_arrays

    return load_body_arrays(art.file("body.npz"))


# ---------------------------------------------------------------------------------------------------------- frames


def frame_path(art_path: Path, frame_id: int) -> Path:
    return art_path / "frames" / f"{frame_id:04d}.npz"


def frames_index(art: Artifact) -> dict[str, Any]:
    """index.json: {"frames": [{id, sequence, split, canonical_distance}], "canonical_frame": id, ...}."""
    return read_json(art.file("index.json"))


def load_frame(art: Artifact, frame_id: int) -> dict[str, np.ndarray]:
    return load_npz(frame_path(art.path, frame_id))


# One model per process: the parent builds it before the pool forks, so workers inherit it instead of rebuilding.
_WORKER: dict[str, Any] = {}


def _frame_job(job: tuple[int, np.ndarray, int]) -> tuple[int, dict[str, np.ndarray]]:
    from .scan import build_frame

    fid, pose, seed = job
    w = _WORKER
    return fid, build_frame(w["model"], w["body"], pose, w["garment"], w["n_scan"], seed)


def run_frames(ctx: StageContext) -> dict[str, Any]:
    from .garments import GarmentSpec
    from .poses import canonical_distance, sequence_poses

    p = ctx.params
    if p.source != "demo":
        return _run_frames_resynth(ctx)
    body = load_body(ctx.inputs["body"])
    model = body_model_for(ctx.subject, ctx.cache.root)
    garment = GarmentSpec.model_validate(p.garment)
    records, jobs = [], []
    fid = 0
    for seq in p.frames.sequences:
        poses = sequence_poses(model, seq, garment)
        for k, pose in enumerate(poses):
            records.append(
                {
                    "id": fid,
                    "sequence": seq.name,
                    "index": k,
                    "split": seq.split,
                    "canonical_distance": round(canonical_distance(pose), 6),
                }
            )
            # per-frame seed from (subject seed, frame id): independent of worker scheduling
            jobs.append((fid, pose, int(np.random.SeedSequence([p.frames.seed, fid]).generate_state(1)[0])))
            fid += 1
    _WORKER.update(model=model, body=body, garment=garment, n_scan=p.frames.scan_points)
    (ctx.out_dir / "frames").mkdir()
    clearances = {}
    sheet_frames = {}
    sheet_ids = set(np.linspace(0, len(jobs) - 1, min(8, len(jobs))).round().astype(int).tolist())
    try:
        for fid_, arrays in ctx.map(_frame_job, jobs):
            save_npz(frame_path(ctx.out_dir, fid_), **arrays)
            clearances[fid_] = float(arrays["clearance"][0])
            if fid_ in sheet_ids:
                sheet_frames[fid_] = {k: arrays[k] for k in ("scan_vertices", "scan_faces", "scan_face_label")}
    finally:
        _WORKER.clear()
    train = [r for r in records if r["split"] == "train"] or records
    canonical = min(train, key=lambda r: (r["canonical_distance"], r["id"]))["id"]
    for r in records:
        r["clearance"] = round(clearances[r["id"]], 6)
    write_json(ctx.out_dir / "index.json", {"frames": records, "canonical_frame": canonical, "source": "demo"})
    from .scan import frames_contact_sheet

    save_png(ctx.out_dir / "contact.png", frames_contact_sheet([sheet_frames[i] for i in sorted(sheet_frames)]))
    return {
        "frames": len(records),
        "splits": {s: sum(r["split"] == s for r in records) for s in ("train", "test")},
        "canonical_frame": canonical,
        "min_clearance_m": round(min(clearances.values()), 6),
    }


def _resynth_job(rec: dict[str, Any]) -> tuple[int, dict[str, np.ndarray]]:
    from .resynth import load_resynth_frame, resynth_frame_arrays

    w = _WORKER
    body = w["body"]
    fr = load_resynth_frame(Path(w["root"]) / rec["file"], n_vertices=len(body["canonical_vertices"]))
    arrays = resynth_frame_arrays(
        fr,
        body["canonical_vertices"],
        body["vertex_parts"],
        len(body["bp_face"]),
        bp_gt_label=w["gt"],
        with_mesh=rec["id"] == w["canonical"],  # only the cut-map frame needs a (Poisson) scan mesh
    )
    return rec["id"], arrays


def _run_frames_resynth(ctx: StageContext) -> dict[str, Any]:
    """ReSynth frames: every npz of <root>/<subject>/{train,test}; the split is the folder's."""
    from .resynth import load_cut_map, resynth_index

    spec = ctx.params.resynth
    body = load_body(ctx.inputs["body"])
    index = resynth_index(spec.root, spec.subject, n_vertices=len(body["canonical_vertices"]))
    gt = load_cut_map(spec.cut_map, spec.subject, len(body["bp_face"])) if spec.cut_map else None
    _WORKER.update(body=body, root=str(spec.root), gt=gt, canonical=index["canonical_frame"])
    (ctx.out_dir / "frames").mkdir()
    try:
        for fid, arrays in ctx.map(_resynth_job, index["frames"]):
            save_npz(frame_path(ctx.out_dir, fid), **arrays)
    finally:
        _WORKER.clear()
    write_json(ctx.out_dir / "index.json", {**index, "source": "resynth"})
    from .scan import frames_contact_sheet

    c = index["canonical_frame"]
    save_png(ctx.out_dir / "contact.png", frames_contact_sheet([load_npz(frame_path(ctx.out_dir, c))]))
    recs = index["frames"]
    return {
        "frames": len(recs),
        "splits": {s: sum(r["split"] == s for r in recs) for s in ("train", "test")},
        "canonical_frame": c,
    }


# ----------------------------------------------------------------------------------------------------------- render


def canonical_frame(frames_art: Artifact) -> tuple[int, dict[str, np.ndarray]]:
    fid = int(frames_index(frames_art)["canonical_frame"])
    return fid, load_frame(frames_art, fid)


def run_render(ctx: StageContext) -> dict[str, Any]:
    from .render import render_views, view_image, views_to_arrays

    p = ctx.params
    fid, frame = canonical_frame(ctx.inputs["frames"])
    views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=p.resolution, margin=p.margin)
    save_npz(ctx.out_dir / "views.npz", **views_to_arrays(views))
    imgs = {name: view_image(v) for name, v in views.items()}
    for name, img in imgs.items():
        save_png(ctx.out_dir / f"{name}.png", img)
    save_png(ctx.out_dir / "views.png", np.concatenate([imgs[n] for n in ("front", "back") if n in imgs], axis=1))
    return {"frame": fid, "resolution": p.resolution, "hit_pixels": {n: int(v["hit"].sum()) for n, v in views.items()}}


def load_views(art: Artifact) -> dict[str, dict[str, Any]]:
    from .render import views_from_arrays

    path = art.file("views.npz")
    return views_from_arrays(load_npz(path), source=str(path))


# ---------------------------------------------------------------------------------------------------------- segment


def run_segment(ctx: StageContext) -> dict[str, Any]:
    from .segment import GeometricParams, SamParams, gt_loose_masks, make_segmenter, mask_iou, masks_to_arrays

    p = ctx.params
    body = load_body(ctx.inputs["body"])
    fid, frame = canonical_frame(ctx.inputs["frames"])
    views = load_views(ctx.inputs["render"])
    seg = make_segmenter(
        p.backend,
        p.sam_encoder,
        p.sam_decoder,
        GeometricParams.model_validate(p.geometric),
        SamParams.model_validate(p.sam) if p.sam is not None else None,
    )
    masks = seg.segment(views, frame, body)
    save_npz(ctx.out_dir / "masks.npz", **masks_to_arrays(masks))
    save_png(ctx.out_dir / "masks.png", np.concatenate([_mask_overlay(views[n], masks[n]) for n in masks], axis=1))
    stats: dict[str, Any] = {
        "backend": seg.name,
        "frame": fid,
        "loose_pixels": {n: int(m.sum()) for n, m in masks.items()},
    }
    if np.all(frame["scan_face_label"] != 255):  # demo ground truth exists: score the masks (never used to make them)
        gt = gt_loose_masks(views, frame["scan_face_label"])
        stats["mask_iou"] = {n: round(mask_iou(masks[n], gt[n]), 4) for n in masks}
    return stats


def _mask_overlay(view: dict[str, Any], mask: np.ndarray) -> np.ndarray:
    from .render import view_image

    img = view_image(view).astype(np.float32)
    tint = np.array([70, 180, 80], np.float32)
    img[mask] = 0.45 * img[mask] + 0.55 * tint
    return img.astype(np.uint8)


def load_masks(art: Artifact) -> dict[str, np.ndarray]:
    from .segment import masks_from_arrays

    path = art.file("masks.npz")
    return masks_from_arrays(load_npz(path), source=str(path))


# ----------------------------------------------------------------------------------------------------------- cutmap


def run_cutmap(ctx: StageContext) -> dict[str, Any]:
    from .cutmap import CutmapParams, compute_cutmap, cutmap_accuracy, cutmap_arrays, cutmap_viz

    body = load_body(ctx.inputs["body"])
    fid, frame = canonical_frame(ctx.inputs["frames"])
    views = load_views(ctx.inputs["render"])
    masks = load_masks(ctx.inputs["segment"])
    result = compute_cutmap(views, masks, frame, body, CutmapParams.model_validate(ctx.params.cutmap))
    save_npz(ctx.out_dir / "cutmap.npz", **cutmap_arrays(result))
    labels = result["labels"]
    stats: dict[str, Any] = {"frame": fid, "counts": {str(k): int((labels == k).sum()) for k in (0, 1, 2)}}
    gt = frame["bp_gt_label"]
    if np.all(gt != 255):
        stats["accuracy"] = {k: round(float(v), 4) for k, v in cutmap_accuracy(labels, gt).items()}
    title = f"{ctx.subject.id}  frame {fid}  " + (
        f"IoU generated {stats['accuracy']['iou_generated']:.3f}" if "accuracy" in stats else ""
    )
    save_png(ctx.out_dir / "cutmap.png", cutmap_viz(views, masks, result, body, frame["posed_vertices"], title=title))
    return stats


# ----------------------------------------------------------------------------------------------------------- shards


def leg_condition_ids(bp_part: np.ndarray, per_part: int, seed: int) -> np.ndarray:
    """Indices of body points on each of the 4 leg parts (LEG_PARTS order), drawn once per subject.

    bp_part: (N,) uint8 -> (4, per_part) int32 (with replacement only if a part has fewer points).
    """
    from .parts import LEG_PARTS

    rng = np.random.default_rng(seed)
    out = []
    for part in LEG_PARTS:
        ids = np.flatnonzero(bp_part == int(part))
        if len(ids) == 0:
            raise ValueError(f"no body points on leg part {part.name}")
        out.append(np.sort(rng.choice(ids, per_part, replace=len(ids) < per_part)))
    return np.stack(out).astype(np.int32)


def run_shards(ctx: StageContext) -> dict[str, Any]:
    from .bodypoints import point_normals, point_transforms
    from .shards import write_split

    body = load_body(ctx.inputs["body"])
    frames_art, cut_art = ctx.inputs["frames"], ctx.inputs["cutmap"]
    cut = load_npz(cut_art.file("cutmap.npz"))
    index = frames_index(frames_art)
    bp = _bp(body)
    faces = body["faces"]
    p = ctx.params

    def arrays_of(rec: dict[str, Any]) -> dict[str, np.ndarray]:
        f = load_frame(frames_art, rec["id"])
        t = point_transforms(f["vertex_transforms"], faces, bp, canonical_vertices=body["canonical_vertices"])
        verts = f["posed_vertices"]
        xyz = np.einsum("nij,nj->ni", t[:, :3, :3], body["bp_canonical"]) + t[:, :3, 3]
        return {
            "pose": f["pose"],
            "body_xyz": xyz.astype(np.float32),
            "body_normal": point_normals(verts, faces, bp),
            "body_transform": t,
            "body_gt_label": f["bp_gt_label"],
            "verts_xyz": verts,
            "verts_transform": f["vertex_transforms"],
            "scan_xyz": f["scan_points"],
            "scan_normal": f["scan_normals"],
            "scan_label": f["scan_label"],
        }

    skin: dict[str, np.ndarray] = {}
    model = None
    if ctx.subject.source == "demo":  # parametric body: per-frame bone transforms + skinning replace (V, 3, 4) reads
        model = body_model_for(ctx.subject, ctx.cache.root)
        skin = {"skin_indices": model.skin_indices, "skin_weights": model.skin_weights}
    lbs_error = [0.0]

    def arrays_of_with_bones(rec: dict[str, Any]) -> dict[str, np.ndarray]:
        out = arrays_of(rec)
        if model is not None:
            b = model.forward_kinematics(out["pose"][None])[0].astype(np.float32)  # (J, 4, 4)
            t = np.einsum("vk,vkij->vij", skin["skin_weights"], b[skin["skin_indices"]])
            lbs_error[0] = max(lbs_error[0], float(np.abs(t[:, :3] - out["verts_transform"][:, :3]).max()))
            out["bones"] = b
        return out

    rows: dict[str, Any] = {}
    ctx.reporter.stage_total(ctx.stage.name, len(index["frames"]))
    for split in ("train", "test"):
        recs = [r for r in index["frames"] if r["split"] == split]
        if not recs:
            continue
        rows[split] = write_split(
            ctx.out_dir,
            split,
            ctx.subject.id,
            recs,
            arrays_of_with_bones,
            p.frames_per_shard,
            advance=lambda: ctx.reporter.stage_advance(ctx.stage.name),
        )
    labels = cut["labels"]
    save_npz(
        ctx.out_dir / "subject.npz",
        canonical_vertices=body["canonical_vertices"],
        faces=faces,
        vertex_normals=body["vertex_normals"],
        vertex_parts=body["vertex_parts"],
        bp_face=body["bp_face"],
        bp_bary=body["bp_bary"],
        bp_pixel=body["bp_pixel"],
        bp_canonical=body["bp_canonical"],
        bp_normal=body["bp_normal"],
        bp_part=body["bp_part"],
        cutmap=labels,
        leg_ids=leg_condition_ids(body["bp_part"], p.leg_samples, seed=0),
        **skin,
    )
    counts = {str(k): int((labels == k).sum()) for k in (0, 1, 2)}
    write_json(
        ctx.out_dir / "subject.json",
        {"subject": ctx.subject.id, "cutmap_key": cut_art.key, "counts": counts, "splits": list(rows)},
    )
    stats: dict[str, Any] = {"rows": rows, "cutmap_counts": counts}
    if model is not None:  # the bones column must reproduce the stored vertex transforms
        stats["bones_lbs_max_error"] = lbs_error[0]
    return stats


def _bp(body: dict[str, np.ndarray]) -> Any:
    from .body import body_points_of

    return body_points_of(body)
