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
        assert not got["body_xyz"].flags.writeable and not got["scan_label"].flags.writeable  # shared via the cache


def test_layout_one_frame_per_row_group(shard_root: Path) -> None:
    f = pq.ParquetFile(shard_root / "train" / "body-000.parquet")
    assert f.metadata.num_row_groups == 3
    for g in range(3):
        frames = f.read_row_group(g, columns=["frame"])["frame"].to_numpy()
        assert (frames == 10 + g).all() and len(frames) == N
    # schema 3: one flat, non-null float32 column per component (no list levels to decode)
    names = [f"{c}_{k}" for c, w in (("xyz", 3), ("normal", 3), ("transform", 12)) for k in range(w)]
    assert f.schema_arrow.names == ["frame", *names, "gt_label"]
    assert all(f.schema_arrow.field(n).type == pa.float32() and not f.schema_arrow.field(n).nullable for n in names)
    col = f.metadata.row_group(0).column(1)
    assert col.path_in_schema == "xyz_0" and f.metadata.schema.column(1).max_definition_level == 0
    assert "BYTE_STREAM_SPLIT" in str(col.encodings) and col.compression == "ZSTD"
    scan = pq.ParquetFile(shard_root / "train" / "scan-000.parquet").metadata.row_group(0)
    xyz, label = scan.column(1), scan.column(scan.num_columns - 1)
    assert xyz.path_in_schema == "xyz_0" and xyz.compression == "UNCOMPRESSED" and "PLAIN" in str(xyz.encodings)
    assert label.path_in_schema == "label" and label.compression == "LZ4"
    # transform_{4r + c} is row r, column c of the 3 x 4 transform
    t = f.read_row_group(1, columns=["transform_3", "transform_11"])
    want = fake_frame(11)["body_transform"]
    np.testing.assert_array_equal(t["transform_3"].to_numpy(), want[:, 0, 3])
    np.testing.assert_array_equal(t["transform_11"].to_numpy(), want[:, 2, 3])
    kv = f.schema_arrow.metadata
    assert kv[b"freecloth.schema_version"] == SCHEMA_VERSION.encode()


def test_plain_pyarrow_and_duckdb(shard_root: Path) -> None:
    import duckdb

    t = pq.read_table(shard_root / "train" / "scan-001.parquet", filters=[("frame", "=", 14)])
    xyz = np.stack([t[f"xyz_{k}"].to_numpy() for k in range(3)], axis=1)
    np.testing.assert_array_equal(xyz, fake_frame(14)["scan_xyz"])
    glob = str(shard_root / "train" / "scan-*.parquet")
    con = duckdb.connect()
    n, mean_z = con.execute(f"SELECT count(*), avg(xyz_2) FROM read_parquet('{glob}') WHERE frame = 12").fetchone()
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


@pytest.mark.parametrize("version", ["0", "2"])
def test_old_schema_says_what_to_rerun(shard_root: Path, tmp_path: Path, version: str) -> None:
    """Schema 2 (fixed-size-list vectors) and older are refused, not read: one line naming the file and the field."""
    root = tmp_path / "old"
    shutil.copytree(shard_root, root)
    p = root / "train" / "verts-000.parquet"
    t = pq.read_table(p)
    if version == "2":  # what a schema-2 writer produced: xyz as fixed_size_list<float>[3]
        xyz = pa.FixedSizeListArray.from_arrays(pa.array(np.stack([t[f"xyz_{k}"] for k in range(3)], 1).ravel()), 3)
        t = pa.table({"frame": t["frame"], "xyz": xyz}).replace_schema_metadata(t.schema.metadata)
    meta = dict(t.schema.metadata)
    meta[b"freecloth.schema_version"] = version.encode()
    pq.write_table(t.replace_schema_metadata(meta), p)
    with pytest.raises(ArtifactError) as e:
        ShardReader(root, "train")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{p}: shard schema version {version}")
    assert "freecloth.schema_version" in msg and msg.endswith("--force shards`")
    assert ("fixed-size-list" in msg) == (version == "2")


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


# ------------------------------------------------------------------------------------------ integrity (issue 13)
def _read_all(root: Path, columns: dict | None = None) -> list[dict]:
    r = ShardReader(root, "train", columns)
    return [r.read(i) for i in range(len(r))]


def _same(a: list[dict], b: list[dict]) -> bool:
    if len(a) != len(b):
        return False
    pairs = [(np.asarray(x[k]), np.asarray(y[k])) for x, y in zip(a, b, strict=True) for k in y]
    return all(np.array_equal(u, v) and u.dtype == v.dtype for u, v in pairs)


def _flip_outcomes(root: Path, rel: str, positions, width: int, columns: dict | None = None) -> dict[str, int]:
    """Flip `width` bytes at each position of root/rel (restored after each); read every frame back."""
    ref, p = _read_all(root, columns), root / rel
    orig = p.read_bytes()
    out = {"error": 0, "same": 0, "silent": 0}
    try:
        for pos in positions:
            b = bytearray(orig)
            b[pos : pos + width] = bytes(x ^ 0xFF for x in b[pos : pos + width])
            p.write_bytes(bytes(b))
            try:
                got = _read_all(root, columns)
            except ArtifactError as e:
                msg = str(e)
                assert "\n" not in msg and p.name in msg, msg
                out["error"] += 1
                continue
            out["same" if _same(got, ref) else "silent"] += 1
    finally:
        p.write_bytes(orig)
    return out


