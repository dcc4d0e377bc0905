"""`freecloth train SUBJECT`: preprocess what is missing, build the model, report parameters (`--dry-run`), train.

Config precedence: the preset (`--preset official|paper|ours|tiny`, `model.train.config`; `python -m
model.train.presets` prints how they differ) < the `--config FILE` overrides (YAML/JSON mapping of
`model.train.config.TrainConfig` fields, nested for `loss` and `model`) < the flags (`--epochs`; `--seed` and `--device`
when they differ from their defaults or the file does not set them; `--amp` / `--no-amp` when given; `--ablation
deform-only`). With `--resume` and no
`--config`, the run's stored config is used (the flags may still change `epochs` and `device`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from model.net.config import SMPLX_N_VERTICES, ModelConfig
from model.net.counts import MODULES, parameter_counts
from model.train.checkpoints import CHECKPOINT, load_checkpoint
from model.train.config import ABLATIONS, PRESET_NAMES, TrainConfig, load_config_file, resolve_device
from model.train.loop import TrainResult
from pipeline.errors import ArtifactError, FreeclothError, interrupt_note

SMPLX_N_POINTS = 47911  # SMPL-X body points of the 256² UV map (REFERENCE §1)
ANNY_N_VERTICES = 13348  # anny "anny-noeyes-notongue" (pipeline.body.anny)
ANNY_N_POINTS = 40898  # anny body points of the 256² UV raster (pipeline.body.points.rasterize_uv)
PAPER_PARAMETERS = 10.83e6  # paper, efficiency table


def make_config(
    preset: str,
    config: Path | None = None,
    epochs: int | None = None,
    device: str = "auto",
    ablation: str | None = None,
    seed: int | None = None,
    base: TrainConfig | None = None,
    amp: bool | None = None,
) -> TrainConfig:
    """The run's `TrainConfig` (see the module docstring for the precedence); errors are `FreeclothError`s."""
    if preset not in PRESET_NAMES:
        raise FreeclothError(f"--preset: unknown preset '{preset}' (known: {', '.join(PRESET_NAMES)})")
    if ablation is not None and ablation not in ABLATIONS:
        raise FreeclothError(f"--ablation: unknown ablation '{ablation}' (known: {', '.join(ABLATIONS)})")
    cfg = base if base is not None else TrainConfig.from_preset(preset)
    file_fields: dict[str, Any] = {}
    if config is not None:
        file_fields = load_config_file(config)
        if "preset" in file_fields and file_fields["preset"] != preset:
            raise FreeclothError(f"{config}: preset: '{file_fields['preset']}' disagrees with --preset {preset}")
        cfg = cfg.with_overrides(file_fields, source=str(config))
    flags: dict[str, Any] = {}
    if epochs is not None:
        flags["epochs"] = epochs
    # --seed / --device win when given explicitly (not their defaults), else the file's (or stored) value stays
    if seed is not None or (base is None and "seed" not in file_fields):
        flags["seed"] = 0 if seed is None else seed
    if device != "auto" or (base is None and "device" not in file_fields):
        flags["device"] = device
    if ablation == "deform-only":
        flags["deform_only"] = True
    if amp is not None:
        flags["amp"] = amp
    return cfg.with_overrides(flags, source="command line") if flags else cfg


def parameter_report(cfg: TrainConfig, model: Any, n_points: int) -> dict[str, dict[str, int]]:
    """Parameter counts per module: the built model (the chosen preset at the subject's sizes) and the official
    sizes (whose count is the paper's efficiency table's) at SMPL-X and at anny sizes (same ablation). Keys: column
    name → module → count."""
    paper = ModelConfig.official()
    rows = (*MODULES, "networks", "garment_codes", "total")
    smplx = parameter_counts(paper, SMPLX_N_VERTICES, deform_only=cfg.deform_only)
    anny = parameter_counts(paper, ANNY_N_VERTICES, deform_only=cfg.deform_only)
    own = model.parameter_counts()
    smplx, anny, own = ({k: c[k] for k in rows} for c in (smplx, anny, own))
    return {
        f"{cfg.run_name} @ subject (V={model.n_vertices}, N={n_points})": own,
        f"official @ SMPL-X (V={SMPLX_N_VERTICES}, N={SMPLX_N_POINTS})": smplx,
        f"official @ anny (V={ANNY_N_VERTICES}, N={ANNY_N_POINTS})": anny,
    }


