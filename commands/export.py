"""``freecloth export SUBJECT DIR``: a self-describing dataset folder that needs no freecloth to read.

Layout::

    README.md               dataset card: tables and columns, units, axes, splits, how it was made, licences;
                            its YAML header lists one Hugging Face `datasets` config per table
    SHA256SUMS              `sha256sum -c SHA256SUMS` checks every other file
    <split>/frames.parquet  one row per frame       <split>/body-<k>.parquet, verts-<k>.parquet, scan-<k>.parquet
    subject.npz, subject.json                       per-subject constants (canonical body, body points, cut map)
    cutmap/cutmap.npz, cutmap/cutmap.png            the clothing-cut map and its picture
    manifest/<id>.yaml      the validated subject manifest (``FREECLOTH_MANIFESTS=DIR/manifest`` rebuilds it)
    provenance/<stage>.json the manifest of every artifact it came from (params, input keys, hashes, libraries)
    .freecloth-export.json  what wrote the folder (subject, artifact keys) and every file it wrote (size, sha256)

The folder is built under a temp name beside DIR and renamed into place; every copied file is re-hashed against the
artifact manifest on the way. The same artifacts give a byte-identical folder. An existing DIR is replaced only when
its marker proves that freecloth wrote every file in it, unchanged (`_owned_export`); of the old folder only those
files are deleted. A temp folder left by kill -9 holds a marker from the start and is recorded in the cache's
``tmp/`` (`Cache.outside_tmp`): the next export of DIR or `gc` removes it.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pipeline.engine.cache import MANIFEST, Artifact, Cache
from pipeline.engine.owned import dead_writer, foreign, names_line, tree
from pipeline.engine.tmpnames import tmp_name
from pipeline.errors import ArtifactError, FreeclothError, interrupt_note
from pipeline.io import atomic_write_text, fsync_dir
from pipeline.sources.registry import source_of

CHECKSUMS = "SHA256SUMS"
MARKER = ".freecloth-export.json"  # what wrote the folder and every file it wrote (size, sha256): see _owned_export
TABLES = ("frames", "body", "verts", "scan")

TABLE_DOCS = {
    "frames": "one row per frame: which pose, which shard and row group holds its points",
    "body": "one row per UV body point per frame (the points FreeCloth deforms), in `subject.npz` body-point order",
    "verts": "one row per body-mesh vertex per frame, in `subject.npz` vertex order",
    "scan": "one row per ground-truth clothed-scan point per frame (the training target)",
}
COLUMN_DOCS: dict[str, dict[str, str]] = {
    "frames": {
        "frame": "frame id, unique within the subject (also the `frame` column of the point tables)",
        "subject": "subject id",
        "split": "`train` or `test`",
        "sequence": "name of the pose sequence in the subject manifest",
        "pose": "body-model pose vector; anny: 104 bones × axis-angle (radians, world axes, relative to the rest "
        "A-pose), then the root translation (m)",
        "shard": "k of the `body-<k>` / `verts-<k>` / `scan-<k>` files holding this frame",
        "row_group": "row group of those files holding this frame (one frame per row group)",
        "bones": "J × 3 × 4 row-major rest → posed bone transforms (R, t; t in m); with `skin_indices`/`skin_weights` "
        "of subject.npz, Σ w_j B_j gives every vertex transform",
    },
    "body": {
        "frame": "frame id",
        "xyz": "posed position (m)",
        "normal": "unit outward surface normal of the posed body",
        "transform": "3 × 4 row-major LBS transform (R, t): xyz = R · bp_canonical[i] + t",
        "gt_label": "ground-truth cut-map label: 0 unclothed, 1 deformed, 2 generated; 255 unknown",
    },
    "verts": {
        "frame": "frame id",
        "xyz": "posed vertex position (m)",
        "transform": "3 × 4 row-major LBS transform (R, t): xyz = R · canonical_vertices[i] + t",
    },
    "scan": {
        "frame": "frame id",
        "xyz": "scan point position (m)",
        "normal": "unit outward normal of the scan surface",
        "label": "what the point lies on: 0 skin, 1 near-body garment, 2 loose garment; 255 unknown",
    },
}
ARRAY_DOCS = {
    "canonical_vertices": "rest-pose (canonical) body vertices (m)",
    "faces": "body triangles (vertex indices)",
    "vertex_normals": "unit normals of the canonical vertices",
    "vertex_parts": "body part of each vertex (codes below)",
    "bp_face": "body triangle of each body point",
    "bp_bary": "barycentric coordinates of each body point in its triangle",
    "bp_pixel": "(row, col) of each body point's pixel in the UV layout (v = 1 at row 0)",
    "bp_canonical": "canonical position of each body point (m)",
    "bp_normal": "canonical unit normal of each body point",
    "bp_part": "body part of each body point (codes below)",
    "cutmap": "clothing-cut label of each body point: 0 unclothed, 1 deformed, 2 generated",
    "leg_ids": "body-point indices on each leg part (upper left, upper right, lower left, lower right): the "
    "legacy generator condition (drawn from the UV points with replacement)",
    "leg_pool_face": "the generator's condition sample sets: triangle of each point, per set and leg part (same "
    "order as leg_ids); area-uniform, distinct points",
    "leg_pool_bary": "barycentric coordinates of those points in their triangles",
    "skin_indices": "bones of each vertex's linear-blend skinning",
    "skin_weights": "their weights (rows sum to 1)",
    "labels": "clothing-cut label of each body point: 0 unclothed, 1 deformed, 2 generated",
    "face_labels": "label of each body triangle (majority of its points)",
    "uv_labels": "label of each UV pixel, 255 where no body point lies",
    "counts": "number of body points per label",
}


LOADING = """
## Loading

