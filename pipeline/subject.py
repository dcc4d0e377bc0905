"""Subject manifests (``manifests/*.yaml``): one person in one outfit, validated with pydantic.

Every model forbids unknown keys; any problem becomes a one-line ``ManifestError`` naming the file and the field,
e.g. ``manifests/demo-skirt.yaml: garment.flare: Input should be less than or equal to 2``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from pipeline.engine.io import DuplicateKeyError, load_yaml
from pipeline.errors import FreeclothError, ManifestError, validation_msg


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Phenotype(Strict):
    gender: float = Field(0.5, ge=0, le=1)
    age: float = Field(0.5, ge=0, le=1)
    muscle: float = Field(0.5, ge=0, le=1)
    weight: float = Field(0.5, ge=0, le=1)
    height: float = Field(0.5, ge=0, le=1)
    proportions: float = Field(0.5, ge=0, le=1)


class BodySpec(Strict):
    model: Literal["anny", "smplx"] = "anny"
    phenotype: Phenotype = Phenotype()
    model_path: Path | None = None  # SMPL-X model files (user-supplied)
    uv_resolution: int = Field(256, ge=32, le=1024)
    # Body-point normals (pipeline.body.points.point_normals): 'face' = FreeCloth's (v1 - v0) x (v2 - v1),
    # 'vertex' = ours (interpolated vertex normals). Unset: 'vertex' for demo subjects, 'face' for ReSynth.
    normals: Literal["vertex", "face"] | None = None

    @model_serializer(mode="wrap")
    def _omit_unset_normals(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """Unset normals are left out of dumps, so the body keys of manifests without `normals` stay as they were."""
        data = handler(self)
        if self.normals is None:
            data.pop("normals", None)
        return data


SEED_MAX = 2**32 - 1  # numpy's SeedSequence takes no negative seed; one range for every seed freecloth reads


class SequenceSpec(Strict):
    name: str = Field(min_length=1)
    kind: Literal["walk", "random", "rest"]
    frames: int = Field(ge=1, le=10000)
    seed: int = Field(0, ge=0, le=SEED_MAX)
    split: Literal["train", "test"]


class ScanSpec(Strict):
    """How the demo source makes a frame's scan. `exact`: the outer surface of the separate meshes (body, top, loose
    garment), labels per face. `fused`: capture-like (``pipeline.sources.demo.capture``): the surfaces a virtual
    multi-view rig sees, with noise along the normals, welded by screened Poisson into one surface."""

    mode: Literal["exact", "fused"] = "exact"
    noise: float = Field(0.001, ge=0.0, le=0.01)  # m, Gaussian along the normal
    capture_points: int = Field(200_000, ge=10_000, le=2_000_000)  # samples drawn before the visibility test
    poisson_depth: int = Field(8, ge=6, le=11)  # 8: ~8 mm cells on a 2 m subject, as the ReSynth path
    cameras_per_ring: int = Field(8, ge=3, le=64)
    min_cos: float = Field(0.15, ge=0.0, le=0.95)  # grazing views drop out below this cosine


class FramesSpec(Strict):
    sequences: list[SequenceSpec] = Field(default_factory=list)  # demo only; ReSynth frames come from its folders
    scan_points: int = Field(40000, ge=1000, le=1_000_000)
    seed: int = Field(0, ge=0, le=SEED_MAX)
    scan: ScanSpec = ScanSpec()

    @model_serializer(mode="wrap")
    def _omit_default_scan(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """The default scan is left out of dumps, so the frames keys of manifests without `scan` stay as they were."""
        data = handler(self)
        if self.scan == ScanSpec():
            data.pop("scan", None)
        return data

    @field_validator("sequences")
    @classmethod
    def _unique_names(cls, v: list[SequenceSpec]) -> list[SequenceSpec]:
        names = [s.name for s in v]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"duplicate sequence name(s): {', '.join(sorted(dup))}")
        return v


class RenderParams(Strict):
    resolution: int = Field(1024, ge=64, le=4096)
    margin: float = Field(0.05, ge=0, le=0.5)


class SegmentParams(Strict):
    backend: Literal["auto", "geometric", "sam"] = "auto"
    sam_encoder: Path | None = None
    sam_decoder: Path | None = None
    geometric: dict[str, Any] = Field(default_factory=dict)  # pipeline.stages.segment.GeometricParams overrides
    sam: dict[str, Any] = Field(default_factory=dict)  # pipeline.stages.segment.SamParams overrides


class ShardParams(Strict):
    frames_per_shard: int = Field(32, ge=1, le=1000)
    leg_samples: int = Field(2048, ge=16, le=65536)


class StageParams(Strict):
    render: RenderParams = RenderParams()
    segment: SegmentParams = SegmentParams()
    cutmap: dict[str, Any] = Field(default_factory=dict)  # pipeline.stages.cutmap.CutmapParams overrides
    shards: ShardParams = ShardParams()


class ResynthSpec(Strict):
    """A ReSynth subject's files in POP's or FreeCloth's layout (``pipeline.sources.resynth.layout``)."""

    root: Path  # <root>/<subject>/{train,test}/*.npz (FreeCloth) or <root>/packed/<subject>/... (POP)
    subject: str
    uv_assets: Path  # POP's assets/ (uv_masks/, bary_coords_uv_map/, smplx_faces.npy) or FreeCloth's (flat)
    cut_map: Path | None = None  # FreeCloth's cut_map.pkl; unset: <root>/cut_map.pkl (beside the subjects) if there
    # The canonical body: 'subject' = minimal_body_shape/<subject>.obj (required), 'template' = SMPL-X v_template.
    canonical: Literal["subject", "template"] = "subject"
    # Part labels (pipeline.body.smplx.smplx_vertex_parts): 'skirt' = SkiRT's merge of joints > 21 (official),
    # 'dominant' = ours (argmax over all 55 joints).
    part_rule: Literal["skirt", "dominant"] = "skirt"
    # Unclothed and leg parts: 'official' = FreeCloth's assets/smplx_face_part.json when it is there, 'skinning' =
    # part_rule everywhere.
    face_parts: Literal["official", "skinning"] = "official"


