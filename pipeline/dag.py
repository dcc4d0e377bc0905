"""The preprocessing DAG: ``body -> frames -> render -> segment -> cutmap -> shards``.

This module is deliberately light (pydantic only): planning and cache look-ups never import torch, trimesh or anny,
so a fully cached ``freecloth preprocess subject`` finishes in well under a second. Each stage's run function lives in
its own module and is imported only when the stage actually executes.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from pipeline.engine.cache import Pipeline, Stage
from pipeline.subject import BodySpec, FramesSpec, RenderParams, ResynthSpec, ShardParams, Subject


class _P(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BodyStageParams(_P):
    source: Literal["demo", "resynth"]
    body: BodySpec
    resynth: ResynthSpec | None = None
    files_sha256: dict[str, str] = {}  # user-supplied inputs enter the key by content


class FramesStageParams(_P):
    source: Literal["demo", "resynth"]
    garment: dict[str, Any]
    frames: FramesSpec
    resynth: ResynthSpec | None = None
    files_fingerprint: str | None = None  # ReSynth frame files: names, sizes and mtimes


class SegmentStageParams(_P):
    backend: Literal["geometric", "sam"]
    geometric: dict[str, Any]
    sam: dict[str, Any] | None = None
    sam_encoder_sha256: str | None = None
    sam_decoder_sha256: str | None = None
    sam_encoder: str | None = None
    sam_decoder: str | None = None


_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def _file_sha(p: Path) -> str:
    st = p.stat()
    k = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if k not in _SHA_CACHE:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            while b := f.read(1 << 22):
                h.update(b)
        _SHA_CACHE[k] = h.hexdigest()
    return _SHA_CACHE[k]


def segment_params(s: Subject) -> SegmentStageParams:
    """The SAM files enter the key by content (sha256), so moving them does not invalidate the cache."""
    seg = s.stages.segment
    has_sam = seg.sam_encoder is not None and seg.sam_decoder is not None
    backend = seg.backend if seg.backend != "auto" else ("sam" if has_sam else "geometric")
    models = s.stage_models()
    geometric = models["stages.segment.geometric"].model_dump(mode="json")
    if backend == "geometric":
        return SegmentStageParams(backend="geometric", geometric=geometric)
    if not has_sam:
        from pipeline.errors import ManifestError

        raise ManifestError(f"{s.id}: stages.segment: backend 'sam' needs sam_encoder and sam_decoder")
    assert seg.sam_encoder is not None and seg.sam_decoder is not None
    return SegmentStageParams(
        backend="sam",
        geometric=geometric,
        sam=models["stages.segment.sam"].model_dump(mode="json"),
        sam_encoder=str(seg.sam_encoder),
        sam_decoder=str(seg.sam_decoder),
        sam_encoder_sha256=_file_sha(seg.sam_encoder),
        sam_decoder_sha256=_file_sha(seg.sam_decoder),
    )


def _body_params(s: Subject) -> BodyStageParams:
    files: dict[str, str] = {}
    if s.source == "resynth" and s.resynth is not None:
        for p in sorted(Path(s.resynth.uv_assets).glob("*.npy")):
            files[f"uv_assets/{p.name}"] = _file_sha(p)
        if s.body.model_path is not None:
            mp = Path(s.body.model_path)
            for p in sorted(mp.rglob("*.npz")) if mp.is_dir() else [mp]:
                files[f"model/{p.name}"] = _file_sha(p)
    return BodyStageParams(source=s.source, body=s.body, resynth=s.resynth, files_sha256=files)


def _frames_params(s: Subject) -> FramesStageParams:
    if s.source == "demo":
        return FramesStageParams(source="demo", garment=s.garment_spec().model_dump(mode="json"), frames=s.frames)
    assert s.resynth is not None
    h = hashlib.sha256()
    for p in sorted((Path(s.resynth.root) / s.resynth.subject).rglob("*.npz")):
        st = p.stat()
        h.update(f"{p.relative_to(s.resynth.root)}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    if s.resynth.cut_map is not None:
        h.update(_file_sha(Path(s.resynth.cut_map)).encode())
    return FramesStageParams(
        source="resynth", garment={}, frames=s.frames, resynth=s.resynth, files_fingerprint=h.hexdigest()
    )


def _render_params(s: Subject) -> RenderParams:
    return s.stages.render


class CutmapStageParams(_P):
    cutmap: dict[str, Any]


def _cutmap_params(s: Subject) -> CutmapStageParams:
    return CutmapStageParams(cutmap=s.stage_models()["stages.cutmap"].model_dump(mode="json"))


def _shard_params(s: Subject) -> ShardParams:
    return s.stages.shards


STAGES = (
    Stage(
        "body",
        "1",
        (),
        _body_params,
        "pipeline.stages.body:run_body",
        outputs=("body.npz",),
        description="canonical body, UV body points, part labels",
    ),
    Stage(
        "frames",
        "2",
        ("body",),
        _frames_params,
        "pipeline.stages.frames:run_frames",
        outputs=("index.json", "frames/*.npz"),
        description="posed bodies, LBS transforms, GT scans",
    ),
    Stage(
        "render",
        "1",
        ("frames",),
        _render_params,
        "pipeline.stages.render:run_render",
        outputs=("views.npz", "front.png", "back.png"),
        description="front/back normal maps of the near-canonical frame",
    ),
    Stage(
        "segment",
        "1",
        ("body", "frames", "render"),
        segment_params,
        "pipeline.stages.segment:run_segment",
        outputs=("masks.npz",),
        description="loose-garment masks per view",
    ),
    Stage(
        "cutmap",
        "1",
        ("body", "frames", "render", "segment"),
        _cutmap_params,
        "pipeline.stages.cutmap:run_cutmap",
        outputs=("cutmap.npz",),
        description="clothing-cut map: unclothed / deformed / generated per body point",
    ),
    Stage(
        "shards",
        "4",
        ("body", "frames", "cutmap"),
        _shard_params,
        "pipeline.stages.shards:run_shards",
        outputs=("train/*.parquet", "subject.npz"),
        description="Parquet point shards per split",
    ),
)

PIPELINE = Pipeline(STAGES)
