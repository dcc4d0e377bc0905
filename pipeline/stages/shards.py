"""Stage ``shards``: the hand-off to training as Parquet point tables, one frame per row group.

Layout of the artifact (per split ``train``/``test``)::

    subject.npz                      per-subject constants (canonical body, body points, cut map, leg condition ids)
    <split>/frames.parquet           one row per frame: frame, subject, split, sequence, pose, shard, row_group and,
                                     for parametric bodies, bones (J x 3 x 4 LBS bone transforms: with the skinning
                                     weights of subject.npz they give every vertex transform, so training can skip
                                     the per-vertex table)
    <split>/body-<k>.parquet         one row per body point per frame: frame, xyz, normal, transform (3x4), gt_label
    <split>/verts-<k>.parquet        one row per body vertex per frame: frame, xyz, transform (3x4)
    <split>/scan-<k>.parquet         one row per GT scan point per frame: frame, xyz, normal, label

Row group ``g`` of ``body-<k>``, ``verts-<k>`` and ``scan-<k>`` hold the same frame. Float leaves are zstd (scan: lz4)
with byte-stream split (set on the leaf path, e.g. ``xyz.list.element``: the bare column name is silently ignored). Any
Parquet reader (pyarrow, DuckDB, Polars) reads them with no freecloth code.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.engine.cache import StageContext
from pipeline.engine.io import fsync_dir, load_npz, save_npz, write_json
from pipeline.errors import ArtifactError

SCHEMA_VERSION = "1"
TABLES = ("body", "verts", "scan")
# Scan floats barely compress (0.86 vs 0.96 MB/frame with zstd) but zstd costs ~1.6x the decode time of lz4 on
# them; body and vertex transforms compress 3x, so they keep zstd.
CODECS = {"body": "zstd", "verts": "zstd", "scan": "lz4"}
FLOAT_COLUMNS = {"body": ("xyz", "normal", "transform"), "verts": ("xyz", "transform"), "scan": ("xyz", "normal")}


def _fsl(a: np.ndarray, width: int) -> pa.FixedSizeListArray:
    """(R, width) float32 -> fixed_size_list<float32>[width] without copying."""
    flat = pa.array(np.ascontiguousarray(a, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, width)


def table_schema(table: str, subject: str) -> pa.Schema:
    f32 = pa.float32()
    fields = {
        "body": [
            ("frame", pa.int32()),
            ("xyz", pa.list_(f32, 3)),
            ("normal", pa.list_(f32, 3)),
            ("transform", pa.list_(f32, 12)),
            ("gt_label", pa.uint8()),
        ],
        "verts": [("frame", pa.int32()), ("xyz", pa.list_(f32, 3)), ("transform", pa.list_(f32, 12))],
        "scan": [("frame", pa.int32()), ("xyz", pa.list_(f32, 3)), ("normal", pa.list_(f32, 3)), ("label", pa.uint8())],
    }[table]
    meta = {"freecloth.schema_version": SCHEMA_VERSION, "freecloth.table": table, "freecloth.subject": subject}
    return pa.schema(fields, metadata=meta)


def frame_tables(frame: int, arrays: Mapping[str, np.ndarray], subject: str) -> dict[str, pa.Table]:
    """One frame's point tables.

    arrays: body_xyz (N,3), body_normal (N,3), body_transform (N,4,4), body_gt_label (N,), verts_xyz (V,3),
    verts_transform (V,4,4), scan_xyz (S,3), scan_normal (S,3), scan_label (S,).
    """
    n, v, s = len(arrays["body_xyz"]), len(arrays["verts_xyz"]), len(arrays["scan_xyz"])

    def fr(k: int) -> pa.Array:
        return pa.array(np.full(k, frame, np.int32))

    cols = {
        "body": [
            fr(n),
            _fsl(arrays["body_xyz"], 3),
            _fsl(arrays["body_normal"], 3),
            _fsl(arrays["body_transform"][:, :3, :].reshape(n, 12), 12),
            pa.array(np.asarray(arrays["body_gt_label"], np.uint8)),
        ],
        "verts": [fr(v), _fsl(arrays["verts_xyz"], 3), _fsl(arrays["verts_transform"][:, :3, :].reshape(v, 12), 12)],
        "scan": [
            fr(s),
            _fsl(arrays["scan_xyz"], 3),
            _fsl(arrays["scan_normal"], 3),
            pa.array(np.asarray(arrays["scan_label"], np.uint8)),
        ],
    }
    return {t: pa.Table.from_arrays(c, schema=table_schema(t, subject)) for t, c in cols.items()}


def writer(path: Path, table: str, subject: str) -> pq.ParquetWriter:
    leaves = [f"{c}.list.element" for c in FLOAT_COLUMNS[table]]
    return pq.ParquetWriter(
        path,
        table_schema(table, subject),
        compression=CODECS[table],
        compression_level=3 if CODECS[table] == "zstd" else None,
        use_dictionary=["frame", "gt_label", "label"],
        column_encoding={leaf: "BYTE_STREAM_SPLIT" for leaf in leaves},
        write_statistics=["frame"],
        write_page_index=False,
    )


def transforms_3x4_to_4x4(t: np.ndarray) -> np.ndarray:
    """(R, 12) or (R, 3, 4) float32 -> (R, 4, 4) with the affine bottom row."""
    t = np.asarray(t, np.float32).reshape(-1, 3, 4)
    out = np.zeros((len(t), 4, 4), np.float32)
    out[:, :3] = t
    out[:, 3, 3] = 1.0
    return out


def check_schema(path: Path, expected_table: str | None = None) -> pq.FileMetaData:
    """Open a shard's footer; a truncated/corrupt file or an old schema is an ArtifactError naming the file."""
    try:
        meta = pq.read_metadata(path)
    except FileNotFoundError:
        raise ArtifactError(f"{path}: shard missing") from None
    except (pa.ArrowInvalid, OSError) as e:
        raise ArtifactError(f"{path}: corrupt or truncated Parquet shard ({e})") from None
    kv = {k.decode(): v.decode() for k, v in (meta.metadata or {}).items()}
    version = kv.get("freecloth.schema_version")
    if version != SCHEMA_VERSION:
        raise ArtifactError(
            f"{path}: shard schema version {version} != {SCHEMA_VERSION}: re-run `freecloth preprocess subject "
            f"{kv.get('freecloth.subject', 'ID')} --force shards`"
        )
    if expected_table and kv.get("freecloth.table") != expected_table:
        raise ArtifactError(f"{path}: holds table '{kv.get('freecloth.table')}', expected '{expected_table}'")
    return meta


