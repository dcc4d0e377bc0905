"""The ``freecloth`` command line: preprocess subjects, build and view cut maps, train, evaluate, inspect the cache."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(
    name="freecloth",
    help="FreeCloth: clothed-human captures -> clothing-cut maps -> Parquet point shards -> the FreeCloth model.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
preprocess_app = typer.Typer(help="Run the preprocessing DAG.", no_args_is_help=True)
app.add_typer(preprocess_app, name="preprocess")


class State:
    cache_dir: Path = Path("~/.cache/freecloth").expanduser()
    verbosity: int = 0
    debug: bool = False


STATE = State()


def _console(stderr: bool = False) -> Any:
    from rich.console import Console

    return Console(stderr=stderr, soft_wrap=True)  # -q silences progress bars, never results


@app.callback()
def _main(
    cache_dir: Annotated[
        Path | None,
        typer.Option("--cache-dir", help="Artifact cache (env FREECLOTH_CACHE, default ~/.cache/freecloth)."),
    ] = None,
    verbose: Annotated[int, typer.Option("-v", "--verbose", count=True, help="More output.")] = 0,
    quiet: Annotated[bool, typer.Option("-q", "--quiet", help="Only errors and results.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks of errors.")] = False,
) -> None:
    env = os.environ.get("FREECLOTH_CACHE")
    STATE.cache_dir = (cache_dir or (Path(env) if env else Path("~/.cache/freecloth"))).expanduser()
    STATE.verbosity = -1 if quiet else verbose
    STATE.debug = debug


def _cache() -> Any:
    from pipeline.engine.cache import Cache

    return Cache(STATE.cache_dir)


class RichReporter:
    """Shows one progress row per stage (rich), 'cached' for those that did no work."""

    def __init__(self) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(
            TextColumn("{task.description:<10}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            console=_console(stderr=True),
            disable=STATE.verbosity < 0,
        )
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> RichReporter:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def stage_start(self, stage: str, key: str, cached: bool) -> None:
        self.tasks[stage] = self.progress.add_task(stage, total=1, status="cached" if cached else f"running {key[:10]}")

    def stage_total(self, stage: str, total: int) -> None:
        self.progress.update(self.tasks[stage], total=max(total, 1), completed=0)

    def stage_advance(self, stage: str, n: int = 1) -> None:
        self.progress.advance(self.tasks[stage], n)

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None:
        t = self.tasks[stage]
        total = self.progress.tasks[self.progress.task_ids.index(t)].total or 1
        self.progress.update(t, completed=total, status=status if status == "cached" else f"done {key[:10]}")


def _run_dag(subject_id: str, targets: list[str], force: list[str] | None = None, workers: int = 2) -> dict[str, Any]:
    from pipeline.dag import PIPELINE
    from pipeline.subject import find_subject

    subject = find_subject(subject_id)
    cache = _cache()
    with RichReporter() as rep:
        results = PIPELINE.run(subject, cache, targets, force=force or [], reporter=rep, workers=workers)
    return {"subject": subject, "results": results, "cache": cache}


def _print_results(results: dict[str, Any]) -> None:
    con = _console()
    ran = [n for n, r in results.items() if r.status == "ran"]
    for n, r in results.items():
        con.print(f"  {n:<8} {r.status:<6} {r.key[:12]}  {r.seconds:7.2f} s")
    if not ran:
        con.print("nothing to do: every stage was cached")


@preprocess_app.command("subject")
def preprocess_subject(
    subject: Annotated[str, typer.Argument(help="Subject id (manifests/ID.yaml) or a manifest path.")],
    until: Annotated[str, typer.Option(help="Last stage to build.")] = "shards",
    force: Annotated[list[str] | None, typer.Option("--force", help="Re-run this stage and its downstream.")] = None,
    workers: Annotated[int, typer.Option(help="Processes for per-frame work.")] = 2,
) -> None:
    """Build every missing artifact of SUBJECT up to --until (default: the training shards)."""
    out = _run_dag(subject, [until], force, workers)
    _print_results(out["results"])


@app.command()
def cutmap(
    subject: Annotated[str, typer.Argument(help="Subject id or manifest path.")],
    viz: Annotated[bool, typer.Option("--viz", help="Write the cut-map PNG and print its path.")] = False,
    segmenter: Annotated[
        str | None, typer.Option(help="geometric | sam (default: sam when ONNX files are set, else geometric).")
    ] = None,
    sam_encoder: Annotated[Path | None, typer.Option(help="SAM encoder ONNX (env FREECLOTH_SAM_ENCODER).")] = None,
    sam_decoder: Annotated[Path | None, typer.Option(help="SAM decoder ONNX (env FREECLOTH_SAM_DECODER).")] = None,
    out: Annotated[Path | None, typer.Option(help="Where to write the PNG (default: in the cutmap artifact).")] = None,
) -> None:
    """Build the clothing-cut map of SUBJECT; print label counts and, for demo subjects, accuracy against the GT."""
    from commands.cutmap import cutmap_command

    cutmap_command(subject, viz, segmenter, sam_encoder, sam_decoder, out, _cache(), RichReporter, _console())


@app.command()
def subjects(json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False) -> None:
    """List the subject manifests: id, source, garment, frames, split sizes."""
    from pipeline.subject import all_subjects, manifests_dir

    rows = []
    for path, s in all_subjects():
        if isinstance(s, Exception):
            rows.append({"id": path.stem, "error": str(s)})
            continue
        rows.append(
            {
                "id": s.id,
                "source": s.source,
                "garment": s.garment.get("type", "-") if s.source == "demo" else "scan",
                "frames": sum(q.frames for q in s.frames.sequences),
                **s.splits(),
            }
        )
    if json_out:
        print(json.dumps(rows, indent=2))
        return
    from rich.table import Table

    t = Table(title=f"subjects in {manifests_dir()}")
    for c in ("id", "source", "garment", "frames", "train", "test"):
        t.add_column(c)
    for r in rows:
        if "error" in r:
            t.add_row(r["id"], f"[red]{r['error']}[/red]", "", "", "", "")
        else:
            t.add_row(*(str(r[c]) for c in ("id", "source", "garment", "frames", "train", "test")))
    _console().print(t)
    if any("error" in r for r in rows):
        raise typer.Exit(1)


@app.command()
def inspect(
    target: Annotated[str | None, typer.Argument(help="SUBJECT, SUBJECT/STAGE or an artifact key prefix.")] = None,
    verify: Annotated[bool, typer.Option("--verify", help="Re-hash every file; exit 1 if any changed.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
    viz: Annotated[bool, typer.Option("--viz", help="Write a preview PNG of the artifact and print its path.")] = False,
) -> None:
    """Show what is cached: a table of artifacts, or one artifact's manifest, schema, row counts and images."""
    from commands.inspect import inspect_command

    code = inspect_command(_cache(), target, verify, json_out, viz, _console())
    if code:
        raise typer.Exit(code)


