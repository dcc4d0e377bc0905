"""``freecloth inspect``: what is cached, an artifact's manifest, Parquet schema and row counts, PNG sizes, --verify."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

from rich.text import Text

from pipeline.engine.cache import Artifact, Cache, verify
from pipeline.engine.manifest import orphans
from pipeline.errors import ArtifactError, FreeclothError


def resolve_targets(cache: Cache, target: str | None) -> list[Artifact]:
    """None -> every artifact; 'SUBJECT' -> its latest artifact per stage; 'SUBJECT/STAGE'; or a key prefix."""
    if target is None:
        return cache.artifacts()
    refs = cache.refs()
    subj, _, stage = target.partition("/")
    if subj in refs:
        stages = refs[subj]
        if stage:
            if stage not in stages:
                raise FreeclothError(f"{target}: subject '{subj}' has no '{stage}' artifact (has: {', '.join(stages)})")
            stages = {stage: stages[stage]}
        arts = [cache.get(st, k) for st, k in stages.items()]
        missing = [f"{st}/{k[:12]}" for (st, k), a in zip(stages.items(), arts, strict=True) if a is None]
        if missing:
            raise FreeclothError(f"{target}: referenced artifact(s) missing from the cache: {', '.join(missing)}")
        return [a for a in arts if a is not None]
    if all(c in "0123456789abcdef" for c in target) and len(target) >= 4:
        return [cache.find(target)]
    known = ", ".join(sorted(refs)) or "none"
    raise FreeclothError(f"{target}: not a cached subject (cached: {known}) nor an artifact key prefix")


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000  # type: ignore[assignment]
    return str(n)


def summary(a: Artifact) -> dict[str, Any]:
    try:
        m = a.manifest
    except ArtifactError as e:  # listed, not fatal: `inspect --verify` reports it
        m = {"files": {}, "subject": f"[unreadable manifest: {e}]"}
    files = m.get("files", {})
    return {
        "subject": m.get("subject"),
        "stage": a.stage,
        "key": a.key,
        "size": sum(f["size"] for f in files.values()),
        "files": len(files),
        "created_at": m.get("created_at"),
        "wall_seconds": m.get("wall_seconds"),
        "path": str(a.path),
    }


def details(a: Artifact) -> dict[str, Any]:
    """Manifest plus what the files say about themselves: Parquet schema and row counts, PNG sizes."""
    import pyarrow.parquet as pq

    out: dict[str, Any] = {"manifest": a.manifest, "parquet": {}, "images": {}}
    for p in sorted(a.path.rglob("*.parquet")):
        try:
            meta = pq.read_metadata(p)
            schema = str(meta.schema.to_arrow_schema()).split("\n-- schema metadata")[0]
        except Exception as e:
            err = " ".join(str(e).split())
            out["parquet"][p.relative_to(a.path).as_posix()] = {"error": f"{p}: unreadable Parquet ({err})"}
            continue
        out["parquet"][p.relative_to(a.path).as_posix()] = {
            "rows": meta.num_rows,
            "row_groups": meta.num_row_groups,
            "schema": schema,
        }
    for p in sorted(a.path.rglob("*.png")):
        out["images"][p.relative_to(a.path).as_posix()] = _png_size(p)
    return out


def _png_size(p: Path) -> list[int]:
    with open(p, "rb") as f:
        head = f.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        return []
    return [int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")]


def cache_problems(cache: Cache) -> list[str]:
    """What the whole cache holds besides intact artifacts: orphaned artifact folders (no manifest.json), stray
    files, unreadable refs and refs to artifacts that are gone."""
    out = [
        f"{p}: orphaned artifact folder (no manifest.json)" if p.is_dir() else f"{p}: stray file"
        for p in orphans(cache.root)
    ]
    for p in sorted((cache.root / "refs").glob("*/*.json")):
        try:
            key = cache.ref(p.parent.name, p.stem)
        except ArtifactError as e:
            out.append(str(e))
            continue
        if key is not None and cache.get(p.stem, key) is None:
            out.append(f"{p}: refers to {p.stem}/{key[:12]}, which is not in the cache")
    return out


def verify_command(cache: Cache, target: str | None, json_out: bool, console: Any) -> int:
    """Re-hash every file and check every manifest of the target (all: also orphans and dangling refs)."""
    arts = resolve_targets(cache, target)
    problems = {a.key: verify(a) for a in arts}
    bad = {k: v for k, v in problems.items() if v}
    extra = cache_problems(cache) if target is None else []
    if json_out:
        print(json.dumps({"checked": len(arts), "problems": bad, "cache": extra}, indent=2))
    else:
        for line in [line for v in bad.values() for line in v]:
            console.print(Text.assemble(("changed", "red"), " ", line), highlight=False)
        for line in extra:
            console.print(Text.assemble(("problem", "red"), " ", line), highlight=False)
        verdict = (
            "all intact"
            if not (bad or extra)
            else f"{len(bad)} changed" + (f", {len(extra)} other problem(s)" if extra else "")
        )
        console.print(f"verified {len(arts)} artifact(s): {verdict}")
    return 1 if bad or extra else 0


def inspect_command(cache: Cache, target: str | None, do_verify: bool, json_out: bool, viz: bool, console: Any) -> int:
    if do_verify:
        return verify_command(cache, target, json_out, console)
    arts = resolve_targets(cache, target)
    if viz:
        from commands.previews import preview_png

        for a in arts:
            console.print(f"{a.stage}: {preview_png(a)}")
        return 0
    if target is None:
        rows = [summary(a) for a in arts]
        if json_out:
            print(json.dumps(rows, indent=2))
            return 0
        from rich.table import Table

        t = Table(title=Text(f"artifacts in {cache.root}"))
        for c in ("subject", "stage", "key", "size", "files", "created"):
            t.add_column(c)
        for r in rows:
            cells = (
                str(r["subject"]),
                r["stage"],
                r["key"][:12],
                _size(r["size"]),
                str(r["files"]),
                str(r["created_at"]),
            )
            t.add_row(*(Text(c) for c in cells))
        console.print(t)
        return 0
    infos = [{**summary(a), **details(a)} for a in arts]
    from pipeline.engine.lifecycle import index, lineage

    idx = index(cache)
    for info in infos:
        info["lineage"] = lineage(cache, info["key"], idx)
    if json_out:
        print(json.dumps(infos if len(infos) > 1 else infos[0], indent=2))
        return 0
    for info in infos:
        m = info["manifest"]
        # every line carries user text (paths, params, notes like '[resynth.canonical: subject]'): never markup
        say = functools.partial(console.print, markup=False, highlight=False)
        console.rule(Text(f"{info['stage']} {info['key'][:12]}  ({info['subject']})"))
        say(f"path: {info['path']}")
        say(
            f"size: {_size(info['size'])} in {info['files']} files; built in {m.get('wall_seconds')} s "
            f"at {m.get('created_at')}"
        )
        say(f"params: {json.dumps(m.get('params'), sort_keys=True)}")
        ins = ", ".join(f"{n}={v['key'][:12]}" for n, v in m.get("inputs", {}).items()) or "-"
        say(f"inputs: {ins}")
        if m.get("stats"):
            say(f"stats: {json.dumps(m['stats'], sort_keys=True)}")
        for note in m.get("stats", {}).get("notes", []):  # the choices a stage made, one per line (ReSynth)
            say(f"note: {note}")
        for rel, pq_info in info["parquet"].items():
            if "error" in pq_info:
                say(pq_info["error"], style="red")
                continue
            say(f"parquet {rel}: {pq_info['rows']} rows in {pq_info['row_groups']} row groups")
        first = next((v for v in info["parquet"].values() if "schema" in v), None)
        if first is not None:  # none when every Parquet file is unreadable (each error is printed above)
            say("schema:\n" + first["schema"])
        for rel, wh in info["images"].items():
            say(f"image {rel}: {wh[0]}x{wh[1]}" if wh else f"image {rel}: not a PNG")
        print_lineage(info["lineage"], console)
    return 0


def print_lineage(lin: dict[str, Any], console: Any) -> None:
    """Two trees: what the artifact was built from, what was built from it (a node seen before is not expanded)."""
    from rich.tree import Tree

    seen: set[str] = set()

    def add(tree: Any, node: dict[str, Any], children: str) -> None:
        if "run" in node:
            tree.add(Text(f"run {node['run']} ({node['path']})"))
            return
        label = Text(f"{node['stage']} {node['key'][:12]}" + (f" ({node['subject']})" if node.get("subject") else ""))
        if not node.get("present", True):
            label.append(" not in the cache", style="red")
        if node["key"] in seen and node.get(children):
            tree.add(label + " …")
            return
        seen.add(node["key"])
        sub = tree.add(label)
        for child in node.get(children, []):
            add(sub, child, children)

    for title, nodes, children in (("built from", lin["built_from"], "inputs"), ("used by", lin["used_by"], "used_by")):
        tree = Tree(title if nodes else f"{title}: -")
        for n in nodes:
            add(tree, n, children)
        console.print(tree)
