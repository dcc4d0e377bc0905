"""The preprocessing DAG: ``body -> frames -> render -> segment -> cutmap -> shards``.

This module is deliberately light (pydantic only): planning and cache look-ups never import torch, trimesh or anny,
so a fully cached ``freecloth preprocess subject`` finishes in well under a second. Each stage's run function lives in
its own module and is imported only when the stage actually executes.
"""

from __future__ import annotations

import hashlib
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, SerializerFunctionWrapHandler, field_serializer

from pipeline.engine.cache import Pipeline, Stage
from pipeline.engine.filehash import file_sha, save_hash_memo
from pipeline.params import (
    BodySpec,
    CutmapParams,
    CutmapSource,
    FramesSpec,
    GarmentSpec,
    GeometricParams,
    RenderParams,
    ResynthSpec,
    SamParams,
    ShardParams,
)
from pipeline.sources.registry import source_of
from pipeline.sources.resynth.layout import resynth_cutmap_choice
from pipeline.subject import Subject


class _P(BaseModel):
    # defer_build: a schema is built on first use, so a warm run pays only for the models it validates (~70 ms)
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)


class BodyStageParams(_P):
    source: str  # pipeline.sources.registry
    body: BodySpec
    resynth: ResynthSpec | None = None
    files_sha256: dict[str, str] = {}  # user-supplied inputs enter the key by content


class FramesStageParams(_P):
    source: str
    garment: GarmentSpec | None  # None: a captured subject's frames are its files
    frames: FramesSpec
    resynth: ResynthSpec | None = None
    files_fingerprint: str | None = None  # ReSynth: the content of the frame files read (see `_frames_params`)

    @field_serializer("garment", mode="wrap")
    def _no_garment_is_empty(self, g: GarmentSpec | None, handler: SerializerFunctionWrapHandler) -> Any:
        """No garment dumps as {}, as when this field was a dict: the ReSynth frames keys stay as they were."""
        return {} if g is None else handler(g)


# Versions of the ReSynth readers (pipeline.sources.resynth), one per stage: bump one when its stage writes other bytes
# for ReSynth subjects from the same inputs. They enter only the ReSynth stages' params (the subclasses below), never
# the demo keys. body 3: FreeCloth's smplx_face_part.json gives the unclothed and leg parts; frames 3: no cut map in
# the frames (the cutmap stage reads cut_map.pkl); cutmap 3: it does.
RESYNTH_READER = "3"
RESYNTH_FRAMES_READER = "3"
RESYNTH_CUTMAP_READER = "3"


class ResynthBodyStageParams(BodyStageParams):
    reader: str = RESYNTH_READER


class ResynthFramesStageParams(FramesStageParams):
    reader: str = RESYNTH_FRAMES_READER


class SegmentStageParams(_P):
    backend: Literal["geometric", "sam"]
    geometric: GeometricParams
    sam: SamParams | None = None
    sam_encoder_sha256: str | None = None
    sam_decoder_sha256: str | None = None
    sam_encoder: str | None = None  # where the stage reads the files: not part of the key (their sha256 is)
    sam_decoder: str | None = None

    @field_serializer("sam_encoder", "sam_decoder")
    def _location_is_not_content(self, _path: str | None) -> None:
        """Dumps (the key, the manifest) hold the files' content hashes only: the same ONNX files elsewhere give the
        same key. Always null, so the geometric backend's dump (and key) is what it was when paths were hashed; every
        SAM key changed with this (which also retires SAM masks made before SAM's own PIL resize was matched), so the
        segment version needs no bump."""
        return None


def segment_params(s: Subject) -> SegmentStageParams:
    """The SAM files enter the key by content (sha256), so moving them does not invalidate the cache."""
    seg = s.stages.segment
    has_sam = seg.sam_encoder is not None and seg.sam_decoder is not None
    backend = seg.backend if seg.backend != "auto" else ("sam" if has_sam else "geometric")
    geometric = seg.geometric
    if backend == "geometric":
        return SegmentStageParams(backend="geometric", geometric=geometric)
    if not has_sam:
        from pipeline.errors import ManifestError

        raise ManifestError(f"{s.id}: stages.segment: backend 'sam' needs sam_encoder and sam_decoder")
    assert seg.sam_encoder is not None and seg.sam_decoder is not None
    return SegmentStageParams(
        backend="sam",
        geometric=geometric,
        sam=seg.sam,
        sam_encoder=str(seg.sam_encoder),
        sam_decoder=str(seg.sam_decoder),
        sam_encoder_sha256=file_sha(seg.sam_encoder),
        sam_decoder_sha256=file_sha(seg.sam_decoder),
    )


