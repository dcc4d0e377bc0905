"""``freecloth status [SUBJECT|all]``: per subject and stage, cached / stale (and why: old → new) / missing.

Runs nothing: it plans each subject and looks its keys up in the cache, like ``dvc status``. Exit 0 when every stage
of every subject is cached, 1 otherwise.
"""

from __future__ import annotations

import json
from typing import Any

from pipeline.engine.cache import Cache
from pipeline.engine.lifecycle import StageStatus, index, subject_status
from pipeline.errors import FreeclothError

COLORS = {"cached": "green", "stale": "yellow", "missing": "red", "error": "red"}


def collect(cache: Cache, target: str | None) -> list[dict[str, Any]]:
    """Rows of `StageStatus.to_json` (plus {"subject", "state": "error", "error"} for a manifest that does not load)."""
    from pipeline.dag import PIPELINE
    from pipeline.subject import all_subjects, find_subject

    if target in (None, "all"):
        subjects: list[tuple[str, Any]] = [(p.stem, s) for p, s in all_subjects()]
    else:
        s = find_subject(target)
        subjects = [(s.id, s)]
    idx = index(cache)
    rows: list[dict[str, Any]] = []
    for name, s in subjects:
        try:
            if isinstance(s, BaseException):
                raise s
            statuses: list[StageStatus] = subject_status(PIPELINE, cache, s, idx)
        except FreeclothError as e:
            rows.append({"subject": name, "stage": None, "state": "error", "error": str(e)})
            continue
        rows += [st.to_json() for st in statuses]
    return rows


def status_command(cache: Cache, target: str | None, json_out: bool, console: Any) -> int:
    rows = collect(cache, target)
    bad = [r for r in rows if r["state"] != "cached"]
    if json_out:
        print(json.dumps({"up_to_date": not bad, "stages": rows}, indent=2))
        return 1 if bad else 0
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=escape(f"status of {target or 'all'} in {cache.root}"))
    for c in ("subject", "stage", "state", "key", "why"):
        t.add_column(c, overflow="fold")
    for r in rows:
        state = f"[{COLORS[r['state']]}]{r['state']}[/]"
        if r["state"] == "error":
            t.add_row(escape(r["subject"]), "-", state, "-", escape(r["error"]))
            continue
        why = ""
        if r["state"] == "stale":
            why = f"was {r['stale_key'][:12]}: " + "; ".join(c["text"] for c in r["why"])
        t.add_row(escape(r["subject"]), r["stage"], state, r["key"][:12], escape(why))
    console.print(t)
    if not rows:
        console.print("no subjects")
    elif bad:
        subjects = sorted({r["subject"] for r in bad})
        console.print(
            f"{len(bad)} stage(s) not up to date: run `freecloth preprocess subject ID` for {', '.join(subjects)}",
            markup=False,
        )
    else:
        console.print("everything is up to date")
    return 1 if bad else 0