class Subject(Strict):
    id: str = Field(pattern=r"^[a-z0-9][a-z0-9_.-]*$")
    description: str = ""
    source: Literal["demo", "resynth"] = "demo"
    body: BodySpec = BodySpec()
    garment: dict[str, Any] = Field(default_factory=dict)
    frames: FramesSpec
    stages: StageParams = StageParams()
    resynth: ResynthSpec | None = None

    @model_validator(mode="after")
    def _check(self) -> Subject:
        if self.source == "resynth":
            if self.resynth is None:
                raise ValueError("resynth: required when source is 'resynth'")
            if self.body.model != "smplx":
                raise ValueError("body.model: ReSynth subjects need 'smplx' (and body.model_path)")
        elif not self.frames.sequences:
            raise ValueError("frames.sequences: at least one sequence is required for demo subjects")
        if self.source == "demo":
            g = self.garment_spec()  # validates the garment section
            if g.mode == "simulated" and self.frames.scan.mode != "fused":
                raise ValueError("frames.scan.mode: simulated garments are scanned capture-like: set it to 'fused'")
        self.stage_models()  # validates the per-stage parameter sections
        return self

    def stage_models(self) -> dict[str, BaseModel]:
        """The stage-module parameter models built from the manifest's dict sections (validated there, lazily
        imported so that loading a manifest stays cheap)."""
        from pipeline.stages.cutmap import CutmapParams
        from pipeline.stages.segment import GeometricParams, SamParams

        self.cutmap_source()  # validates stages.cutmap.source
        cutmap = {k: v for k, v in self.stages.cutmap.items() if k != "source"}
        out: dict[str, BaseModel] = {}
        for name, cls, data in (
            ("stages.cutmap", CutmapParams, cutmap),
            ("stages.segment.geometric", GeometricParams, self.stages.segment.geometric),
            ("stages.segment.sam", SamParams, self.stages.segment.sam),
        ):
            try:
                out[name] = cls.model_validate(data)
            except ValidationError as e:
                err = e.errors()[0]
                loc = ".".join(str(x) for x in err["loc"])
                msg = validation_msg(err)
                raise ValueError(f"{name}.{loc}: {msg}") from None
        return out

    def cutmap_source(self) -> Literal["ours", "official"] | None:
        """``stages.cutmap.source`` as written: 'ours' (our cut map trains), 'official' (FreeCloth's cut_map.pkl
        trains; ReSynth only) or None (unset: official when the cut map file is there, else ours)."""
        v = self.stages.cutmap.get("source")
        if v is None:
            return None
        if v not in ("ours", "official"):
            raise ValueError(f"stages.cutmap.source: must be 'ours' or 'official', got {v!r}")
        if v == "official" and self.source != "resynth":
            raise ValueError("stages.cutmap.source: 'official' needs a ReSynth subject with FreeCloth's cut_map.pkl")
        return v

    def garment_spec(self) -> Any:
        """The validated ``pipeline.sources.demo.garments.GarmentSpec`` (preset of ``garment.type`` overridden by the
        rest)."""
        from pipeline.sources.demo.garments import GarmentSpec

        g = dict(self.garment)
        kind = g.pop("type", None)
        if kind is None:
            raise ValueError("garment.type: required for demo subjects")
        if not isinstance(kind, str):
            raise ValueError(f"garment.type: expected a preset name, got {type(kind).__name__}")
        try:
            base = GarmentSpec.preset(kind).model_dump()
        except ValueError as e:
            raise ValueError(f"garment.type: {e}") from None
        base.update(g)
        try:
            return GarmentSpec.model_validate(base)
        except ValidationError as e:
            err = e.errors()[0]
            msg = validation_msg(err)
            raise ValueError(f"garment.{'.'.join(str(x) for x in err['loc'])}: {msg}") from None

    def splits(self) -> dict[str, int]:
        out = {"train": 0, "test": 0}
        for s in self.frames.sequences:
            out[s.split] += s.frames
        return out