def print_parameter_report(report: dict[str, dict[str, int]], model: Any, console: Any | None) -> None:
    if console is None:
        return
    from rich.table import Table

    table = Table(title="parameters")
    table.add_column("module")
    for col in report:
        table.add_column(col, justify="right")
    for row in (*MODULES, "networks", "garment_codes", "total"):
        table.add_row(row, *(f"{report[c][row]:,}" for c in report))
    console.print(table)
    smplx = list(report.values())[1]
    for name in ("networks", "total"):
        dev = smplx[name] / PAPER_PARAMETERS - 1.0
        ok = "within" if abs(dev) <= 0.10 else "OUTSIDE"
        console.print(
            f"official @ SMPL-X {name}: {smplx[name] / 1e6:.2f} M, {dev:+.1%} vs the paper's 10.83 M ({ok} ±10 %)"
        )
    counts = model.branch_counts()
    console.print(
        "output points: "
        + ", ".join(f"{k} {v:,}" for k, v in counts.items())
        + f" = {sum(counts.values()):,} per frame"
    )


def train_command(
    subject: str,
    preset: str | None = None,
    config: Path | None = None,
    epochs: int | None = None,
    device: str = "auto",
    resume: bool = False,
    ablation: str | None = None,
    run_dir: Path | None = None,
    dry_run: bool = False,
    seed: int | None = None,
    amp: bool | None = None,
    cache: Any = None,
    run_dag: Callable[..., dict[str, Any]] | None = None,
    console: Any | None = None,
    executor: Any = None,
    cpus: int = 2,
) -> TrainResult | dict[str, dict[str, int]]:
    """The `freecloth train` command. Returns the `TrainResult`, or the parameter report with `dry_run`.

    Under torchrun (`model.train.distributed`) every process runs it: the first to take an artifact's lock builds it
    and the others wait and reuse it (the cache's per-key locks); rank 0 alone writes the run's files and output.
    With a `RayExecutor` (`--executor ray`) the preprocessing runs on Ray (through `run_dag`) and so does the
    training, as one task of `cpus` CPUs and one GPU when the cluster has one (`RayExecutor.train_resources`); the
    cache, hence the run directory, must be on a filesystem the nodes share."""
    from model.train import distributed

    given_preset, preset = preset, preset or "tiny"  # None: not given (a resume keeps the stored one)
    cfg = make_config(preset, config, epochs, device, ablation, seed, amp=amp)
    resolve_device(cfg.device)  # fail before any preprocessing
    if run_dag is None:
        raise FreeclothError("train: no preprocessing runner given")
    world = distributed.init_from_env(cfg.device)
    try:
        on_ray = getattr(executor, "name", "local") == "ray"
        if on_ray and world.size > 1:
            raise FreeclothError("--executor ray: not under torchrun (one Ray task trains on one device)")
        dag = run_dag(subject, ["shards"])
        shards_dir = Path(dag["results"]["shards"].artifact.path)
        subject_id = str(getattr(dag.get("subject"), "id", subject))
        if run_dir is None:
            if cache is None:
                raise FreeclothError("train: no --run-dir and no cache to put the run in")
            run_dir = Path(cache.root) / "runs" / f"{subject_id}-{cfg.run_name}"
        args = (cfg, shards_dir, subject_id, Path(run_dir), given_preset, config, epochs, device, resume, ablation,
                dry_run, seed, amp)  # fmt: skip
        if on_ray and not dry_run:
            return _train_on_ray(executor, cfg, subject_id, Path(run_dir), args, cpus, console)
        return _train(*args, console if world.main else None)
    finally:
        if world.size > 1:
            distributed.shutdown()


def _train_on_ray(
    executor: Any,
    cfg: TrainConfig,
    subject_id: str,
    run_dir: Path,
    args: tuple[Any, ...],
    cpus: int,
    console: Any | None,
) -> TrainResult:
    """`_train(*args)` as one Ray task; the driver's bar follows the run's metrics.jsonl (on the shared filesystem)."""
    res = executor.train_resources(cfg.device, cpus)
    what = f"{res['num_cpus']:g} CPU" + (", 1 GPU" if "num_gpus" in res else "")
    follow = _MetricsFollower(run_dir / "metrics.jsonl", f"train {subject_id} on Ray ({what})", console)
    with follow:
        result = executor.call(
            _train_task, cpus, *args, resources=res, where=f"subject {subject_id}, train", poll=follow
        )
    assert isinstance(result, TrainResult)  # dry runs never go to Ray
    if console is not None:
        console.print(result.summary())
    return result


