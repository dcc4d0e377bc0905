"""The fidelity experiment: hybrid FreeCloth vs deform-only (the paper's Ours*), or any variants, over seeds, as
learning curves.

For each subject (the config's; `benchmarks/fidelity.yaml`: sim-longdress first, then sim-skirt, demo-longdress):
build the shards if missing (the preprocessing DAG, cached), train every variant once per seed at the config's batch
(8, the official and the paper's: the generator's part encoder batch-normalises its pooled code over the items of a
batch, `model.eval.batchstats`), and evaluate each run on the test split at every step of the config's `curve`
(training resumes exactly from one curve point to the next). Per subject, metric and curve step it prints the mean ±
sample std (n − 1) over the seeds, the difference to the first variant and Welch's t ("exceeds the seed spread" when
|t| exceeds the two-sided 5 % Student t of n_a + n_b − 2 dof: 2.78 for 3 + 3 seeds), and draws `<subject>.png`: CD,
normal-map MSE, NML and FID (official protocol) against the steps, mean ± std band per variant.

Converged (printed per subject, variant and metric): the seed-mean of the metric changed by less than `tolerance`
(default 2 %) of its final value over the last `window` (default 25 %) of the run's steps, i.e. between the last
curve step S and the last curve step ≤ (1 − window)·S. Train vs eval mode: for every run with a generator, at every
curve step, the trained weights predict two batches of its own training frames in train mode (batch statistics) and
in eval mode (running statistics), and both Chamfer distances are printed; they agree when the batch suits the layer.

Resumable over several sittings: a run directory holding a checkpoint of the same config on the same shards
continues from its step; an evaluation already written at a curve step (same config, same eval settings) is read
back, not redone (`--fresh` retrains). Each run's training CPU seconds are summed over sittings (`budget.json`);
the total CPU time is printed. The machine's load average is recorded at the start and the end.

The paper's claim (Tab. supp. "Effects of the Hybrid Paradigm"): hybrid better on loose garments (ReSynth: FID 37.75 vs
56.23, MSE 2.61 vs 2.73 × 1e-2; deform-only better on MSE for 2 of 5 subjects); Chamfer penalises dense generation.
This script reports whatever direction the curves give. Other variant sets (the N_g ablation:
``benchmarks/fidelity_ng.yaml``; the options: ``benchmarks/options.yaml``) use the same script with another config.

Run:   .venv/bin/python benchmarks/fidelity.py [--config benchmarks/fidelity.yaml] [--subjects S ...] [--seeds 0 1 2]
                                                [--curve 30 75 150 ...] [--frames N] [--out DIR] [--threads 1]
                                                [--settled] [--train-split] [--report STEM] [--fresh]
  or:  make fidelity
`--train-split` also evaluates every run at the last curve step on its training split (the same evaluation on the
first N training frames): the generalisation gap of each variant. Each training sitting records the commit it ran
from (`budget.json`), and the report lists them.

Writes <out>/fidelity.md, <out>/fidelity.json (`--report` renames all three) and <out>/<subject>.png (default
<cache>/runs/<config name>; cache = $FREECLOTH_CACHE or ~/.cache/freecloth), each run's eval-<split>-step<N>/
directories (metrics, pictures).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from curves import curve_png

from model.eval.batchstats import settled_checkpoint, train_eval_gap
from model.eval.protocol import evaluate_run
from model.eval.report import protocol_names, summary
from model.train.checkpoints import CHECKPOINT, load_checkpoint
from model.train.config import RESUME_MUTABLE, TrainConfig, load_config_file
from model.train.loop import train
from pipeline.errors import FreeclothError
from pipeline.io import atomic_write_text, read_json, write_json

HERE = Path(__file__).resolve().parent


def t_crit(na: int, nb: int) -> float:
    """Two-sided 5 % Student t for na + nb − 2 degrees of freedom (2.776 for 3 + 3 seeds)."""
    from scipy import stats

    return float(stats.t.ppf(0.975, max(na + nb - 2, 1)))


def cache_root() -> Path:
    env = os.environ.get("FREECLOTH_CACHE")
    return (Path(env) if env else Path("~/.cache/freecloth")).expanduser()


def shards_of(subject_id: str, cache: Any) -> Path:
    """The subject's shards artifact (built now if missing; cached stages do no work)."""
    from pipeline.dag import PIPELINE
    from pipeline.subject import find_subject

    subject = find_subject(subject_id)
    results = PIPELINE.run(subject, cache, ["shards"], workers=2)
    return Path(results["shards"].artifact.path)


