"""Parquet point shards: round trip, plain-pyarrow and DuckDB interop, integrity errors, the torch datasets."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from torch.utils.data import DataLoader

from model.train.data import FrameDataset, FrameStream, ShardReader, collate
from pipeline.errors import ArtifactError
from pipeline.stages.shards import SCHEMA_VERSION, write_split

N, V, S, P = 500, 120, 300, 9


def fake_frame(i: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    t = np.tile(np.eye(4, dtype=np.float32), (N, 1, 1))
    t[:, :3, 3] = rng.normal(size=(N, 3))
    tv = np.tile(np.eye(4, dtype=np.float32), (V, 1, 1))
    tv[:, :3, :3] *= 1 + i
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
    }


@pytest.fixture(scope="module")
def shard_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("shards")
    recs = [{"id": 10 + i, "sequence": "walk" if i < 4 else "rand"} for i in range(7)]
    rows = write_split(root, "train", "subj", recs, lambda r: fake_frame(r["id"]), frames_per_shard=3)
    assert rows == {"body": 7 * N, "verts": 7 * V, "scan": 7 * S, "frames": 7}
    return root


def test_round_trip(shard_root: Path) -> None:
    r = ShardReader(shard_root, "train")
    assert len(r) == 7 and list(r.frame_ids) == list(range(10, 17))
    for i in (0, 3, 6):
        got, want = r.read(i), fake_frame(10 + i)
        assert got["frame"] == 10 + i
        np.testing.assert_array_equal(got["pose"], want["pose"])
        for k in ("body_xyz", "body_normal", "body_gt_label", "verts_xyz", "scan_xyz", "scan_normal", "scan_label"):
            np.testing.assert_array_equal(got[k], want[k])
        np.testing.assert_array_equal(got["body_transform"], want["body_transform"][:, :3])
        np.testing.assert_array_equal(got["verts_transform"], want["verts_transform"][:, :3])
        assert not got["body_xyz"].flags.writeable  # a view of the Arrow buffer, not a copy


def test_layout_one_frame_per_row_group(shard_root: Path) -> None:
    f = pq.ParquetFile(shard_root / "train" / "body-000.parquet")
    assert f.metadata.num_row_groups == 3
    for g in range(3):
        frames = f.read_row_group(g, columns=["frame"])["frame"].to_numpy()
        assert (frames == 10 + g).all() and len(frames) == N
    col = f.metadata.row_group(0).column(1)
    assert col.path_in_schema == "xyz.list.element"
    assert "BYTE_STREAM_SPLIT" in str(col.encodings) and col.compression == "ZSTD"
    scan = pq.ParquetFile(shard_root / "train" / "scan-000.parquet").metadata.row_group(0).column(1)
    assert scan.path_in_schema == "xyz.list.element" and scan.compression == "LZ4"
    kv = f.schema_arrow.metadata
    assert kv[b"freecloth.schema_version"] == SCHEMA_VERSION.encode()


def test_plain_pyarrow_and_duckdb(shard_root: Path) -> None:
    import duckdb

    t = pq.read_table(shard_root / "train" / "scan-001.parquet", filters=[("frame", "=", 14)])
    xyz = np.asarray(t["xyz"].to_pylist(), np.float32)
    np.testing.assert_array_equal(xyz, fake_frame(14)["scan_xyz"])
    glob = str(shard_root / "train" / "scan-*.parquet")
    con = duckdb.connect()
    n, mean_z = con.execute(f"SELECT count(*), avg(xyz[3]) FROM read_parquet('{glob}') WHERE frame = 12").fetchone()
    assert n == S
    assert mean_z == pytest.approx(float(fake_frame(12)["scan_xyz"][:, 2].mean()), abs=1e-5)
    counts = con.execute(f"SELECT count(DISTINCT frame) FROM read_parquet('{glob}')").fetchone()[0]
    assert counts == 7


def test_dataloader_workers_match_serial(shard_root: Path) -> None:
    ds = FrameDataset(shard_root, "train")
    serial = [ds[i]["body_xyz"].copy() for i in range(len(ds))]
    dl = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate, shuffle=False)
    batches = list(dl)
    got = torch.cat([b["body_xyz"] for b in batches]).numpy()
    np.testing.assert_array_equal(got, np.stack(serial))
    assert batches[0]["body_transform"].shape == (2, N, 3, 4) and batches[0]["frame"].dtype == torch.int64


def test_stream_shards_across_workers_and_shuffles_by_seed(shard_root: Path) -> None:
    st = FrameStream(shard_root, "train", shuffle=True, seed=3)
    dl = DataLoader(st, batch_size=None, num_workers=2, collate_fn=None)
    frames = [int(it["frame"]) for it in dl]
    assert sorted(frames) == list(range(10, 17))  # every frame exactly once across both workers
    o0 = st.order()
    st.set_epoch(1)
    assert not np.array_equal(o0, st.order())
    st.set_epoch(0)
    np.testing.assert_array_equal(o0, FrameStream(shard_root, "train", seed=3).order())


def test_truncated_shard_is_named(shard_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "copy"
    shutil.copytree(shard_root, root)
    p = root / "train" / "scan-001.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ArtifactError, match=r"scan-001\.parquet: corrupt or truncated"):
        ShardReader(root, "train")


def test_old_schema_says_what_to_rerun(shard_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "old"
    shutil.copytree(shard_root, root)
    p = root / "train" / "verts-000.parquet"
    t = pq.read_table(p)
    meta = dict(t.schema.metadata)
    meta[b"freecloth.schema_version"] = b"0"
    pq.write_table(t.replace_schema_metadata(meta), p)
    with pytest.raises(ArtifactError, match=r"verts-000\.parquet: shard schema version 0 .*--force shards"):
        ShardReader(root, "train")


def test_missing_split_file(tmp_path: Path) -> None:
    with pytest.raises(ArtifactError, match=r"frames\.parquet: shard missing"):
        ShardReader(tmp_path, "test")


def test_fixed_size_list_zero_copy() -> None:
    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    arr = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), 3)
    from model.train.data import _column_numpy

    got = _column_numpy(pa.chunked_array([arr]), "xyz")
    np.testing.assert_array_equal(got, a)


def test_frame_cache_is_bounded_lru(shard_root: Path) -> None:
    per_frame = sum(v.nbytes for v in ShardReader(shard_root, "train").read(0).values() if isinstance(v, np.ndarray))
    r = ShardReader(shard_root, "train", cache_mb=2.5 * per_frame / 1e6)
    a = r.read(0)
    assert r.read(0) is a  # served from the cache
    r.read(1)
    r.read(2)  # over budget: frame 0 (least recently used) is evicted
    assert 0 not in r._cache and set(r._cache) == {1, 2}
    np.testing.assert_array_equal(r.read(0)["scan_xyz"], a["scan_xyz"])