def _train_task(cpus: int, *args: Any) -> TrainResult | dict[str, dict[str, int]]:
    """`_train` inside a Ray task: torch's threads = the task's CPUs; no console (the driver shows progress)."""
    import torch

    torch.set_num_threads(max(1, cpus))
    return _train(*args, None)


class _MetricsFollower:
    """A rich bar over a run's steps, read from the metrics.jsonl the training writes (`poll()` rereads it)."""

    def __init__(self, path: Path, title: str, console: Any | None) -> None:
        from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.path, self.offset = path, path.stat().st_size if path.is_file() else 0  # past a resumed run's lines
        self.progress = Progress(
            SpinnerColumn(), TextColumn(title), TextColumn("{task.fields[step]}"), TimeElapsedColumn(),
            console=console, disable=console is None, transient=True,
        )  # fmt: skip
        self.task = self.progress.add_task("train", total=None, step="starting")

    def __enter__(self) -> _MetricsFollower:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def __call__(self) -> None:
        import json

        if not self.path.is_file():
            return
        with self.path.open("rb") as f:  # only what was appended since the last poll, up to its last whole line
            f.seek(self.offset)
            new = f.read()
        done = new.rfind(b"\n") + 1
        self.offset += done
        for line in reversed(new[:done].splitlines()):
            try:
                rec = json.loads(line)
            except ValueError:  # not ours to judge: the bar skips it
                continue
            if rec.get("kind") == "step":
                self.progress.update(self.task, step=f"step {rec['step']} ep {rec['epoch']} loss {rec['loss']:.4g}")
                break


def _train(
    cfg: TrainConfig,
    shards_dir: Path,
    subject_id: str,
    run_dir: Path,
    given_preset: str | None,
    config: Path | None,
    epochs: int | None,
    device: str,
    resume: bool,
    ablation: str | None,
    dry_run: bool,
    seed: int | None,
    amp: bool | None,
    console: Any | None,
) -> TrainResult | dict[str, dict[str, int]]:
    ckpt_path = run_dir / CHECKPOINT
    preset = given_preset or cfg.preset
    if resume:
        if not ckpt_path.is_file():
            raise FreeclothError(
                f"{run_dir}: nothing to resume (no {CHECKPOINT}: the run never reached a checkpoint); train without "
                "--resume"
            )
        stored = TrainConfig.model_validate(load_checkpoint(ckpt_path)["config"])
        if config is not None and given_preset is None:  # the file's overrides apply to the run's own preset
            cfg = make_config(stored.preset, config, epochs, device, ablation, seed, amp=amp)
        if config is None:  # continue with the stored config; flags may change only what RESUME_MUTABLE names
            # one rule for every option the checkpoint fixes: given and different is refused (by the loop, naming
            # it); --preset is one of them (without --config it would otherwise be ignored)
            base = stored if given_preset in (None, stored.preset) else TrainConfig.from_preset(given_preset)
            cfg = make_config(base.preset, None, epochs, device, ablation, seed, base=base, amp=amp)
    from model.train.checkpoints import build_model, garment_of
    from model.train.config import batch_norm_warning
    from model.train.loop import train

    warning = batch_norm_warning(cfg, garment_of(shards_dir))
    if warning and console is not None:
        console.print(f"warning: {warning}", markup=False, highlight=False)
    if dry_run:
        model = build_model(cfg, shards_dir, "cpu")
        report = parameter_report(cfg, model, model.n_body_points)
        print_parameter_report(report, model, console)
        return report
    from model.train import distributed

    main = distributed.current().main
    before = {f for f in RUN_FILES if (run_dir / f).exists()}  # a failed run removes only what it wrote itself
    created, marked = claim_run_dir(run_dir, subject_id, cfg.run_name) if main else (False, False)
    if not resume and ckpt_path.is_file():
        raise FreeclothError(
            f"{run_dir}: holds a trained run ({CHECKPOINT}); pass --resume, or --run-dir for a new one"
        )
    try:
        return train(cfg, shards_dir, run_dir, resume=resume, console=console, subject=subject_id)
    except ArtifactError as e:
        if main and (marked or not resume):
            drop_if_unused(run_dir, created, before, marked)
        if str(shards_dir) not in str(e):
            raise
        fix = f"rebuild the shards: freecloth preprocess subject {subject_id} --force shards"
        raise ArtifactError(f"{error_text(e)}; {fix}") from None
    except BaseException as e:
        if main and (marked or not resume):
            drop_if_unused(run_dir, created, before, marked)
        if isinstance(e, KeyboardInterrupt):
            again = f"freecloth train {subject_id} --preset {preset} --run-dir {run_dir}"
            if ckpt_path.is_file():
                interrupt_note(e, next=f"`{again} --resume` continues exactly")
            else:
                interrupt_note(e, what=f"training setup in {run_dir}", kept="no checkpoint yet", next=f"`{again}`")
        raise


