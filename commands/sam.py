"""``freecloth sam export CHECKPOINT DIR``: a Segment Anything checkpoint -> the ONNX pair the segment stage reads
(``pipeline.stages.sam_export``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def export_command(checkpoint: Path, out_dir: Path, check: bool, console: Any) -> None:
    from pipeline.stages.sam_export import DECODER_FILE, ENCODER_FILE, RECORD_FILE, export_sam

    with console.status("exporting SAM to ONNX (vit_b: about a minute)"):
        rec = export_sam(checkpoint, out_dir, check=check)
    say = lambda text: console.print(text, markup=False, highlight=False)  # noqa: E731 (paths are user text)
    a = rec["architecture"]
    say(f"{checkpoint}: {a['model']}, image encoder width {a['embed_dim']}, depth {a['depth']}, {a['num_heads']} heads")
    for name, f in rec["files"].items():
        say(f"  {out_dir / name}: {f['size'] / 1e6:.1f} MB, sha256 {f['sha256']}")
    if "check" in rec:
        c = rec["check"]
        lo, hi = c["logit_range"]
        say(
            f"  check against the torch model ({c['image']}): sign agreement {c['sign_agreement']:.6f}, "
            f"max |logit diff| {c['max_abs_logit_diff']:.2e} (logits {lo:.1f}..{hi:.1f})"
        )
    say(f"  recorded in {out_dir / RECORD_FILE}")
    say(
        f"use: freecloth cutmap ID --segmenter sam --sam-encoder {out_dir / ENCODER_FILE} "
        f"--sam-decoder {out_dir / DECODER_FILE}"
    )
