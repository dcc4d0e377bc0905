"""The staged DAG engine and its content-addressed artifact cache.

A stage declares a name, a version, its input stages, a params model and the files it writes. Its artifact lives at
``<cache>/artifacts/<stage>/<key>/`` where ``key = sha256(name, version, canonical params JSON, input keys)``, so keys
are known before anything runs: an unchanged DAG executes nothing, and changing one parameter changes the keys of that
stage and everything downstream only.

Atomicity: a stage writes into ``<cache>/tmp/<unique>/``; the engine hashes the files, writes ``manifest.json``, fsyncs
and renames the directory into place. An artifact therefore exists whole or not at all — a stage that raises, Ctrl-C or
kill -9 leaves only a temp directory, which the next run removes. A file lock per key (``fcntl.flock``) makes a second
process wait for the first and then reuse its result; a shared 'in use' lock per key (``Cache.reading``), held by a
run on every artifact it uses, keeps ``freecloth gc`` (``pipeline.engine.lifecycle``) from removing it meanwhile.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import importlib
import json
import os
import platform
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol, TypeVar

from pydantic import BaseModel

from pipeline.engine.executors import Executor, LocalExecutor
from pipeline.engine.io import fsync_dir, read_json, sha256_file, write_json
from pipeline.engine.manifest import MANIFEST, key_of, read_manifest, seal
from pipeline.engine.manifest import verify as verify  # re-exported: `from pipeline.engine.cache import verify`
from pipeline.engine.tmpnames import FOREIGN_TMP_STALE_S, HOST, alive, parse_tmp_name, tmp_name
from pipeline.errors import ArtifactError, FreeclothError, interrupt_note

T = TypeVar("T")
R = TypeVar("R")

ENGINE_VERSION = "2"  # bump when the bytes a stage writes change for the same inputs (e.g. npz level)


# ----------------------------------------------------------------------------------------------------------- stages
@dataclass(frozen=True)
class Stage:
    """A node of the DAG.

    run: ``"module:function"`` (imported lazily so a fully cached run never imports torch) or a callable taking a
        ``StageContext`` and returning a dict of stats for the manifest (e.g. ``{"rows": 64}``).
    params_for: subject -> params model instance; only what this stage depends on goes into its key.
    outputs: glob patterns of the files the stage must produce (checked after it runs).
    """

    name: str
    version: str
    inputs: tuple[str, ...]
    params_for: Callable[[Any], BaseModel]
    run: str | Callable[[StageContext], dict[str, Any] | None]
    outputs: tuple[str, ...] = ()
    description: str = ""

    def resolve(self) -> Callable[[StageContext], dict[str, Any] | None]:
        if callable(self.run):
            return self.run
        mod, _, fn = self.run.partition(":")
        return getattr(importlib.import_module(mod), fn)


def artifact_key(stage: Stage, params: BaseModel, input_keys: dict[str, str]) -> str:
    """sha256 over (engine version, stage name, stage version, canonical params JSON, input keys)."""
    return key_of(ENGINE_VERSION, stage.name, stage.version, params.model_dump(mode="json"), input_keys)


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


# --------------------------------------------------------------------------------------------------------- running
class Reporter(Protocol):
    """What the engine tells the outside world (the CLI shows it with rich)."""

    def stage_start(self, stage: str, key: str, cached: bool) -> None: ...

    def stage_total(self, stage: str, total: int) -> None: ...

    def stage_advance(self, stage: str, n: int = 1) -> None: ...

    def stage_status(self, stage: str, text: str) -> None:
        """What a running stage is doing now, when it is slow one-time work (a line on its progress row)."""
        ...

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None: ...


class NullReporter:
    def stage_start(self, stage: str, key: str, cached: bool) -> None:
        pass

    def stage_total(self, stage: str, total: int) -> None:
        pass

    def stage_advance(self, stage: str, n: int = 1) -> None:
        pass

    def stage_status(self, stage: str, text: str) -> None:
        pass

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None:
        pass


@dataclass
class StageContext:
    """What a stage's run function receives."""

    stage: Stage
    subject: Any
    params: BaseModel
    inputs: dict[str, Artifact]
    out_dir: Path
    cache: Cache
    reporter: Reporter = field(default_factory=NullReporter)
    workers: int = 1
    executor: Executor | None = None  # None: LocalExecutor(workers)

    def track(self, items: Sequence[T]) -> Iterator[T]:
        """Iterate while advancing the progress bar."""
        self.reporter.stage_total(self.stage.name, len(items))
        for it in items:
            yield it
            self.reporter.stage_advance(self.stage.name)

    def status(self, text: str) -> None:
        """Show what the stage is doing now on its progress row (for slow one-time work)."""
        self.reporter.stage_status(self.stage.name, text)

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
        labels: Sequence[str] | None = None,
    ) -> list[R]:
        """Ordered map over items on the run's executor (a fork pool when workers > 1, or Ray tasks; results
        identical either way). `initializer(*initargs)` sets per-process state; `labels` name items in errors."""
        self.reporter.stage_total(self.stage.name, len(items))
        ex = self.executor or LocalExecutor(self.workers)
        where = f"subject {getattr(self.subject, 'id', '?')}, stage {self.stage.name}"
        tick = functools.partial(self.reporter.stage_advance, self.stage.name)
        return ex.map(fn, items, initializer, initargs, labels=labels, where=where, advance=tick)