def run_config(spec: dict[str, Any], subject: str, variant: str, seed: int) -> TrainConfig:
    """The preset, the `train` overrides, the subject's, the variant's, then the seed."""
    cfg = TrainConfig.from_preset(str(spec.get("preset", "tiny")))
    cfg = cfg.with_overrides(spec.get("train", {}), source="fidelity config: train")
    cfg = cfg.with_overrides(spec.get("subjects", {}).get(subject) or {}, source=f"fidelity config: subjects.{subject}")
    cfg = cfg.with_overrides(spec["variants"][variant] or {}, source=f"fidelity config: variants.{variant}")
    return cfg.with_overrides({"seed": seed}, source="--seeds")


def same_config(stored: dict[str, Any], cfg: TrainConfig) -> bool:
    """A stored run config equals `cfg` in everything a resume may not change (`RESUME_MUTABLE` aside)."""
    a = TrainConfig.model_validate(stored).model_dump(mode="json")
    b = cfg.model_dump(mode="json")
    return {k: v for k, v in a.items() if k not in RESUME_MUTABLE} == {
        k: v for k, v in b.items() if k not in RESUME_MUTABLE
    }


def train_to(cfg: TrainConfig, shards: Path, run_dir: Path, subject: str, step: int, fresh: bool) -> dict[str, Any]:
    """Bring `run_dir` to global step `step`: reuse a checkpoint of the same config on these very `shards` (another
    shards key — new data, a new cut map or shard format — retrains) at that step, resume one that stopped earlier,
    else train from scratch. The run's CPU and wall seconds are summed over sittings in ``budget.json``. Returns
    {"step", "reused", "cpu_s", "wall_s"} (the seconds of this call)."""
    ckpt = run_dir / CHECKPOINT
    resume = False
    if ckpt.is_file() and not fresh:
        stored = load_checkpoint(ckpt)
        meta = run_dir / "config.json"
        same_data = meta.is_file() and Path(read_json(meta).get("shards", "")) == shards
        if same_data and same_config(stored["config"], cfg):
            done = int(stored["step"])
            if done >= step:  # at the step (or past it: the curve point's evaluation was written on the way)
                return {"step": done, "reused": True, "cpu_s": 0.0, "wall_s": 0.0}
            resume = True
    if not resume and run_dir.exists():
        # replaced only when everything in it is what train and this benchmark write there
        foreign = [p.name for p in run_dir.iterdir() if not _ours(p.name)]
        if foreign:
            raise FreeclothError(f"{run_dir}: holds {', '.join(sorted(foreign)[:5])}, not written by this benchmark")
        shutil.rmtree(run_dir)  # the benchmark's own run directory of another config
    from rich.console import Console

    c0, w0 = time.process_time(), time.perf_counter()
    try:
        res = train(cfg, shards, run_dir, resume=resume, console=Console(stderr=True), subject=subject, stop_after=step)
    except KeyboardInterrupt:  # Ctrl-C / SIGTERM: train checkpointed at the step boundary; count what it spent
        if (run_dir / CHECKPOINT).is_file():
            add_budget(run_dir, resume, time.process_time() - c0, time.perf_counter() - w0, checkpoint_step(run_dir))
        raise
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    add_budget(run_dir, resume, cpu, wall, res.step)
    return {"step": res.step, "reused": False, "cpu_s": cpu, "wall_s": wall, "last_loss": res.losses[-1]}


