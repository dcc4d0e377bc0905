"""The ``body`` stage: canonical body, UV body points and part labels of the subject's body model."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.engine.cache import Artifact, StageContext
from pipeline.io import save_npz

# ------------------------------------------------------------------------------------------------------------ body


def body_model_for(ctx_or_params: Any, cache_root: Path, status: Callable[[str], None] | None = None) -> Any:
    from pipeline.body.model import load_body_model

    b = ctx_or_params.body
    return load_body_model(
        b.model, b.phenotype.model_dump(), cache_dir=cache_root, model_path=b.model_path, status=status
    )


def run_body(ctx: StageContext) -> dict[str, Any]:
    from pipeline.body.parts import parts_png
    from pipeline.sources.registry import resolve, source_of

    # choices: explicit choices (ReSynth: canonical, normals, part rule) for the manifest; notes: the CLI's lines
    arrays, choices, notes = resolve(source_of(ctx.params).body)(ctx.params, ctx.cache.root, ctx.status)
    save_npz(ctx.out_dir / "body.npz", **arrays)
    parts_png(
        ctx.out_dir / "parts.png",
        arrays["canonical_vertices"],
        arrays["faces"],
        arrays["corner_uvs"],
        arrays["vertex_parts"],
    )
    return {
        "vertices": len(arrays["canonical_vertices"]),
        "faces": len(arrays["faces"]),
        "body_points": len(arrays["bp_face"]),
        "faces_with_points": len(np.unique(arrays["bp_face"])),
        **({"choices": choices, "notes": notes} if choices else {}),
    }


def parametric_body_arrays(
    p: Any, cache_root: Path, status: Callable[[str], None] | None
) -> tuple[dict[str, np.ndarray], dict[str, Any], list[str]]:
    """The body of a parametric model (anny, SMPL-X): (body arrays, choices, notes) of `run_body`."""
    from pipeline.body.arrays import build_body_arrays

    normals = p.body.normals or "vertex"
    arrays = build_body_arrays(body_model_for(p, cache_root, status), resolution=p.body.uv_resolution, normals=normals)
    choices = {"normals": normals} if p.body.normals else {}
    return arrays, choices, [f"normals: {normals} [body.normals]"] if choices else []


def resynth_body_arrays(
    p: Any, cache_root: Path, status: Callable[[str], None] | None
) -> tuple[dict[str, np.ndarray], dict[str, Any], list[str]]:
    """A ReSynth subject's body from its files (``pipeline.sources.resynth.assets``): as `parametric_body_arrays`."""
    from pipeline.sources.resynth.assets import choice_notes, resynth_body

    arrays, choices = resynth_body(p.resynth, p.body)
    return arrays, choices, choice_notes(choices)


def load_body(art: Artifact) -> dict[str, np.ndarray]:
    from pipeline.body.arrays import load_body_arrays

    return load_body_arrays(art.file("body.npz"))
