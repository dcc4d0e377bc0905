"""The on-disk format of the ``shards`` artifact (layout: ``pipeline.stages.shards``): table schemas, checksums and
verified reading. Pure pyarrow + numpy; the writer is ``pipeline.stages.shards``, the reader ``model.train.data``.

Columns (schema 3): every per-point vector is stored as flat, non-null float32 columns, one per component
(``xyz`` -> ``xyz_0, xyz_1, xyz_2``; ``transform`` (3 x 4, row-major) -> ``transform_0 … transform_11``), because
pyarrow decodes a flat non-null column faster than a ``fixed_size_list`` one (no repetition or definition levels;
benchmarks/loader.py's profile prints the "shard read" CPU ms per frame). Readers see the vectors again as (R, width)
arrays (`read_row_group`). Schema 2 (fixed-size lists) and older are refused with a one-line error naming the file
and the field and saying what to re-run (the stage version moved with the schema, so a re-run rebuilds the shards).

Integrity: each row group's columns are checked on every read against the CRC-32 of their decoded (R, width) C-order
values recorded in ``frames.parquet``, whose own columns are covered by ``freecloth.content_crc32`` in its key-value
metadata (and by page checksums, verified when it is read). That check is end to end: it catches a damaged page as
well as a damaged footer or page header that changes what is decoded (a flipped type, offset or name), which Parquet's
page checksums miss. Every page of a shard still carries its CRC-32 (for other Parquet readers, and for
``open_shard(..., pages=True)``); the training reader does not verify them a second time: on a 40k-point scan frame
that costs 0.35 ms of a 1.5 ms read and finds nothing the column CRCs do not (tests/test_shards.py flips bytes
everywhere). A corrupt file is an ``ArtifactError`` naming the file (and row group and column), never a silent wrong
read.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import ArtifactError

SCHEMA_VERSION = "3"  # 2: page checksums + per-row-group column CRCs in frames.parquet; 3: flat component columns
TABLES = ("body", "verts", "scan")
# The (logical) columns a reader may ask for; each has a CRC-32 per frame in frames.parquet.
CHECKED_COLUMNS = {
    "body": ("xyz", "normal", "transform", "gt_label"),
    "verts": ("xyz", "transform"),
    "scan": ("xyz", "normal", "label"),
}
# Float vector columns and their number of components, each stored as its own float32 column (`leaf_names`).
WIDTHS = {"xyz": 3, "normal": 3, "transform": 12}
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


def leaf_names(column: str) -> list[str]:
    """The stored columns of a logical column: ``xyz`` -> ``xyz_0, xyz_1, xyz_2``; a label column is itself."""
    return [f"{column}_{k}" for k in range(WIDTHS[column])] if column in WIDTHS else [column]


def leaf_type(column: str) -> pa.DataType:
    return pa.float32() if column in WIDTHS else pa.uint8()


def table_schema(table: str, subject: str) -> pa.Schema:
    """frame (int32), then each column of CHECKED_COLUMNS[table] as its leaves; all non-null (no definition levels
    to decode)."""
    fields = [pa.field("frame", pa.int32(), nullable=False)]
    for c in CHECKED_COLUMNS[table]:
        fields += [pa.field(leaf, leaf_type(c), nullable=False) for leaf in leaf_names(c)]
    meta = {"freecloth.schema_version": SCHEMA_VERSION, "freecloth.table": table, "freecloth.subject": subject}
    return pa.schema(fields, metadata=meta)


def column_values(column: str, values: np.ndarray) -> np.ndarray:
    """A logical column's values as stored and checksummed: vectors (R, width) float32 C order, labels (R,) uint8."""
    if column in WIDTHS:
        return np.ascontiguousarray(np.asarray(values, np.float32).reshape(len(values), WIDTHS[column]))
    return np.ascontiguousarray(values, np.uint8)


def leaf_arrays(column: str, values: np.ndarray) -> list[pa.Array]:
    """`column_values` output -> one Arrow array per leaf (a contiguous copy of each component)."""
    if values.ndim == 1:
        return [pa.array(values)]
    return [pa.array(np.ascontiguousarray(values[:, k])) for k in range(values.shape[1])]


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
        was = " (fixed-size-list vectors)" if version == "2" else ""
        raise ArtifactError(
            f"{path}: shard schema version {version}{was} != {SCHEMA_VERSION} (field freecloth.schema_version): "
            f"re-run `freecloth preprocess subject {kv.get('freecloth.subject', 'ID')} --force shards`"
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


def open_shard(path: Path, table: str, pages: bool = False) -> pq.ParquetFile:
    """A point shard opened for verified reads with `read_row_group` (memory-mapped; `pages`: also verify the page
    checksums, a second check of what the column CRCs cover, see the module docstring)."""
    check_schema(path, table)
    try:
        return pq.ParquetFile(path, memory_map=True, page_checksum_verification=pages)
    except READ_ERRORS as e:
        raise ArtifactError(f"{path}: corrupt or truncated Parquet shard ({_one_line(e)})") from None


def read_row_group(
    pf: pq.ParquetFile, path: Path, group: int, table: str, columns: Sequence[str], crcs: Mapping[str, int]
) -> dict[str, np.ndarray]:
    """Row group `group` of a shard opened with `open_shard`: column -> values, vectors (R, width) float32 (one copy
    from the Arrow buffers, assembled from the leaves), labels (R,) (zero-copy); all read-only.

    Each leaf must have its written type and each column the CRC-32 `crcs[column]` recorded in frames.parquet;
    anything else (a failed page checksum, a damaged footer, a frame of the wrong row group) is an ArtifactError
    naming the file, row group and column.
    """
    leaves = {c: leaf_names(c) for c in columns}
    try:  # one thread: the loader's parallelism is its worker processes
        tab = pf.read_row_group(group, columns=[x for c in columns for x in leaves[c]], use_threads=False)
    except READ_ERRORS as e:
        raise ArtifactError(f"{path}: unreadable row group {group} ({_one_line(e)})") from None
    out = {}
    for c in columns:
        want = leaf_type(c)
        for leaf in leaves[c]:
            if leaf not in tab.column_names or not tab.schema.field(leaf).type.equals(want):
                got = tab.schema.field(leaf).type if leaf in tab.column_names else "missing"
                raise ArtifactError(f"{path}: row group {group}: column '{leaf}': {got}, expected {want}")
        try:
            parts = [values_of(tab[leaf]) for leaf in leaves[c]]
        except READ_ERRORS as e:
            raise ArtifactError(f"{path}: row group {group}: column '{c}': unreadable ({_one_line(e)})") from None
        if c in WIDTHS:
            v = np.empty((tab.num_rows, len(parts)), np.float32)
            for k, p in enumerate(parts):
                v[:, k] = p
            v.flags.writeable = False  # as the zero-copy label views: items may be shared (frame cache)
        else:
            v = parts[0]
        if values_crc32(v) != crcs[c]:
            raise ArtifactError(f"{path}: row group {group}: column '{c}': checksum mismatch (corrupt shard)")
        out[c] = v
    return out
