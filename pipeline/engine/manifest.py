"""Artifact manifests: what they must hold, their self-checksum, and verification of an artifact against its manifest.

A manifest (``<artifact>/manifest.json``) records the stage, version, key, params, input keys and, per file, the size
and sha256. Three things make it checkable on its own: ``engine`` + ``stage`` + ``version`` + ``params`` + ``inputs``
hash to the artifact's key (the folder name), ``files`` must match the files, and ``manifest_sha256`` is the sha256 of
the canonical JSON of everything else (manifests written before it existed have none; the other two checks still
apply). A manifest that is not JSON or misses a field is an ``ArtifactError`` naming the file and the field.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any, Protocol

from pipeline.errors import ArtifactError
from pipeline.io import canonical_json, read_json, sha256_file

ENGINE_VERSION = "2"  # bump when the bytes a stage writes change for the same inputs (e.g. npz level)

MANIFEST = "manifest.json"
CHECKSUM = "manifest_sha256"
_SHA = re.compile(r"^[0-9a-f]{64}$")


class _ArtifactLike(Protocol):
    stage: str
    key: str
    path: Path


def key_of(engine: str, stage: str, version: str, params: dict[str, Any], input_keys: dict[str, str]) -> str:
    """The artifact key: sha256 over (engine version, stage name, stage version, canonical params JSON, input keys)."""
    payload = canonical_json(
        {"engine": engine, "stage": stage, "version": version, "params": params, "inputs": input_keys}
    )
    return hashlib.sha256(payload.encode()).hexdigest()


def checksum(manifest: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a manifest without its own checksum field."""
    return hashlib.sha256(canonical_json({k: v for k, v in manifest.items() if k != CHECKSUM}).encode()).hexdigest()


def seal(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest with its checksum added (what the engine writes)."""
    return {**manifest, CHECKSUM: checksum(manifest)}


def check_manifest(man: Any, path: Path) -> dict[str, Any]:
    """`man` if it has the fields the engine and readers rely on, else an ArtifactError '<path>: <field>: ...'."""
    if not isinstance(man, dict):
        raise ArtifactError(f"{path}: (top level): expected a JSON object, got {type(man).__name__}")
    for name in ("stage", "version", "key"):
        if not isinstance(man.get(name), str):
            raise ArtifactError(f"{path}: {name}: missing or not a string")
    for name in ("params", "inputs", "files"):
        if not isinstance(man.get(name), dict):
            raise ArtifactError(f"{path}: {name}: missing or not an object")
    for n, v in man["inputs"].items():
        if not isinstance(v, dict) or not isinstance(v.get("key"), str) or not isinstance(v.get("stage"), str):
            raise ArtifactError(f"{path}: inputs.{n}: expected {{stage, key}}")
    for rel, e in man["files"].items():
        size = e.get("size") if isinstance(e, dict) else None
        sha = e.get("sha256") if isinstance(e, dict) else None
        if not isinstance(size, int) or isinstance(size, bool) or not isinstance(sha, str) or not _SHA.match(sha):
            raise ArtifactError(f"{path}: files.{rel}: expected {{size: int, sha256: 64 hex digits}}")
    if "stats" in man and not isinstance(man["stats"], dict):
        raise ArtifactError(f"{path}: stats: not an object")
    return man


def read_manifest(path: Path) -> dict[str, Any]:
    """Read and check one manifest.json (ArtifactError naming the file and field when it is not usable)."""
    return check_manifest(read_json(path), Path(path))


def manifest_problems(artifact: _ArtifactLike, engine: str) -> list[str]:
    """What is wrong with the artifact's manifest itself (empty = it is consistent with its folder and its key)."""
    path = artifact.path / MANIFEST
    try:
        man = read_manifest(path)
    except ArtifactError as e:
        return [str(e)]
    problems = []
    if man["stage"] != artifact.stage or man["key"] != artifact.key:
        problems.append(f"{path}: stage/key: {man['stage']}/{man['key'][:12]} is not its folder's")
    if CHECKSUM in man and man[CHECKSUM] != checksum(man):
        problems.append(f"{path}: content changed (manifest_sha256 differs)")
    inputs = {n: v["key"] for n, v in man["inputs"].items()}
    recomputed = key_of(str(man.get("engine", engine)), man["stage"], man["version"], man["params"], inputs)
    if recomputed != artifact.key:
        problems.append(f"{path}: params/inputs changed (they no longer hash to the key {artifact.key[:12]})")
    return problems


def verify(artifact: _ArtifactLike, engine: str | None = None) -> list[str]:
    """Check the manifest (above) and re-hash every file against it; returns the problems found (empty = intact)."""
    if engine is None:
        engine = ENGINE_VERSION
    problems = manifest_problems(artifact, engine)
    try:
        recorded = read_manifest(artifact.path / MANIFEST)["files"]
    except ArtifactError:
        return problems
    actual = {p.relative_to(artifact.path).as_posix() for p in artifact.path.rglob("*") if p.is_file()} - {MANIFEST}
    for rel, entry in recorded.items():
        p = artifact.path / rel
        if not p.is_file():
            problems.append(f"{p}: missing")
        elif p.stat().st_size != entry["size"] or sha256_file(p) != entry["sha256"]:
            problems.append(f"{p}: content changed (sha256 differs from manifest)")
    for rel in sorted(actual - set(recorded)):
        problems.append(f"{artifact.path / rel}: not in manifest")
    return problems


def orphans(cache_root: Path) -> list[Path]:
    """Entries under ``<cache>/artifacts`` that are no artifact: folders without a manifest.json (left by hand or by
    a tool that deleted it) and stray files."""
    out = []
    root = Path(cache_root) / "artifacts"
    for p in sorted(root.glob("*")):
        if not p.is_dir():
            out.append(p)
            continue
        for q in sorted(p.iterdir()):
            if not q.is_dir() or not (q / MANIFEST).is_file():
                out.append(q)
    return out
