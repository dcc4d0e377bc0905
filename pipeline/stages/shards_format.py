"""The on-disk format of the ``shards`` artifact (layout: ``pipeline.stages.shards``): table schemas, checksums and
verified reading. Pure pyarrow + numpy; the writer is ``pipeline.stages.shards``, the reader ``model.train.data``.

Integrity (schema 2): every page carries a CRC-32 (Parquet page checksums), verified on read; they miss corruption
of the footer or page headers that changes what is decoded (a flipped type, offset or name), so each row group's
columns are also checked against the CRC-32 of their values recorded in ``frames.parquet``, whose own columns are
covered by ``freecloth.content_crc32`` in its key-value metadata. A corrupt file is an ``ArtifactError`` naming the
file (and row group and column), never a silent wrong read.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import ArtifactError

SCHEMA_VERSION = "2"  # 2: page checksums + per-row-group column CRCs in frames.parquet
TABLES = ("body", "verts", "scan")
# The columns a reader may ask for; each has a CRC-32 per frame in frames.parquet.
CHECKED_COLUMNS = {
    "body": ("xyz", "normal", "transform", "gt_label"),
    "verts": ("xyz", "transform"),
    "scan": ("xyz", "normal", "label"),
}
CONTENT_CRC = "freecloth.content_crc32"
# What a pyarrow read of a damaged file may raise (ArrowException covers ArrowInvalid/IOError/MemoryError/...).
READ_ERRORS = (pa.ArrowException, OSError, ValueError, KeyError, IndexError, TypeError, MemoryError)


def crc_column(table: str, column: str) -> str:
    """Name of the frames.parquet column holding the CRC-32 of `table`.`column` per frame, e.g. ``crc_scan_xyz``."""
    return f"crc_{table}_{column}"


def values_of(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """A numeric column's values as a flat numpy array: (R * width,) for fixed-size lists, else (R,); zero-copy for
    one chunk. Raises pyarrow's ArrowInvalid for nulls (never written: a damaged file)."""
    arr = col if isinstance(col, pa.Array) else (col.chunk(0) if col.num_chunks == 1 else col.combine_chunks())
    if pa.types.is_fixed_size_list(arr.type):
        arr = arr.flatten()
    return arr.to_numpy(zero_copy_only=True)


def values_crc32(values: np.ndarray) -> int:
    """CRC-32 of an array's bytes (C order); ~5 GB/s, i.e. ~0.2 ms for a 40k-point scan frame."""
    return zlib.crc32(np.ascontiguousarray(values).data)


def content_crc32(table: pa.Table) -> int:
    """CRC-32 over every column of a (small) table: names, then values (strings with their lengths)."""
    crc = 0
    for name in sorted(table.column_names):
        crc = zlib.crc32(name.encode(), crc)
        col = table[name]
        if pa.types.is_string(col.type):
            for s in col.to_pylist():
                b = s.encode() if s is not None else b"\xff"
                crc = zlib.crc32(len(b).to_bytes(8, "little") + b, crc)
        else:
            crc = zlib.crc32(np.ascontiguousarray(values_of(col)).data, crc)
    return crc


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


# ---------------------------------------------------------------------------------------------------------- reading


def check_schema(path: Path, expected_table: str | None = None) -> pq.FileMetaData:
    """Open a shard's footer; a truncated/corrupt file or an old schema is an ArtifactError naming the file."""
    try:
        meta = pq.read_metadata(path)
    except FileNotFoundError:
        raise ArtifactError(f"{path}: shard missing") from None
    except READ_ERRORS as e:
        raise ArtifactError(f"{path}: corrupt or truncated Parquet shard ({_one_line(e)})") from None
    kv = {k.decode(errors="replace"): v.decode(errors="replace") for k, v in (meta.metadata or {}).items()}
    version = kv.get("freecloth.schema_version")
    if version != SCHEMA_VERSION:
        raise ArtifactError(
            f"{path}: shard schema version {version} != {SCHEMA_VERSION}: re-run `freecloth preprocess subject "
            f"{kv.get('freecloth.subject', 'ID')} --force shards`"
        )
    if expected_table and kv.get("freecloth.table") != expected_table:
        raise ArtifactError(f"{path}: holds table '{kv.get('freecloth.table')}', expected '{expected_table}'")
    return meta


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text[:200] + ("..." if len(text) > 200 else "")


