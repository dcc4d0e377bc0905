"""Fuzzing the training reader on damaged shards: byte flips, truncation, appended junk, schema drift.

Invariant (tests/fuzzing.py): `ShardReader` gives exactly the frames that were written, or a one-line ArtifactError
naming the damaged file — never different data, never another exception.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fuzzing import assert_one_line, fuzz
from hypothesis import given
from hypothesis import strategies as st

from model.train.data import ShardReader
from pipeline.errors import FreeclothError
from pipeline.stages.shards import write_split

N, V, S, P = 40, 12, 30, 6


def _frame(i: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    t = np.tile(np.eye(4, dtype=np.float32), (N, 1, 1))
    t[:, :3, 3] = rng.normal(size=(N, 3))
    tv = np.tile(np.eye(4, dtype=np.float32), (V, 1, 1))
    tv[:, :3, 3] = rng.normal(size=(V, 3))
    return {
        "pose": rng.normal(size=P).astype(np.float32),
        "body_xyz": rng.normal(size=(N, 3)).astype(np.float32),
        "body_normal": rng.normal(size=(N, 3)).astype(np.float32),
        "body_transform": t,
        "body_gt_label": rng.integers(0, 3, N).astype(np.uint8),
        "verts_xyz": rng.normal(size=(V, 3)).astype(np.float32),
        "verts_transform": tv,
        "scan_xyz": rng.normal(size=(S, 3)).astype(np.float32),
        "scan_normal": rng.normal(size=(S, 3)).astype(np.float32),
        "scan_label": rng.integers(0, 3, S).astype(np.uint8),
        "bones": np.tile(np.eye(4, dtype=np.float32), (3, 1, 1)),
    }


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    root = tmp_path_factory.mktemp("clean")
    recs = [{"id": 3 + i, "sequence": "walk"} for i in range(5)]
    write_split(root, "train", "subj", recs, lambda r: _frame(r["id"]), frames_per_shard=2)
    r = ShardReader(root, "train")
    return root, [{k: np.array(v) for k, v in r.read(i).items()} for i in range(len(r))]


FILES = ["frames.parquet", "body-000.parquet", "verts-001.parquet", "scan-001.parquet", "scan-002.parquet"]


def _same(got: list[dict], ref: list[dict]) -> bool:
    pairs = [(np.asarray(g[k]), r[k]) for g, r in zip(got, ref, strict=True) for k in r]
    return all(a.dtype == b.dtype and np.array_equal(a, b) for a, b in pairs)


def _check(root: Path, target: Path, ref: list[dict]) -> str:
    try:
        r = ShardReader(root, "train")
        got = [r.read(i) for i in range(len(r))]
    except FreeclothError as e:
        assert_one_line(e, target)
        return "error"
    assert len(got) == len(ref) and _same(got, ref), f"silent wrong read after damaging {target.name}"
    return "same"


@fuzz(150)
@given(
    name=st.sampled_from(FILES),
    op=st.sampled_from(["flip", "flip", "flip-footer", "truncate", "append"]),
    at=st.floats(0, 1),
    width=st.integers(1, 16),
    junk=st.binary(min_size=1, max_size=32),
)
def test_damaged_bytes(clean, tmp_path_factory, name: str, op: str, at: float, width: int, junk: bytes) -> None:
    src, ref = clean
    root = tmp_path_factory.mktemp("d")
    shutil.copytree(src, root, dirs_exist_ok=True)
    p = root / "train" / name
    raw = p.read_bytes()
    footer = int.from_bytes(raw[-8:-4], "little")
    if op == "flip-footer":  # the part page checksums do not cover
        i = len(raw) - 8 - footer + int(at * (footer + 7))
    else:
        i = int(at * (len(raw) - 1))
    if op.startswith("flip"):
        b = bytearray(raw)
        b[i : i + width] = bytes(x ^ 0x5A for x in b[i : i + width])
        p.write_bytes(bytes(b))
    elif op == "truncate":
        p.write_bytes(raw[:i])
    else:
        p.write_bytes(raw + junk)
    _check(root, p, ref)


def _rewrite(p: Path, table: pa.Table, drift: str, rng: np.random.Generator) -> pa.Table:
    """A schema drift of a shard's table: what an old or foreign writer could have produced."""
    names = table.column_names
    if drift == "drop":
        return table.drop_columns([names[int(rng.integers(1, len(names)))]])
    if drift == "rename":
        k = int(rng.integers(0, len(names)))
        return table.rename_columns([n + "_x" if i == k else n for i, n in enumerate(names)])
    if drift == "reorder":
        return table.select(list(reversed(names)))
    if drift == "cast":
        k = int(rng.integers(0, len(names)))
        col = table[names[k]]
        if pa.types.is_fixed_size_list(col.type):
            to = pa.list_(pa.float64(), col.type.list_size)
        elif pa.types.is_floating(col.type):  # the point vectors' component columns (shard schema 3)
            to = pa.float64()
        else:
            to = pa.large_string() if pa.types.is_string(col.type) else pa.int64()
        return table.set_column(k, names[k], col.cast(to))
    if drift == "meta":
        meta = dict(table.schema.metadata or {})
        key = [k for k in meta if k.startswith(b"freecloth.")][int(rng.integers(0, 3))]
        meta[key] = b"zz"
        return table.replace_schema_metadata(meta)
    if drift == "rows":  # same schema, other values: a stale file
        idx = rng.permutation(len(table))
        return table.take(pa.array(idx))
    raise AssertionError(drift)


@fuzz(60)
@given(
    name=st.sampled_from(FILES),
    drift=st.sampled_from(["drop", "rename", "reorder", "cast", "meta", "rows"]),
    seed=st.integers(0, 1000),
)
def test_schema_drift(clean, tmp_path_factory, name: str, drift: str, seed: int) -> None:
    src, ref = clean
    root = tmp_path_factory.mktemp("s")
    shutil.copytree(src, root, dirs_exist_ok=True)
    p = root / "train" / name
    f = pq.ParquetFile(p)
    groups = [f.read_row_group(g) for g in range(f.metadata.num_row_groups)]
    drifted = [_rewrite(p, t, drift, np.random.default_rng(seed)) for t in groups]  # the same drift in each group
    with pq.ParquetWriter(p, drifted[0].schema) as w:
        for t in drifted:
            w.write_table(t, row_group_size=max(1, len(t)))
    outcome = _check(root, p, ref)
    if drift == "reorder":  # columns are read by name: reordering is harmless
        assert outcome == "same"
