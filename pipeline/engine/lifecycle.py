"""The cache over time: what is stale and why (``status``), what may go (``gc``), and lineage both ways.

Everything here reads the artifact manifests (``params``, ``inputs``, ``subject``, ``created_at``) and the current
plans of the subject manifests; nothing runs a stage. An artifact is *reachable* when a loadable subject manifest's
current plan names its key, when a training run under ``<cache>/runs/`` trained on it (its ``config.json`` records
the shards directory), or when ``--keep`` names its subject — and so is everything upstream of it.

``gc`` removes one artifact at a time, atomically: it claims the artifact's two locks without waiting (a process that
builds it or has it in use keeps it, see ``Cache.try_claim``), renames the directory into ``tmp/`` (after which no
reader, ``inspect`` included, sees it) and only then deletes the files. A crash midway leaves a temp directory that
the next run or gc removes, never a half-deleted artifact.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pipeline.engine.cache import Pipeline
from pipeline.engine.manifest import ENGINE_VERSION, MANIFEST
from pipeline.engine.store import Cache, outside_target, remove_tmp
from pipeline.engine.tmpnames import tmp_name
from pipeline.errors import FreeclothError
from pipeline.io import fsync_dir, read_json

RUNS = "runs"
RUN_CONFIG = "config.json"  # model.train.loop.RUN_CONFIG: records "shards", the artifact directory a run trained on
RUN_CHECKPOINT = "last.pt"


# ---------------------------------------------------------------------------------------------------- the index
@dataclass(frozen=True)
class Entry:
    """One artifact directory as its manifest describes it (`error` set when the manifest is unreadable)."""

    stage: str
    key: str
    path: Path
    subject: str | None = None
    version: str | None = None
    created_at: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)  # input stage name -> key
    mtime_ns: int = 0
    error: str | None = None


def index(cache: Cache) -> dict[str, Entry]:
    """key -> Entry for every artifact directory (keys hash the stage name, so they are unique across stages).
    Directories without a manifest (never produced by the engine) appear with `error` set."""
    out: dict[str, Entry] = {}
    for p in sorted((cache.root / "artifacts").glob("*/*")):
        if not p.is_dir():
            continue
        m = p / MANIFEST
        if not m.is_file():
            out[p.name] = Entry(p.parent.name, p.name, p, error="no manifest.json")
            continue
        try:
            man = read_json(m)
            inputs = {n: str(v["key"]) for n, v in man.get("inputs", {}).items()}
        except (FreeclothError, KeyError, TypeError, AttributeError) as e:
            out[p.name] = Entry(p.parent.name, p.name, p, error=f"unreadable manifest ({e})")
            continue
        out[p.name] = Entry(
            stage=p.parent.name,
            key=p.name,
            path=p,
            subject=man.get("subject"),
            version=man.get("version"),
            created_at=str(man.get("created_at", "")),
            params=man.get("params", {}),
            inputs=inputs,
            mtime_ns=m.stat().st_mtime_ns,
        )
    return out


def dir_size(path: Path) -> int:
    """Bytes of the files under `path` (apparent sizes)."""
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            with contextlib.suppress(FileNotFoundError):  # removed meanwhile
                total += os.lstat(os.path.join(dirpath, f)).st_size
    return total


@dataclass(frozen=True)
class Run:
    """A training run directory and the shards artifact key its config records (None: unreadable, see `error`)."""

    path: Path
    shards_key: str | None
    error: str | None = None


def training_runs(cache: Cache) -> list[Run]:
    """The run directories under ``<cache>/runs/`` that hold a config or a checkpoint."""
    runs = []
    for d in sorted((cache.root / RUNS).glob("*")):
        cfg = d / RUN_CONFIG
        if not cfg.is_file():
            if (d / RUN_CHECKPOINT).is_file():
                runs.append(Run(d, None, f"{cfg}: missing (the run has a checkpoint)"))
            continue
        try:
            data = read_json(cfg)
            shards = data.get("shards_key") or Path(str(data["shards"])).name
        except (FreeclothError, KeyError, TypeError, AttributeError):
            runs.append(Run(d, None, f"{cfg}: shards: missing or unreadable"))
            continue
        runs.append(Run(d, str(shards)))
    return runs


def upstream_closure(idx: dict[str, Entry], keys: Iterable[str]) -> set[str]:
    """`keys` and every key their manifests' inputs reach, transitively (keys missing from the cache included)."""
    seen: set[str] = set()
    todo = list(keys)
    while todo:
        k = todo.pop()
        if k in seen:
            continue
        seen.add(k)
        if k in idx:
            todo.extend(idx[k].inputs.values())
    return seen


