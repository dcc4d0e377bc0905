"""Stage ``shards``: the hand-off to training as Parquet point tables, one frame per row group.

Layout of the artifact (per split ``train``/``test``)::

    subject.npz                      per-subject constants (canonical body, body points, cut map, the generator's
                                     condition sample sets leg_pool_face/leg_pool_bary and the legacy leg_ids)
    <split>/frames.parquet           one row per frame: frame, subject, split, sequence, pose, shard, row_group,
                                     crc_<table>_<column> (CRC-32 of that column's values in the frame's row group)
                                     and, for parametric bodies, bones (J x 3 x 4 LBS bone transforms: with the
                                     skinning weights of subject.npz they give every vertex transform, so training
                                     can skip the per-vertex table)
    <split>/body-<k>.parquet         one row per body point per frame: frame, xyz, normal, transform (3x4), gt_label
    <split>/verts-<k>.parquet        one row per body vertex per frame: frame, xyz, transform (3x4)
    <split>/scan-<k>.parquet         one row per GT scan point per frame: frame, xyz, normal, label

Each vector is stored as flat non-null float32 columns, one per component (``xyz_0, xyz_1, xyz_2``; ``transform_0``
… ``transform_11``, row-major 3 x 4: shard schema 3, ``shards_format``), which pyarrow decodes faster than the
fixed-size lists of schema 2 (benchmarks/loader.py). Row group ``g`` of ``body-<k>``, ``verts-<k>`` and ``scan-<k>``
hold the same frame. Scan floats are plain and uncompressed; vertex floats lz4, body floats zstd, both with
byte-stream split. Any Parquet reader (pyarrow, DuckDB, Polars) reads them with no freecloth code.

Integrity: page checksums (written) and per-row-group column CRCs (verified on every read), ``shards_format``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.engine.cache import StageContext
from pipeline.io import fsync_dir, load_npz, save_npz, write_json
from pipeline.stages.shards_format import (
    CHECKED_COLUMNS,
    CONTENT_CRC,
    SCHEMA_VERSION,
    TABLES,
    WIDTHS,
    column_values,
    content_crc32,
    crc_column,
    leaf_arrays,
    leaf_names,
    table_schema,
    values_crc32,
)

# Scan floats barely compress: lz4 with byte-stream split saved 7 % on a 40k-point frame (0.97 -> 0.91 MB) and its
# decode cost 0.17 ms of a 1.0 ms read (zstd: 0.86 MB, slower still); training reads the scan every step, so its
# floats are stored plain and uncompressed. The vertex table (read every step on the ReSynth path) compresses 2.7x
# with lz4 + byte-stream split (0.30 vs 0.80 MB per anny frame) for 0.3 ms of decode: it keeps them. The body table,
# which training does not read, keeps zstd.
CODECS = {"body": "zstd", "verts": "lz4", "scan": "lz4"}  # frame / label columns and compressed floats
RAW_FLOATS = {"scan"}


def _fsl(a: np.ndarray, width: int) -> pa.FixedSizeListArray:
    """(R, width) float32 -> fixed_size_list<float32>[width] without copying."""
    flat = pa.array(np.ascontiguousarray(a, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, width)


def frame_values(arrays: Mapping[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """One frame's point tables as stored and checksummed: table -> column -> `column_values` (vectors (R, width)
    float32, transforms as their top 3 x 4 rows, labels (R,) uint8).

    arrays: body_xyz (N,3), body_normal (N,3), body_transform (N,4,4), body_gt_label (N,), verts_xyz (V,3),
    verts_transform (V,4,4), scan_xyz (S,3), scan_normal (S,3), scan_label (S,).
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    for t in TABLES:
        out[t] = {}
        for c in CHECKED_COLUMNS[t]:
            v = np.asarray(arrays[f"{t}_{c}"])
            out[t][c] = column_values(c, v[:, :3, :] if c == "transform" else v)
    return out


def frame_tables(frame: int, values: Mapping[str, Mapping[str, np.ndarray]], subject: str) -> dict[str, pa.Table]:
    """`frame_values` output -> one Arrow table per point table: frame, then every column's leaves (schema 3)."""
    tables = {}
    for t, cols in values.items():
        n = len(next(iter(cols.values())))
        arrs = [pa.array(np.full(n, frame, np.int32))]
        arrs += [a for c in CHECKED_COLUMNS[t] for a in leaf_arrays(c, cols[c])]
        tables[t] = pa.Table.from_arrays(arrs, schema=table_schema(t, subject))
    return tables