@dataclass(frozen=True)
class PlannedStage:
    stage: Stage
    params: BaseModel
    key: str
    input_keys: dict[str, str]


@dataclass(frozen=True)
class StageResult:
    stage: str
    key: str
    status: str  # "cached" | "ran"
    seconds: float
    artifact: Artifact


class Pipeline:
    """A set of stages forming a DAG (inputs must name stages of the same pipeline)."""

    def __init__(self, stages: Iterable[Stage]):
        self.stages: dict[str, Stage] = {}
        for s in stages:
            missing = [i for i in s.inputs if i not in self.stages]
            if missing:
                raise ValueError(f"stage {s.name}: inputs {missing} must be declared before it")
            self.stages[s.name] = s

    def upstream(self, targets: Iterable[str]) -> list[str]:
        """Stage names needed for `targets`, in topological (declaration) order."""
        need: set[str] = set()

        def visit(n: str) -> None:
            if n not in self.stages:
                raise FreeclothError(f"unknown stage '{n}' (stages: {', '.join(self.stages)})")
            if n in need:
                return
            need.add(n)
            for i in self.stages[n].inputs:
                visit(i)

        for t in targets:
            visit(t)
        return [n for n in self.stages if n in need]

    def downstream(self, names: Iterable[str]) -> set[str]:
        out = set(names)
        for n, s in self.stages.items():  # declaration order is topological
            if any(i in out for i in s.inputs):
                out.add(n)
        return out

    def plan(self, subject: Any, targets: Iterable[str]) -> list[PlannedStage]:
        keys: dict[str, str] = {}
        plan = []
        for name in self.upstream(targets):
            st = self.stages[name]
            params = st.params_for(subject)
            ikeys = {i: keys[i] for i in st.inputs}
            keys[name] = artifact_key(st, params, ikeys)
            plan.append(PlannedStage(st, params, keys[name], ikeys))
        return plan

    def run(
        self,
        subject: Any,
        cache: Cache,
        targets: Iterable[str],
        force: Iterable[str] = (),
        reporter: Reporter | None = None,
        workers: int = 1,
        executor: Executor | None = None,
    ) -> dict[str, StageResult]:
        """Build what is missing for `targets`; `force` re-runs those stages and everything downstream of them.
        `executor` runs the stages and their per-frame work (default: this process + a fork pool of `workers`)."""
        reporter = reporter or NullReporter()
        executor = executor or LocalExecutor(workers)
        force = set(force)
        for f in force:
            if f not in self.stages:
                raise FreeclothError(f"--force: unknown stage '{f}' (stages: {', '.join(self.stages)})")
        forced = self.downstream(force)
        cache.clean_tmp()
        results: dict[str, StageResult] = {}
        with contextlib.ExitStack() as in_use:  # every artifact of the run stays 'in use' (safe from gc) until it ends
            for ps in self.plan(subject, targets):
                inputs = {i: results[i].artifact for i in ps.stage.inputs}
                redo = ps.stage.name in forced
                try:
                    while True:
                        res = _run_one(ps, subject, cache, inputs, redo, reporter, executor)
                        in_use.enter_context(cache.reading(ps.key))
                        if cache.get(ps.stage.name, ps.key) is not None:
                            break
                        redo = False  # removed by gc between its build and our claim: build it again
                except KeyboardInterrupt as e:
                    done = ", ".join(results) or "none"
                    interrupt_note(
                        e,
                        what=f"stage {ps.stage.name} of {getattr(subject, 'id', '?')}",
                        kept=f"the stages done are cached ({done}); the unfinished {ps.stage.name} left nothing",
                        next="run the same command again (cached stages are not redone)",
                    )
                    raise
                results[ps.stage.name] = res
                if not cache.read_only:  # refs are hints for inspect/status; a read-only cache keeps its own
                    cache.set_ref(subject.id, ps.stage.name, ps.key)
        return results