# ------------------------------------------------------------------------------------------------------- status
@dataclass(frozen=True)
class Change:
    """One reason an artifact is stale: `what` changed from `old` to `new` (MISSING: not set on that side)."""

    what: str
    old: Any
    new: Any

    def __str__(self) -> str:
        return f"{self.what}: {_fmt(self.old)} → {_fmt(self.new)}"


MISSING = "(unset)"


def _fmt(v: Any) -> str:
    s = v if isinstance(v, str) else json.dumps(v, sort_keys=True)
    return s if len(s) <= 60 else s[:57] + "..."


def param_changes(old: Any, new: Any, prefix: str = "") -> list[Change]:
    """Leaf-wise differences of two JSON values, dotted paths (lists of equal length element-wise, ``a[1].b``)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[Change] = []
        for k in sorted(set(old) | set(new)):
            path = f"{prefix}.{k}" if prefix else str(k)
            if k not in old:
                out.append(Change(path, MISSING, new[k]))
            elif k not in new:
                out.append(Change(path, old[k], MISSING))
            else:
                out.extend(param_changes(old[k], new[k], path))
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [c for i, (a, b) in enumerate(zip(old, new, strict=True)) for c in param_changes(a, b, f"{prefix}[{i}]")]
    return [] if old == new else [Change(prefix or "params", old, new)]


@dataclass(frozen=True)
class StageStatus:
    subject: str
    stage: str
    key: str
    state: Literal["cached", "stale", "missing"]
    old_key: str | None = None  # stale: the newest artifact of this subject and stage
    old_created_at: str | None = None
    why: tuple[Change, ...] = ()

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"subject": self.subject, "stage": self.stage, "key": self.key, "state": self.state}
        if self.state == "stale":
            out["stale_key"] = self.old_key
            out["stale_created_at"] = self.old_created_at
            out["why"] = [{"what": c.what, "old": c.old, "new": c.new, "text": str(c)} for c in self.why]
        return out


def subject_status(pipeline: Pipeline, cache: Cache, subject: Any, idx: dict[str, Entry]) -> list[StageStatus]:
    """Per stage of the subject's full plan: cached (its key is in the cache), stale (another artifact of the same
    subject and stage is: the one its last run used, else the newest, with what differs between its manifest and the
    plan) or missing."""
    out = []
    for ps in pipeline.plan(subject, list(pipeline.stages)):
        name = ps.stage.name
        if cache.get(name, ps.key) is not None:
            out.append(StageStatus(subject.id, name, ps.key, "cached"))
            continue
        olds = [e for e in idx.values() if e.stage == name and e.subject == subject.id and e.error is None]
        if not olds:
            out.append(StageStatus(subject.id, name, ps.key, "missing"))
            continue
        # what the subject's last run used for this stage (its ref), else the newest such artifact
        ref = cache.ref(subject.id, name)
        old = next((e for e in olds if e.key == ref), None) or max(olds, key=lambda e: (e.created_at, e.mtime_ns))
        why = []
        if old.version != ps.stage.version:
            why.append(Change("stage version", old.version, ps.stage.version))
        why += param_changes(old.params, ps.params.model_dump(mode="json"))
        for n in sorted(set(old.inputs) | set(ps.input_keys)):
            a, b = old.inputs.get(n, MISSING), ps.input_keys.get(n, MISSING)
            if a != b:
                why.append(Change(f"input {n}", a[:12], b[:12]))
        if not why:  # same stage version, params and inputs: only the key scheme can differ
            why.append(Change("engine version", "older", ENGINE_VERSION))
        out.append(StageStatus(subject.id, name, ps.key, "stale", old.key, old.created_at, tuple(why)))
    return out


# ----------------------------------------------------------------------------------------------------------- gc
@dataclass(frozen=True)
class Victim:
    entry: Entry
    size: int
    reason: str


@dataclass
class GcPlan:
    remove: list[Victim]  # downstream stages first
    kept: dict[str, str]  # key -> why it is kept
    kept_size: int
    tmp: list[tuple[Path, int]]  # stale temp directories and their sizes
    warnings: list[str]
    plans: dict[str, dict[str, str]]  # subject -> stage -> key of its current plan

    @property
    def freeable(self) -> int:
        return sum(v.size for v in self.remove) + sum(s for _, s in self.tmp)


def plan_gc(
    cache: Cache,
    pipeline: Pipeline,
    subjects: Sequence[tuple[Path, Any]],
    keep: Sequence[str] = (),
) -> GcPlan:
    """What gc would remove. subjects: (manifest path, Subject or the exception loading it raised). The artifacts of
    a subject whose manifest does not load are all kept (its plan is unknown); a run whose config is unreadable is an
    error (which shards it needs is unknown)."""
    idx = index(cache)
    warnings: list[str] = []
    why: dict[str, str] = {}
    plans: dict[str, dict[str, str]] = {}
    broken: set[str] = set()
    for path, s in subjects:
        try:
            if isinstance(s, BaseException):
                raise s
            plans[s.id] = {ps.stage.name: ps.key for ps in pipeline.plan(s, list(pipeline.stages))}
        except FreeclothError as e:
            broken.add(path.stem)  # a manifest's id must equal its file name
            warnings.append(f"{path}: does not load, so all of subject '{path.stem}'s artifacts are kept ({e})")
            continue
        for k in upstream_closure(idx, plans[s.id].values()):
            why.setdefault(k, f"current plan of {s.id}")
    known = set(plans) | broken | {e.subject for e in idx.values() if e.subject}
    unknown = [k for k in keep if k not in known]
    if unknown:
        raise FreeclothError(f"--keep: no subject {', '.join(unknown)} in the manifests or the cache")
    for k in keep:
        for e in idx.values():
            if e.subject == k:
                for u in upstream_closure(idx, [e.key]):
                    why.setdefault(u, f"--keep {k}")
    for run in training_runs(cache):
        if run.shards_key is None:
            raise FreeclothError(f"{run.error}: cannot tell which shards it trained on; fix or remove the run")
        if run.shards_key not in idx:
            warnings.append(f"{run.path}: its shards {run.shards_key[:12]} are not in this cache")
        for k in upstream_closure(idx, [run.shards_key]):
            why.setdefault(k, f"run {run.path.name}")
    for e in idx.values():
        if e.subject in broken:
            why.setdefault(e.key, f"{e.subject}: manifest does not load")
    order = {n: i for i, n in enumerate(pipeline.stages)}
    remove = []
    for e in idx.values():
        if e.key in why:
            continue
        if e.error is not None:
            reason = e.error
        elif e.subject in plans:
            reason = f"superseded: not in {e.subject}'s current plan"
        else:
            reason = f"no manifest for subject '{e.subject}'"
        remove.append(Victim(e, dir_size(e.path), reason))
    remove.sort(key=lambda v: (-order.get(v.entry.stage, len(order)), v.entry.subject or "", v.entry.key))
    kept_size = sum(dir_size(idx[k].path) for k in why if k in idx)
    tmp = [(p, _tmp_size(p)) for p in cache.stale_tmp()]
    return GcPlan(remove, {k: v for k, v in why.items() if k in idx}, kept_size, tmp, warnings, plans)


def _tmp_size(p: Path) -> int:
    if not p.is_dir():
        return p.stat().st_size
    target = outside_target(p)
    return dir_size(p) + (dir_size(target) if target is not None else 0)


@dataclass
class GcResult:
    removed: list[Victim] = field(default_factory=list)
    in_use: list[Victim] = field(default_factory=list)  # claimed by another process: kept this time
    freed: int = 0
    tmp_removed: int = 0
    refs_fixed: list[str] = field(default_factory=list)


def remove_artifact(cache: Cache, entry: Entry) -> bool:
    """Remove one artifact atomically (claim its locks, rename it out of ``artifacts/``, then delete). False when
    another process builds or uses it (left as it is)."""
    with cache.try_claim(entry.key) as claimed:
        if not claimed:
            return False
        if not entry.path.exists():
            return True
        trash = cache.root / "tmp" / tmp_name(f"gc-{entry.stage}")
        os.rename(entry.path, trash)
        fsync_dir(entry.path.parent)
    shutil.rmtree(trash, ignore_errors=True)
    return True


def run_gc(cache: Cache, plan: GcPlan) -> GcResult:
    """Carry out a `plan_gc` plan: artifacts one by one, then the refs that named them, then stale temp dirs."""
    res = GcResult()
    for v in plan.remove:
        if remove_artifact(cache, v.entry):
            res.removed.append(v)
            res.freed += v.size
        else:
            res.in_use.append(v)
    gone = {v.entry.key for v in res.removed}
    for subject, stages in cache.refs().items():
        for stage, key in stages.items():
            if key not in gone:
                continue
            planned = plan.plans.get(subject, {}).get(stage)
            if planned is not None and cache.get(stage, planned) is not None:
                cache.set_ref(subject, stage, planned)  # `inspect SUBJECT` then shows the current artifact
                res.refs_fixed.append(f"{subject}/{stage} -> {planned[:12]}")
            else:
                cache.drop_ref(subject, stage)
                res.refs_fixed.append(f"{subject}/{stage} dropped")
    for p, size in plan.tmp:  # their processes are dead: nobody can be writing them
        remove_tmp(p)
        res.tmp_removed += 1
        res.freed += size
    return res


# ------------------------------------------------------------------------------------------------------ lineage
def _up(idx: dict[str, Entry], key: str, stage: str, depth: int = 0) -> dict[str, Any]:
    e = idx.get(key)
    node: dict[str, Any] = {"stage": e.stage if e else stage, "key": key, "present": e is not None}
    if e is not None:
        node["subject"] = e.subject
        if depth < 32:
            node["inputs"] = [_up(idx, k, n, depth + 1) for n, k in e.inputs.items()]
    return node


def _down(
    idx: dict[str, Entry], children: dict[str, list[str]], runs: dict[str, list[Run]], key: str, depth: int = 0
) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = [{"run": r.path.name, "path": str(r.path)} for r in runs.get(key, [])]
    for k in children.get(key, []):
        e = idx[k]
        node: dict[str, Any] = {"stage": e.stage, "key": k, "subject": e.subject}
        if depth < 32:
            node["used_by"] = _down(idx, children, runs, k, depth + 1)
        out.append(node)
    return out


def lineage(cache: Cache, key: str, idx: dict[str, Entry] | None = None) -> dict[str, Any]:
    """What the artifact `key` was built from (its inputs, recursively; ``present`` False once gc removed one) and
    what was built from it (artifacts whose manifests name it as an input, recursively, and training runs)."""
    idx = idx if idx is not None else index(cache)
    children: dict[str, list[str]] = {}
    for e in idx.values():
        for k in e.inputs.values():
            children.setdefault(k, []).append(e.key)
    runs: dict[str, list[Run]] = {}
    for r in training_runs(cache):
        if r.shards_key:
            runs.setdefault(r.shards_key, []).append(r)
    e = idx.get(key)
    upstream = [_up(idx, k, n) for n, k in e.inputs.items()] if e else []
    return {"built_from": upstream, "used_by": _down(idx, children, runs, key)}
