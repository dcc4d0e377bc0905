"""``freecloth subjects --check ID``: check one subject's files before any work (``pipeline.sources.resynth.check``)
and print what was found and the choices the pipeline will make."""

from __future__ import annotations

import json
from typing import Any

from pipeline.subject import find_subject

STATUS_STYLE = {"ok": "green", "warn": "yellow", "error": "red"}


def check_command(subject_id: str, json_out: bool, console: Any) -> int:
    """Print the check report of SUBJECT_ID (table, or JSON with --json); return 1 when anything is an error."""
    from pipeline.sources.resynth.check import CheckReport, check_resynth

    subject = find_subject(subject_id)  # a bad manifest is a one-line ManifestError (exit 1)
    if subject.source == "resynth":
        rep = check_resynth(subject)
    else:
        rep = CheckReport(subject.id)
        rep.add("manifest", "ok", f"{subject.source} subject: generated here from the manifest, no user files")
        n = subject.body.normals
        rep.choices["normals"] = f"{n or 'vertex'} ({'as written' if n else 'default'}) [body.normals: vertex | face]"
    if json_out:
        print(json.dumps(rep.as_dict(), indent=2))
        return 0 if rep.ok else 1
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=f"files of {subject.id}", show_lines=False)
    for c in ("item", "", "found"):
        t.add_column(c, overflow="fold")
    for item, status, text in rep.findings:
        t.add_row(escape(item), f"[{STATUS_STYLE[status]}]{status}[/]", escape(text))
    console.print(t)
    console.print("choices (change them in the manifest):")
    for k, v in rep.choices.items():
        console.print(f"  {k:<15} {v}", markup=False, highlight=False)
    n_err = sum(s == "error" for _, s, _ in rep.findings)
    console.print("all files usable" if rep.ok else f"[red]{n_err} problem(s): fix them before preprocessing[/red]")
    return 0 if rep.ok else 1