def _body_params(s: Subject) -> BodyStageParams:
    if not source_of(s).user_files or s.resynth is None:
        return BodyStageParams(source=s.source, body=s.body, resynth=s.resynth)
    from pipeline.sources.resynth.layout import find_uv_files, resolve_layout

    # The files actually read enter the key by content; a missing canonical body fails here, before any work.
    files = {
        f"uv_assets/{k}": file_sha(p)
        for k, p in find_uv_files(s.resynth.uv_assets, s.body.uv_resolution).files().items()
    }
    if s.resynth.face_parts == "official":
        from pipeline.sources.resynth.layout import face_part_file

        lists = face_part_file(s.resynth.uv_assets, s.body.uv_resolution)
        if lists is not None:
            files["uv_assets/face_parts"] = file_sha(lists)
    obj = resolve_layout(s.resynth.root, s.resynth.subject, s.resynth.cut_map).canonical_body(s.resynth.canonical)
    if obj is not None:
        files["minimal_body_shape"] = file_sha(obj)
    if s.body.model_path is not None:  # the one npz the body stage reads, not its neighbours
        from pipeline.body.smplx import smplx_model_file

        mf = smplx_model_file(s.body.model_path)
        files[f"model/{mf.name}"] = file_sha(mf)
    save_hash_memo()
    return ResynthBodyStageParams(source=s.source, body=s.body, resynth=s.resynth, files_sha256=files)


def _frames_params(s: Subject) -> FramesStageParams:
    if not source_of(s).user_files:
        return FramesStageParams(source=s.source, garment=s.garment_spec(), frames=s.frames)
    assert s.resynth is not None
    from pipeline.sources.resynth.frames import list_resynth_frames

    # exactly the files the stage reads (train/ and test/ <subject>*.npz; not val/, not other names), by content: a
    # touched, copied or moved-with-the-root file keeps the key; the cut map is the cutmap stage's input
    h = hashlib.sha256()
    for ref in list_resynth_frames(s.resynth.root, s.resynth.subject):
        h.update(f"{ref.path.relative_to(s.resynth.root).as_posix()}|{file_sha(ref.path)}\n".encode())
    save_hash_memo()
    return ResynthFramesStageParams(
        source="resynth", garment=None, frames=s.frames, resynth=s.resynth, files_fingerprint=h.hexdigest()
    )


def _render_params(s: Subject) -> RenderParams:
    return s.stages.render


class CutmapStageParams(_P):
    cutmap: CutmapParams


class ResynthCutmapStageParams(CutmapStageParams):
    source: CutmapSource  # which cut map the artifact holds (stages.cutmap.source, resolved)
    cut_map_sha256: str | None = None  # FreeCloth's cut_map.pkl, read by this stage (trains, or scores ours)
    reader: str = RESYNTH_CUTMAP_READER


def _cutmap_params(s: Subject) -> CutmapStageParams:
    cutmap = s.stages.cutmap.params()
    if not source_of(s).user_files:
        return CutmapStageParams(cutmap=cutmap)
    c = resynth_cutmap_choice(s)
    sha = file_sha(c.cut_map) if c.cut_map is not None else None
    save_hash_memo()
    return ResynthCutmapStageParams(cutmap=cutmap, source=c.source, cut_map_sha256=sha)


class ShardStageParams(ShardParams):
    # garment.type (demo and ReSynth manifests): recorded in subject.json, it sizes the generator (N_g), so a change
    # rebuilds the shards (for ReSynth nothing else upstream depends on it)
    garment: str | None = None


class FaceNormalShardStageParams(ShardStageParams):
    # body.normals 'face' (ReSynth's default): the shards' body `normal` column holds each point's posed face normal,
    # as its canonical normal is its face's. Only these subjects carry the field: the vertex-normal keys (the demo
    # DAG's, pinned by tests/test_layout.py) stay as they were.
    body_normals: Literal["face"] = "face"


def body_normals_kind(s: Subject) -> Literal["face", "vertex"]:
    """body.normals as the body stage resolves it: as written, else 'face' for ReSynth, 'vertex' for demo subjects."""
    return s.body.normals or source_of(s).default_normals


def _shard_params(s: Subject) -> ShardParams:
    cls = FaceNormalShardStageParams if body_normals_kind(s) == "face" else ShardStageParams
    return cls(**s.stages.shards.model_dump(), garment=s.garment_type())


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
        "2",  # 2: one welded surface: the garment's rim at half its step, contact spots kept (issue 12)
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
        # 5: Parquet page checksums + per-row-group column CRCs (shard schema 2); 6: the condition sample-set pool
        # (leg_pool_face / leg_pool_bary) in subject.npz and the garment type in subject.json (issue 11); 7: shard
        # schema 3, vectors as flat float32 component columns (issue 11: faster to decode than fixed-size lists);
        # 8: scan floats uncompressed (0.17 ms less per 40k-point frame read, +7 % on disk)
        "8",
        ("body", "frames", "cutmap"),
        _shard_params,
        "pipeline.stages.shards:run_shards",
        outputs=("train/*.parquet", "subject.npz"),
        description="Parquet point shards per split",
    ),
)

PIPELINE = Pipeline(STAGES)
