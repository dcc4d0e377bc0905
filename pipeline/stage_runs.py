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
    model = body_model_for(p, ctx.cache.root)
    arrays = build_body_arrays(model, resolution=p.body.uv_resolution)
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
        "faces_with_points": int(len(np.unique(arrays["bp_face"]))),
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
        t = point_transforms(f["vertex_transforms"], faces, bp)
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
            arrays_of,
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
        bp_canonical=body["bp_canonical"],
        bp_normal=body["bp_normal"],
        bp_part=body["bp_part"],
        cutmap=labels,
        leg_ids=leg_condition_ids(body["bp_part"], p.leg_samples, seed=0),
    )
    counts = {str(k): int((labels == k).sum()) for k in (0, 1, 2)}
    write_json(
        ctx.out_dir / "subject.json",
        {"subject": ctx.subject.id, "cutmap_key": cut_art.key, "counts": counts, "splits": list(rows)},
    )
    return {"rows": rows, "cutmap_counts": counts}


def _bp(body: dict[str, np.ndarray]) -> Any:
    from .body import body_points_of

    return body_points_of(body)
