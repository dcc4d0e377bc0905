"""Running the DAG for a command: the rich stage bars (`RichReporter`), `run_dag` (what `preprocess`, `train`,
`export` and `view` call to build what they need) and the results table. Quiet runs (-q) import no rich: the bars
are off and the results are plain lines."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def console(stderr: bool = False) -> Any:
    from rich.console import Console

    return Console(stderr=stderr, soft_wrap=True)  # -q silences progress bars, never results


class RichReporter:
    """Shows one progress row per stage (rich), 'cached' for those that did no work; nothing when `quiet`."""

    def __init__(self, quiet: bool = False) -> None:
        self.progress: Any = None
        self.tasks: dict[str, Any] = {}
        if quiet:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(
            TextColumn("{task.description:<10}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            console=console(stderr=True),
        )

    def __enter__(self) -> RichReporter:
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()

    def stage_start(self, stage: str, key: str, cached: bool) -> None:
        if self.progress is not None:
            status = "cached" if cached else f"running {key[:10]}"
            self.tasks[stage] = self.progress.add_task(stage, total=1, status=status)

    def stage_total(self, stage: str, total: int) -> None:
        if self.progress is not None:
            self.progress.update(self.tasks[stage], total=max(total, 1), completed=0)

    def stage_advance(self, stage: str, n: int = 1) -> None:
        if self.progress is not None:
            self.progress.advance(self.tasks[stage], n)

    def stage_status(self, stage: str, text: str) -> None:
        # on the row while it runs, and kept as a line above the bars: it is one-time work the user should see
        if self.progress is not None:
            self.progress.update(self.tasks[stage], status=text)
            self.progress.console.print(f"{stage}: {text}", markup=False, highlight=False)

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None:
        if self.progress is None:
            return
        t = self.tasks[stage]
        total = self.progress.tasks[self.progress.task_ids.index(t)].total or 1
        self.progress.update(t, completed=total, status=status if status == "cached" else f"done {key[:10]}")


def open_cache(root: Path) -> Any:
    """The artifact cache at `root`, with user files' hashes remembered across commands (keys stay content)."""
    from pipeline.engine.cache import Cache
    from pipeline.engine.filehash import use_hash_memo

    use_hash_memo(root)
    return Cache(root)


def run_dag(
    subject_id: str,
    targets: list[str],
    cache_root: Path,
    quiet: bool,
    force: list[str] | None = None,
    workers: int = 2,
    executor: Any = None,
    close: bool = True,
) -> dict[str, Any]:
    """Build `targets` of a subject with the stage bars; `close=False` leaves the executor open (for the caller's
    own tasks after it). Returns {"subject", "results": {stage: StageResult}, "cache"}."""
    from pipeline.dag import PIPELINE
    from pipeline.subject import find_subject

    subject = find_subject(subject_id)
    cache = open_cache(cache_root)
    try:
        with RichReporter(quiet) as rep:
            res = PIPELINE.run(
                subject, cache, targets, force=force or [], reporter=rep, workers=workers, executor=executor
            )
    finally:
        if executor is not None and close:
            executor.close()
    return {"subject": subject, "results": res, "cache": cache}


def print_results(results: dict[str, Any], quiet: bool) -> None:
    """One line per stage (status, key, seconds) and the notes of the choices a stage made (ReSynth)."""
    out = print if quiet else console().print
    plain: dict[str, Any] = {} if quiet else {"markup": False, "highlight": False}
    for n, r in results.items():
        out(f"  {n:<8} {r.status:<6} {r.key[:12]}  {r.seconds:7.2f} s")
        for note in r.artifact.manifest.get("stats", {}).get("notes", []):
            out(f"           {note}", **plain)
    if not any(r.status == "ran" for r in results.values()):
        out("nothing to do: every stage was cached")