def add_budget(run_dir: Path, resume: bool, cpu: float, wall: float, step: int) -> None:
    """Add one training sitting (its CPU and wall seconds, the steps it covered, the code it ran) to
    ``budget.json``."""
    budget_path = run_dir / "budget.json"
    budget = read_json(budget_path) if resume and budget_path.is_file() else {"train_cpu_s": 0.0, "train_wall_s": 0.0}
    start = int(budget.get("step", 0)) if resume else 0
    # a run begun before sittings were recorded: its earlier steps' code is unknown, and said so
    earlier = budget.get("sittings") or ([{"code": "unrecorded", "from": 0, "to": start}] if start else [])
    budget = {
        "train_cpu_s": budget["train_cpu_s"] + cpu,
        "train_wall_s": budget["train_wall_s"] + wall,
        "step": step,
        "sittings": [*earlier, {"code": code_version(), "from": start, "to": step}],
    }
    write_json(budget_path, budget)


def _ours(name: str) -> bool:
    """A name that `train` (its run files and marker) or this benchmark (budget, evaluations, checks) writes."""
    files = {"config.json", "metrics.jsonl", CHECKPOINT, ".freecloth-run.json", "budget.json"}
    return name in files or name.startswith(("eval-", "settled-step", "train-eval-step"))


def code_version() -> str:
    """The commit this benchmark runs from (short hash, ``+dirty`` when tracked files differ from it), or
    "unknown" outside a git checkout: recorded per training sitting, so a run resumed across code changes says so."""

    def git(*cmd: str) -> str:
        out = subprocess.run(["git", "-C", str(HERE.parent), *cmd], capture_output=True, text=True, check=False)
        return out.stdout.strip() if out.returncode == 0 else ""

    head = git("rev-parse", "--short=12", "HEAD")
    if not head:
        return "unknown"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def checkpoint_step(run_dir: Path) -> int:
    """The global step of the run's checkpoint."""
    return int(load_checkpoint(run_dir / CHECKPOINT)["step"])


def stamp_of(*parts: Any) -> str:
    """A short hash of JSON-able parts (what an evaluation was made with)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def evaluate_at(
    run_dir: Path, step: int, split: str, frames: Any, ev: dict[str, Any], threads: int, stamp: str
) -> tuple[dict[str, Any], float]:
    """The run's evaluation at `step` (``eval-<split>-step<N>/``): read back when its stamp matches, else computed
    now from the run's checkpoint (which must be at `step`). Returns (metrics, CPU seconds spent now)."""
    out_dir = run_dir / f"eval-{split}-step{step:06d}"
    stamp_path = out_dir / "stamp.json"
    if (out_dir / "metrics.json").is_file() and stamp_path.is_file() and read_json(stamp_path) == {"stamp": stamp}:
        return read_json(out_dir / "metrics.json"), 0.0
    at = checkpoint_step(run_dir)
    if at != step:
        raise FreeclothError(f"{run_dir}: checkpoint at step {at}, cannot evaluate step {step} (run with --fresh)")
    c0 = time.process_time()
    res = evaluate_run(run_dir, split, frames=frames, out_dir=out_dir, threads=threads, **ev)
    write_json(stamp_path, {"stamp": stamp})
    return res, time.process_time() - c0


def settled_at(
    run_dir: Path, step: int, split: str, frames: Any, ev: dict[str, Any], threads: int, stamp: str
) -> tuple[dict[str, Any] | None, float]:
    """The run's evaluation at `step` with its BatchNorm statistics settled on its training frames
    (`model.eval.batchstats.settled_checkpoint` into ``settled-step<N>/``, evaluated into
    ``eval-<split>-step<N>-settled/``): read back when its stamp matches; None when the run's checkpoint is at
    another step and nothing was cached at this one. Returns (metrics | None, CPU seconds spent now)."""
    out_dir = run_dir / f"eval-{split}-step{step:06d}-settled"
    stamp_path = out_dir / "stamp.json"
    if (out_dir / "metrics.json").is_file() and stamp_path.is_file() and read_json(stamp_path) == {"stamp": stamp}:
        return read_json(out_dir / "metrics.json"), 0.0
    if checkpoint_step(run_dir) != step:
        return None, 0.0
    c0 = time.process_time()
    settled = run_dir / f"settled-step{step:06d}"
    settled_checkpoint(run_dir, settled)
    res = evaluate_run(settled, split, frames=frames, out_dir=out_dir, threads=threads, **ev)
    write_json(stamp_path, {"stamp": stamp})
    return res, time.process_time() - c0