def writer(path: Path, table: str, subject: str) -> pq.ParquetWriter:
    leaves = [leaf for c in CHECKED_COLUMNS[table] if c in WIDTHS for leaf in leaf_names(c)]
    schema = table_schema(table, subject)
    return pq.ParquetWriter(
        path,
        schema,
        compression={
            name: "none" if table in RAW_FLOATS and name in leaves else CODECS[table] for name in schema.names
        },
        compression_level=3 if CODECS[table] == "zstd" else None,
        use_dictionary=["frame", "gt_label", "label"],
        column_encoding={leaf: "PLAIN" if table in RAW_FLOATS else "BYTE_STREAM_SPLIT" for leaf in leaves},
        write_statistics=["frame"],
        write_page_index=False,
        write_page_checksum=True,
    )


def transforms_3x4_to_4x4(t: np.ndarray) -> np.ndarray:
    """(R, 12) or (R, 3, 4) float32 -> (R, 4, 4) with the affine bottom row."""
    t = np.asarray(t, np.float32).reshape(-1, 3, 4)
    out = np.zeros((len(t), 4, 4), np.float32)
    out[:, :3] = t
    out[:, 3, 3] = 1.0
    return out


# ---------------------------------------------------------------------------------------------------------- writing


@contextlib.contextmanager
def _naming(path: Path) -> Iterator[None]:
    """pyarrow's write errors (a full disk) carry no file name: add it, so the CLI's one line names the file."""
    try:
        yield
    except OSError as e:
        if e.filename is None:
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise


def _write_shard(
    d: Path,
    k: int,
    subject: str,
    frames: Sequence[dict],
    load_frame_arrays: Callable[[dict], Mapping[str, np.ndarray]],
    index: dict[str, list],
    rows: dict[str, int],
    advance: Callable[[], None],
) -> None:
    """Shard k of a split: one row group per frame in each table; appends the frames' rows to `index`."""
    paths = {t: d / f"{t}-{k:03d}.parquet" for t in TABLES}
    with _naming(d):
        writers = {t: writer(paths[t], t, subject) for t in TABLES}
    try:
        for g, rec in enumerate(frames):
            arrays = load_frame_arrays(rec)
            values = frame_values(arrays)
            for t, tab in frame_tables(rec["id"], values, subject).items():
                with _naming(paths[t]):
                    writers[t].write_table(tab, row_group_size=len(tab))
                rows[t] += len(tab)
                for c in CHECKED_COLUMNS[t]:
                    index[crc_column(t, c)].append(values_crc32(values[t][c]))
            index["frame"].append(rec["id"])
            index["sequence"].append(rec["sequence"])
            index["pose"].append(np.asarray(arrays["pose"], np.float32))
            if "bones" in arrays:
                index["bones"].append(np.asarray(arrays["bones"], np.float32)[:, :3, :].reshape(-1))
            index["shard"].append(k)
            index["row_group"].append(g)
            advance()
    finally:
        for t, w in writers.items():
            with _naming(paths[t]):
                w.close()


def _frames_table(split: str, subject: str, index: dict[str, list]) -> pa.Table:
    n = len(index["frame"])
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
    for t in TABLES:
        for c in CHECKED_COLUMNS[t]:
            cols[crc_column(t, c)] = pa.array(index[crc_column(t, c)], pa.uint32())
    ftab = pa.table(cols)
    meta = {
        "freecloth.schema_version": SCHEMA_VERSION,
        "freecloth.table": "frames",
        "freecloth.subject": subject,
        CONTENT_CRC: str(content_crc32(ftab)),
    }
    return ftab.replace_schema_metadata(meta)


