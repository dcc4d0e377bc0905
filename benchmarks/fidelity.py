"""The fidelity experiment: hybrid FreeCloth vs deform-only (the paper's Ours*) with the same training budget.

For each subject (default demo-longdress and demo-skirt): build the shards if missing (the preprocessing DAG, cached),
train the hybrid model and the deform-only ablation with the same config and the same number of steps (the reduced
`tiny`-based preset of ``benchmarks/fidelity.yaml``: tiny widths, the paper's N_g), evaluate both on the test split
(`model.eval.protocol.evaluate_run`: normal-map MSE and FID of point renders, CD / NML on FPS-reduced predictions, per
view and per region) and print / write a comparison table. Runs that already hold a finished checkpoint of the same
config are reused (`--fresh` retrains).

The paper's claim (Tab. supp. "Effects of the Hybrid Paradigm"): hybrid better on loose garments (ReSynth: FID 37.75 vs
56.23, MSE 2.61 vs 2.73 × 1e-2). This script reports whatever direction this budget gives.

Run:   .venv/bin/python benchmarks/fidelity.py [--subjects demo-longdress demo-skirt] [--epochs E] [--frames N]
                                                [--config benchmarks/fidelity.yaml] [--out DIR] [--threads 1] [--fresh]
  or:  make fidelity
Writes <out>/fidelity.md and <out>/fidelity.json (default <cache>/runs/fidelity; cache = $FREECLOTH_CACHE or
~/.cache/freecloth), each run's eval-test/ directory (metrics, pictures, PLYs).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch

from model.eval.protocol import compare_markdown, evaluate_run, summary
from model.train.loop import CHECKPOINT, TrainConfig, load_checkpoint, load_config_file, train
from pipeline.engine.io import atomic_write_text, write_json
from pipeline.errors import FreeclothError

HERE = Path(__file__).resolve().parent
VARIANTS = (("hybrid", False), ("deform-only", True))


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


def run_config(spec: dict[str, Any], subject: str, deform_only: bool, epochs: int | None) -> TrainConfig:
    cfg = TrainConfig.from_preset(str(spec.get("preset", "tiny")))
    cfg = cfg.with_overrides(spec.get("train", {}), source="fidelity.yaml: train")
    cfg = cfg.with_overrides(spec.get("subjects", {}).get(subject, {}), source=f"fidelity.yaml: subjects.{subject}")
    over: dict[str, Any] = {"deform_only": deform_only}
    if epochs is not None:
        over["epochs"] = epochs
    return cfg.with_overrides(over, source="command line")


def ensure_trained(cfg: TrainConfig, shards: Path, run_dir: Path, subject: str, fresh: bool) -> dict[str, Any]:
    """Train unless `run_dir` holds a finished checkpoint of exactly `cfg`; returns {"seconds", "step", "reused"}."""
    ckpt = run_dir / CHECKPOINT
    if ckpt.is_file() and not fresh:
        stored = load_checkpoint(ckpt)
        if TrainConfig.model_validate(stored["config"]) == cfg and int(stored["epoch"]) >= cfg.epochs:
            return {"seconds": None, "step": int(stored["step"]), "reused": True}
    if run_dir.exists():
        shutil.rmtree(run_dir)
    from rich.console import Console

    res = train(cfg, shards, run_dir, console=Console(stderr=True), subject=subject)
    return {"seconds": res.seconds, "step": res.step, "reused": False, "last_loss": res.losses[-1]}


def log(t0: float, msg: str) -> None:
    print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", file=sys.stderr, flush=True)


def fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def table(rows: list[dict[str, Any]]) -> str:
    keys = list(summary(rows[0]["results"]))
    head = ["subject", "variant", "steps", *keys, "FID images", "train s", "eval s/frame"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 2 + "---:|" * (len(head) - 2)]
    for r in rows:
        s = summary(r["results"])
        tr = r["train"]
        lines.append(
            "| "
            + " | ".join(
                [
                    r["subject"],
                    r["variant"],
                    str(tr["step"]),
                    *(fmt(s[k], 2 if k == "FID" else 3) for k in keys),
                    str(r["results"]["overall"]["fid_images"]),
                    "reused" if tr["reused"] else f"{tr['seconds']:.0f}",
                    f"{r['results']['timings']['per_frame_s']:.2f}",
                ]
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", nargs="+", default=["demo-longdress", "demo-skirt"])
    ap.add_argument("--config", type=Path, default=HERE / "fidelity.yaml")
    ap.add_argument("--epochs", type=int, default=None, help="override the config's epochs (both variants)")
    ap.add_argument("--frames", type=int, default=None, help="evaluate only the first N test frames")
    ap.add_argument("--out", type=Path, default=None, help="default <cache>/runs/fidelity")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core machine)")
    ap.add_argument("--fresh", action="store_true", help="retrain even if a finished run of the same config exists")
    args = ap.parse_args()

    torch.set_num_threads(max(1, args.threads))
    from pipeline.engine.cache import Cache

    cache = Cache(cache_root())
    out = (args.out or cache.root / "runs" / "fidelity").expanduser()
    spec = load_config_file(args.config)
    ev = dict(spec.get("eval", {}))
    split = str(ev.pop("split", "test"))
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    compares: list[str] = []
    for subject in args.subjects:
        shards = shards_of(subject, cache)
        pair = []
        for variant, deform_only in VARIANTS:
            cfg = run_config(spec, subject, deform_only, args.epochs)
            run_dir = out / f"{subject}-{variant}"
            log(t0, f"{subject} {variant}: training ({cfg.epochs} epochs)")
            tr = ensure_trained(cfg, shards, run_dir, subject, args.fresh)
            log(t0, f"{subject} {variant}: evaluating on '{split}'")
            res = evaluate_run(run_dir, split, frames=args.frames, threads=args.threads, **ev)
            rows.append({"subject": subject, "variant": variant, "train": tr, "results": res})
            pair.append(res)
        compares.append(compare_markdown(pair[0], pair[1]))
    total = time.perf_counter() - t0
    fids = {r["results"]["timings"]["fid_images_per_s"] for r in rows} - {None}
    text = "\n".join(
        [
            "# Fidelity: hybrid vs deform-only (same config, same steps)",
            "",
            f"config {args.config.name} (preset {spec.get('preset', 'tiny')}), split `{split}`, "
            f"torch threads {args.threads}; total {total:.0f} s. Units: MSE 1e-2, CD 1e-4 m², NML 1e-1; "
            "'loose' = cut-map region 2 vs GT scan label 2 (the generated branch for hybrid, the deformed points of "
            "that region for deform-only). Lower is better everywhere.",
            "",
            table(rows),
            *compares,
            "FID images/s (Inception, this machine): "
            + (", ".join(f"{f:.2f}" for f in sorted(fids)) if fids else "n/a (FID skipped)"),
            "",
        ]
    )
    atomic_write_text(out / "fidelity.md", text)
    write_json(
        out / "fidelity.json",
        {
            "config": str(args.config),
            "spec": spec,
            "total_s": total,
            "rows": [
                {
                    "subject": r["subject"],
                    "variant": r["variant"],
                    "train": r["train"],
                    "summary": summary(r["results"]),
                    "eval_dir": r["results"]["out_dir"],
                    "timings": r["results"]["timings"],
                }
                for r in rows
            ],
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