def gap_at(run_dir: Path, step: int, stamp: str) -> tuple[dict[str, Any] | None, float]:
    """`model.eval.batchstats.train_eval_gap` of the run at `step` (cached in the run directory); None when the
    run's checkpoint is at another step and nothing was cached at this one."""
    path = run_dir / f"train-eval-step{step:06d}.json"
    if path.is_file() and read_json(path).get("stamp") == stamp:
        return read_json(path), 0.0
    # the run went past this step in an earlier sitting (before the check ran at every step)
    if checkpoint_step(run_dir) != step:
        return None, 0.0
    c0 = time.process_time()
    gap = {**train_eval_gap(run_dir, batches=2), "stamp": stamp}
    write_json(path, gap)
    return gap, time.process_time() - c0


def log(t0: float, msg: str) -> None:
    print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", file=sys.stderr, flush=True)


def fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def spread(values: list[float | None]) -> tuple[float | None, float | None, int]:
    """(mean, sample std (n − 1; None for one value), n) of the values that are not None."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if len(v) == 0:
        return None, None, 0
    return float(v.mean()), (float(v.std(ddof=1)) if len(v) > 1 else None), len(v)


def welch_t(a: tuple[float | None, float | None, int], b: tuple[float | None, float | None, int]) -> float | None:
    """Welch's t of b − a from (mean, std, n) pairs; None when a std is missing; ±inf for a nonzero difference of
    two spread-free sets."""
    (ma, sa, na), (mb, sb, nb) = a, b
    if ma is None or mb is None or sa is None or sb is None:
        return None
    se = math.sqrt(sa * sa / na + sb * sb / nb)
    if se == 0:
        return 0.0 if mb == ma else math.copysign(math.inf, mb - ma)
    return (mb - ma) / se


def aggregate(rows: list[dict[str, Any]], variants: list[str]) -> list[dict[str, Any]]:
    """Per subject, protocol and metric: (mean, std, n) per variant over its seeds, and each variant's difference and
    Welch t against the first."""
    out: list[dict[str, Any]] = []
    subjects = list(dict.fromkeys(r["subject"] for r in rows))
    for subject in subjects:
        mine = [r for r in rows if r["subject"] == subject]
        protos = list(dict.fromkeys(p for r in mine for p in r["summary"]))
        for proto in protos:
            metrics = list(mine[0]["summary"][proto])
            for metric in metrics:
                stats = {v: spread([r["summary"][proto][metric] for r in mine if r["variant"] == v]) for v in variants}
                if all(st[2] == 0 for st in stats.values()):
                    continue  # not measured (e.g. no GT mesh)
                base = stats[variants[0]]
                cmp = {}
                for v in variants[1:]:
                    t = welch_t(base, stats[v])
                    diff = None if base[0] is None or stats[v][0] is None else stats[v][0] - base[0]
                    crit = t_crit(base[2], stats[v][2])
                    cmp[v] = {"diff": diff, "t": t, "t_crit": crit, "exceeds": t is not None and abs(t) > crit}
                out.append({"subject": subject, "protocol": proto, "metric": metric, "stats": stats, "vs_first": cmp})
    return out


def table(agg: list[dict[str, Any]], variants: list[str]) -> str:
    """Markdown: one row per subject × protocol × metric."""
    head = ["subject", "protocol", "metric", *(f"{v} (mean ± std)" for v in variants)]
    for v in variants[1:]:
        head += [f"{v} − {variants[0]}", "Welch t", "exceeds spread"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 3 + "---:|" * (len(head) - 3)]
    for row in agg:
        digits = 2 if row["metric"] == "FID" else 3
        cells = [row["subject"], row["protocol"], row["metric"]]
        for v in variants:
            m, s, n = row["stats"][v]
            cells.append(f"{fmt(m, digits)} ± {fmt(s, digits)} (n={n})")
        for v in variants[1:]:
            c = row["vs_first"][v]
            t = c["t"]
            cells += [
                "–" if c["diff"] is None else f"{c['diff']:+.{digits}f}",
                "–" if t is None else (f"{t:+.2f}" if math.isfinite(t) else f"{t:+}"),
                "**yes**" if c["exceeds"] else "no",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


CURVE_METRICS = ("CD (1e-4 m²)", "MSE (1e-2)", "NML (1e-1)", "FID", "CD loose (1e-4 m²)")


def converged(curve: list[tuple[int, float | None]], window: float, tolerance: float) -> dict[str, Any]:
    """The convergence rule on one seed-mean curve [(step, value)] of at least 3 points: relative change of the
    value between the last curve step S and the last curve step ≤ (1 − window)·S, against `tolerance`."""
    pts = [(s, v) for s, v in curve if v is not None]
    if len(pts) < 3:  # two points say nothing of a trend
        return {"converged": False, "change": None, "from_step": None, "to_step": pts[-1][0] if pts else None}
    last_s, last_v = pts[-1]
    ref = [(s, v) for s, v in pts[:-1] if s <= (1 - window) * last_s]
    if not ref:
        return {"converged": False, "change": None, "from_step": None, "to_step": last_s}
    ref_s, ref_v = ref[-1]
    change = (last_v - ref_v) / abs(last_v) if last_v else math.inf
    return {"converged": abs(change) < tolerance, "change": change, "from_step": ref_s, "to_step": last_s}


def curve_tables(
    rows: list[dict[str, Any]], variants: list[str], proto: str, rule: dict[str, float]
) -> tuple[str, dict[str, Any]]:
    """Markdown per subject: metric × step rows (mean ± std per variant) and the convergence verdicts; plus the data
    {subject: {metric: {variant: [(step, mean, std)]}}} for the PNGs."""
    lines: list[str] = []
    data: dict[str, Any] = {}
    for subject in dict.fromkeys(r["subject"] for r in rows):
        mine = [r for r in rows if r["subject"] == subject]
        steps = sorted({r["step"] for r in mine})
        data[subject] = {}
        lines += [f"### {subject} ({proto} protocol)", ""]
        lines += ["| metric | step | " + " | ".join(variants) + " |", "|---|---:|" + "---:|" * len(variants)]
        verdicts = []
        for metric in CURVE_METRICS:
            per_variant: dict[str, list[tuple[int, float, float | None]]] = {}
            for v in variants:
                pts = []
                for st in steps:
                    m, sd, _n = spread(
                        [r["summary"][proto][metric] for r in mine if r["variant"] == v and r["step"] == st]
                    )
                    if m is not None:
                        pts.append((st, m, sd))
                per_variant[v] = pts
                c = converged([(st, m) for st, m, _ in pts], rule["window"], rule["tolerance"])
                ch = "–" if c["change"] is None else f"{100 * c['change']:+.1f} %"
                verdicts.append(
                    f"- {v}, {metric}: {'converged' if c['converged'] else 'NOT converged'} ({ch} from step "
                    f"{c['from_step']} to {c['to_step']})"
                )
            if all(not pts for pts in per_variant.values()):
                continue
            data[subject][metric] = per_variant
            digits = 1 if metric == "FID" else 3
            for st in steps:
                cells = []
                for v in variants:
                    hit = [(m, sd) for s2, m, sd in per_variant[v] if s2 == st]
                    cells.append(f"{fmt(hit[0][0], digits)} ± {fmt(hit[0][1], digits)}" if hit else "–")
                lines.append(f"| {metric} | {st} | " + " | ".join(cells) + " |")
        lines += ["", *verdicts, ""]
    return "\n".join(lines), data


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=HERE / "fidelity.yaml")
    ap.add_argument("--subjects", nargs="+", default=None, help="default: the config's subjects")
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="default: the config's seeds")
    ap.add_argument("--variants", nargs="+", default=None, help="default: all of the config's, its first is the base")
    ap.add_argument("--curve", nargs="+", type=int, default=None, help="training steps of the evaluations")
    ap.add_argument("--frames", type=int, default=None, help="evaluate only the first N test frames")
    ap.add_argument("--out", type=Path, default=None, help="default <cache>/runs/<config name>")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core machine)")
    ap.add_argument(
        "--settled",
        action="store_true",
        help="also evaluate every run at every curve step with its BatchNorm statistics settled on its training frames",
    )
    ap.add_argument(
        "--train-split",
        action="store_true",
        help="also evaluate every run at the last curve step on the first N frames of its training split "
        "(the generalisation gap: train vs test metrics per variant)",
    )
    ap.add_argument(
        "--report",
        default="fidelity",
        help="report file stem in --out (default fidelity: .md, .json; others also prefix the PNGs)",
    )
    ap.add_argument("--fresh", action="store_true", help="retrain even if a run of the same config exists")
    return ap.parse_args()


def main() -> int:
    args = _args()
    torch.set_num_threads(max(1, args.threads))
    from pipeline.engine.cache import Cache

    cache = Cache(cache_root())
    spec = load_config_file(args.config)
    if not spec.get("variants"):
        raise FreeclothError(f"{args.config}: variants: at least one variant is required")
    out = (args.out or cache.root / "runs" / args.config.stem).expanduser()
    subjects = args.subjects or list(spec.get("subjects") or {"sim-longdress": {}})
    seeds = args.seeds if args.seeds is not None else [int(s) for s in spec.get("seeds", [0, 1, 2])]
    variants = args.variants or list(spec["variants"])
    unknown = [v for v in variants if v not in spec["variants"]]
    if unknown:
        raise FreeclothError(
            f"--variants: {', '.join(unknown)} not in {args.config} (have {', '.join(spec['variants'])})"
        )
    # `steps: N` (options.yaml and older configs): a curve of one point
    points = spec.get("curve") or ([spec["steps"]] if "steps" in spec else [])
    curve = sorted(set(args.curve if args.curve is not None else [int(x) for x in points]))
    if not curve or curve[0] < 1:
        raise FreeclothError(f"{args.config}: curve: a list of positive training steps is required")
    rule = {"window": 0.25, "tolerance": 0.02, **(spec.get("convergence") or {})}
    ev = dict(spec.get("eval", {}))
    split = str(ev.pop("split", "test"))
    frames = args.frames if args.frames is not None else ev.pop("frames", None)
    ev.pop("frames", None)
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    cpu_now = 0.0
    rows: list[dict[str, Any]] = []
    settled_rows: list[dict[str, Any]] = []
    train_rows: list[dict[str, Any]] = []
    gaps: list[dict[str, Any]] = []
    shards = {subject: shards_of(subject, cache) for subject in subjects}
    jobs = [(subject, variant, seed) for subject in subjects for variant in variants for seed in seeds]
    # Step-major: every run reaches a curve step before any goes further, and the report is rewritten after each
    # step, so a sitting that ends early leaves whole curves up to the last step it finished.
    for step in curve:
        for subject, variant, seed in jobs:
            cfg = run_config(spec, subject, variant, seed)
            run_dir = out / f"{subject}-{variant}-s{seed}"
            dump = cfg.model_dump(mode="json")
            stamp = stamp_of(dump, str(shards[subject]), split, frames, ev, step)
            stamp_path = run_dir / f"eval-{split}-step{step:06d}" / "stamp.json"
            if not (stamp_path.is_file() and read_json(stamp_path) == {"stamp": stamp}):
                log(t0, f"{subject} {variant} seed {seed}: training to step {step} (batch {cfg.batch_size})")
                tr = train_to(cfg, shards[subject], run_dir, subject, step, args.fresh and step == curve[0])
                cpu_now += tr["cpu_s"]
                log(t0, f"{subject} {variant} seed {seed}: evaluating step {step} on '{split}'")
            res, cpu = evaluate_at(run_dir, step, split, frames, ev, args.threads, stamp)
            cpu_now += cpu
            rows.append(
                {
                    "subject": subject,
                    "variant": variant,
                    "seed": seed,
                    "step": step,
                    "summary": {p: summary(res, p) for p in protocol_names(res)},
                    "frames": res["frames"],
                }
            )
            if args.settled:
                sres, cpu = settled_at(run_dir, step, split, frames, ev, args.threads, stamp)
                cpu_now += cpu
                if sres is not None:
                    settled_rows.append({**rows[-1], "summary": {p: summary(sres, p) for p in protocol_names(sres)}})
            if args.train_split and step == curve[-1]:
                tstamp = stamp_of(dump, str(shards[subject]), "train", frames, ev, step)
                tres, cpu = evaluate_at(run_dir, step, "train", frames, ev, args.threads, tstamp)
                cpu_now += cpu
                train_rows.append({**rows[-1], "summary": {p: summary(tres, p) for p in protocol_names(tres)}})
            if not cfg.deform_only:  # at every step: a sitting that ends early still has the check at its last one
                gap, cpu = gap_at(run_dir, step, stamp_of(dump, step))
                cpu_now += cpu
                if gap is not None:
                    gaps.append({"subject": subject, "variant": variant, "seed": seed, "step": step, **gap})
        runs = []
        for subject, variant, seed in jobs:
            budget_path = out / f"{subject}-{variant}-s{seed}" / "budget.json"
            runs.append(
                {
                    "subject": subject,
                    "variant": variant,
                    "seed": seed,
                    **(read_json(budget_path) if budget_path.is_file() else {}),
                }
            )
        context = {
            "args": args, "spec": spec, "subjects": subjects, "variants": variants, "seeds": seeds, "curve": curve,
            "rule": rule, "split": split, "t0": t0, "cpu_now": cpu_now, "load_start": load_start, "out": out,
            "settled": settled_rows, "train_split": train_rows,
        }  # fmt: skip
        write_report(rows, gaps, runs, step, context)
    return 0


def write_report(
    rows: list[dict[str, Any]], gaps: list[dict[str, Any]], runs: list[dict[str, Any]], done: int, c: dict[str, Any]
) -> None:
    """Write fidelity.md / fidelity.json / <subject>.png for the curve up to step `done` and print the Markdown."""
    args, spec, variants, seeds, curve, rule, out = (
        c["args"], c["spec"], c["variants"], c["seeds"], c["curve"], c["rule"], c["out"]
    )  # fmt: skip
    load_start, load_end = c["load_start"], os.getloadavg()
    total = time.perf_counter() - c["t0"]
    final = [r for r in rows if r["step"] == done]
    agg = aggregate(final, variants)
    proto = "official" if final and "official" in final[0]["summary"] else (protocol_names(final[0]) if final else "")
    curves_md, data = curve_tables(rows, variants, str(proto), rule)
    pngs = []
    for subject, panels in data.items():
        title = f"{subject}: {' vs '.join(variants)}, {len(seeds)} seeds, {proto} protocol"
        # a partial report (--report) draws its own curves, never over the main report's
        stem = subject if args.report == "fidelity" else f"{args.report}-{subject}"
        pngs.append(curve_png(out / f"{stem}.png", title, panels))
    train_cpu = sum(float(r.get("train_cpu_s", 0.0)) for r in runs)
    gap_lines = [
        f"- {g['subject']} {g['variant']} seed {g['seed']} at step {g['step']}: CD train mode {fmt(g['cd_train'])} / "
        f"eval mode {fmt(g['cd_eval'])}; generated points → scan {fmt(g['gen_train'])} / {fmt(g['gen_eval'])} "
        f"(1e-4 m²); mean shift of the generated points between the modes {fmt(g['gen_shift'], 1)} mm"
        for g in gaps
        if g["step"] == done
    ]
    settled = [r for r in c.get("settled", []) if r["step"] == done]
    settled_md = (
        [
            f"## At step {done}, BatchNorm statistics settled on the training frames (not the official protocol)",
            "",
            "Every BatchNorm's running statistics recomputed over one pass of the run's training frames in batches "
            "of its batch size, weights unchanged (`model.eval.batchstats.settled_checkpoint`), same evaluation:",
            "",
            table(aggregate(settled, variants), variants),
        ]
        if settled
        else []
    )
    on_train = [r for r in c.get("train_split", []) if r["step"] == done]
    train_md = (
        [
            f"## At step {done} on the training split (not the official protocol's split)",
            "",
            f"The same evaluation on the first {len(on_train[0]['frames'])} frames of each run's training split; "
            "against the test table above, the generalisation gap of each variant:",
            "",
            table(aggregate(on_train, variants), variants),
        ]
        if on_train
        else []
    )
    # a run trained only before sittings were recorded has none: its code is "unrecorded" too
    run_codes = [
        {s["code"] for s in r.get("sittings") or ([{"code": "unrecorded"}] if r.get("step") else [])} for r in runs
    ]
    codes = sorted(set().union(*run_codes))
    unrecorded = sum("unrecorded" in c for c in run_codes)
    code_line = f"Code versions the runs were trained with: {', '.join(codes) or 'none recorded'}" + (
        f" ({unrecorded} runs began before the version was recorded)." if unrecorded else "."
    )
    batch = run_config(spec, c["subjects"][0], variants[0], 0).batch_size
    status = "finished" if done == curve[-1] else f"in progress: curve done to step {done} of {curve[-1]}"
    text = "\n".join(
        [
            f"# Fidelity: {' vs '.join(variants)} ({args.config.name}), {len(seeds)} seeds, curve {curve} ({status})",
            "",
            f"preset {spec.get('preset', 'tiny')}, batch {batch}, seeds {seeds}, split `{c['split']}` "
            f"({len(rows[0]['frames']) if rows else 0} frames), torch threads "
            f"{args.threads}; training CPU over all sittings {train_cpu:.0f} s ({train_cpu / 3600:.2f} h) over "
            f"{len(runs)} runs; this sitting {total:.0f} s wall, {c['cpu_now']:.0f} s CPU; load average (1/5/15 min) "
            f"{load_start[0]:.2f}/{load_start[1]:.2f}/{load_start[2]:.2f} at the start, "
            f"{load_end[0]:.2f}/{load_end[1]:.2f}/{load_end[2]:.2f} now, on {os.cpu_count()} cores. {code_line}",
            "",
            "Units: MSE 1e-2, CD 1e-4 m², NML 1e-1 (official: L1/3, paper: ‖·‖₁); 'loose' = cut-map region 2 vs GT "
            "scan label 2. Lower is better everywhere. mean ± sample std over the seeds; 'exceeds spread' = "
            f"|Welch t| > the two-sided 5 % Student t of n_a + n_b − 2 dof ({t_crit(len(seeds), len(seeds)):.2f}). "
            f"Converged: the seed mean moved < {100 * rule['tolerance']:.0f} % over the last "
            f"{100 * rule['window']:.0f} % of the steps.",
            "",
            f"## At step {done}",
            "",
            table(agg, variants),
            "## Curves",
            "",
            curves_md,
            *settled_md,
            *train_md,
            "## Train mode vs eval mode (two batches of training frames, symmetric squared CD)",
            "",
            *(gap_lines or ["- (no run with a generator)"]),
            "",
        ]
    )
    atomic_write_text(out / f"{args.report}.md", text)
    write_json(
        out / f"{args.report}.json",
        {
            "config": str(args.config), "spec": spec, "seeds": seeds, "curve": curve, "done": done, "rule": rule,
            "total_s": total, "train_cpu_s": train_cpu, "loadavg_start": list(load_start),
            "loadavg_end": list(load_end), "rows": rows, "aggregate": agg, "gaps": gaps, "runs": runs,
            "settled": settled, "train_split": on_train,
        },
    )  # fmt: skip
    print(text, flush=True)
    print(f"wrote {out / (args.report + '.md')}, {', '.join(str(p) for p in pngs)}", flush=True)


if __name__ == "__main__":
    try:
        sys.exit(main())
    except FreeclothError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted: checkpoints and evaluations so far are kept; the same command resumes", file=sys.stderr)
        sys.exit(130)
