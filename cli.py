"""The ``freecloth`` command line: preprocess subjects, build and view cut maps, train, evaluate, inspect the cache."""

from __future__ import annotations

import errno
import os
import re
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup


class HelpGroup(TyperGroup):
    """Click's plain help, not typer's rich panels: rich's help formatter imports rich.markdown, markdown_it and
    pygments, which cost more than the rest of `freecloth --help` (issue 23). The commands list gives each command's
    whole first sentence, wrapped, where click would cut it with "..." at the line's end."""

    def format_commands(self, ctx: Any, formatter: Any) -> None:
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                rows.append((name, cmd.get_short_help_str(limit=10_000)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


# PLAIN_HELP goes to every Typer: rich_markup_mode=None keeps rich out of --help (HelpGroup lists the commands);
# max_content_width, set on the app and inherited by every command, lets the help use up to 120 columns (click: 80).
PLAIN_HELP: dict[str, Any] = {"cls": HelpGroup, "rich_markup_mode": None}
app = typer.Typer(
    name="freecloth",
    help="FreeCloth: clothed-human captures -> clothing-cut maps -> Parquet point shards -> the FreeCloth model.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"max_content_width": 120},
    **PLAIN_HELP,
)
preprocess_app = typer.Typer(help="Run the preprocessing DAG.", no_args_is_help=True, **PLAIN_HELP)
app.add_typer(preprocess_app, name="preprocess")
sam_app = typer.Typer(
    help="Segment Anything: turn a checkpoint into the ONNX files the segment stage reads.", **PLAIN_HELP
)
app.add_typer(sam_app, name="sam", no_args_is_help=True)


class State:
    cache_dir: Path = Path("~/.cache/freecloth").expanduser()
    verbosity: int = 0
    debug: bool = False


STATE = State()


def _console(stderr: bool = False) -> Any:
    from commands.dagrun import console

    return console(stderr)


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
    from commands.dagrun import open_cache

    return open_cache(STATE.cache_dir)


def _reporter() -> Any:
    """The stage bars of this invocation (none with -q)."""
    from commands.dagrun import RichReporter

    return RichReporter(quiet=STATE.verbosity < 0)


def _run_dag(
    subject_id: str,
    targets: list[str],
    force: list[str] | None = None,
    workers: int = 2,
    executor: Any = None,
    close: bool = True,
) -> dict[str, Any]:
    """`commands.dagrun.run_dag` with this invocation's cache and verbosity (the callback train, export and view
    take)."""
    from commands.dagrun import run_dag

    return run_dag(subject_id, targets, STATE.cache_dir, STATE.verbosity < 0, force, workers, executor, close)


EXECUTOR_HELP = "local (this machine: a process pool of --workers) | ray (Ray tasks; see --ray-address)."
RAY_ADDRESS_HELP = (
    "Ray cluster to use (env RAY_ADDRESS; e.g. auto, ray://head:10001); default: a local Ray of --workers CPUs."
)


def _executor(name: str, workers: int, ray_address: str | None) -> Any:
    from pipeline.engine.executors import make_executor

    return make_executor(name, workers, ray_address)


@preprocess_app.command("subject")
def preprocess_subject(
    subject: Annotated[str, typer.Argument(help="Subject id (manifests/ID.yaml) or a manifest path.")],
    until: Annotated[str, typer.Option(help="Last stage to build.")] = "shards",
    force: Annotated[list[str] | None, typer.Option("--force", help="Re-run this stage and its downstream.")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Processes for per-frame work.")] = 2,
    executor: Annotated[str, typer.Option(help=EXECUTOR_HELP)] = "local",
    ray_address: Annotated[str | None, typer.Option(help=RAY_ADDRESS_HELP, envvar="RAY_ADDRESS")] = None,
) -> None:
    """Build every missing artifact of SUBJECT up to --until (default: the training shards)."""
    ex = _executor(executor, workers, ray_address if executor == "ray" else None)
    out = _run_dag(subject, [until], force, workers, ex)
    from commands.dagrun import print_results

    print_results(out["results"], quiet=STATE.verbosity < 0)


@preprocess_app.command("all")
def preprocess_all(
    pattern: Annotated[
        str | None, typer.Argument(help="Only ids matching this glob (demo-*), or manifest files (dir/*.yaml).")
    ] = None,
    until: Annotated[str, typer.Option(help="Last stage to build.")] = "shards",
    force: Annotated[list[str] | None, typer.Option("--force", help="Re-run this stage and its downstream.")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Processes for per-frame work (local Ray: its CPUs).")] = 2,
    executor: Annotated[str, typer.Option(help=EXECUTOR_HELP)] = "local",
    ray_address: Annotated[str | None, typer.Option(help=RAY_ADDRESS_HELP, envvar="RAY_ADDRESS")] = None,
) -> None:
    """Build every subject's missing artifacts (all manifests, or PATTERN); a failing subject is reported in one
    line and the others finish (exit 1 if any failed)."""
    from commands.preprocess import preprocess_all_command

    ex = _executor(executor, workers, ray_address if executor == "ray" else None)
    code = preprocess_all_command(
        pattern, until, force or [], ex, _cache(), _reporter, _console(), _console(stderr=True)
    )
    if code:
        raise typer.Exit(code)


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

    cutmap_command(subject, viz, segmenter, sam_encoder, sam_decoder, out, _cache(), _reporter, _console())


@sam_app.command("export")
def sam_export(
    checkpoint: Annotated[Path, typer.Argument(help="SAM checkpoint (.pth), e.g. sam_vit_b_01ec64.pth.")],
    out_dir: Annotated[
        Path, typer.Argument(help="Folder for encoder.onnx, decoder.onnx, sam-export.json (new or empty).")
    ],
    check: Annotated[bool, typer.Option(help="Compare the ONNX pair with the torch model on one image.")] = True,
) -> None:
    """Export CHECKPOINT to the encoder/decoder ONNX pair for --sam-encoder/--sam-decoder (needs the sam extra)."""
    from commands.sam import export_command

    export_command(checkpoint, out_dir, check, _console())


@app.command()
def subjects(
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
    check: Annotated[
        str | None,
        typer.Option(
            "--check",
            metavar="ID",
            help="Check subject ID's files before any work: every file found, shapes, counts, and the choices the "
            "pipeline will make (cut map source, canonical body, normals, part rule). Exit 1 on any problem.",
        ),
    ] = None,
) -> None:
    """List the subject manifests: id, source, garment, frames, split sizes (or --check one subject's files)."""
    from commands.subjects import check_command, list_command

    if check is not None:
        code = check_command(check, json_out, _console(), quiet=STATE.verbosity < 0)
    else:
        code = list_command(json_out, _console())
    if code:
        raise typer.Exit(code)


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
def status(
    target: Annotated[str | None, typer.Argument(help="SUBJECT (id or manifest path), or all (default).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """Per subject and stage: cached, stale (with what changed, old -> new) or missing. Exit 1 unless all cached."""
    from commands.status import status_command

    code = status_command(_cache(), target, json_out, _console())
    if code:
        raise typer.Exit(code)


@app.command()
def gc(
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only print what would be removed.")] = False,
    keep: Annotated[list[str] | None, typer.Option("--keep", help="Keep every artifact of this subject.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """Remove artifacts no manifest's current plan and no training run reaches, and stale temp folders."""
    from commands.gc import gc_command

    gc_command(_cache(), dry_run, keep or [], json_out, _console())


@app.command()
def export(
    subject: Annotated[str, typer.Argument(help="Subject id or manifest path.")],
    out: Annotated[Path, typer.Argument(help="Folder to write (must not exist or be empty).")],
    force: Annotated[bool, typer.Option("--force", help="Replace an earlier export in OUT.")] = False,
) -> None:
    """Write SUBJECT's dataset (shards, subject.npz, cut map, manifest, dataset card, checksums) to OUT."""
    from commands.export import export_command

    progress = _console(stderr=True) if STATE.verbosity >= 0 else None
    export_command(subject, out, force, _cache(), _run_dag, _console(), progress)


@app.command()
def train(
    subject: Annotated[str, typer.Argument(help="Subject id or manifest path.")],
    preset: Annotated[
        str | None,
        typer.Option(help="official | paper | ours | tiny (default: tiny; python -m model.train.presets)"),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="YAML/JSON file overriding config fields.")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, help="Override the number of epochs.")] = None,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda")] = "auto",
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the run's last checkpoint.")] = False,
    ablation: Annotated[str | None, typer.Option(help="deform-only: no generator (the paper's Ours*).")] = None,
    run_dir: Annotated[
        Path | None, typer.Option(help="Run directory (default: <cache>/runs/<subject>-<preset>).")
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Build the model, print parameter counts, exit.")] = False,
    seed: Annotated[
        int | None, typer.Option(min=0, max=2**32 - 1, help="Random seed, 0 … 2³² − 1 (default 0).")
    ] = None,
    amp: Annotated[
        bool | None, typer.Option("--amp/--no-amp", help="Mixed precision on CUDA (default: the preset's, off).")
    ] = None,
    executor: Annotated[
        str, typer.Option(help="local | ray (preprocessing as Ray tasks, then training as one Ray task).")
    ] = "local",
    ray_address: Annotated[str | None, typer.Option(help=RAY_ADDRESS_HELP, envvar="RAY_ADDRESS")] = None,
    workers: Annotated[
        int,
        typer.Option(min=1, help="Processes for per-frame preprocessing; with Ray also the training task's CPUs."),
    ] = 2,
) -> None:
    """Train FreeCloth on SUBJECT's shards (preprocessing whatever is missing first). Several processes / GPUs:
    torchrun --standalone --nproc-per-node N -m cli train SUBJECT ... (DDP; see model/train/distributed.py). On a
    Ray cluster: --executor ray --ray-address ADDR (the training task asks for a GPU when the cluster has one)."""
    from functools import partial

    from commands.train import train_command

    if os.environ.get("RANK", "0") != "0":  # under torchrun only rank 0 shows progress and results
        STATE.verbosity = -1
    ex = _executor(executor, workers, ray_address if executor == "ray" else None)
    try:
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
            amp=amp,
            cache=_cache(),
            run_dag=partial(_run_dag, workers=workers, executor=ex, close=False),
            console=_console(),
            executor=ex,
            cpus=workers,
        )
    finally:
        ex.close()


@app.command("eval")
def eval_(
    run: Annotated[Path, typer.Argument(help="A training run directory.")],
    split: Annotated[str, typer.Option(help="train | test")] = "test",
    compare: Annotated[Path | None, typer.Option(help="A second run to print side by side.")] = None,
    mesh: Annotated[bool, typer.Option("--mesh", help="Also export screened-Poisson meshes.")] = False,
    frames: Annotated[int | None, typer.Option(min=1, help="Evaluate only the first N frames.")] = None,
    protocol: Annotated[
        str, typer.Option(help="official | paper | both (= official,paper): CD/NML forms and renders")
    ] = "both",
    resolution: Annotated[
        int | None,
        typer.Option(
            min=16, max=8192, help="Render size in px for every protocol (default: official 1024, paper 512)."
        ),
    ] = None,
    splat: Annotated[
        str | None, typer.Option(help="Point radius in px or 'auto' (default: official 2.5, paper auto).")
    ] = None,
    splat_shape: Annotated[
        str | None, typer.Option(help="disk | square (default: official square, paper disk).")
    ] = None,
) -> None:
    """Score a trained run on a split: normal-map MSE, FID, CD, NML under the official and paper protocols."""
    from commands.eval import eval_command

    eval_command(
        run=run,
        split=split,
        compare=compare,
        mesh=mesh,
        frames=frames,
        cache=_cache(),
        console=_console(),
        protocols=protocol,
        resolution=resolution,
        splat=splat,
        splat_shape=splat_shape,
    )


@app.command()
def view(
    target: Annotated[str, typer.Argument(help="A training run directory, a shards artifact, or a subject.")],
    split: Annotated[str | None, typer.Option(help="train | test (default: test when the shards have it).")] = None,
    frame: Annotated[int, typer.Option(min=0, help="Index of the first frame shown (in the split).")] = 0,
    port: Annotated[
        int, typer.Option(min=0, max=65535, help="Port on 127.0.0.1 (taken: the next free one; 0: any).")
    ] = 8080,
    export: Annotated[
        Path | None, typer.Option(help="Write one self-contained FILE.html (plays offline, no server) and exit.")
    ] = None,
    frames: Annotated[int | None, typer.Option(min=1, help="--export: only N frames from --frame on.")] = None,
    layout: Annotated[str, typer.Option(help="side-by-side | overlay")] = "side-by-side",
    colors: Annotated[str, typer.Option(help="labels | normals")] = "labels",
    layers: Annotated[
        str | None, typer.Option(help="Layers shown first, comma-separated: scan,body,prediction.")
    ] = None,
) -> None:
    """Orbit frames in the browser: GT scan, body points by cut-map label, a run's prediction by branch (viser)."""
    from commands.view import view_command

    view_command(
        target=target,
        split=split,
        frame=frame,
        port=port,
        export=export,
        frames=frames,
        layout=layout,
        colors=colors,
        layers=[x.strip() for x in layers.split(",")] if layers else None,
        cache=_cache(),
        run_dag=_run_dag,
        console=_console(),
    )


@app.command()
def animate(
    run: Annotated[Path, typer.Argument(help="A training run directory.")],
    motion: Annotated[
        str, typer.Option(help="walk | random | a pose file (.npz with poses (T, P) or pose (P,), or .npy (T, P)).")
    ] = "walk",
    out: Annotated[Path | None, typer.Option(help="Output folder (default RUN/animate-MOTION).")] = None,
    frames: Annotated[
        int | None, typer.Option(help="Frames: generator length (default 60) or a file's first N.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the random motion.")] = 0,
    runtime: Annotated[str, typer.Option(help="torch | onnx (onnxruntime; needs --onnx).")] = "torch",
    onnx: Annotated[Path | None, typer.Option(help="The ONNX file of --runtime onnx (freecloth export-onnx).")] = None,
    points: Annotated[str, typer.Option(help="Points per frame: all | eval (the FPS-reduced eval cloud) | N.")] = "all",
    mesh: Annotated[bool, typer.Option("--mesh", help="Also a screened-Poisson mesh per frame.")] = False,
    video: Annotated[bool, typer.Option("--video/--no-video", help="An MP4 of the front view (OpenCV).")] = True,
    device: Annotated[str, typer.Option(help="cpu | cuda | auto")] = "cpu",
    threads: Annotated[int, typer.Option(help="CPU threads for torch / onnxruntime.")] = 1,
    motion_up: Annotated[
        str, typer.Option(help="SMPL-X subjects: the motion's up axis, z (AMASS) | y (the SMPL-X model's frame).")
    ] = "z",
    export: Annotated[
        Path | None, typer.Option(help="Also one self-contained FILE.html playing the sequence offline (a time bar).")
    ] = None,
) -> None:
    """Drive a trained avatar with new motion: per frame a PLY by branch, a contact sheet and an MP4."""
    from commands.animate import animate_command

    animate_command(
        run=run,
        motion=motion,
        cache=_cache(),
        out=out,
        frames=frames,
        seed=seed,
        runtime=runtime,
        onnx_file=onnx,
        points=points,
        mesh=mesh,
        video=video,
        device=device,
        threads=threads,
        motion_up=motion_up,
        export_html=export,
        console=_console() if STATE.verbosity >= 0 else None,
    )


@app.command("export-onnx")
def export_onnx(
    run: Annotated[Path, typer.Argument(help="A training run directory.")],
    file: Annotated[Path, typer.Argument(help="The FILE.onnx to write.")],
    frames: Annotated[int, typer.Option(help="Held-out frames torch and onnxruntime are compared on.")] = 2,
    opset: Annotated[int, typer.Option(help="ONNX opset (>= 16).")] = 17,
) -> None:
    """Export a run's network as ONNX, checked against torch with onnxruntime (max abs difference <= 1e-4 m)."""
    from commands.animate import export_onnx_command

    export_onnx_command(run, file, _cache(), frames=frames, opset=opset, console=_console())


# Errors of the machine rather than of freecloth: one line too (a full disk, a read-only or foreign cache folder).
ENVIRONMENT_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO, errno.EFBIG, errno.EMFILE}
)


def error_line(exc: BaseException) -> str:
    """The one line printed for a user error. An error raised in a DataLoader worker arrives re-wrapped by torch as
    'Caught X in DataLoader worker process N. Original Traceback ...': its own message is the traceback's last line."""
    text = str(exc)
    if "\nOriginal Traceback" in text:
        name = f"{type(exc).__module__}.{type(exc).__qualname__}: "
        last = [ln for ln in text.splitlines() if ln.startswith((name, type(exc).__qualname__ + ": "))]
        if last:
            text = last[-1].split(": ", 1)[1]
    return short_line(text)


LONG_WORD = 240  # characters: longer runs without a space (an echoed 10,000-character id) are cut; paths fit
MAX_LINE = 800


def short_line(text: str) -> str:
    """`text` as one short line: whitespace collapsed, each run of more than LONG_WORD non-space characters cut in
    the middle (saying how long it was), then the line cut at MAX_LINE; field names, early in a line, stay."""

    def cut(m: re.Match[str]) -> str:
        w = m.group()
        return f"{w[:100]}…({len(w)} chars)…{w[-60:]}"

    line = re.sub(rf"\S{{{LONG_WORD + 1},}}", cut, " ".join(text.split()))
    return line if len(line) <= MAX_LINE else line[: MAX_LINE - 1] + "…"


def environment_error(exc: OSError) -> str | None:
    """'<file>: <reason>' for an OSError caused by the machine (ENVIRONMENT_ERRNOS; pyarrow's carry the errno in the
    message only), else None (a bug: the traceback stays)."""
    code = exc.errno
    if code is None:
        m = re.search(r"\[errno (\d+)\]", str(exc), re.IGNORECASE)
        code = int(m.group(1)) if m else None
    if code not in ENVIRONMENT_ERRNOS:
        return None
    where = exc.filename or "freecloth"
    return short_line(f"{where}: {os.strerror(code)}")


def _signal(signum: int, frame: Any) -> None:
    from pipeline.errors import interrupt

    raise interrupt(signum)


def main() -> None:
    """Entry point: user errors become one line on stderr and exit 1 (``--debug`` shows the traceback), usage errors
    one line and exit 2; Ctrl-C and SIGTERM one line saying what was interrupted, what was kept and what to run next
    (exit 130 / 143)."""
    import signal

    from pipeline.errors import FreeclothError, Terminated, interrupt_line, last_interrupt

    t0 = time.perf_counter()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _signal)
    code: Any = 0
    try:
        # usage errors and Exit come back here; typer turns a KeyboardInterrupt into 130 (`last_interrupt` has it)
        code = app(standalone_mode=False)
    except KeyboardInterrupt as e:
        if STATE.debug:
            raise
        code = 130
        _LAST_SEEN.append(e)
    except typer.TyperException as e:  # usage: an unknown option, a bad type or range
        if STATE.debug:
            raise
        if type(e).__name__ == "NoArgsIsHelpError":  # `freecloth` or a group alone: its help, as --help prints it
            print(e.format_message())
            sys.exit(2)
        print(f"error: {short_line(getattr(e, 'format_message', e.__str__)())}", file=sys.stderr)
        sys.exit(getattr(e, "exit_code", 2))
    except typer.Abort:
        sys.exit(1)
    except FreeclothError as e:
        if STATE.debug:
            raise
        print(f"error: {error_line(e)}", file=sys.stderr)
        sys.exit(1)
    except OSError as e:
        line = environment_error(e)
        if line is None or STATE.debug:
            raise
        print(f"error: {line}", file=sys.stderr)
        sys.exit(1)
    finally:
        if STATE.verbosity > 0:
            print(f"[{time.perf_counter() - t0:.2f} s]", file=sys.stderr)
    if code == 130:
        exc = _LAST_SEEN[-1] if _LAST_SEEN else last_interrupt() or KeyboardInterrupt()
        print(f"\n{interrupt_line(exc)}", file=sys.stderr)
        sys.exit(143 if isinstance(exc, Terminated) else 130)
    sys.exit(code if isinstance(code, int) else 0)


_LAST_SEEN: list[BaseException] = []


if __name__ == "__main__":
    main()