def _frames_types(tables: Sequence[str]) -> dict[str, pa.DataType]:
    types = {"frame": pa.int32(), "sequence": pa.string(), "shard": pa.int16(), "row_group": pa.int16()}
    types.update({crc_column(t, c): pa.uint32() for t in tables for c in CHECKED_COLUMNS[t]})
    return types


def read_frames_index(path: Path, tables: Sequence[str] = TABLES) -> pa.Table:
    """A split's frames.parquet, verified (footer and schema version, page checksums, column types, content CRC).

    tables: the point tables whose CRC columns must be present. Returns the Arrow table (one row per frame).
    """
    meta = check_schema(path, "frames")
    try:
        ft = pq.read_table(path, page_checksum_verification=True)
    except READ_ERRORS as e:
        raise ArtifactError(f"{path}: corrupt frames index ({_one_line(e)})") from None
    for name, typ in _frames_types(tables).items():
        if name not in ft.column_names:
            raise ArtifactError(f"{path}: column '{name}' missing")
        if not ft.schema.field(name).type.equals(typ):
            raise ArtifactError(f"{path}: column '{name}': type {ft.schema.field(name).type}, expected {typ}")
    kv = {k.decode(errors="replace"): v.decode(errors="replace") for k, v in (meta.metadata or {}).items()}
    try:
        ok = kv.get(CONTENT_CRC) == str(content_crc32(ft))
    except READ_ERRORS:
        ok = False
    if not ok:
        raise ArtifactError(f"{path}: content checksum mismatch (corrupt frames index)")
    return ft


def open_shard(path: Path, table: str) -> pq.ParquetFile:
    """A point shard opened for verified reads (memory-mapped, page checksums on)."""
    check_schema(path, table)
    try:
        return pq.ParquetFile(path, memory_map=True, page_checksum_verification=True)
    except READ_ERRORS as e:
        raise ArtifactError(f"{path}: corrupt or truncated Parquet shard ({_one_line(e)})") from None


def read_row_group(
    pf: pq.ParquetFile, path: Path, group: int, table: str, columns: Sequence[str], crcs: Mapping[str, int]
) -> dict[str, np.ndarray]:
    """Row group `group` of a shard opened with `open_shard`: column -> flat values (zero-copy, read-only).

    Each column must have its written type and the CRC-32 `crcs[column]` recorded in frames.parquet; anything else
    (a failed page checksum, a damaged footer, a frame of the wrong row group) is an ArtifactError naming the file,
    row group and column.
    """
    expected = table_schema(table, "")
    try:
        tab = pf.read_row_group(group, columns=list(columns))
    except READ_ERRORS as e:
        raise ArtifactError(f"{path}: unreadable row group {group} ({_one_line(e)})") from None
    out = {}
    for c in columns:
        if c not in tab.column_names or not tab.schema.field(c).type.equals(expected.field(c).type):
            got = tab.schema.field(c).type if c in tab.column_names else "missing"
            raise ArtifactError(f"{path}: row group {group}: column '{c}': {got}, expected {expected.field(c).type}")
        try:
            out[c] = values_of(tab[c])
        except READ_ERRORS as e:
            raise ArtifactError(f"{path}: row group {group}: column '{c}': unreadable ({_one_line(e)})") from None
        if values_crc32(out[c]) != crcs[c]:
            raise ArtifactError(f"{path}: row group {group}: column '{c}': checksum mismatch (corrupt shard)")
    return out
