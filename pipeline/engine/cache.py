"""The staged DAG engine: stages, keys and the runner over the content-addressed store (``pipeline.engine.store``).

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
import functools
import importlib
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
from pipeline.engine.manifest import ENGINE_VERSION as ENGINE_VERSION  # re-exported, as the store's names below
from pipeline.engine.manifest import MANIFEST as MANIFEST
from pipeline.engine.manifest import key_of, seal
from pipeline.engine.manifest import verify as verify  # re-exported: `from pipeline.engine.cache import verify`
from pipeline.engine.store import Artifact as Artifact  # the store, re-exported: `from pipeline.engine.cache import`
from pipeline.engine.store import Cache as Cache
from pipeline.engine.tmpnames import tmp_name
from pipeline.errors import ArtifactError, FreeclothError, interrupt_note
from pipeline.io import fsync_dir, sha256_file, write_json

T = TypeVar("T")
R = TypeVar("R")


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
