"""``freecloth subjects``: the subject manifests with their frame counts, and ``--check ID``: one subject's files
checked before any work (``pipeline.sources.resynth.check``), with what was found and the choices the pipeline will
make."""

from __future__ import annotations

import json
from typing import Any

from pipeline.errors import FreeclothError
from pipeline.sources.registry import resolve, source_of
from pipeline.subject import Subject, find_subject

STATUS_STYLE = {"ok": "green", "warn": "yellow", "error": "red"}


class _Bar:
    """The check's frame bar (rich, on stderr; off with -q)."""

    def __init__(self, quiet: bool) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(
            TextColumn("reading frames"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=Console(stderr=True),
            disable=quiet,
            transient=True,
        )
        self.task = self.progress.add_task("frames", total=None)

    def __enter__(self) -> _Bar:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def total(self, n: int) -> None:
        self.progress.update(self.task, total=n)

    def advance(self) -> None:
        self.progress.advance(self.task)


def check_command(subject_id: str, json_out: bool, console: Any, quiet: bool = False) -> int:
    """Print the check report of SUBJECT_ID (table, or JSON with --json); return 1 when anything is an error."""
    from pipeline.sources.resynth.check import CheckReport

    subject = find_subject(subject_id)  # a bad manifest is a one-line ManifestError (exit 1)
    if source_of(subject).check is not None:
        with _Bar(quiet) as bar:
            rep = resolve(source_of(subject).check)(subject, bar)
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

    t = Table(title=escape(f"files of {subject.id}"), show_lines=False)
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


def subject_counts(s: Subject) -> dict[str, Any]:
    """{frames, train, test} of a subject: from its sequences (demo), or the frame files that preprocessing reads
    (ReSynth: ``<subject folder>/{train,test}/<subject>*.npz``, listed, not read). A ReSynth folder that cannot be
    listed gives None counts and a 'problem' naming it."""
    if source_of(s).sequences or s.resynth is None:
        split = s.splits()
        return {"frames": sum(q.frames for q in s.frames.sequences), **split}
    from pipeline.sources.resynth.frames import list_resynth_frames

    try:
        refs = list_resynth_frames(s.resynth.root, s.resynth.subject)
    except FreeclothError as e:
        return {"frames": None, "train": None, "test": None, "problem": str(e)}
    return {"frames": len(refs), **{k: sum(r.split == k for r in refs) for k in ("train", "test")}}


def list_command(json_out: bool, console: Any) -> int:
    """The table (or JSON) of every manifest; 1 when a manifest is invalid (its row says why)."""
    from rich.markup import escape
    from rich.table import Table

    from pipeline.subject import all_subjects, manifests_dir

    rows: list[dict[str, Any]] = []
    for path, s in all_subjects():
        if isinstance(s, Exception):
            rows.append({"id": path.stem, "error": str(s)})
            continue
        garment = (s.garment_type() or "-") if source_of(s).garment == "spec" else "scan"
        rows.append({"id": s.id, "source": s.source, "garment": garment, **subject_counts(s)})
    if json_out:
        print(json.dumps(rows, indent=2))
        return 1 if any("error" in r for r in rows) else 0
    t = Table(title=escape(f"subjects in {manifests_dir()}"))
    for c in ("id", "source", "garment", "frames", "train", "test"):
        t.add_column(c)
    for r in rows:
        if "error" in r:
            t.add_row(escape(r["id"]), f"[red]{escape(r['error'])}[/red]", "", "", "", "")
            continue
        cells = [escape(str(r[c])) if r[c] is not None else "?" for c in ("id", "source", "garment")]
        cells += ["?" if r[c] is None else str(r[c]) for c in ("frames", "train", "test")]
        t.add_row(*cells)
    console.print(t)
    for r in rows:
        if r.get("problem"):
            console.print(f"{r['id']}: {r['problem']}", style="yellow", markup=False, highlight=False)
    return 1 if any("error" in r for r in rows) else 0
