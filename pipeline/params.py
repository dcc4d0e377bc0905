"""Every parameter model a subject manifest validates, in one leaf (pydantic, the stdlib and ``pipeline.labels``).

`pipeline.subject.Subject` types its sections with these models, `pipeline.dag` wraps them into the stages' params,
and the stages and sources import them downward; nothing here imports numpy, so loading a manifest stays cheap.

Dumps are keys: several models leave fields out of their dumps at the default (``model_serializer`` wrappers), so
the artifact keys of manifests written before a field existed stay as they were (pinned by ``tests/test_layout.py``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
)

from pipeline.errors import validation_msg
from pipeline.labels import LEG_PARTS, Part


class Strict(BaseModel):
    # defer_build: a schema is built on first use, so a warm run pays only for the models it validates (~70 ms)
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)


SEED_MAX = 2**32 - 1  # numpy's SeedSequence takes no negative seed; one range for every seed freecloth reads

# --------------------------------------------------------------------------------------------------------------------
# body, frames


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


# --------------------------------------------------------------------------------------------------------------------
# garment (demo source): the procedural garment and its simulation


class SimChecks(Strict):
    """Per-frame quality bounds of a simulated garment (``pipeline.sources.demo.cloth_checks``); a frame outside them
    fails the `frames` stage with an error naming it. Edge crossings depend on the cloth resolution: a 2-2.5 cm grid
    pressed against a leg lets some edges chord through it with no vertex inside (measured on sim-longdress: up to
    0.8 % of the edges, 0 vertices deeper than 5 mm)."""

    penetration_depth: float = Field(0.005, ge=0.0, le=0.05, description="cloth deeper inside the body counts")
    max_penetrating: float = Field(0.002, ge=0.0, le=1.0, description="share of cloth vertices allowed that deep")
    max_body_crossings: float = Field(0.01, ge=0.0, le=1.0, description="share of cloth edges crossing the body")
    max_self_crossings: float = Field(0.01, ge=0.0, le=1.0, description="share of cloth edges crossing the cloth")
    max_stretch_p99: float = Field(0.2, gt=0.0, le=10.0, description="99th percentile of edge length / rest - 1")
    max_distance: float = Field(0.6, gt=0.0, le=10.0, description="explosion: cloth this far from the body")


class SimSpec(Strict):
    """The simulated garment mode (``garment.mode: simulated``; ``garment.sim``): cloth model, time stepping and drive
    (defaults measured on this CPU: see benchmarks/sim_garment.py). The loose garment's rest shape is the procedural
    garment of the same spec built on the rest-pose body at the simulation's resolution (`columns`, `row_spacing`);
    it is draped under gravity at the rest pose for `drape_s`, then every pose sequence is simulated in order from
    that draped state (``pipeline.sources.demo.simulate``). The near-body top stays procedural. Units: metres,
    seconds, kilograms."""

    columns: int = Field(96, ge=8, le=512, description="cloth grid columns around the body")
    row_spacing: float = Field(0.02, ge=0.005, le=0.1, description="cloth grid row spacing (m)")
    fps: float = Field(30.0, ge=5.0, le=240.0, description="frame rate of the drive")
    substeps: int = Field(20, ge=1, le=200, description="solver steps per drive frame")
    iterations: int = Field(2, ge=1, le=50, description="VBD iterations per step")
    density: float = Field(0.2, gt=0.0, le=5.0, description="kg / m^2")
    stretch_stiffness: float = Field(1.0e3, gt=0.0, description="tri_ke = tri_ka")
    stretch_damping: float = Field(2.0e-4, ge=0.0)
    bend_stiffness: float = Field(1.0e-3, ge=0.0)
    bend_damping: float = Field(1.0e-2, ge=0.0)
    particle_radius: float = Field(0.004, gt=0.0, le=0.05)
    contact_stiffness: float = Field(1.0e4, gt=0.0)
    contact_damping: float = Field(1.0e-2, ge=0.0)
    friction: float = Field(0.3, ge=0.0, le=2.0)
    contact_gap: float = Field(0.01, ge=0.0, le=0.1, description="body-contact detection distance (m)")
    self_contact: bool = Field(True, description="cloth-cloth contact (VBD self-contact, ~2x the cost)")
    self_contact_margin: float = Field(0.003, gt=0.0, le=0.05, description="cloth-cloth interaction distance (m)")
    self_contact_gap: float = Field(0.003, ge=0.0, le=0.05, description="extra self-contact detection reach (m)")
    drape_s: float = Field(1.5, ge=0.0, le=20.0, description="settle at the rest pose from the rest shape")
    blend_s: float = Field(0.5, ge=0.0, le=10.0, description="rest pose -> a sequence's first pose")
    walk_period_s: float = Field(1.2, gt=0.1, le=10.0, description="duration of one gait cycle")
    walk_warmup_cycles: int = Field(1, ge=0, le=10, description="unrecorded gait cycles before the recorded one")
    move_s: float = Field(0.4, gt=0.0, le=10.0, description="random sequences: time to the next pose")
    hold_s: float = Field(0.2, ge=0.0, le=10.0, description="random sequences: time at a pose before it is kept")
    checks: SimChecks = SimChecks()


GarmentType = Literal["skirt", "dress", "longdress"]
GarmentMode = Literal["procedural", "simulated"]
TopType = Literal["none", "tank", "tshirt", "bodice"]


class GarmentSpec(Strict):
    """A demo outfit: one loose garment plus a near-body top (built by ``pipeline.sources.demo.garments``).

    type: skirt | dress | longdress. length: hem depth below the waist as a fraction of the canonical waist-to-ankle
    height. flare: A-line slope (extra radius per metre below any level the cloth hangs from; 0 = straight).
    waist_height: the waist line between the crotch (0) and the natural waist (1). fold_count / fold_amplitude
    (metres, reached towards the hem): radial folds. top: none | tank | tshirt | bodice. top_offset: distance of the
    top from the skin (m). ease: gap between the body's hull and the loose garment at the waist and hips (m).
    clearance: the minimum garment-body distance guaranteed (m). row_spacing (m), columns: grid resolution.
    seed: fold phases and irregularity. mode: 'procedural' (a function of the current pose, built per frame) or
    'simulated' (cloth simulated through the pose sequences: ``pipeline.sources.demo.simulate``, parameters `sim`).
    """

    type: GarmentType
    length: float = Field(ge=0.1, le=1.0)
    flare: float = Field(ge=0.0, le=2.0)
    waist_height: float = Field(ge=0.0, le=1.3)
    fold_count: int = Field(ge=0, le=48)
    fold_amplitude: float = Field(ge=0.0, le=0.08)
    top: TopType
    top_offset: float = Field(0.008, ge=0.004, le=0.02)
    ease: float = Field(0.016, ge=0.006, le=0.1)
    clearance: float = Field(0.005, ge=0.001, le=0.05)
    row_spacing: float = Field(0.012, ge=0.004, le=0.05)
    columns: int = Field(128, ge=16, le=1024)
    seed: int = 0
    mode: GarmentMode = "procedural"
    sim: SimSpec = SimSpec()

    @model_serializer(mode="wrap")
    def _omit_procedural(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """The default mode and simulation settings are left out of dumps, so the frames keys of procedural
        manifests stay as they were."""
        data = handler(self)
        if self.mode == "procedural":
            data.pop("mode", None)
        if self.sim == SimSpec():
            data.pop("sim", None)
        return data

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        # Short A-line skirt with a fitted t-shirt: loose.
        "skirt": dict(length=0.45, flare=0.15, waist_height=0.85, fold_count=9, fold_amplitude=0.010, top="tshirt"),
        # Knee-length dress with a fitted bodice: looser.
        "dress": dict(length=0.62, flare=0.28, waist_height=1.0, fold_count=11, fold_amplitude=0.018, top="bodice"),
        # Ankle-length flowing dress: very loose.
        "longdress": dict(
            length=0.96, flare=0.42, waist_height=1.0, fold_count=13, fold_amplitude=0.028, top="bodice", columns=160
        ),
    }

    @classmethod
    def preset(cls, kind: str) -> GarmentSpec:
        """The default spec of a garment type; ValueError naming the known types otherwise."""
        if kind not in cls.PRESETS:
            raise ValueError(f"unknown garment type {kind!r} (known: {', '.join(cls.PRESETS)})")
        return cls(type=kind, **cls.PRESETS[kind])  # type: ignore[arg-type]


class GarmentTag(Strict):
    """A captured subject's garment (ReSynth): only its name, which sizes the generator (``generated_points``)."""

    type: str | None = None