@app.command()
def train(
    subject: Annotated[str, typer.Argument(help="Subject id or manifest path.")],
    preset: Annotated[str, typer.Option(help="tiny | paper")] = "tiny",
    config: Annotated[Path | None, typer.Option(help="YAML/JSON file overriding config fields.")] = None,
    epochs: Annotated[int | None, typer.Option(help="Override the number of epochs.")] = None,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda")] = "auto",
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the run's last checkpoint.")] = False,
    ablation: Annotated[str | None, typer.Option(help="deform-only: no generator (the paper's Ours*).")] = None,
    run_dir: Annotated[
        Path | None, typer.Option(help="Run directory (default: <cache>/runs/<subject>-<preset>).")
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Build the model, print parameter counts, exit.")] = False,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
) -> None:
    """Train FreeCloth on SUBJECT's shards (preprocessing whatever is missing first)."""
    from commands.train import train_command

    train_command(
        subject=subject,
        preset=preset,
        config=config,
        epochs=epochs,
        device=device,
        resume=resume,
        ablation=ablation,
        run_dir=run_dir,
        dry_run=dry_run,
        seed=seed,
        cache=_cache(),
        run_dag=_run_dag,
        console=_console(),
    )


@app.command("eval")
def eval_(
    run: Annotated[Path, typer.Argument(help="A training run directory.")],
    split: Annotated[str, typer.Option(help="train | test")] = "test",
    compare: Annotated[Path | None, typer.Option(help="A second run to print side by side.")] = None,
    mesh: Annotated[bool, typer.Option("--mesh", help="Also export screened-Poisson meshes.")] = False,
    frames: Annotated[int | None, typer.Option(help="Evaluate only the first N frames.")] = None,
) -> None:
    """Score a trained run on a split: normal-map MSE, FID, CD, NML; renders and PLY exports."""
    from commands.eval import eval_command

    eval_command(run=run, split=split, compare=compare, mesh=mesh, frames=frames, cache=_cache(), console=_console())


def main() -> None:
    """Entry point: user errors become one line on stderr and exit 1 (``--debug`` shows the traceback)."""
    from pipeline.errors import FreeclothError

    t0 = time.perf_counter()
    try:
        app()  # standalone: typer turns usage errors into exit 2 and typer.Exit into its code
    except FreeclothError as e:
        if STATE.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    finally:
        if STATE.verbosity > 0:
            print(f"[{time.perf_counter() - t0:.2f} s]", file=sys.stderr)


if __name__ == "__main__":
    main()
