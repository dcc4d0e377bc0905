"""Training data from the ``shards`` artifact: random access by frame and an iterable mode, both memory-mapped.

Each item is a dict of read-only numpy arrays: vectors (R, width) assembled in one copy from the shard's flat component
columns, labels zero-copy views of Arrow buffers; ``collate`` stacks a batch into torch tensors. File handles are
opened lazily per process, so the datasets are safe to pickle into DataLoader workers (``num_workers > 0``).
"""

from __future__ import annotations

import os
import warnings
import zipfile
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import scipy.sparse
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from pipeline.errors import ArtifactError
from pipeline.io import load_npz
from pipeline.readers import check_schema, open_shard, read_frames_index, read_row_group, values_of

# Everything a shard holds; TRAIN_COLUMNS is what the model needs per frame (body-point transforms and positions are
# barycentric blends of the vertex ones, computed on the training device instead of read).
COLUMNS = {
    "body": ("xyz", "normal", "transform", "gt_label"),
    "verts": ("xyz", "transform"),
    "scan": ("xyz", "normal", "label"),
}
TRAIN_COLUMNS = {"verts": ("xyz", "transform"), "scan": ("xyz", "normal")}
# With per-frame bones (parametric bodies) the vertices are skinned on the training device (`skin_vertices`), so the
# only per-point table read per step is the scan.
TRAIN_COLUMNS_BONES = {"scan": ("xyz", "normal")}
WIDTHS = {"xyz": (3,), "normal": (3,), "transform": (3, 4)}


def _column_numpy(col: pa.ChunkedArray, name: str) -> np.ndarray:
    """A column of one row group as numpy, zero-copy where the column has a single chunk."""
    return _shaped(values_of(col), name)


def _shaped(flat: np.ndarray, name: str) -> np.ndarray:
    """Flat column values -> (R, *WIDTHS[name]) for vector columns, else as they are."""
    return flat.reshape(-1, *WIDTHS[name]) if name in WIDTHS else flat


class ShardReader:
    """Random access to the frames of one split of a ``shards`` artifact directory.

    read(i) -> dict: frame (), pose (P,), body_xyz (N,3), body_normal (N,3), body_transform (N,3,4),
    body_gt_label (N,), verts_xyz (V,3), verts_transform (V,3,4), scan_xyz (S,3), scan_normal (S,3), scan_label (S,).
    Every read is verified (each column against its CRC-32 in frames.parquet): a corrupt shard
    is an ArtifactError naming the file, row group and column, never different data.
    """

    def __init__(
        self,
        root: Path | str,
        split: str = "train",
        columns: Mapping[str, Sequence[str]] | None = None,
        cache_mb: float = 0.0,
    ) -> None:
        """columns: table -> the columns to read (default: all of COLUMNS); reading fewer is proportionally faster.
        cache_mb: keep up to this many MB of decoded frames per process (LRU), so later epochs skip the decode;
        0 disables it. Nothing is loaded up front either way."""
        self.root, self.split = Path(root), split
        self.columns = {t: tuple(c) for t, c in (columns if columns is not None else COLUMNS).items()}
        bad = [f"{t}.{c}" for t, cs in self.columns.items() for c in cs if t not in COLUMNS or c not in COLUMNS[t]]
        if bad:
            raise ValueError(f"unknown shard column(s): {', '.join(bad)}")
        self.tables = tuple(self.columns)
        ft = read_frames_index(self.root / split / "frames.parquet", self.tables)
        # CRC-32 per (table, column) and frame, checked on every read
        self.crcs = {(t, c): ft[f"crc_{t}_{c}"].to_numpy() for t, cs in self.columns.items() for c in cs}
        self.frame_ids = ft["frame"].to_numpy()
        self.sequences = ft["sequence"].to_pylist()
        self.poses = ft["pose"].combine_chunks().flatten().to_numpy().reshape(len(ft), -1)
        # per-frame LBS bone transforms (parametric bodies only): tiny, so held in memory and served with every item
        self.bones = (
            ft["bones"].combine_chunks().flatten().to_numpy().reshape(len(ft), -1, 3, 4)
            if "bones" in ft.column_names
            else None
        )
        self.shard = ft["shard"].to_numpy().astype(np.int64)
        self.row_group = ft["row_group"].to_numpy().astype(np.int64)
        for k in np.unique(self.shard):
            for t in self.tables:
                meta = check_schema(self._path(t, int(k)), t)
                n_rg = int((self.shard == k).sum())
                if meta.num_row_groups != n_rg:
                    raise ArtifactError(f"{self._path(t, int(k))}: {meta.num_row_groups} row groups, index says {n_rg}")
        self._files: dict[tuple[str, int], pq.ParquetFile] = {}
        self._pid = -1
        self.cache_bytes = int(cache_mb * 1e6)
        self._cache: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self._cached_bytes = 0

    def _path(self, table: str, shard: int) -> Path:
        return self.root / self.split / f"{table}-{shard:03d}.parquet"

    def _file(self, table: str, shard: int) -> pq.ParquetFile:
        if self._pid != os.getpid():  # fresh handles (and an empty frame cache) in each worker process
            self._files, self._pid = {}, os.getpid()
            self._cache, self._cached_bytes = OrderedDict(), 0
        key = (table, shard)
        if key not in self._files:
            self._files[key] = open_shard(self._path(table, shard), table)
        return self._files[key]

    def __len__(self) -> int:
        return len(self.frame_ids)

    def read(self, i: int) -> dict[str, Any]:
        if self.cache_bytes and self._pid == os.getpid() and i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        out = self._read(i)
        if self.cache_bytes:
            self._cache[i] = out
            self._cached_bytes += sum(v.nbytes for v in out.values() if isinstance(v, np.ndarray))
            while self._cached_bytes > self.cache_bytes and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._cached_bytes -= sum(v.nbytes for v in old.values() if isinstance(v, np.ndarray))
        return out

    def _read(self, i: int) -> dict[str, Any]:
        k, g = int(self.shard[i]), int(self.row_group[i])
        out: dict[str, Any] = {"frame": int(self.frame_ids[i]), "pose": self.poses[i]}
        if self.bones is not None:
            out["bones"] = self.bones[i]
        for t in self.tables:
            cols = self.columns[t]
            crcs = {c: int(self.crcs[(t, c)][i]) for c in cols}
            flat = read_row_group(self._file(t, k), self._path(t, k), g, t, cols, crcs)
            for c in cols:
                out[f"{t}_{c}"] = _shaped(flat[c], c)
        return out

    def __getstate__(self) -> dict[str, Any]:
        st = self.__dict__.copy()
        st["_files"], st["_pid"], st["_cache"], st["_cached_bytes"] = {}, -1, OrderedDict(), 0
        return st