def garment_from_manifest(data: Any, demo: bool) -> GarmentSpec | GarmentTag | None:
    """A manifest's ``garment`` section -> its model. Demo subjects: the preset of ``type`` overridden by the rest
    (``GarmentSpec``); captured subjects: a `GarmentTag` (or None when absent). A model passes through. ValueError
    '<field>: <problem>' otherwise."""
    if isinstance(data, GarmentSpec | GarmentTag):
        return data
    if data is None:
        if not demo:
            return None
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"garment: expected a mapping, got {type(data).__name__}")
    if not demo:
        return _validated("garment", GarmentTag, data)
    g = dict(data)
    kind = g.pop("type", None)
    if kind is None:
        raise ValueError("garment.type: required for demo subjects")
    if not isinstance(kind, str):
        raise ValueError(f"garment.type: expected a preset name, got {type(kind).__name__}")
    try:
        base = GarmentSpec.preset(kind).model_dump()
    except ValueError as e:
        raise ValueError(f"garment.type: {e}") from None
    return _validated("garment", GarmentSpec, {**base, **g})


M = TypeVar("M", bound=BaseModel)


def _validated(where: str, cls: type[M], data: dict[str, Any]) -> M:
    """cls(data), its first error as ValueError '<where>.<field>: <problem>'."""
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        raise ValueError(f"{where}.{'.'.join(str(x) for x in err['loc'])}: {validation_msg(err)}") from None


