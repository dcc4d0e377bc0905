"""The ``frames`` stage: posed bodies, LBS transforms and GT scans per frame, from the subject's source
(``pipeline.sources.demo`` or ``pipeline.sources.resynth``); the layout of the frames artifact."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.engine.cache import Artifact, StageContext
from pipeline.io import atomic_write_bytes, load_npz, npz_bytes, read_json, save_npz, save_png, write_json
from pipeline.sources.frames_contract import frame_path

# ---------------------------------------------------------------------------------------------------------- frames


def frames_index(art: Artifact) -> dict[str, Any]:
    """index.json: {"frames": [{id, sequence, split, canonical_distance}], "canonical_frame": id, ...}."""
    return read_json(art.file("index.json"))


def load_frame(art: Artifact, frame_id: int) -> dict[str, np.ndarray]:
    return load_npz(frame_path(art.path, frame_id))


# Per-process state of the per-frame jobs, set by `_init_worker` (the map's initializer): a forked worker inherits
# it from the parent without a copy, a Ray worker receives it once per map (not once per frame).
_WORKER: dict[str, Any] = {}


def _init_worker(state: dict[str, Any]) -> None:
    _WORKER.clear()
    _WORKER.update(state)


_SHEET_KEYS = ("scan_vertices", "scan_faces", "scan_face_label")


def _packed(
    fid: int, arrays: dict[str, np.ndarray], sheet_ids: set[int]
) -> tuple[int, bytes, float, dict[str, np.ndarray] | None]:
    """(frame id, the frame's npz bytes, its clearance, its contact-sheet arrays or None): what the stage keeps."""
    sheet = {k: arrays[k] for k in _SHEET_KEYS} if fid in sheet_ids else None
    return fid, npz_bytes(arrays), float(arrays["clearance"][0]), sheet


def _frame_job(job: tuple[int, np.ndarray, int]) -> tuple[int, bytes, float, dict[str, np.ndarray] | None]:
    from pipeline.sources.demo.scan import build_frame

    fid, pose, seed = job
    w = _WORKER
    arrays = build_frame(w["model"], w["body"], pose, w["garment"], w["n_scan"], seed, w["scan"])
    # compressed here, in the worker: deflating the frames one by one in the parent took as long as building them
    return _packed(fid, arrays, w["sheet_ids"])


def run_frames(ctx: StageContext) -> dict[str, Any]:
    """The frames of the subject's source (``pipeline.sources.registry``)."""
    from pipeline.sources.registry import resolve, source_of

    return resolve(source_of(ctx.params).frames)(ctx)  # type: ignore[no-any-return]


def run_demo_frames(ctx: StageContext) -> dict[str, Any]:
    """The demo source's frames: anny posed by the pose sequences, in procedural (or simulated) garments."""
    from pipeline.sources.demo.poses import canonical_distance, sequence_poses
    from pipeline.stages.body import body_model_for, load_body

    p = ctx.params
    body = load_body(ctx.inputs["body"])
    model = body_model_for(ctx.subject, ctx.cache.root)
    garment = p.garment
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
    sheet_ids = set(np.linspace(0, len(jobs) - 1, min(8, len(jobs))).round().astype(int).tolist())
    state = {
        "model": model,
        "body": body,
        "garment": garment,
        "n_scan": p.frames.scan_points,
        "scan": p.frames.scan,
        "sheet_ids": sheet_ids,
    }
    (ctx.out_dir / "frames").mkdir()
    clearances = {}
    sheet_frames = {}
    sim: dict[str, Any] = {}
    try:
        if garment.mode == "simulated":  # cloth simulated through the sequences (pipeline.sources.demo.sim_stage)
            from pipeline.sources.demo.sim_stage import checkpoint_dir, simulated_frames

            ck = checkpoint_dir(ctx.cache.root, p, ctx.stage.version, ctx.inputs["body"].key)
            frames, sim = simulated_frames(p, ctx.cache.root, ck, state, jobs, records, ctx.map)
            results = [_packed(fid_, arrays, sheet_ids) for fid_, arrays in frames]
        else:
            from pipeline.sources.demo.clearance import load_kernels

            load_kernels(ctx.status)  # here, once: the fork pool's workers inherit them
            labels = [f"frame {j[0]}" for j in jobs]
            results = ctx.map(_frame_job, jobs, _init_worker, (state,), labels=labels)
        for fid_, blob, clearance, sheet in results:
            atomic_write_bytes(frame_path(ctx.out_dir, fid_), blob)  # the bytes save_npz writes
            clearances[fid_] = clearance
            if sheet is not None:
                sheet_frames[fid_] = sheet
    finally:
        _WORKER.clear()
    train = [r for r in records if r["split"] == "train"] or records
    canonical = min(train, key=lambda r: (r["canonical_distance"], r["id"]))["id"]
    for r in records:
        r["clearance"] = round(clearances[r["id"]], 6)
        if r["id"] in sim.get("records", {}):
            r["cloth_quality"] = sim["records"][r["id"]]
    write_json(ctx.out_dir / "index.json", {"frames": records, "canonical_frame": canonical, "source": "demo"})
    from pipeline.sources.demo.scan import frames_contact_sheet

    save_png(ctx.out_dir / "contact.png", frames_contact_sheet([sheet_frames[i] for i in sorted(sheet_frames)]))
    return {
        "frames": len(records),
        "splits": {s: sum(r["split"] == s for r in records) for s in ("train", "test")},
        "canonical_frame": canonical,
        "min_clearance_m": round(min(clearances.values()), 6),
        **sim.get("stats", {}),
    }


def _resynth_job(rec: dict[str, Any]) -> tuple[int, dict[str, np.ndarray]]:
    from pipeline.sources.resynth.frames import load_resynth_frame, resynth_frame_arrays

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


def run_resynth_frames(ctx: StageContext) -> dict[str, Any]:
    """ReSynth frames: every npz of <root>/<subject>/{train,test}; the split is the folder's. FreeCloth's cut map is
    not part of the frames (bp_gt_label 255): the cutmap stage reads it, so editing it stales only what follows."""
    from pipeline.sources.resynth.frames import resynth_index
    from pipeline.stages.body import load_body

    spec = ctx.params.resynth
    body = load_body(ctx.inputs["body"])
    index = resynth_index(spec.root, spec.subject, n_vertices=len(body["canonical_vertices"]))
    state = {"body": body, "root": str(spec.root), "gt": None, "canonical": index["canonical_frame"]}
    (ctx.out_dir / "frames").mkdir()
    try:
        labels = [f"frame {r['id']}" for r in index["frames"]]
        for fid, arrays in ctx.map(_resynth_job, index["frames"], _init_worker, (state,), labels=labels):
            save_npz(frame_path(ctx.out_dir, fid), **arrays)
    finally:
        _WORKER.clear()
    write_json(ctx.out_dir / "index.json", {**index, "source": "resynth"})
    from pipeline.sources.demo.scan import frames_contact_sheet

    c = index["canonical_frame"]
    save_png(ctx.out_dir / "contact.png", frames_contact_sheet([load_npz(frame_path(ctx.out_dir, c))]))
    recs = index["frames"]
    return {
        "frames": len(recs),
        "splits": {s: sum(r["split"] == s for r in recs) for s in ("train", "test")},
        "canonical_frame": c,  # the nearest-canonical train frame
        "canonical_frame_file": recs[c]["file"],
    }
