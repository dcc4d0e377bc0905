"""``freecloth gc [--dry-run] [--keep SUBJECT...]``: remove the artifacts no current plan and no training run reaches.

See ``pipeline.engine.lifecycle`` for what is reachable and how one artifact is removed atomically, safely beside
other freecloth processes on the same cache.
"""

from __future__ import annotations

import json
from typing import Any

from commands.inspect import _size
from pipeline.engine.cache import Cache
from pipeline.engine.lifecycle import GcPlan, GcResult, plan_gc, run_gc


def _json(plan: GcPlan, res: GcResult | None) -> dict[str, Any]:
    done = {v.entry.key for v in res.removed} if res else set()
    busy = {v.entry.key for v in res.in_use} if res else set()
    return {
        "dry_run": res is None,
        "artifacts": [
            {
                "subject": v.entry.subject,
                "stage": v.entry.stage,
                "key": v.entry.key,
                "size": v.size,
                "reason": v.reason,
                "removed": v.entry.key in done,
                "in_use": v.entry.key in busy,
            }
            for v in plan.remove
        ],
        "tmp": [{"path": str(p), "size": s} for p, s in plan.tmp],
        "freeable": plan.freeable,
        "freed": res.freed if res else 0,
        "kept": {"artifacts": len(plan.kept), "size": plan.kept_size},
        "refs_fixed": res.refs_fixed if res else [],
        "warnings": plan.warnings,
    }


def gc_command(cache: Cache, dry_run: bool, keep: list[str], json_out: bool, console: Any) -> int:
    from pipeline.dag import PIPELINE
    from pipeline.subject import all_subjects

    plan = plan_gc(cache, PIPELINE, all_subjects(), keep)
    res = None if dry_run else run_gc(cache, plan)
    if json_out:
        print(json.dumps(_json(plan, res), indent=2))
        return 0
    from rich.markup import escape

    for w in plan.warnings:
        console.print(f"[yellow]warning[/yellow] {escape(w)}")
    if plan.remove:
        from rich.table import Table

        t = Table(title=escape(("would remove" if dry_run else "removed") + f" from {cache.root}"))
        for c in ("subject", "stage", "key", "size", "why"):
            t.add_column(c)
        busy = {v.entry.key for v in res.in_use} if res else set()
        for v in plan.remove:
            why = escape(v.reason) + (
                " [yellow](in use by another process: kept)[/yellow]" if v.entry.key in busy else ""
            )
            t.add_row(escape(str(v.entry.subject)), v.entry.stage, v.entry.key[:12], _size(v.size), why)
        console.print(t)
    for p, s in plan.tmp:
        console.print(f"{'would remove' if dry_run else 'removed'} stale temp {p.name} ({_size(s)})", markup=False)
    kept = f"kept {len(plan.kept)} artifact(s), {_size(plan.kept_size)}"
    if res is None:
        console.print(f"dry run: would free {_size(plan.freeable)}; {kept}")
    else:
        busy_note = f"; {len(res.in_use)} in use, left for later" if res.in_use else ""
        console.print(f"freed {_size(res.freed)} ({len(res.removed)} artifact(s), {res.tmp_removed} temp){busy_note}")
        console.print(kept)
    return 0