def write_split(
    out_dir: Path,
    split: str,
    subject: str,
    frames: list[dict],
    load_frame_arrays,  # callable(frame_record) -> arrays for frame_tables
    frames_per_shard: int,
    advance=lambda: None,
) -> dict[str, int]:
    """Write the split's shards; returns row counts per table. frames: records with id, sequence, pose."""
    d = out_dir / split
    d.mkdir(parents=True, exist_ok=True)
    rows = dict.fromkeys(TABLES, 0)
    index: dict[str, list] = {"frame": [], "sequence": [], "pose": [], "shard": [], "row_group": [], "bones": []}
    for start in range(0, len(frames), frames_per_shard):
        k = start // frames_per_shard
        writers = {t: writer(d / f"{t}-{k:03d}.parquet", t, subject) for t in TABLES}
        try:
            for g, rec in enumerate(frames[start : start + frames_per_shard]):
                arrays = load_frame_arrays(rec)
                for t, tab in frame_tables(rec["id"], arrays, subject).items():
                    writers[t].write_table(tab, row_group_size=len(tab))
                    rows[t] += len(tab)
                index["frame"].append(rec["id"])
                index["sequence"].append(rec["sequence"])
                index["pose"].append(np.asarray(arrays["pose"], np.float32))
                if "bones" in arrays:
                    index["bones"].append(np.asarray(arrays["bones"], np.float32)[:, :3, :].reshape(-1))
                index["shard"].append(k)
                index["row_group"].append(g)
                advance()
        finally:
            for w in writers.values():
                w.close()
    n = len(index["frame"])
    if n == 0:
        raise ValueError(f"split '{split}' has no frames")
    cols = {
        "frame": pa.array(index["frame"], pa.int32()),
        "subject": pa.array([subject] * n, pa.string()),
        "split": pa.array([split] * n, pa.string()),
        "sequence": pa.array(index["sequence"], pa.string()),
        "pose": _fsl(np.stack(index["pose"]), len(index["pose"][0])),
        "shard": pa.array(index["shard"], pa.int16()),
        "row_group": pa.array(index["row_group"], pa.int16()),
    }
    if index["bones"]:
        if len(index["bones"]) != n:
            raise ValueError("bones: given for some frames only")
        cols["bones"] = _fsl(np.stack(index["bones"]), len(index["bones"][0]))
    ftab = pa.table(cols)
    meta = {"freecloth.schema_version": SCHEMA_VERSION, "freecloth.table": "frames", "freecloth.subject": subject}
    pq.write_table(ftab.replace_schema_metadata(meta), d / "frames.parquet", compression="zstd")
    fsync_dir(d)
    rows["frames"] = n
    return rows


# ----------------------------------------------------------------------------------------------------------- shards


def leg_condition_ids(bp_part: np.ndarray, per_part: int, seed: int) -> np.ndarray:
    """Indices of body points on each of the 4 leg parts (LEG_PARTS order), drawn once per subject.

    bp_part: (N,) uint8 -> (4, per_part) int32 (with replacement only if a part has fewer points).
    """
    from pipeline.body.parts import LEG_PARTS

    rng = np.random.default_rng(seed)
    out = []
    for part in LEG_PARTS:
        ids = np.flatnonzero(bp_part == int(part))
        if len(ids) == 0:
            raise ValueError(f"no body points on leg part {part.name}")
        out.append(np.sort(rng.choice(ids, per_part, replace=len(ids) < per_part)))
    return np.stack(out).astype(np.int32)


def run_shards(ctx: StageContext) -> dict[str, Any]:
    from pipeline.body.points import point_normals, point_transforms
    from pipeline.stages.body import body_model_for, load_body
    from pipeline.stages.frames import frames_index, load_frame
    from pipeline.stages.shards import write_split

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
    from pipeline.body.arrays import body_points_of

    return body_points_of(body)