def _run_one(
    ps: PlannedStage,
    subject: Any,
    cache: Cache,
    inputs: dict[str, Artifact],
    force: bool,
    reporter: Reporter,
    executor: Executor,
) -> StageResult:
    name, key = ps.stage.name, ps.key
    art = cache.get(name, key)
    if art is not None and not force:
        _check_cached(art)
        reporter.stage_start(name, key, cached=True)
        reporter.stage_done(name, key, "cached", 0.0)
        return StageResult(name, key, "cached", 0.0, art)
    with cache.lock(key, f"stage {name} of {getattr(subject, 'id', '?')}"):
        art = cache.get(name, key)
        if art is not None and not force:  # another process built it while we waited
            _check_cached(art)
            reporter.stage_start(name, key, cached=True)
            reporter.stage_done(name, key, "cached", 0.0)
            return StageResult(name, key, "cached", 0.0, art)
        reporter.stage_start(name, key, cached=False)
        tmp = cache.new_tmp(name)
        t0 = time.perf_counter()
        try:
            workers = getattr(executor, "workers", 1)
            ctx = StageContext(ps.stage, subject, ps.params, inputs, tmp, cache, reporter, workers, executor)
            stats = executor.run_stage(ctx) or {}
            seconds = time.perf_counter() - t0
            _check_outputs(ps.stage, tmp)
            _write_manifest(ps, subject, inputs, tmp, stats, seconds)
            final = cache.path(name, key)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():  # forced re-run: swap the new directory in, then drop the old one
                trash = cache.root / "tmp" / tmp_name(f"old-{name}")
                os.rename(final, trash)
                os.rename(tmp, final)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.rename(tmp, final)
            fsync_dir(final.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    reporter.stage_done(name, key, "ran", seconds)
    return StageResult(name, key, "ran", seconds, Artifact(name, key, final))


def _check_cached(art: Artifact) -> None:
    """A cached artifact is used only when its manifest is readable and complete (never a KeyError later) and its
    files pass `structure_problem` (sizes, footers: cheap, on every cached hit; `inspect --verify` re-hashes)."""
    try:
        man = art.manifest
    except ArtifactError as e:
        raise ArtifactError(f"{e}; rebuild it with --force {art.stage}") from None
    for rel, entry in man["files"].items():
        problem = structure_problem(art.path / rel, int(entry["size"]))
        if problem is not None:
            subject = man.get("subject") or "SUBJECT"
            raise ArtifactError(
                f"{art.path / rel}: damaged ({problem}); rebuild it: freecloth preprocess subject {subject} --force "
                f"{art.stage}"
            )


# The last bytes a whole file of each kind ends with (Parquet: footer length + magic, PNG: the IEND chunk).
_TAILS = {".parquet": b"PAR1", ".png": b"IEND\xaeB`\x82"}


def structure_problem(path: Path, size: int) -> str | None:
    """Why `path` is not the whole file the manifest recorded, from its size and, for Parquet / npz / PNG, its
    head and footer (a few bytes read, no hash), or None."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return "missing"
    if st.st_size != size:
        return f"{st.st_size} bytes, built with {size}"
    suffix = path.suffix.lower()
    if suffix not in (*_TAILS, ".npz") or size == 0:
        return None
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(max(0, size - 65558))  # a zip's end record sits in its last 64 KiB + 22 bytes
        tail = f.read()
    if suffix == ".parquet":
        footer = int.from_bytes(tail[-8:-4], "little") if len(tail) >= 8 else -1
        if head[:4] != b"PAR1" or not tail.endswith(b"PAR1") or not 0 < footer <= size - 12:
            return "no Parquet footer"
    elif suffix == ".npz" and (head[:2] != b"PK" or b"PK\x05\x06" not in tail):
        return "no zip end record"
    elif suffix == ".png" and not tail.endswith(_TAILS[".png"]):
        return "no PNG end chunk"
    return None


def _check_outputs(stage: Stage, out: Path) -> None:
    for pattern in stage.outputs:
        if not any(out.glob(pattern)):
            raise RuntimeError(f"stage {stage.name} did not write its declared output '{pattern}'")


def library_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in (
        "freecloth",
        "numpy",
        "scipy",
        "torch",
        "trimesh",
        "pyarrow",
        "anny",
        "onnxruntime",
        "opencv-contrib-python-headless",
    ):
        with contextlib.suppress(PackageNotFoundError):
            out[pkg] = version(pkg)
    return out


def file_entries(root: Path) -> dict[str, dict[str, Any]]:
    """Relative path -> {size, sha256} for every file under root except the manifest."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            out[p.relative_to(root).as_posix()] = {"size": p.stat().st_size, "sha256": sha256_file(p)}
    return out


def _write_manifest(
    ps: PlannedStage,
    subject: Any,
    inputs: dict[str, Artifact],
    out: Path,
    stats: dict[str, Any],
    seconds: float,
) -> None:
    for p in out.rglob("*"):  # make file contents durable before the directory becomes visible
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    manifest = {
        "engine": ENGINE_VERSION,
        "stage": ps.stage.name,
        "version": ps.stage.version,
        "key": ps.key,
        "subject": getattr(subject, "id", None),
        "params": ps.params.model_dump(mode="json"),
        "inputs": {n: {"stage": a.stage, "key": a.key} for n, a in inputs.items()},
        "files": file_entries(out),
        "stats": stats,
        "wall_seconds": round(seconds, 3),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "libraries": library_versions(),
    }
    write_json(out / MANIFEST, seal(manifest))
    fsync_dir(out)