class FrameDataset(Dataset):
    """Map-style dataset over a split (random access by index)."""

    def __init__(
        self,
        root: Path | str,
        split: str = "train",
        columns: Mapping[str, Sequence[str]] | None = None,
        cache_mb: float = 0.0,
    ) -> None:
        self.reader = ShardReader(root, split, columns, cache_mb)

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.reader.read(i)


class FrameStream(IterableDataset):
    """Iterable mode: a seeded shuffle per epoch, split across DataLoader workers without overlap."""

    def __init__(
        self,
        root: Path | str,
        split: str = "train",
        shuffle: bool = True,
        seed: int = 0,
        columns: Mapping[str, Sequence[str]] | None = None,
        cache_mb: float = 0.0,
    ) -> None:
        self.reader = ShardReader(root, split, columns, cache_mb)
        self.shuffle, self.seed, self.epoch = shuffle, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def order(self) -> np.ndarray:
        n = len(self.reader)
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng((self.seed, self.epoch)).permutation(n)

    def __len__(self) -> int:
        return len(self.reader)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        order = self.order()
        info = get_worker_info()
        if info is not None:
            order = order[info.id :: info.num_workers]
        for i in order:
            yield self.reader.read(int(i))


def _batch_tensor(first: np.ndarray, n: int) -> torch.Tensor:
    """An empty (n, *first.shape) tensor of first's dtype; in a DataLoader worker in shared memory, so that handing
    the batch to the main process copies nothing (what torch's default_collate does)."""
    elem = torch.from_numpy(np.empty(0, first.dtype))
    if get_worker_info() is None:
        return elem.new_empty((n, *first.shape))
    storage = elem._typed_storage()._new_shared(n * first.size, device=elem.device)
    return elem.new(storage).resize_(n, *first.shape)


