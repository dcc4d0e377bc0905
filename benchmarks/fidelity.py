"""The fidelity experiment: hybrid FreeCloth vs deform-only (the paper's Ours*), or any variants, over seeds.

For each subject (default demo-longdress and demo-skirt): build the shards if missing (the preprocessing DAG, cached),
train every variant of the config (``benchmarks/fidelity.yaml``: `hybrid` and `deform-only`, the same tiny-width
config and the same number of steps; N_g by garment: 32,768 for the long dress, 16,384 for the skirt) once per seed,
evaluate each on the test split under both protocols (`model.eval.protocols`: official and paper; normal-map MSE and
FID of point renders, CD / NML on FPS-reduced predictions, the loose region), and print / write per metric the mean ±
standard deviation over the seeds (sample std, n − 1), the difference to the first variant and Welch's t; a difference
"exceeds the seed spread" when |t| exceeds the two-sided 5 % Student t of n_a + n_b − 2 degrees of freedom (2.78 for
3 + 3 seeds). Runs that
already hold a finished checkpoint of the same config are reused (`--fresh` retrains). The machine's load average
(os.getloadavg, as `uptime` prints it) is recorded at the start and the end.

The paper's claim (Tab. supp. "Effects of the Hybrid Paradigm"): hybrid better on loose garments (ReSynth: FID 37.75 vs
56.23, MSE 2.61 vs 2.73 × 1e-2). This script reports whatever direction this budget gives. Other variant sets (e.g.
the flip or the condition sampling options) use the same script with another config (``benchmarks/options.yaml``).

Run:   .venv/bin/python benchmarks/fidelity.py [--config benchmarks/fidelity.yaml] [--subjects S ...] [--seeds 0 1 2]
                                                [--steps N] [--frames N] [--out DIR] [--threads 1] [--fresh]
  or:  make fidelity
Writes <out>/fidelity.md and <out>/fidelity.json (default <cache>/runs/<config name>; cache = $FREECLOTH_CACHE or
~/.cache/freecloth), each run's eval-test/ directory (metrics, pictures, PLYs).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.eval.protocol import evaluate_run
from model.eval.report import protocol_names, summary
from model.train.checkpoints import CHECKPOINT, load_checkpoint
from model.train.config import TrainConfig, load_config_file
from model.train.loop import train
from pipeline.engine.io import atomic_write_text, read_json, write_json
from pipeline.errors import FreeclothError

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


def ensure_trained(
    cfg: TrainConfig, shards: Path, run_dir: Path, subject: str, steps: int | None, fresh: bool
) -> dict[str, Any]:
    """Train unless `run_dir` holds a finished checkpoint of exactly `cfg` (at `steps` when given) trained on these
    very `shards` (another shards key — new data, a new cut map or shard format — retrains); returns
    {"seconds", "step", "reused"}."""
    ckpt = run_dir / CHECKPOINT
    if ckpt.is_file() and not fresh:
        stored = load_checkpoint(ckpt)
        done = int(stored["step"]) >= steps if steps else int(stored["epoch"]) >= cfg.epochs
        meta = run_dir / "config.json"
        same_data = meta.is_file() and Path(read_json(meta).get("shards", "")) == shards
        if TrainConfig.model_validate(stored["config"]) == cfg and done and same_data:
            return {"seconds": None, "step": int(stored["step"]), "reused": True}
    if run_dir.exists():
        shutil.rmtree(run_dir)
    from rich.console import Console

    res = train(cfg, shards, run_dir, console=Console(stderr=True), subject=subject, stop_after=steps)
    return {"seconds": res.seconds, "step": res.step, "reused": False, "last_loss": res.losses[-1]}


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


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=HERE / "fidelity.yaml")
    ap.add_argument("--subjects", nargs="+", default=None, help="default: the config's subjects")
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="default: the config's seeds")
    ap.add_argument("--variants", nargs="+", default=None, help="default: all of the config's, its first is the base")
    ap.add_argument("--steps", type=int, default=None, help="training steps per run (default: the config's)")
    ap.add_argument("--frames", type=int, default=None, help="evaluate only the first N test frames")
    ap.add_argument("--out", type=Path, default=None, help="default <cache>/runs/<config name>")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core machine)")
    ap.add_argument("--fresh", action="store_true", help="retrain even if a finished run of the same config exists")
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
    subjects = args.subjects or list(spec.get("subjects") or {"demo-longdress": {}, "demo-skirt": {}})
    seeds = args.seeds if args.seeds is not None else [int(s) for s in spec.get("seeds", [0, 1, 2])]
    variants = args.variants or list(spec["variants"])
    unknown = [v for v in variants if v not in spec["variants"]]
    if unknown:
        raise FreeclothError(
            f"--variants: {', '.join(unknown)} not in {args.config} (have {', '.join(spec['variants'])})"
        )
    steps = args.steps if args.steps is not None else spec.get("steps")
    ev = dict(spec.get("eval", {}))
    split = str(ev.pop("split", "test"))
    frames = args.frames if args.frames is not None else ev.pop("frames", None)
    ev.pop("frames", None)
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for subject in subjects:
        shards = shards_of(subject, cache)
        for variant in variants:
            for seed in seeds:
                cfg = run_config(spec, subject, variant, seed)
                run_dir = out / f"{subject}-{variant}-s{seed}"
                budget = f"{steps} steps" if steps else f"{cfg.epochs} epochs"
                log(t0, f"{subject} {variant} seed {seed}: training ({budget})")
                tr = ensure_trained(cfg, shards, run_dir, subject, steps, args.fresh)
                log(t0, f"{subject} {variant} seed {seed}: evaluating on '{split}'")
                res = evaluate_run(run_dir, split, frames=frames, threads=args.threads, **ev)
                rows.append(
                    {
                        "subject": subject,
                        "variant": variant,
                        "seed": seed,
                        "train": tr,
                        "summary": {p: summary(res, p) for p in protocol_names(res)},
                        "eval_dir": res["out_dir"],
                        "eval_s": res["timings"]["total_s"],
                        "frames": res["frames"],
                    }
                )
    total = time.perf_counter() - t0
    load_end = os.getloadavg()
    agg = aggregate(rows, variants)
    train_s = [r["train"]["seconds"] for r in rows if r["train"]["seconds"] is not None]
    text = "\n".join(
        [
            f"# Fidelity: {' vs '.join(variants)} ({args.config.name}), {len(seeds)} seeds",
            "",
            f"preset {spec.get('preset', 'tiny')}, {steps or 'config'} training steps per run, seeds {seeds}, split "
            f"`{split}` ({len(rows[0]['frames']) if rows else 0} frames), torch threads {args.threads}; total "
            f"{total:.0f} s (training {sum(train_s):.0f} s over {len(train_s)} runs trained now); load average "
            f"(1/5/15 min) {load_start[0]:.2f}/{load_start[1]:.2f}/{load_start[2]:.2f} at the start, "
            f"{load_end[0]:.2f}/{load_end[1]:.2f}/{load_end[2]:.2f} at the end, on {os.cpu_count()} cores.",
            "",
            "Units: MSE 1e-2, CD 1e-4 m², NML 1e-1 (official: L1/3, paper: ‖·‖₁); 'loose' = cut-map region 2 vs GT "
            "scan label 2. Lower is better everywhere. mean ± sample std over the seeds; 'exceeds spread' = "
            f"|Welch t| > the two-sided 5 % Student t of n_a + n_b − 2 dof ({t_crit(len(seeds), len(seeds)):.2f}).",
            "",
            table(agg, variants),
        ]
    )
    atomic_write_text(out / "fidelity.md", text)
    write_json(
        out / "fidelity.json",
        {
            "config": str(args.config),
            "spec": spec,
            "seeds": seeds,
            "steps": steps,
            "total_s": total,
            "loadavg_start": list(load_start),
            "loadavg_end": list(load_end),
            "rows": rows,
            "aggregate": agg,
        },
    )
    print(text)
    print(f"wrote {out / 'fidelity.md'}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except FreeclothError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
