"""`freecloth view SUBJECT|SHARDS|RUN [--split S] [--port P] [--export FILE.html]`: orbit a subject's frames in the
browser (viser, `commands.viewer`), or write them into one self-contained HTML file that opens offline.

What a frame shows (one split of a ``shards`` artifact, read with `model.train.data.ShardReader`), one layer each:

* ``scan`` — the GT scan points, coloured by scan label (skin / near-body garment / loose garment; unknown: grey);
* ``body`` — the body points at the frame's pose, coloured by the subject's cut map (unclothed / deformed / generated);
* ``prediction`` — a training run only: the model's whole output cloud (`FreeCloth.predict`, no FPS), by branch.

The three label sets share one palette (`pipeline.readers.LABEL_COLORS`): scan label k is the garment part that branch k
(and cut-map region k) should produce. Colour mode ``normals`` shows the unit normal n as RGB (n + 1) / 2, world frame.

TARGET is a run directory (holds ``last.pt``), a shards artifact directory (holds ``subject.npz``), or a subject id /
manifest path (preprocessed first when anything is missing, as `freecloth train` does).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from commands.view_data import (  # the data model, re-exported for the command's readers
    COLOR_MODES,
    LAYER_TITLES,
    LAYERS,
    LAYOUTS,
    LEGENDS,
    UNKNOWN_COLOR,
    Layer,
    ViewData,
    column_spacing,
    label_colors,
    layer_colors,
    layer_offsets,
    model_api,
    next_in_sequence,
    normal_colors,
    resolve_target,
    sequence_span,
)
from pipeline.errors import FreeclothError
from pipeline.readers import shards_meta

__all__ = [
    "COLOR_MODES",
    "LAYERS",
    "LAYER_TITLES",
    "LAYOUTS",
    "LEGENDS",
    "UNKNOWN_COLOR",
    "Layer",
    "ViewData",
    "column_spacing",
    "label_colors",
    "layer_colors",
    "layer_offsets",
    "model_api",
    "next_in_sequence",
    "normal_colors",
    "resolve_target",
    "sequence_span",
    "view_command",
]


def view_command(
    target: str,
    split: str | None = None,
    frame: int = 0,
    port: int = 8080,
    export: Path | None = None,
    frames: int | None = None,
    layout: str = "side-by-side",
    colors: str = "labels",
    layers: Sequence[str] | None = None,
    cache: Any | None = None,
    run_dag: Callable[..., dict[str, Any]] | None = None,
    console: Any | None = None,
    block: bool = True,
) -> Any:
    """The `freecloth view` command. With `export`: writes the HTML file and returns its path. Else serves on
    127.0.0.1 and blocks until Ctrl-C (`block=False`: returns the running `commands.viewer.Viewer`). `layers`: the
    layers shown first (default: GT scan | prediction for a run, GT scan | body points for a subject); a layer the
    target lacks (a subject's prediction) is left out."""
    if layout not in LAYOUTS:
        raise FreeclothError(f"--layout: unknown layout '{layout}' (known: {', '.join(LAYOUTS)})")
    if colors not in COLOR_MODES:
        raise FreeclothError(f"--colors: unknown colour mode '{colors}' (known: {', '.join(COLOR_MODES)})")
    if frames is not None and frames < 1:
        raise FreeclothError(f"--frames: must be >= 1, got {frames}")
    if layers is not None:
        bad = [x for x in layers if x not in LAYERS]
        if bad or not layers:
            known = ", ".join(LAYERS)
            raise FreeclothError(f"--layers: unknown layer(s) {', '.join(bad) or '(none)'} (known: {known})")
    if not 0 <= port < 65536:
        raise FreeclothError(f"--port: {port} is not a TCP port")
    if export is not None and Path(export).suffix.lower() not in (".html", ".htm"):
        raise FreeclothError(f"--export: {export}: expected a .html file name")
    shards, run = resolve_target(target, cache, run_dag)
    splits: list[str] = list(shards_meta(shards)["splits"])  # type: ignore[call-overload]
    if split is not None and split not in splits:  # before the model loads
        raise FreeclothError(f"--split: '{split}' not in {shards} (has: {', '.join(splits)})")
    data = ViewData(shards, run)
    if layers is not None and (missing := [x for x in layers if x not in data.layers]):
        raise FreeclothError(f"--layers: {', '.join(missing)}: only a training run has a prediction to show")
    split = split if split is not None else ("test" if "test" in data.splits else data.splits[0])
    n = len(data.frame_ids(split))
    if not 0 <= frame < n:
        raise FreeclothError(f"--frame: index {frame} out of range for {n} '{split}' frames")
    from commands.viewer import Viewer, export_html

    if export is not None:
        stop = n if frames is None else min(n, frame + frames)
        path = export_html(data, split, Path(export), range(frame, stop), layout, colors, layers, console=console)
        _say(console, f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {stop - frame} '{split}' frames)")
        return path
    viewer = Viewer(data, split, frame=frame, port=port, layout=layout, colors=colors, visible=layers)
    _say(console, f"freecloth view: {viewer.url}  ({data.subject}, {split}: {n} frames; Ctrl-C stops)")
    if not block:
        return viewer
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return None


def _say(console: Any | None, text: str) -> None:
    if console is None:
        print(text)
    else:
        console.print(text, markup=False, highlight=False, soft_wrap=True)
