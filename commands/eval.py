"""`freecloth eval RUN [--split test] [--compare RUN2] [--mesh] [--frames N] [--protocol official,paper]
[--resolution PX] [--splat auto|PX] [--splat-shape disk|square]`: score a trained run under the official and / or
the paper protocol (`model.eval.protocols`, both by default, side by side in one table), print the Markdown table
(and, with `--compare`, both runs side by side with their differences), write ``<RUN>/eval-<split>/``. The render
options override every requested protocol's own settings (official: 1024², 5 px squares; paper: 512², auto disks).

Errors (missing run directory or checkpoint, unknown split, shards gone) are one-line `FreeclothError`s; a missing FID
weights file only skips FID, with one line in the report saying so ("FID skipped: …").
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from model.eval.plan import SPLITS
from model.eval.protocol import evaluate_run
from model.eval.protocols import parse_protocols
from model.eval.report import compare_markdown, metrics_markdown
from model.train.checkpoints import CHECKPOINT
from pipeline.errors import FreeclothError
from pipeline.io import atomic_write_text


def _emit(console: Any | None, text: str) -> None:
    """Print plain text (no rich markup: Markdown tables contain brackets and pipes)."""
    if console is None:
        print(text)
    else:
        console.print(text, markup=False, highlight=False, soft_wrap=True)


def eval_command(
    run: Path,
    split: str = "test",
    compare: Path | None = None,
    mesh: bool = False,
    frames: int | None = None,
    cache: Any | None = None,
    console: Any | None = None,
    **options: Any,
) -> dict[str, Any]:
    """The `freecloth eval` command. Evaluates `run` (and `compare`, on the same frames and views), prints the Markdown
    table(s), writes ``metrics.json`` / ``metrics.md`` per run and, with `compare`, ``compare-<run2>.md`` into the
    first run's eval directory. `options` go to `model.eval.protocol.evaluate_run` (views, resolution, device, fid, …).

    Returns {"results": metrics of `run`, "compare": metrics of `compare` or None, "markdown": what was printed}.
    """
    if split not in SPLITS:
        raise FreeclothError(f"--split: unknown split '{split}' (known: {', '.join(SPLITS)})")
    if frames is not None and frames < 1:
        raise FreeclothError(f"--frames: must be >= 1, got {frames}")
    if "protocols" in options:
        parse_protocols(options["protocols"])  # a bad name fails before any work
    for proto in parse_protocols(options.get("protocols", "both")):
        proto.with_render(options.get("resolution"), options.get("splat"), options.get("splat_shape"))
    runs = [Path(run)] + ([Path(compare)] if compare is not None else [])
    for r in runs:  # fail on either run before spending minutes on the first
        if not r.exists():
            raise FreeclothError(f"{r}: run directory not found")
        if not (r / CHECKPOINT).is_file():
            raise FreeclothError(f"{r / CHECKPOINT}: checkpoint not found (train first: freecloth train SUBJECT)")
    results = [evaluate_run(r, split, frames=frames, mesh=mesh, cache=cache, console=console, **options) for r in runs]
    parts = [metrics_markdown(res) for res in results]
    if len(results) == 2:
        cmp = compare_markdown(results[0], results[1])
        parts.append(cmp)
        atomic_write_text(Path(results[0]["out_dir"]) / f"compare-{runs[1].name}.md", cmp)
    text = "\n".join(parts)
    _emit(console, text)
    for res in results:
        _emit(console, f"wrote {res['out_dir']}")
    return {"results": results[0], "compare": results[1] if len(results) == 2 else None, "markdown": text}
