"""``freecloth cutmap``: build the DAG up to the cut map, print label counts and accuracy, optionally the PNG."""

from __future__ import annotations

import functools
import shutil
from pathlib import Path
from typing import Any

from pipeline.subject import Subject, find_subject, resolve_segment

LABEL_NAMES = ("unclothed", "deformed", "generated")


def with_segmenter(subject: Subject, segmenter: str | None, encoder: Path | None, decoder: Path | None) -> Subject:
    """The subject with its segment settings resolved (manifest < env vars < flags; `resolve_segment`), exactly as
    `preprocess` and `train` resolve them, so `cutmap` plans the segment key the shards were built from."""
    return resolve_segment(subject, segmenter, encoder, decoder)


def cutmap_command(
    subject_id: str,
    viz: bool,
    segmenter: str | None,
    sam_encoder: Path | None,
    sam_decoder: Path | None,
    out: Path | None,
    cache: Any,
    reporter_cls: Any,
    console: Any,
) -> None:
    from pipeline.dag import PIPELINE

    subject = with_segmenter(find_subject(subject_id), segmenter, sam_encoder, sam_decoder)
    with reporter_cls() as rep:
        results = PIPELINE.run(subject, cache, ["cutmap"], reporter=rep, workers=2)
    art = results["cutmap"].artifact
    stats = art.manifest.get("stats", {})
    counts = stats.get("counts", {})
    total = sum(counts.values()) or 1
    say = functools.partial(console.print, markup=False, highlight=False)  # ids and paths are user text
    backend = results["segment"].artifact.manifest["params"]["backend"]
    if stats.get("source") == "official":  # ReSynth: FreeCloth's labels, ours only scored against them
        say(f"cut map of {subject.id} (official: FreeCloth's {stats.get('cut_map_file')}; {stats.get('source_why')}):")
    elif stats.get("source") == "ours":
        say(f"cut map of {subject.id} (ours, {backend} segmenter; {stats.get('source_why')}):")
    else:
        say(f"cut map of {subject.id} ({backend} segmenter):")
    for i, name in enumerate(LABEL_NAMES):
        n = counts.get(str(i), 0)
        say(f"  {i} {name:<10} {n:6d} body points ({100 * n / total:5.1f} %)")
    acc = stats.get("accuracy")
    if acc:
        against = "ours vs the official map" if stats.get("source") else "vs ground truth"
        say(
            f"  {against}: IoU generated {acc['iou_generated']:.3f}, IoU unclothed {acc['iou_unclothed']:.3f}, "
            f"IoU deformed {acc['iou_deformed']:.3f}, accuracy {acc['accuracy']:.3f} ({backend} segmenter)"
        )
    if stats.get("frame_file"):
        say(f"  cut-map frame: {stats['frame']} ({stats['frame_file']})")
    if viz:
        png = art.file("cutmap.png")
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(png, out)
            png = out
        say(f"cut-map PNG: {png}")