```python
import glob
import pyarrow.dataset as ds
scan = ds.dataset(sorted(glob.glob("train/scan-*.parquet"))).to_table(filter=ds.field("frame") == 1)

import duckdb
duckdb.sql("SELECT frame, count(*) AS points FROM 'train/scan-*.parquet' GROUP BY frame ORDER BY frame")

import datasets
scan = datasets.load_dataset(".", "scan", split="train")  # configs: frames, body, verts, scan
```

`sha256sum -c SHA256SUMS` checks every file.
"""


@dataclass(frozen=True)
class ExportResult:
    path: Path
    files: int
    bytes: int
    seconds: float
    kept: Path | None = None  # files that appeared in the replaced export during the export: kept in this folder


def _copy_hashed(src: Path, dst: Path, expected: str | None) -> str:
    """Copy `src` to `dst`, hashing on the way; the hash must match the artifact manifest's."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    h = hashlib.sha256()
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        while block := fi.read(1 << 22):
            h.update(block)
            fo.write(block)
        fo.flush()
        os.fsync(fo.fileno())
    digest = h.hexdigest()
    if expected is not None and digest != expected:
        raise ArtifactError(f"{src}: content changed since it was built (run `freecloth inspect --verify`)")
    return digest


def _sha(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def _arrays(p: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    import numpy as np

    with np.load(p, allow_pickle=False) as z:
        return {k: (tuple(z[k].shape), str(z[k].dtype)) for k in z.files}


def _schemas(root: Path) -> dict[str, list[tuple[str, str]]]:
    """table -> [(column, Arrow type)] read from the exported files themselves."""
    import pyarrow.parquet as pq

    out: dict[str, list[tuple[str, str]]] = {}
    for t in TABLES:
        files = sorted(root.glob(f"*/{t}.parquet" if t == "frames" else f"*/{t}-*.parquet"))
        if files:
            out[t] = [(f.name, str(f.type)) for f in pq.read_schema(files[0])]
    return out


def _hf_configs(root: Path, splits: list[str]) -> list[dict[str, Any]]:
    configs = []
    for t in TABLES:
        pattern = "frames.parquet" if t == "frames" else f"{t}-*.parquet"
        files = [{"split": s, "path": f"{s}/{pattern}"} for s in splits if any((root / s).glob(pattern))]
        if files:
            configs.append({"config_name": t, "data_files": files, **({"default": True} if t == "scan" else {})})
    return configs


def _licence(subject: Any) -> tuple[str, str]:
    if not source_of(subject).user_files:  # generated here from shipped models: ours to license
        return "apache-2.0", (
            "- Body: the anny body model (Python package `anny`, NAVER Corp.) — code Apache-2.0, its mesh and "
            "shape assets adapted from MakeHuman/MPFB2 under CC0-1.0.\n"
            "- Garments, poses and scans: generated procedurally by freecloth (Apache-2.0); no captured data.\n"
        )
    return "other", (
        "- Frames, scans and cut map come from ReSynth and the body from SMPL-X, supplied by the user: the licences "
        "under which you obtained them apply to this folder; check them before sharing it.\n"
        "- The processing (freecloth) is Apache-2.0.\n"
    )


def _column_doc(docs: dict[str, str], column: str) -> str:
    """A column's meaning; a vector component (shard schema 3: ``xyz_1``) gets its vector's, with the component."""
    base, _, k = column.rpartition("_")
    if column not in docs and base in docs and k.isdigit():
        return f"{docs[base]}: component {k}"
    return docs.get(column, "")


def _md_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def dataset_card(subject: Any, arts: dict[str, Artifact], root: Path) -> str:
    """The README.md of an export folder (`root` already holds the data files). Deterministic: built only from the
    artifacts' manifests and the files."""
    from pipeline.body.parts import Part
    from pipeline.dag import PIPELINE

    shards = arts["shards"].manifest
    rows = shards["stats"]["rows"]
    splits = [s for s in ("train", "test") if s in rows]
    licence, licence_text = _licence(subject)
    header = {
        "license": licence,
        "pretty_name": f"freecloth {subject.id}",
        "tags": ["3d", "point-cloud", "clothed-human", "freecloth"],
        "configs": _hf_configs(root, splits),
    }
    out = ["---\n" + yaml.safe_dump(header, sort_keys=False) + "---\n"]
    out.append(f"# {subject.id}: clothed-human point data for FreeCloth\n\n")
    what = subject.description or subject.id
    garment = (subject.garment_type() or "scan") if source_of(subject).garment == "spec" else "ReSynth scan"
    out.append(
        f"{what}. Source: {subject.source}; body model: {subject.body.model}; garment: {garment}. Made by the "
        "preprocessing DAG of freecloth (training data for the FreeCloth model, arXiv:2411.19942) from the manifest "
        "in `manifest/`.\n"
    )
    out.append("\n## Splits\n\n")
    split_rows = [(s, *(f"{rows[s].get(t, 0):,}" for t in TABLES)) for s in splits]
    out.append(_md_table(("split", "frames", "body rows", "verts rows", "scan rows"), split_rows))
    out.append(
        "\n## Units and axes\n\nfloat32, metres, right-handed world frame: **Z up, the body faces −Y, its left "
        "is +X**. Normals have unit length. Transforms are stored 3 × 4 row-major [R | t] (the 4th row is 0 0 0 1) "
        "and take canonical (rest-pose) points to posed ones. In the point tables a vector is one float32 column per "
        "component: `xyz_0, xyz_1, xyz_2` are x, y, z and `transform_<4r + c>` is row r, column c of [R | t].\n"
    )
    out.append(
        "\n## Tables\n\nFiles `<split>/frames.parquet` and `<split>/<table>-<k>.parquet` (row group g of every "
        "`<table>-<k>` holds the same frame, one frame per row group).\n"
    )
    for t, cols in _schemas(root).items():
        out.append(f"\n### {t}\n\n{TABLE_DOCS[t]}.\n\n")
        docs = COLUMN_DOCS[t]
        out.append(_md_table(("column", "type", "meaning"), [(c, f"`{ty}`", _column_doc(docs, c)) for c, ty in cols]))
    parts = ", ".join(f"{p.value} {p.name.lower()}" for p in Part)
    for rel, title in (("subject.npz", "subject.npz (per-subject constants)"), ("cutmap/cutmap.npz", "cutmap.npz")):
        arrays = _arrays(root / rel)
        out.append(f"\n### {title}\n\n")
        table = [
            (k, f"`{'×'.join(map(str, s)) or 'scalar'}`", f"`{d}`", ARRAY_DOCS.get(k, ""))
            for k, (s, d) in arrays.items()
        ]
        out.append(_md_table(("array", "shape", "dtype", "meaning"), table))
    out.append(
        f"\nPart codes: {parts}. `cutmap/cutmap.png` shows the cut map (yellow unclothed, blue deformed, green "
        "generated).\n"
    )
    out.append("\n## How it was made\n\n")
    for name, art in arts.items():
        m = art.manifest
        desc = PIPELINE.stages[name].description if name in PIPELINE.stages else ""
        params = json.dumps(m.get("params", {}), sort_keys=True, separators=(",", ":"))
        out.append(f"- `{name}` v{m.get('version')} `{art.key[:12]}`: {desc}; params `{params}`\n")
    libs = ", ".join(f"{k} {v}" for k, v in sorted(shards.get("libraries", {}).items()))
    out.append(f"\nBuilt {shards.get('created_at')} with {libs}. `provenance/` holds every artifact manifest.\n")
    out.append(f"\n## Licence\n\n{licence_text}")
    out.append(LOADING)
    return "".join(out)


def _owned_export(root: Path) -> tuple[dict[str, Any] | None, str | None]:
    """(the export marker of `root`, None) when every file in `root` is one this freecloth export wrote, unchanged;
    else (marker or None, what is not: the one-line reason)."""
    marker = root / MARKER
    if not marker.is_file() or marker.is_symlink():
        return None, f"not a freecloth export (no {MARKER}); it holds {names_line(foreign(root, ()))}"
    try:
        data = json.loads(marker.read_text())
        files = data["files"] if data.get("freecloth") == "export" else None
        if not isinstance(files, dict):
            raise TypeError
        sizes = {str(k): int(v["size"]) for k, v in files.items()}
        shas = {str(k): str(v["sha256"]) for k, v in files.items()}
    except (ValueError, TypeError, KeyError, AttributeError, UnicodeDecodeError):
        return None, f"{MARKER}: unreadable, so which files freecloth wrote is unknown"
    extra = foreign(root, (*sizes, MARKER, CHECKSUMS))
    if extra:
        return data, f"holds files freecloth did not write: {names_line(extra)}"
    changed = []
    for rel in sizes:
        p = root / rel
        if p.is_file() and (p.stat().st_size != sizes[rel] or _sha(p) != shas[rel]):
            changed.append(rel)
    sums = root / CHECKSUMS
    if sums.is_file() and sums.read_bytes() != _checksums(root, sorted(sizes), shas).encode():
        changed.append(CHECKSUMS)
    if changed:
        return data, f"files changed since freecloth wrote them: {names_line(changed)}"
    return data, None


def _checksums(root: Path, rels: list[str], shas: dict[str, str]) -> str:
    """SHA256SUMS of an export: every file but itself (the marker, hashed from `root`, included)."""
    rows = {**shas, MARKER: _sha(root / MARKER)}
    return "".join(f"{rows[r]}  {r}\n" for r in sorted({*rels, MARKER}))


def _prepare_target(out_dir: Path, force: bool) -> dict[str, Any] | None:
    """Check that `out_dir` may be written: missing, empty, or (with `force`) an unchanged earlier export, whose
    marker is returned. Anything else in it is the user's: refused, whatever the flags."""
    if out_dir.is_symlink() or (out_dir.exists() and not out_dir.is_dir()):
        raise FreeclothError(f"{out_dir}: exists and is not a folder; choose another DIR")
    if not out_dir.exists() or not any(out_dir.iterdir()):
        return None
    marker, problem = _owned_export(out_dir)
    if problem is not None:
        raise FreeclothError(f"{out_dir}: {problem}: freecloth replaces only its own export (choose another DIR)")
    if not force:
        what = (marker or {}).get("subject", "?")
        raise FreeclothError(f"{out_dir}: holds an earlier export of {what} (pass --force to replace it)")
    return marker


def clean_leftovers(out_dir: Path) -> list[Path]:
    """Remove the temp folders an interrupted export of `out_dir` left beside it (``.DIR.tmp-…``, ``.DIR.old-…``,
    named after a process of this host that is gone; only those holding an export marker). Returns them."""
    removed = []
    if not out_dir.parent.is_dir():
        return removed
    for p in sorted(out_dir.parent.glob(f".{glob.escape(out_dir.name)}.*-@*")):
        kind = p.name[len(out_dir.name) + 2 :].split("-", 1)[0]
        if kind not in ("tmp", "old") or p.is_symlink() or not p.is_dir() or not dead_writer(p.name):
            continue
        if not (p / MARKER).is_file():
            continue
        _remove_export_folder(p, whole=kind == "tmp")
        removed.append(p)
    return removed


def _remove_export_folder(p: Path, whole: bool) -> bool:
    """Delete an export folder freecloth wrote: `whole` (an unfinished temp folder, ours entirely) or only the files
    its marker lists that still hold what it wrote, then its emptied folders. True when nothing is left."""
    if whole:
        shutil.rmtree(p, ignore_errors=True)
        return not p.exists()
    marker, _ = _owned_export(p)
    files: dict[str, Any] = (marker or {}).get("files") or {}
    ours = [r for r, e in files.items() if _unchanged(p / r, e)]
    sums = p / CHECKSUMS
    expected = _checksums(p, sorted(files), {r: e["sha256"] for r, e in files.items()}) if marker else None
    if expected is not None and sums.is_file() and sums.read_bytes() == expected.encode():
        ours.append(CHECKSUMS)
    for rel in ours:
        (p / rel).unlink()
    _, dirs, _ = tree(p)
    for d in sorted(dirs, key=lambda d: -d.count("/")):
        with contextlib.suppress(OSError):  # not empty: something not ours, kept
            (p / d).rmdir()
    if foreign(p, ()) == [MARKER]:  # the marker goes last, once nothing it speaks for is left
        (p / MARKER).unlink()
    with contextlib.suppress(OSError):
        p.rmdir()
    return not p.exists()


def _unchanged(p: Path, entry: dict[str, Any]) -> bool:
    return p.is_file() and not p.is_symlink() and p.stat().st_size == int(entry["size"]) and _sha(p) == entry["sha256"]


def export_subject(cache: Cache, subject: Any, out_dir: Path, force: bool = False, console: Any = None) -> ExportResult:
    """Write the export folder of `subject`'s cached shards and cut map to `out_dir` (see the module docstring)."""
    from pipeline.dag import PIPELINE

    t0 = time.perf_counter()
    out_dir = Path(out_dir).expanduser().absolute()
    clean_leftovers(out_dir)
    _prepare_target(out_dir, force)
    plan = PIPELINE.plan(subject, ["shards"])
    arts: dict[str, Artifact] = {}
    for ps in plan:
        a = cache.get(ps.stage.name, ps.key)
        if a is None:
            raise FreeclothError(
                f"{subject.id}: {ps.stage.name} is not built; run `freecloth preprocess subject {subject.id}` first"
            )
        arts[ps.stage.name] = a
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / tmp_name(f".{out_dir.name}.tmp")
    tmp.mkdir()
    identity = {"freecloth": "export", "format": 1, "subject": subject.id, "keys": {n: a.key for n, a in arts.items()}}
    try:
        # the marker first: a temp folder left by kill -9 is provably ours (the next export or gc removes it)
        atomic_write_text(tmp / MARKER, json.dumps({**identity, "freecloth": "export-unfinished"}) + "\n")
        with cache.outside_tmp(tmp, MARKER), cache.reading(arts["shards"].key), cache.reading(arts["cutmap"].key):
            if any(cache.get(n, a.key) is None for n, a in arts.items()):
                raise FreeclothError(f"{subject.id}: an artifact was removed while exporting; run it again")
            copies = [(arts["shards"].path / rel, tmp / rel, e) for rel, e in arts["shards"].manifest["files"].items()]
            cut = arts["cutmap"].manifest["files"]
            copies += [(arts["cutmap"].path / r, tmp / "cutmap" / r, cut[r]) for r in ("cutmap.npz", "cutmap.png")]
            _copy_all(copies, console)
            for name, a in arts.items():
                _copy_hashed(a.path / MANIFEST, tmp / "provenance" / f"{name}.json", None)
            manifest_yaml = yaml.safe_dump(subject.model_dump(mode="json", exclude_defaults=False), sort_keys=False)
            atomic_write_text(tmp / "manifest" / f"{subject.id}.yaml", manifest_yaml)
            atomic_write_text(tmp / "README.md", dataset_card(subject, arts, tmp))
            files = sorted(p for p in tmp.rglob("*") if p.is_file() and p != tmp / MARKER)
            entries = {p.relative_to(tmp).as_posix(): {"size": p.stat().st_size, "sha256": _sha(p)} for p in files}
            atomic_write_text(tmp / MARKER, json.dumps({**identity, "files": entries}, sort_keys=True, indent=1) + "\n")
            shas = {r: e["sha256"] for r, e in entries.items()}
            atomic_write_text(tmp / CHECKSUMS, _checksums(tmp, sorted(entries), shas))
            for d in {p.parent for p in files} | {tmp}:
                fsync_dir(d)
            left = _swap_in(tmp, out_dir, force)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, KeyboardInterrupt):
            was = "as it was" if out_dir.exists() else "not created"
            kept = f"{out_dir} {was} (the temp folder was removed)"
            interrupt_note(e, what=f"export of {subject.id} to {out_dir}", kept=kept)
        raise
    size = sum(p.stat().st_size for p in out_dir.rglob("*") if p.is_file())
    return ExportResult(out_dir, len(files) + 2, size, time.perf_counter() - t0, left)


def _copy_all(copies: list[tuple[Path, Path, dict[str, Any]]], console: Any) -> None:
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn

    total = sum(int(e["size"]) for _, _, e in copies)
    with Progress(TextColumn("export"), BarColumn(), DownloadColumn(), console=console, disable=console is None) as pr:
        task = pr.add_task("copy", total=total)
        for src, dst, e in copies:
            _copy_hashed(src, dst, e.get("sha256"))
            pr.advance(task, int(e["size"]))


def _swap_in(tmp: Path, out_dir: Path, force: bool) -> Path | None:
    """Rename the finished folder into place. An earlier export there (checked again now, just before) is renamed
    aside and only the files it wrote are deleted; returns that folder when something else appeared in it meanwhile
    (kept there), else None."""
    _prepare_target(out_dir, force)
    if out_dir.exists():
        trash = out_dir.parent / tmp_name(f".{out_dir.name}.old")
        os.rename(out_dir, trash)
        os.rename(tmp, out_dir)
        fsync_dir(out_dir.parent)
        return None if _remove_export_folder(trash, whole=False) else trash
    os.rename(tmp, out_dir)
    fsync_dir(out_dir.parent)
    return None


def export_command(
    subject_ref: str,
    out_dir: Path,
    force: bool,
    cache: Cache,
    run_dag: Callable[..., dict[str, Any]],
    console: Any,
    progress: Any = None,
) -> ExportResult:
    """Preprocess what is missing, export (progress on `progress`, a rich Console or None), print where and how big."""
    from commands.inspect import _size
    from pipeline.subject import find_subject

    subject = find_subject(subject_ref)
    target = Path(out_dir).expanduser().absolute()
    clean_leftovers(target)
    _prepare_target(target, force)  # fail before any preprocessing
    run_dag(subject_ref, ["shards"])
    res = export_subject(cache, subject, out_dir, force=force, console=progress)
    console.print(f"exported {subject.id}: {res.files} files, {_size(res.bytes)} in {res.seconds:.2f} s -> {res.path}")
    if res.kept is not None:
        console.print(f"note: files appeared in the old export while it was replaced; they are kept in {res.kept}")
    return res