def _one_line(text: str) -> str:
    """Control characters (a YAML key may hold a newline) escaped, so an error stays one line."""
    return re.sub(r"[\x00-\x1f\x7f]", lambda m: repr(m.group())[1:-1], text)


def _format_error(path: Path, err: ValidationError) -> str:
    e = err.errors()[0]
    if e["type"] == "value_error" and not e["loc"]:  # our model validators say "<field>: <problem>" themselves
        return _one_line(f"{path}: {e['msg'].removeprefix('Value error, ')}")
    loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
    msg = validation_msg(e)
    extra = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    return _one_line(f"{path}: {loc}: {msg}{extra}")


def load_subject(path: Path) -> Subject:
    """Parse and validate one manifest file, with the SAM env vars applied (`resolve_segment`); raises
    ManifestError('<file>: <field>: <problem>')."""
    path = Path(path)
    try:
        data = load_yaml(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ManifestError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ManifestError(f"{path}: is a directory, not a manifest file") from None
    except UnicodeDecodeError as e:
        raise ManifestError(f"{path}: byte {e.start}: not UTF-8 text") from None
    except OSError as e:
        raise ManifestError(f"{path}: unreadable ({e.strerror})") from None
    except DuplicateKeyError as e:
        raise ManifestError(f"{path}: {e}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "?"
        raise ManifestError(f"{path}: {where}: invalid YAML") from None
    if not isinstance(data, dict):
        raise ManifestError(f"{path}: (top level): expected a mapping")
    try:
        subj = Subject.model_validate(data)
    except ValidationError as e:
        raise ManifestError(_format_error(path, e)) from None
    if subj.id != path.stem:
        raise ManifestError(f"{path}: id: '{subj.id}' must match the file name '{path.stem}'")
    _check_files(path, subj)
    try:  # $FREECLOTH_SAM_ENCODER/DECODER apply wherever a manifest is loaded: every command plans the same keys
        return resolve_segment(subj)
    except FreeclothError as e:
        raise ManifestError(f"{path}: stages.segment: {e}") from None


def _check_files(path: Path, s: Subject) -> None:
    seg = s.stages.segment
    for name, p in (("stages.segment.sam_encoder", seg.sam_encoder), ("stages.segment.sam_decoder", seg.sam_decoder)):
        if p is not None and not p.is_file():
            raise ManifestError(f"{path}: {name}: file not found: {p}")
    if s.resynth is not None:
        for name, p in (("resynth.root", s.resynth.root), ("resynth.uv_assets", s.resynth.uv_assets)):
            if not p.exists():
                raise ManifestError(f"{path}: {name}: not found: {p}")
        if s.resynth.cut_map is not None and not s.resynth.cut_map.is_file():
            raise ManifestError(f"{path}: resynth.cut_map: file not found: {s.resynth.cut_map}")
    if s.body.model == "smplx" and (s.body.model_path is None or not s.body.model_path.exists()):
        raise ManifestError(f"{path}: body.model_path: SMPL-X needs the user's model files (not found)")


SAM_ENV = {"sam_encoder": "FREECLOTH_SAM_ENCODER", "sam_decoder": "FREECLOTH_SAM_DECODER"}


def resolve_segment(
    subject: Subject,
    backend: str | None = None,
    sam_encoder: Path | None = None,
    sam_decoder: Path | None = None,
    environ: Mapping[str, str] | None = None,
) -> Subject:
    """The subject with its segment settings resolved, the one resolution every command uses: the manifest's
    ``stages.segment`` < ``$FREECLOTH_SAM_ENCODER`` / ``$FREECLOTH_SAM_DECODER`` < the flags (``--segmenter``,
    ``--sam-encoder``, ``--sam-decoder``). The manifest's geometric / sam sections are kept. A named file that does not
    exist is a FreeclothError naming it and where it came from."""
    env = os.environ if environ is None else environ
    seg = subject.stages.segment
    values = seg.model_dump()
    for field, flag, given in (
        ("sam_encoder", "--sam-encoder", sam_encoder),
        ("sam_decoder", "--sam-decoder", sam_decoder),
    ):
        var = SAM_ENV[field]
        if given is not None:
            value, src = Path(given), flag
        elif env.get(var):
            value, src = Path(env[var]), var
        else:
            continue
        if not value.is_file():
            raise FreeclothError(f"{value}: file not found ({src})")
        values[field] = value
    if backend is not None:
        if backend not in ("geometric", "sam"):
            raise FreeclothError(f"--segmenter: '{backend}' is not one of geometric, sam")
        values["backend"] = backend
    new = SegmentParams.model_validate(values)
    if new == seg:
        return subject
    return subject.model_copy(update={"stages": subject.stages.model_copy(update={"segment": new})})


def manifests_dir() -> Path:
    """``$FREECLOTH_MANIFESTS`` or the ``manifests/`` folder of this checkout."""
    env = os.environ.get("FREECLOTH_MANIFESTS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "manifests"


def find_subject(ref: str) -> Subject:
    """A subject by id (looked up in manifests_dir()) or by path to a YAML file."""
    p = Path(ref)
    try:  # an id too long for a file name (or holding a NUL) names no manifest
        if p.suffix in (".yaml", ".yml") and p.exists():
            return load_subject(p)
        cand = manifests_dir() / f"{ref}.yaml"
        found = cand.is_file()
    except (OSError, ValueError):
        found = False
    if not found:
        known = ", ".join(sorted(q.stem for q in manifests_dir().glob("*.yaml"))) or "none"
        raise FreeclothError(f"unknown subject '{ref}' (manifests in {manifests_dir()}: {known})")
    return load_subject(cand)


def all_subjects() -> list[tuple[Path, Subject | ManifestError]]:
    out: list[tuple[Path, Subject | ManifestError]] = []
    for p in sorted(manifests_dir().glob("*.yaml")):
        try:
            out.append((p, load_subject(p)))
        except ManifestError as e:
            out.append((p, e))
    return out