# --------------------------------------------------------------------------------------------------------------------
# stages: render, segment, cutmap, shards


class RenderParams(Strict):
    resolution: int = Field(1024, ge=64, le=4096)
    margin: float = Field(0.05, ge=0, le=0.5)


# Geometric parameters added after the first release: left out of dumps at their default (see `GeometricParams`).
_ADDED_GEOMETRIC = (
    "welded_skin_frac",
    "contact",
    "contact_margin",
    "contact_quantile",
    "step_edge",
    "step_window",
    "contact_holes",
    "hole_step",
)


class GeometricParams(Strict):
    """Thresholds of the geometric segmenter (``pipeline.stages.segment_geometric``; metres, image sizes as fractions
    of the image side)."""

    skin_distance: float = Field(0.003, ge=0.0, le=0.05, description="scan-to-body distance of skin")
    seed_distance: float = Field(0.02, gt=0.0, le=0.5, description="distance beyond which a pixel is surely loose")
    grow_distance: float = Field(0.009, ge=0.0, le=0.5, description="growth bound when the scan is one surface")
    min_seed_frac: float = Field(2e-4, ge=0.0, le=0.1, description="smallest seed blob, fraction of image pixels")
    use_surfaces: bool = Field(True, description="use the scan's separate surfaces (connected components)")
    surface_seed_frac: float = Field(0.2, ge=0.0, le=1.0, description="seed share that makes a surface loose")
    surface_skin_frac: float = Field(0.2, ge=0.0, le=1.0, description="largest skin share of a loose surface")
    surface_band: float = Field(0.08, ge=0.0, le=1.0, description="near-body part of a loose surface kept (m)")
    open_frac: float = Field(0.002, ge=0.0, le=0.05, description="opening kernel of the seeds")
    close_frac: float = Field(0.004, ge=0.0, le=0.05, description="closing kernel of the final mask")
    adaptive: bool = Field(True, description="raise seed/grow thresholds above a detected near-body layer")
    layer_share: float = Field(0.3, gt=0.0, le=1.0, description="share of cloth pixels that makes a layer")
    layer_margin: float = Field(0.01, ge=0.0, le=0.1, description="seeds lie this far beyond a near-body layer")
    distance_mode: str = Field(
        "auto", pattern="^(auto|pixel|vertex)$", description="per pixel (exact), per scan vertex, or the cheaper"
    )
    welded_skin_frac: float = Field(
        0.01, ge=0.0, le=1.0, description="a loose surface with more skin is welded to the body: one surface"
    )
    contact: bool = Field(True, description="one surface: add the cloth touching the body below the far parts' top")
    contact_margin: float = Field(0.01, ge=0.0, le=0.2, description="above the top of the seeds, m (contact growth)")
    contact_quantile: float = Field(0.995, gt=0.5, le=1.0, description="the seeds' top: this quantile of their z")
    step_edge: bool = Field(True, description="one surface: place the garment's welded rim at half the step height")
    step_window: float = Field(0.01, gt=0.0, le=0.2, description="width of the welded rim's step (m): a Poisson cell")
    contact_holes: bool = Field(True, description="one surface: fill mask holes without an occlusion edge")
    hole_step: float = Field(0.01, gt=0.0, le=0.5, description="depth jump of an occlusion edge (m)")

    @model_serializer(mode="wrap")
    def _omit_new_defaults(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """Parameters added after the first release are left out of dumps at their default, so the segment keys of
        manifests that do not set them stay as they were."""
        data = handler(self)
        for name in _ADDED_GEOMETRIC:
            if getattr(self, name) == type(self).model_fields[name].default:
                data.pop(name, None)
        return data


class SamParams(Strict):
    """Prompting of the SAM segmenter (``pipeline.stages.segment.SamSegmenter``)."""

    rounds: int = Field(2, ge=1, le=8)
    n_pos: int = Field(3, ge=1, le=32)
    n_neg: int = Field(4, ge=0, le=32)
    seed: int = 0
    negative_erode_frac: float = Field(0.006, ge=0.0, le=0.1, description="erosion of the negative regions")
    min_prior_iou: float = Field(0.5, ge=0.0, le=1.0, description="below this IoU with the prior keep the prior")


class SegmentParams(Strict):
    backend: Literal["auto", "geometric", "sam"] = "auto"
    sam_encoder: Path | None = None
    sam_decoder: Path | None = None
    geometric: GeometricParams = GeometricParams()
    sam: SamParams = SamParams()


DEFAULT_LOOSE_PARTS: tuple[int, ...] = (int(Part.TORSO), *(int(p) for p in LEG_PARTS))


class CutmapParams(Strict):
    """Parameters of ``pipeline.stages.cutmap.compute_cutmap`` (metres)."""

    skin_distance: float = Field(
        0.003, gt=0.0, le=0.05, description="a body point is skin when the scan meets its normal this close"
    )
    hull_tolerance: float = Field(0.01, ge=0.0, le=0.1, description="depth slack of the visual-hull test")
    nn_max_distance: float = Field(0.25, gt=0.0, description="ignore rendered points farther than this (NN test)")
    closing_radius: float = Field(0.02, ge=0.0, le=0.2, description="radius of the closing over body points")
    vote_radius: float = Field(0.015, ge=0.0, le=0.2, description="radius of the final majority vote")
    closing: bool = True
    loose_parts: tuple[int, ...] = DEFAULT_LOOSE_PARTS

    @field_validator("loose_parts")
    @classmethod
    def _known_parts(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        """An unknown code or an empty list would silently leave the generated region empty."""
        known = sorted(int(p) for p in Part)
        if not v:
            raise ValueError("empty: no part could be generated (the generated region would be empty)")
        bad = sorted({p for p in v if p not in known})
        if bad:
            raise ValueError(f"unknown part code(s) {bad} (body parts are {known[0]}-{known[-1]})")
        if len(set(v)) != len(v):
            raise ValueError("a part is listed twice")
        return v


CutmapSource = Literal["ours", "official"]


class CutmapSection(CutmapParams):
    """A manifest's ``stages.cutmap``: the cut-map parameters plus which cut map trains: 'ours', 'official'
    (FreeCloth's cut_map.pkl; ReSynth only) or unset (official when the cut map file is there, else ours)."""

    source: CutmapSource | None = None

    def params(self) -> CutmapParams:
        """The stage's parameters (`source` is the DAG's choice of input, not a parameter of the computation)."""
        return CutmapParams.model_validate(self.model_dump(exclude={"source"}))


class ShardParams(Strict):
    frames_per_shard: int = Field(32, ge=1, le=1000)
    leg_samples: int = Field(2048, ge=16, le=65536)


class StageParams(Strict):
    render: RenderParams = RenderParams()
    segment: SegmentParams = SegmentParams()
    cutmap: CutmapSection = CutmapSection()
    shards: ShardParams = ShardParams()
