"""Subject manifests (``manifests/*.yaml``): one person in one outfit, validated with pydantic.

Every model forbids unknown keys; any problem becomes a one-line ``ManifestError`` naming the file and the field,
e.g. ``manifests/demo-skirt.yaml: garment.flare: Input should be less than or equal to 2``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.errors import FreeclothError, ManifestError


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


class SequenceSpec(Strict):
    name: str = Field(min_length=1)
    kind: Literal["walk", "random", "rest"]
    frames: int = Field(ge=1, le=10000)
    seed: int = 0
    split: Literal["train", "test"]


class FramesSpec(Strict):
    sequences: list[SequenceSpec] = Field(default_factory=list)  # demo only; ReSynth frames come from its folders
    scan_points: int = Field(40000, ge=1000, le=1_000_000)
    seed: int = 0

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
    root: Path  # <root>/<subject>/{train,test}/*.npz
    subject: str
    uv_assets: Path  # folder with uv_mask256_with_faceid_smplx.npy, bary_coords_smplx_uv256.npy, smplx_faces.npy
    cut_map: Path | None = None  # FreeCloth's cut_map.pkl, if the user has it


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
            self.garment_spec()  # validates the garment section
        self.stage_models()  # validates the per-stage parameter sections
        return self

    def stage_models(self) -> dict[str, BaseModel]:
        """The stage-module parameter models built from the manifest's dict sections (validated there, lazily
        imported so that loading a manifest stays cheap)."""
        from pipeline.stages.cutmap import CutmapParams
        from pipeline.stages.segment import GeometricParams, SamParams

        out: dict[str, BaseModel] = {}
        for name, cls, data in (
            ("stages.cutmap", CutmapParams, self.stages.cutmap),
            ("stages.segment.geometric", GeometricParams, self.stages.segment.geometric),
            ("stages.segment.sam", SamParams, self.stages.segment.sam),
        ):
            try:
                out[name] = cls.model_validate(data)
            except ValidationError as e:
                err = e.errors()[0]
                loc = ".".join(str(x) for x in err["loc"])
                msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
                raise ValueError(f"{name}.{loc}: {msg}") from None
        return out

    def garment_spec(self) -> Any:
        """The validated ``pipeline.sources.demo.garments.GarmentSpec`` (preset of ``garment.type`` overridden by the
        rest)."""
        from pipeline.sources.demo.garments import GarmentSpec

        g = dict(self.garment)
        kind = g.pop("type", None)
        if kind is None:
            raise ValueError("garment.type: required for demo subjects")
        try:
            base = GarmentSpec.preset(kind).model_dump()
        except ValueError as e:
            raise ValueError(f"garment.type: {e}") from None
        base.update(g)
        try:
            return GarmentSpec.model_validate(base)
        except ValidationError as e:
            err = e.errors()[0]
            msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
            raise ValueError(f"garment.{'.'.join(str(x) for x in err['loc'])}: {msg}") from None

    def splits(self) -> dict[str, int]:
        out = {"train": 0, "test": 0}
        for s in self.frames.sequences:
            out[s.split] += s.frames
        return out


def _format_error(path: Path, err: ValidationError) -> str:
    e = err.errors()[0]
    if e["type"] == "value_error" and not e["loc"]:  # our model validators say "<field>: <problem>" themselves
        return f"{path}: {e['msg'].removeprefix('Value error, ')}"
    loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
    msg = e["msg"]
    if e["type"] == "extra_forbidden":
        msg = "unknown key"
    extra = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    return f"{path}: {loc}: {msg}{extra}"


def load_subject(path: Path) -> Subject:
    """Parse and validate one manifest file; raises ManifestError('<file>: <field>: <problem>')."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ManifestError(f"{path}: file not found") from None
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
    return subj


def _check_files(path: Path, s: Subject) -> None:
    seg = s.stages.segment
    for name, p in (("stages.segment.sam_encoder", seg.sam_encoder), ("stages.segment.sam_decoder", seg.sam_decoder)):
        if p is not None and not p.is_file():
            raise ManifestError(f"{path}: {name}: file not found: {p}")
    if s.resynth is not None:
        for name, p in (("resynth.root", s.resynth.root), ("resynth.uv_assets", s.resynth.uv_assets)):
            if not p.exists():
                raise ManifestError(f"{path}: {name}: not found: {p}")
    if s.body.model == "smplx" and (s.body.model_path is None or not s.body.model_path.exists()):
        raise ManifestError(f"{path}: body.model_path: SMPL-X needs the user's model files (not found)")


def manifests_dir() -> Path:
    """``$FREECLOTH_MANIFESTS`` or the ``manifests/`` folder of this checkout."""
    env = os.environ.get("FREECLOTH_MANIFESTS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "manifests"


def find_subject(ref: str) -> Subject:
    """A subject by id (looked up in manifests_dir()) or by path to a YAML file."""
    p = Path(ref)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return load_subject(p)
    cand = manifests_dir() / f"{ref}.yaml"
    if not cand.is_file():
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