def write_split(
    out_dir: Path,
    split: str,
    subject: str,
    frames: list[dict],
    load_frame_arrays: Callable[[dict], Mapping[str, np.ndarray]],
    frames_per_shard: int,
    advance: Callable[[], None] = lambda: None,
) -> dict[str, int]:
    """Write the split's shards; returns row counts per table. frames: records with id, sequence, pose."""
    d = out_dir / split
    d.mkdir(parents=True, exist_ok=True)
    rows = dict.fromkeys(TABLES, 0)
    index: dict[str, list] = {"frame": [], "sequence": [], "pose": [], "shard": [], "row_group": [], "bones": []}
    index.update({crc_column(t, c): [] for t in TABLES for c in CHECKED_COLUMNS[t]})
    for start in range(0, len(frames), frames_per_shard):
        chunk = frames[start : start + frames_per_shard]
        _write_shard(d, start // frames_per_shard, subject, chunk, load_frame_arrays, index, rows, advance)
    if not index["frame"]:
        raise ValueError(f"split '{split}' has no frames")
    ftab = _frames_table(split, subject, index)
    with _naming(d / "frames.parquet"):
        pq.write_table(ftab, d / "frames.parquet", compression="zstd", write_page_checksum=True)
    fsync_dir(d)
    rows["frames"] = len(ftab)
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


LEG_POOL_SETS = 16  # condition sample sets per subject (model.net.condition: one drawn per training item)


def leg_condition_pool(
    vertices: np.ndarray, faces: np.ndarray, vertex_parts: np.ndarray, per_part: int, n_sets: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """`n_sets` sets of `per_part` points on each of the 4 leg parts (LEG_PARTS order), area-uniform on the canonical
    surface of the part and distinct (continuous barycentrics), drawn once per subject.

    A point belongs to the part its nearest corner belongs to (`pipeline.body.parts.point_parts`, the rule of the
    body points' labels): points are drawn area-uniformly on the triangles touching the part and kept if labelled so.
    vertices: (V, 3), faces: (F, 3), vertex_parts: (V,) -> (face (n_sets, 4, per_part) int32, bary (n_sets, 4,
    per_part, 3) float32), each set sorted by face id. Deterministic for a seed.
    """
    from pipeline.body.geometry import sample_surface
    from pipeline.body.parts import LEG_PARTS, point_parts

    rng = np.random.default_rng(seed)
    faces = np.asarray(faces)
    corner_parts = np.asarray(vertex_parts)[faces]
    face_out = np.empty((n_sets, len(LEG_PARTS), per_part), np.int32)
    bary_out = np.empty((n_sets, len(LEG_PARTS), per_part, 3), np.float32)
    for j, part in enumerate(LEG_PARTS):
        touching = np.flatnonzero((corner_parts == int(part)).any(axis=1))
        if len(touching) == 0:
            raise ValueError(f"no body triangles on leg part {part.name}")
        for k in range(n_sets):
            got_f: list[np.ndarray] = []
            got_b: list[np.ndarray] = []
            n_have = 0
            while n_have < per_part:
                smp = sample_surface(vertices, faces[touching], 2 * per_part, rng)
                f = touching[smp.face]
                keep = point_parts(vertex_parts, faces, f, smp.bary) == int(part)
                got_f.append(f[keep])
                got_b.append(smp.bary[keep])
                n_have += int(keep.sum())
            f_all, b_all = np.concatenate(got_f)[:per_part], np.concatenate(got_b)[:per_part]
            order = np.argsort(f_all, kind="stable")
            face_out[k, j], bary_out[k, j] = f_all[order], b_all[order]
    return face_out, bary_out


class _FrameArrays:
    """Per-frame arrays for `frame_tables` from the frames artifact (see `run_shards`); with a parametric body model
    also the frame's bone transforms, checked against the stored vertex transforms (max error in `lbs_error`)."""

    def __init__(self, ctx: StageContext, body: dict[str, np.ndarray]) -> None:
        from pipeline.stages.body import body_model_for

        self.frames_art, self.body, self.bp = ctx.inputs["frames"], body, _bp(body)
        self.normals = getattr(ctx.params, "body_normals", "vertex")  # posed normals of the kind body.normals names
        self.model = None
        self.skin: dict[str, np.ndarray] = {}
        from pipeline.sources.registry import source_of

        if source_of(ctx.subject).parametric_body:  # per-frame bones + skinning replace (V, 4, 4) reads
            self.model = body_model_for(ctx.subject, ctx.cache.root)
            self.skin = {"skin_indices": self.model.skin_indices, "skin_weights": self.model.skin_weights}
        # ReSynth: FreeCloth's cut map comes through the cutmap artifact (the frames carry 255, see the frames stage)
        official = load_npz(ctx.inputs["cutmap"].file("cutmap.npz")).get("official_labels")
        self.gt = None if official is None else np.asarray(official, dtype=np.uint8)
        self.lbs_error = 0.0
        self.blend_max, self.blend_sum, self.blend_n = 0.0, 0.0, 0  # plain LBS blend vs posed surface (stage stat)

    def __call__(self, rec: dict[str, Any]) -> dict[str, np.ndarray]:
        from pipeline.body.points import lbs_blend_error, point_normals, point_transforms
        from pipeline.stages.frames import load_frame

        body, faces = self.body, self.body["faces"]
        f = load_frame(self.frames_art, rec["id"])
        t = point_transforms(f["vertex_transforms"], faces, self.bp, canonical_vertices=body["canonical_vertices"])
        err = lbs_blend_error(f["vertex_transforms"], faces, self.bp, body["canonical_vertices"])
        self.blend_max = max(self.blend_max, float(err.max(initial=0.0)))
        self.blend_sum, self.blend_n = self.blend_sum + float(err.astype(np.float64).sum()), self.blend_n + err.size
        verts = f["posed_vertices"]
        xyz = np.einsum("nij,nj->ni", t[:, :3, :3], body["bp_canonical"]) + t[:, :3, 3]
        out = {
            "pose": f["pose"],
            "body_xyz": xyz.astype(np.float32),
            "body_normal": point_normals(verts, faces, self.bp, self.normals),
            "body_transform": t,
            "body_gt_label": f["bp_gt_label"] if self.gt is None else self.gt,
            "verts_xyz": verts,
            "verts_transform": f["vertex_transforms"],
            "scan_xyz": f["scan_points"],
            "scan_normal": f["scan_normals"],
            "scan_label": f["scan_label"],
        }
        if self.model is not None:
            b = self.model.forward_kinematics(out["pose"][None])[0].astype(np.float32)  # (J, 4, 4)
            tv = np.einsum("vk,vkij->vij", self.skin["skin_weights"], b[self.skin["skin_indices"]])
            self.lbs_error = max(self.lbs_error, float(np.abs(tv[:, :3] - out["verts_transform"][:, :3]).max()))
            out["bones"] = b
        return out


def _write_subject(ctx: StageContext, body: dict[str, np.ndarray], skin: dict[str, np.ndarray]) -> dict[str, int]:
    """subject.npz (per-subject constants) and subject.json; returns the cut-map label counts."""
    cut_art = ctx.inputs["cutmap"]
    labels = load_npz(cut_art.file("cutmap.npz"))["labels"]
    pool_face, pool_bary = leg_condition_pool(
        body["canonical_vertices"], body["faces"], body["vertex_parts"], ctx.params.leg_samples, LEG_POOL_SETS, seed=0
    )
    save_npz(
        ctx.out_dir / "subject.npz",
        canonical_vertices=body["canonical_vertices"],
        faces=body["faces"],
        vertex_normals=body["vertex_normals"],
        vertex_parts=body["vertex_parts"],
        bp_face=body["bp_face"],
        bp_bary=body["bp_bary"],
        bp_pixel=body["bp_pixel"],
        bp_canonical=body["bp_canonical"],
        bp_normal=body["bp_normal"],
        bp_part=body["bp_part"],
        cutmap=labels,
        leg_ids=leg_condition_ids(body["bp_part"], ctx.params.leg_samples, seed=0),
        leg_pool_face=pool_face,
        leg_pool_bary=pool_bary,
        **skin,
    )
    return {str(k): int((labels == k).sum()) for k in (0, 1, 2)}


def run_shards(ctx: StageContext) -> dict[str, Any]:
    from pipeline.stages.body import load_body
    from pipeline.stages.frames import frames_index

    body = load_body(ctx.inputs["body"])
    index = frames_index(ctx.inputs["frames"])
    arrays_of = _FrameArrays(ctx, body)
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
            ctx.params.frames_per_shard,
            advance=lambda: ctx.reporter.stage_advance(ctx.stage.name),
        )
    counts = _write_subject(ctx, body, arrays_of.skin)
    write_json(
        ctx.out_dir / "subject.json",
        {
            "subject": ctx.subject.id,
            "cutmap_key": ctx.inputs["cutmap"].key,
            "counts": counts,
            "splits": list(rows),
            "garment": ctx.params.garment,  # sizes the generator (model.train.config.generated_points)
        },
    )
    stats: dict[str, Any] = {"rows": rows, "cutmap_counts": counts}
    # what the body points' translation correction removes: the plain barycentric LBS blend T_i [p_c, 1] vs the
    # posed surface point, over all body points of all frames, metres
    n = max(arrays_of.blend_n, 1)
    stats["lbs_blend_error_m"] = {"mean": arrays_of.blend_sum / n, "max": arrays_of.blend_max}
    if arrays_of.model is not None:  # the bones column must reproduce the stored vertex transforms
        stats["bones_lbs_max_error"] = arrays_of.lbs_error
    return stats


def _bp(body: dict[str, np.ndarray]) -> Any:
    from pipeline.body.arrays import body_points_of

    return body_points_of(body)