@pytest.mark.parametrize("rel", ["train/scan-001.parquet", "train/body-000.parquet", "train/frames.parquet"])
def test_random_byte_flips_never_read_back_silently(shard_root: Path, tmp_path: Path, rel: str) -> None:
    """The issue's test: 16 bytes flipped at 30 random positions. Before page checksums + column CRCs, 24 of 30 scan
    flips came back as different data with no error (and frames.parquet flips as bare thrift OSErrors)."""
    root = tmp_path / "c"
    shutil.copytree(shard_root, root)
    size = (root / rel).stat().st_size
    positions = np.random.default_rng(13).integers(0, size - 16, 30)
    out = _flip_outcomes(root, rel, positions, 16)
    assert out["silent"] == 0 and out["error"] >= 25, out


def test_footer_byte_flips_never_read_back_silently(shard_root: Path, tmp_path: Path) -> None:
    """Page checksums do not cover the footer: a flipped type, offset or column name there must still be caught (by
    the per-row-group column CRCs) or leave the data unchanged."""
    root = tmp_path / "c"
    shutil.copytree(shard_root, root)
    p = root / "train" / "scan-001.parquet"
    data = p.read_bytes()
    footer = int.from_bytes(data[-8:-4], "little")
    positions = range(len(data) - 8 - footer, len(data) - 8, 7)
    out = _flip_outcomes(root, "train/scan-001.parquet", positions, 1, {"scan": ("xyz", "normal", "label")})
    assert out["silent"] == 0 and out["error"] > 0, out


def test_truncated_frames_index_is_named(shard_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "c"
    shutil.copytree(shard_root, root)
    p = root / "train" / "frames.parquet"
    for cut in (8, p.stat().st_size // 2, p.stat().st_size - 9):
        p.write_bytes((shard_root / "train" / "frames.parquet").read_bytes()[:cut])
        with pytest.raises(ArtifactError, match=r"frames\.parquet: ") as e:
            ShardReader(root, "train")
        assert "\n" not in str(e.value)


def test_verify_catches_every_flip_of_a_shards_artifact(tmp_path: Path) -> None:
    """`inspect --verify` (engine.verify) re-hashes the files: every flip of a shard is reported."""
    from pydantic import BaseModel

    from pipeline.engine.cache import Cache, Pipeline, Stage, verify

    class P(BaseModel):
        n: int = 3

    def run(ctx) -> dict:
        recs = [{"id": i, "sequence": "walk"} for i in range(ctx.params.n)]
        return {"rows": write_split(ctx.out_dir, "train", "s", recs, lambda r: fake_frame(r["id"]), 2)}

    class S:
        id = "s"

    art = Pipeline([Stage("shards", "1", (), lambda s: P(), run)]).run(S(), Cache(tmp_path), ["shards"])["shards"]
    art = art.artifact
    assert verify(art) == []
    p = art.path / "train" / "scan-000.parquet"
    orig = p.read_bytes()
    for pos in np.random.default_rng(0).integers(0, len(orig) - 16, 30):
        b = bytearray(orig)
        b[pos : pos + 16] = bytes(x ^ 0xFF for x in b[pos : pos + 16])
        p.write_bytes(bytes(b))
        assert [q for q in verify(art) if "scan-000.parquet: content changed" in q]
    p.write_bytes(orig)
    assert verify(art) == []


def test_worker_errors_reach_the_cli_as_one_line(shard_root: Path, tmp_path: Path) -> None:
    """An ArtifactError raised in a DataLoader worker arrives re-wrapped with the worker's traceback in its message;
    the CLI prints only the original line."""
    from cli import error_line

    root = tmp_path / "c"
    shutil.copytree(shard_root, root)
    p = root / "train" / "scan-000.parquet"
    b = bytearray(p.read_bytes())
    b[200:216] = bytes(x ^ 0xFF for x in b[200:216])  # inside the first data page
    p.write_bytes(bytes(b))
    dl = DataLoader(FrameDataset(root, "train"), batch_size=1, num_workers=1, collate_fn=collate)
    with pytest.raises(ArtifactError) as e:
        list(dl)
    assert "Original Traceback" in str(e.value)  # what torch hands back
    line = error_line(e.value)
    assert "\n" not in line and line.startswith(str(p)) and "Traceback" not in line


def test_train_columns_names_a_corrupt_subject_file(shard_root: Path, tmp_path: Path) -> None:
    from model.train.data import train_columns

    root = tmp_path / "c"
    shutil.copytree(shard_root, root)
    (root / "subject.npz").write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(ArtifactError, match=r"subject\.npz: unreadable npz"):
        train_columns(root)


def test_a_valid_shard_of_other_frames_is_caught(shard_root: Path, tmp_path: Path) -> None:
    """Intact pages and footer, wrong content (a stale or misplaced file: shard 0 copied over shard 1, same row-group
    count): only the per-frame column CRCs of frames.parquet can tell, and they do."""
    root = tmp_path / "c"
    shutil.copytree(shard_root, root)
    shutil.copyfile(root / "train" / "scan-000.parquet", root / "train" / "scan-001.parquet")
    r = ShardReader(root, "train")
    r.read(0)  # shard 0 itself is fine
    with pytest.raises(ArtifactError, match=r"scan-001\.parquet: row group 0: column 'xyz': checksum mismatch"):
        r.read(3)
