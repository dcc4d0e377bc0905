"""The data sources, declared in one place: what each contributes to the manifest rules, the DAG and the commands.

Light (no numpy, no source code imported): a manifest is validated against it, and each stage asks it what to do
instead of testing a source's name. The work itself is named "module:function" and imported when it runs. Adding a
source: a module (or package) under ``pipeline/sources/`` with its body and frames functions (frames in
``pipeline.sources.frames_contract``), and one `Source` here (tests/test_layout.py shows a tiny one).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal


@dataclass(frozen=True)
class Source:
    """One data source.

    body / frames: "module:function" (or a callable) of the body stage's arrays (``(body stage params, cache root,
    status) -> (arrays, choices, notes)``) and of the frames stage (``(StageContext) -> stats``). parametric_body:
    the body model re-poses each frame (per-frame bones + skinning), else each frame carries its (V, 4, 4)
    transforms.
    default_normals: body.normals when unset. sequences: the frames come from the manifest's pose sequences (else
    from the source's files). user_files: the source reads the user's files, whose content enters the keys.
    garment: the manifest's garment section is a demo `GarmentSpec` ("spec") or a name only ("tag").
    eval_camera: the camera of the evaluation renders. check: "module:function" of ``subjects --check``, or None.
    validate: the source's own manifest rules (``(Subject) -> None``, ValueError '<field>: <problem>').
    """

    name: str
    body: str | Callable[..., Any]
    frames: str | Callable[..., Any]
    parametric_body: bool
    default_normals: Literal["vertex", "face"]
    sequences: bool
    user_files: bool
    garment: Literal["spec", "tag"]
    eval_camera: Literal["orthographic", "pinhole"]
    check: str | None = None
    validate: Callable[[Any], None] | None = None


def resolve(ref: str | Callable[..., Any]) -> Any:
    """A "module:function" reference -> the function (imported now); a callable is itself."""
    if callable(ref):
        return ref
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


def _validate_demo(s: Any) -> None:
    if not s.frames.sequences:
        raise ValueError("frames.sequences: at least one sequence is required for demo subjects")


def _validate_resynth(s: Any) -> None:
    if s.resynth is None:
        raise ValueError("resynth: required when source is 'resynth'")
    if s.body.model != "smplx":
        raise ValueError("body.model: ReSynth subjects need 'smplx' (and body.model_path)")


SOURCES: dict[str, Source] = {
    "demo": Source(
        name="demo",
        body="pipeline.stages.body:parametric_body_arrays",
        frames="pipeline.stages.frames:run_demo_frames",
        parametric_body=True,
        default_normals="vertex",
        sequences=True,
        user_files=False,
        garment="spec",
        eval_camera="orthographic",
        validate=_validate_demo,
    ),
    "resynth": Source(
        name="resynth",
        body="pipeline.stages.body:resynth_body_arrays",
        frames="pipeline.stages.frames:run_resynth_frames",
        parametric_body=False,
        default_normals="face",
        sequences=False,
        user_files=True,
        garment="tag",
        eval_camera="pinhole",
        check="pipeline.sources.resynth.check:check_resynth",
        validate=_validate_resynth,
    ),
}


def source_of(name: str | Any) -> Source:
    """The `Source` of a name or of anything with a `source` attribute (a Subject, a stage's params); KeyError for an
    unknown name (a manifest cannot name one: `Subject.source` is checked against SOURCES)."""
    return SOURCES[name if isinstance(name, str) else name.source]