def error_text(e: BaseException) -> str:
    """An error's own message, also when torch re-raised it from a DataLoader worker with the worker's traceback."""
    text = str(e)
    if "\nOriginal Traceback" in text:
        text = text.rstrip().splitlines()[-1].split(": ", 1)[-1]
    return text


# What a run writes in its directory (model.train.loop); anything else there is the user's (or eval's) and stays.
RUN_FILES = ("config.json", "metrics.jsonl", CHECKPOINT)
RUN_MARKER = ".freecloth-run.json"


def _looks_ours(path: Path) -> bool:
    """Whether a run file without a marker (a run from before markers) holds what `train` writes there."""
    import json

    try:
        if path.name == "config.json":
            data = json.loads(path.read_text())
            return isinstance(data, dict) and {"config", "model_config", "shards"} <= set(data)
        if path.name == "metrics.jsonl":
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            return all(isinstance(r, dict) and r.get("kind") in ("step", "epoch") for r in rows)
        load_checkpoint(path)
        return True
    except (ValueError, OSError, UnicodeDecodeError, FreeclothError):
        return False


def claim_run_dir(run_dir: Path, subject: str, run_name: str) -> tuple[bool, bool]:
    """Make `run_dir` a run directory this command may write: a new one or one whose run files (`RUN_FILES`)
    freecloth wrote — listed in its marker, or, in a run from before markers, of the shape `train` writes. A run file
    that is the user's is refused (one line naming it) and nothing is written. Writes the marker; returns (the folder
    was created, the marker was written now)."""
    import json

    from pipeline.engine.owned import names_line
    from pipeline.io import atomic_write_text

    if (run_dir.exists() or run_dir.is_symlink()) and not run_dir.is_dir():
        raise FreeclothError(f"{run_dir}: exists and is not a folder; choose another --run-dir")
    created = not run_dir.exists()
    marker = run_dir / RUN_MARKER
    listed: set[str] = set()
    if marker.is_file():
        try:
            data = json.loads(marker.read_text())
            listed = set(data["files"]) if data.get("freecloth") == "run" else set()
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            listed = set()
    present = [f for f in RUN_FILES if (run_dir / f).exists() or (run_dir / f).is_symlink()]
    theirs = [
        f for f in present
        if (run_dir / f).is_symlink() or not (run_dir / f).is_file()
        or (f not in listed and not _looks_ours(run_dir / f))
    ]  # fmt: skip
    if theirs:
        raise FreeclothError(
            f"{run_dir}: {names_line(theirs)} not written by freecloth; a run never replaces them (choose another "
            "--run-dir)"
        )
    if listed >= set(RUN_FILES):
        return created, False
    identity = {"freecloth": "run", "format": 1, "subject": subject, "run": run_name, "files": list(RUN_FILES)}
    atomic_write_text(marker, json.dumps(identity, indent=1) + "\n")
    return created, True


def drop_if_unused(run_dir: Path, created: bool, before: set[str], marked: bool) -> None:
    """Undo `claim_run_dir` after a run that failed before its first checkpoint: the run files this command wrote (not
    in `before`, the names present when it started; a config and metrics of no checkpoint resume nothing), the marker
    when this command wrote it (`marked`) and no run file is left, and the folder when this command created it and it
    is empty now."""
    import contextlib

    if (run_dir / CHECKPOINT).exists():
        return
    for name in RUN_FILES:
        if name not in before:
            (run_dir / name).unlink(missing_ok=True)
    if marked and not any((run_dir / f).exists() for f in RUN_FILES):
        (run_dir / RUN_MARKER).unlink(missing_ok=True)
    if created:
        with contextlib.suppress(OSError):  # not empty: something not ours appeared, kept
            run_dir.rmdir()