def collate(items: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """Stack a batch: arrays -> (B, ...) tensors (float32 / int64 / uint8 kept), ints -> (B,) int64; one copy."""
    out: dict[str, torch.Tensor] = {}
    for k in items[0]:
        v = items[0][k]
        if isinstance(v, np.ndarray):
            out[k] = _batch_tensor(v, len(items))
            np.stack([it[k] for it in items], out=out[k].numpy())
        else:
            out[k] = torch.tensor([it[k] for it in items])
    return out


def train_columns(root: Path | str, split: str = "train") -> dict[str, tuple[str, ...]]:
    """The columns training reads: the scan only when the shards carry bones and skinning weights, else also the
    per-vertex table."""
    root = Path(root)
    names = check_schema(root / split / "frames.parquet", "frames").schema.to_arrow_schema().names
    try:
        with np.load(root / "subject.npz", allow_pickle=False) as z:
            has_skin = "skin_indices" in z.files and "skin_weights" in z.files
    except FileNotFoundError:
        raise ArtifactError(f"{root / 'subject.npz'}: file missing") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ArtifactError(f"{root / 'subject.npz'}: unreadable npz ({e})") from None
    return dict(TRAIN_COLUMNS_BONES if "bones" in names and has_skin else TRAIN_COLUMNS)


def dense_skin_weights(skin_indices: np.ndarray, skin_weights: np.ndarray, n_bones: int) -> torch.Tensor:
    """(V, K) bone indices + weights -> (V, J) dense float32 weights (duplicate indices add up)."""
    idx = torch.from_numpy(np.asarray(skin_indices, np.int64))
    w = torch.from_numpy(np.asarray(skin_weights, np.float32))
    rows = torch.arange(len(idx))[:, None].expand_as(idx)
    return torch.zeros(len(idx), n_bones).index_put_((rows, idx), w, accumulate=True)


def device_skin_weights(
    skin_indices: np.ndarray, skin_weights: np.ndarray, n_bones: int, device: torch.device
) -> torch.Tensor:
    """The (V, J) skin weights `skin_vertices` takes on `device`: sparse CSR on the CPU (scipy's product, ~2.5 bones
    per vertex), dense on a GPU (one matmul)."""
    w = dense_skin_weights(skin_indices, skin_weights, n_bones)
    if device.type != "cpu":
        return w.to(device)
    with warnings.catch_warnings():  # torch flags its CSR layout "beta"; only its three arrays are used
        warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta", UserWarning)
        return w.to_sparse_csr()


def skin_vertices(
    bones: torch.Tensor, weights: torch.Tensor, canonical: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear blend skinning on any device: per-vertex transforms and posed vertices from bone transforms.

    bones: (B, J, 3, 4); weights: (V, J) dense (`dense_skin_weights`: one matmul, cheaper on CPU than gathering
    (B, V, K, 3, 4) bone transforms) or its `.to_sparse_csr()` (on CPU without gradient: scipy's sparse product,
    faster still); canonical: (V, 3) -> verts_xyz (B, V, 3), verts_transform (B, V, 3, 4),
    T_i = sum_j w_ij bones_j, x_i = T_i [c_i, 1]. Both are views of vertex-major (V, B, ...) storage: one
    (V, J) @ (J, B * 12) product (wider than B products of 12 columns, so faster), and the layout the blends of
    `model.net.surface.point_transforms` read without a transpose copy; `.contiguous()` gives batch-major.
    """
    b, j = bones.shape[:2]
    x = bones.reshape(b, j, 12).transpose(0, 1).reshape(j, b * 12)
    if (
        weights.layout == torch.sparse_csr
        and x.device.type == "cpu"
        and not (torch.is_grad_enabled() and bones.requires_grad)
    ):  # scipy's CSR product: ~2.5 bones per vertex, faster than the dense one (benchmarks/loader.py 'proposed')
        w = scipy.sparse.csr_matrix(
            (weights.values().numpy(), weights.col_indices().numpy(), weights.crow_indices().numpy()),
            shape=tuple(weights.shape),
        )
        t = torch.from_numpy(w @ x.to(weights.dtype).numpy()).view(-1, b, 3, 4)
    else:
        t = (weights @ x).view(-1, b, 3, 4)
    c = canonical[:, None].to(t.dtype)  # (V, 1, 3); R c + t as multiply-adds over R's columns (cheaper than einsum)
    xyz = t[..., 3].addcmul(t[..., 0], c[..., 0:1])
    xyz.addcmul_(t[..., 1], c[..., 1:2]).addcmul_(t[..., 2], c[..., 2:3])  # in place: one buffer
    return xyz.transpose(0, 1), t.transpose(0, 1)


def load_subject_constants(root: Path | str) -> dict[str, np.ndarray]:
    """The per-subject arrays of the shards artifact (canonical body, body points, cut map, leg condition ids)."""
    return load_npz(Path(root) / "subject.npz")
