"""Subject manifests (``manifests/*.yaml``): one person in one outfit, validated with pydantic.

Every model forbids unknown keys; any problem becomes a one-line ``ManifestError`` naming the file and the field,
e.g. ``manifests/demo-skirt.yaml: garment.flare: Input should be less than or equal to 2``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from pipeline.errors import FreeclothError, ManifestError, validation_msg
from pipeline.io import DuplicateKeyError, load_yaml
from pipeline.params import (
    BodySpec,
    CutmapParams,
    CutmapSource,
    FramesSpec,
    GarmentSpec,
    GarmentTag,
    GeometricParams,
    ResynthSpec,
    SamParams,
    SegmentParams,
    StageParams,
    Strict,
    garment_from_manifest,
)
from pipeline.sources.registry import SOURCES


class Subject(Strict):
    id: str = Field(pattern=r"^[a-z0-9][a-z0-9_.-]*$")
    description: str = ""
    source: str = "demo"  # a name in pipeline.sources.registry.SOURCES
    body: BodySpec = BodySpec()
    # demo: the preset of `garment.type` overridden by the rest (a GarmentSpec); ReSynth: its name only
    garment: GarmentSpec | GarmentTag | None = None
    frames: FramesSpec
    stages: StageParams = StageParams()
    resynth: ResynthSpec | None = None

    @field_validator("source")
    @classmethod
    def _known_source(cls, v: str) -> str:
        if v not in SOURCES:
            raise ValueError(f"Input should be {' or '.join(repr(k) for k in SOURCES)}")
        return v

    @model_validator(mode="before")
    @classmethod
    def _garment_model(cls, data: Any) -> Any:
        """The garment section becomes its model here, as its presets need the source to read it."""
        src = data.get("source", "demo") if isinstance(data, dict) else None
        if isinstance(src, str) and src in SOURCES:  # else the source field's own error
            spec = SOURCES[src].garment == "spec"
            data = {**data, "garment": garment_from_manifest(data.get("garment"), spec)}
        return data

    @model_validator(mode="after")
    def _check(self) -> Subject:
        validate = SOURCES[self.source].validate
        if validate is not None:
            validate(self)
        g = self.garment
        if isinstance(g, GarmentSpec) and g.mode == "simulated" and self.frames.scan.mode != "fused":
            raise ValueError("frames.scan.mode: simulated garments are scanned capture-like: set it to 'fused'")
        if self.stages.cutmap.source == "official" and not SOURCES[self.source].user_files:
            raise ValueError("stages.cutmap.source: 'official' needs a ReSynth subject with FreeCloth's cut_map.pkl")
        return self

    def stage_models(self) -> dict[str, CutmapParams | GeometricParams | SamParams]:
        """The stage-module parameter models of the manifest's sections."""
        seg = self.stages.segment
        return {
            "stages.cutmap": self.stages.cutmap.params(),
            "stages.segment.geometric": seg.geometric,
            "stages.segment.sam": seg.sam,
        }

    def cutmap_source(self) -> CutmapSource | None:
        """``stages.cutmap.source`` as written: 'ours' (our cut map trains), 'official' (FreeCloth's cut_map.pkl
        trains; ReSynth only) or None (unset: official when the cut map file is there, else ours)."""
        return self.stages.cutmap.source

    def garment_spec(self) -> GarmentSpec:
        """The demo garment (``garment.type``'s preset overridden by the rest); ValueError for a captured subject."""
        if not isinstance(self.garment, GarmentSpec):
            raise ValueError(f"{self.id}: garment: only demo subjects have a garment spec")
        return self.garment

    def garment_type(self) -> str | None:
        """``garment.type`` as written (ReSynth: optional; it sizes the generator)."""
        return None if self.garment is None else self.garment.type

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
