"""The content-addressed artifact store: ``<cache>/artifacts/<stage>/<key>/`` directories (`Artifact`), the refs,
the per-key locks (a writer's exclusive lock, the readers' shared 'in use' lock) and the temp folders. The runner that
fills it is ``pipeline.engine.cache``."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.engine.manifest import MANIFEST, read_manifest
from pipeline.engine.tmpnames import FOREIGN_TMP_STALE_S, HOST, alive, parse_tmp_name, tmp_name
from pipeline.errors import ArtifactError, FreeclothError
from pipeline.io import read_json, write_json


# -------------------------------------------------------------------------------------------------------- artifacts
@dataclass(frozen=True)
class Artifact:
    """A finished, immutable stage output directory."""

    stage: str
    key: str
    path: Path

    def file(self, name: str) -> Path:
        p = self.path / name
        if not p.exists():
            raise ArtifactError(f"{p}: missing from artifact {self.stage}/{self.key[:12]}")
        return p

    @property
    def manifest(self) -> dict[str, Any]:
        """The checked manifest (an ArtifactError naming the file and field when it is unreadable or incomplete)."""
        return read_manifest(self.path / MANIFEST)


READ_ONLY_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


class Cache:
    """On-disk cache: ``artifacts/<stage>/<key>/``, ``refs/<subject>/<stage>`` (latest key), ``locks/``, ``tmp/``."""

    def __init__(self, root: Path | str):
        self.root = Path(root).expanduser()
        self.read_only = False  # a shared, published cache: read-only work needs no write (see `reading`)
        for sub in ("artifacts", "refs", "locks", "tmp"):
            p = self.root / sub
            try:
                p.mkdir(parents=True, exist_ok=True)
            except (FileExistsError, NotADirectoryError):
                bad = next((q for q in (self.root, *self.root.parents) if q.exists() and not q.is_dir()), p)
                raise FreeclothError(
                    f"{bad}: not a folder, so it cannot hold the cache (--cache-dir, FREECLOTH_CACHE)"
                ) from None
            except OSError as e:
                if e.errno not in READ_ONLY_ERRNOS:
                    raise
                self.read_only = True
        if not self.read_only and not os.access(self.root / "locks", os.W_OK):
            self.read_only = True

    def path(self, stage: str, key: str) -> Path:
        return self.root / "artifacts" / stage / key

    def get(self, stage: str, key: str) -> Artifact | None:
        p = self.path(stage, key)
        return Artifact(stage, key, p) if (p / MANIFEST).is_file() else None

    @contextlib.contextmanager
    def lock(self, key: str, what: str = "") -> Iterator[None]:
        """Exclusive per-key lock; released by the kernel if the process dies. In a read-only cache: a
        `FreeclothError` saying what cannot be built (`what`, e.g. 'stage render of demo-skirt')."""
        path = self.root / "locks" / f"{key}.lock"
        try:
            f = open(path, "a+")  # noqa: SIM115 (closed below; the error of opening it is the message)
        except OSError as e:
            if e.errno not in READ_ONLY_ERRNOS:
                raise
            raise FreeclothError(
                f"{self.root}: the cache is read-only ({os.strerror(e.errno or 0)}), so {what or key[:12]} cannot be "
                "built in it; use a writable --cache-dir (or build it where the cache is writable)"
            ) from None
        with f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    @contextlib.contextmanager
    def reading(self, key: str) -> Iterator[None]:
        """Shared 'in use' lock of an artifact (``locks/<key>.use``): `gc` never removes an artifact while any process
        holds it. Separate from `lock`, so builders never wait for readers. In a read-only cache the lock file is
        opened read-only (flock needs no write access), and where it does not exist no lock is taken: nobody can
        create it to claim the artifact, and a gc with write access would create it first."""
        path = self.root / "locks" / f"{key}.use"
        try:
            f = open(path, "a+")  # noqa: SIM115
        except OSError as e:
            if e.errno not in READ_ONLY_ERRNOS:
                raise
            try:
                f = open(path)  # noqa: SIM115
            except FileNotFoundError:
                yield
                return
        with f:
            fcntl.flock(f.fileno(), fcntl.LOCK_SH)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    @contextlib.contextmanager
    def try_claim(self, key: str) -> Iterator[bool]:
        """Both locks of `key`, exclusive and without waiting: yields False when a process builds or reads it."""
        with open(self.root / "locks" / f"{key}.lock", "a+") as b, open(self.root / "locks" / f"{key}.use", "a+") as u:
            try:
                fcntl.flock(b.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.flock(u.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(u.fileno(), fcntl.LOCK_UN)
                fcntl.flock(b.fileno(), fcntl.LOCK_UN)

    def set_ref(self, subject: str, stage: str, key: str) -> None:
        p = self.root / "refs" / subject / f"{stage}.json"
        ref = {"stage": stage, "key": key}
        with contextlib.suppress(OSError, ValueError):
            if json.loads(p.read_text()) == ref:  # a warm run writes nothing (its fsyncs were a tenth of its time)
                return
        write_json(p, ref)

    def drop_ref(self, subject: str, stage: str) -> None:
        (self.root / "refs" / subject / f"{stage}.json").unlink(missing_ok=True)

    def ref(self, subject: str, stage: str) -> str | None:
        p = self.root / "refs" / subject / f"{stage}.json"
        return _ref_key(p) if p.is_file() else None

    def refs(self) -> dict[str, dict[str, str]]:
        """subject -> stage -> key of the latest run."""
        out: dict[str, dict[str, str]] = {}
        for p in sorted((self.root / "refs").glob("*/*.json")):
            out.setdefault(p.parent.name, {})[p.stem] = _ref_key(p)
        return out

    def artifacts(self) -> list[Artifact]:
        arts = []
        for p in sorted((self.root / "artifacts").glob("*/*")):
            if (p / MANIFEST).is_file():
                arts.append(Artifact(p.parent.name, p.name, p))
        return arts

    def find(self, prefix: str) -> Artifact:
        """An artifact by (unique) key prefix."""
        hits = [a for a in self.artifacts() if a.key.startswith(prefix)]
        if not hits:
            raise FreeclothError(f"{self.root}: no artifact with key prefix '{prefix}'")
        if len(hits) > 1:
            raise FreeclothError(f"{self.root}: key prefix '{prefix}' is ambiguous ({len(hits)} artifacts)")
        return hits[0]

    def stale_tmp(self) -> list[Path]:
        """Temp directories left by dead processes (kill -9, power loss). A name from this host carries a pid that is
        checked; one from another host (a cluster's shared cache) is stale only when untouched for
        `FOREIGN_TMP_STALE_S`, since its pid cannot be checked from here. Old names without a host are checked as
        local."""
        out = []
        for p in sorted((self.root / "tmp").iterdir()):
            host, pid = parse_tmp_name(p.name)
            if host not in (None, HOST):
                try:
                    if time.time() - p.stat().st_mtime < FOREIGN_TMP_STALE_S:
                        continue
                except FileNotFoundError:
                    continue
            elif pid is not None and alive(pid):
                continue
            out.append(p)
        return out

    def clean_tmp(self) -> int:
        """Remove the `stale_tmp` directories. Returns how many."""
        stale = self.stale_tmp()
        for p in stale:
            remove_tmp(p)
        return len(stale)

    @contextlib.contextmanager
    def outside_tmp(self, path: Path, marker: str) -> Iterator[None]:
        """Record `path`, a temp folder this process writes outside the cache (an export's) holding the file
        `marker`, in ``tmp/``: should the process die, gc (or the next run) removes it with the record. A cache that
        is read-only keeps no record (the next export of the same folder still removes it)."""
        try:
            rec = self.new_tmp("outside")
            write_json(rec / OUTSIDE, {"path": str(path), "marker": marker})
        except OSError:
            rec = None
        try:
            yield
        finally:
            if rec is not None:
                shutil.rmtree(rec, ignore_errors=True)

    def new_tmp(self, stage: str) -> Path:
        p = self.root / "tmp" / tmp_name(stage)
        p.mkdir(parents=True)
        return p


OUTSIDE = "outside.json"  # Cache.outside_tmp's record


def outside_target(p: Path) -> Path | None:
    """The folder outside the cache that the temp entry `p` records (`Cache.outside_tmp`) when it is still there and
    provably that writer's: named after the same host and pid, holding its marker file."""
    rec = p / OUTSIDE
    if not rec.is_file():
        return None
    try:
        data = read_json(rec)
        target, marker = Path(str(data["path"])), str(data["marker"])
    except (FreeclothError, KeyError, TypeError):
        return None
    same = parse_tmp_name(target.name) == parse_tmp_name(p.name)
    ok = same and target.is_dir() and not target.is_symlink() and (target / marker).is_file()
    return target if ok else None


def remove_tmp(p: Path) -> None:
    """Remove a stale entry of ``tmp/`` (and the outside temp folder it records)."""
    if p.is_dir() and not p.is_symlink():
        target = outside_target(p)
        if target is not None:
            shutil.rmtree(target, ignore_errors=True)
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def _ref_key(p: Path) -> str:
    ref = read_json(p)
    if not isinstance(ref, dict) or not isinstance(ref.get("key"), str):
        raise ArtifactError(f"{p}: key: missing or not a string (delete the file; the next run rewrites it)")
    return ref["key"]
