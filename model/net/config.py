"""Model configuration: frozen dataclasses, the presets `official`, `paper`, `ours` and `tiny` (CPU tests).

`official` is the released FreeCloth code (AlvinYH/FreeCloth, config/config.yaml + lib/): at SMPL-X sizes its four
modules (local pose encoder, pose decoder, part-aware pose encoder, generator) total 10,826,644 parameters, the
paper's 10.83 M (garment codes excluded: they add `n_vertices * code_dim + code_dim`, 670,464 for SMPL-X's 10,475
vertices). `paper` is the paper's text where it says something: local pose codes of M_p = 256 channels (the official
code uses 128, and its parameter count is the one the paper's table reports) and unclothed points replicated; where
the text is silent it takes the official value. `ours` keeps the official sizes with the options this project
chooses where they measured better (`model.train.presets`, README "Presets"). `tiny` has small widths and this
project's pre-issue-11 options. `python -m model.train.presets` prints the items side by side.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from pipeline.errors import FreeclothError

SMPLX_N_VERTICES = 10475

FlipMode = Literal["posed-x", "mirror-swap"]
NormalSource = Literal["face", "vertex"]
BodyNormals = Literal["artifact", "face"]
UnclothedNormals = Literal["predicted", "body"]
ConditionSampling = Literal["pool", "first", "uv"]
OPTION_VALUES: dict[str, tuple[str, ...]] = {
    "flip": ("posed-x", "mirror-swap"),
    "condition_normals": ("face", "vertex"),
    "body_normals": ("artifact", "face"),
    "unclothed_normals": ("predicted", "body"),
    "condition_sampling": ("pool", "first", "uv"),
}
GLOBAL_NORMS = ("batch", "group", "none")
GENERATOR_ANCHORS = ("box", "body")


@dataclass(frozen=True)
class SALayerSpec:
    """One PointNet++ set-abstraction level: FPS to `npoint` centres, ball query (`radius` m, `nsample` neighbours)
    on the grouping coordinates, shared MLP with output widths `mlp` (the input width is derived), max-pool."""

    npoint: int
    radius: float
    nsample: int
    mlp: tuple[int, ...]


@dataclass(frozen=True)
class LocalEncoderConfig:
    """PointNet++ local pose encoder E_d: canonical vertices as the point cloud, cat(canonical, posed) xyz as features.

    `fp_mlps` lists the feature-propagation MLP output widths from the deepest level back to the input points
    (one entry per SA level); the code width is `fp_mlps[-1][-1]`.
    """

    in_features: int = 6
    sa: tuple[SALayerSpec, ...] = (
        SALayerSpec(2048, 0.1, 32, (32, 32, 64)),
        SALayerSpec(512, 0.2, 32, (64, 64, 128)),
        SALayerSpec(128, 0.4, 32, (128, 128, 256)),
        SALayerSpec(32, 0.8, 32, (256, 256, 512)),
    )
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 256), (256, 128), (128, 128, 128))
    use_xyz: bool = True

    @property
    def out_dim(self) -> int:
        return self.fp_mlps[-1][-1]


@dataclass(frozen=True)
class DecoderConfig:
    """POP pose decoder: input pose code + canonical xyz (3) + canonical normal (3) + local + global garment code."""

    pose_dim: int = 128
    code_dim: int = 64
    hidden: int = 256

    @property
    def in_dim(self) -> int:
        return self.pose_dim + 3 + 3 + 2 * self.code_dim


@dataclass(frozen=True)
class PartEncoderConfig:
    """Structure-aware pose encoder E_g: one PointNet++ shared by the leg parts (grouping on canonical xyz, features
    posed xyz + posed normal), max-pooled per part, plus a global PointNet on all posed points (xyz + normal)."""

    n_parts: int = 4
    in_features: int = 6
    sa: tuple[SALayerSpec, ...] = (
        SALayerSpec(512, 0.1, 32, (32, 32, 64)),
        SALayerSpec(128, 0.2, 32, (64, 64, 128)),
        SALayerSpec(32, 0.4, 32, (128, 128, 256)),
        SALayerSpec(8, 0.8, 32, (256, 256, 256)),
    )
    use_xyz: bool = False
    global_mlp: tuple[int, ...] = (64, 128, 256)
    global_out: int = 256
    use_se: bool = True
    se_reduction: int = 16
    # The norm after the pooled global code's Linear: "batch" (official, SpareNet's BatchNorm1d over the B items; a
    # binary code at batch 2: `model.net.encoders.GlobalPointNet`), "group" (GroupNorm over the item's own channels)
    # or "none" (Linear + ReLU). Only the batch norm depends on the other items of the batch.
    global_norm: str = "batch"

    @property
    def part_dim(self) -> int:
        return self.sa[-1].mlp[-1]

    @property
    def style_dim(self) -> int:
        return self.part_dim + self.global_out


@dataclass(frozen=True)
class GeneratorConfig:
    """SpareNet-style folding generator: `n_primitives` grids of `grid` = (rows, cols) points folded by per-primitive
    decoders 2 → b → b//2 → b//4 → 6 (b = `bottleneck`) with AdaIN from the part style.

    anchor: "box" (official): xyz = xyz_centre + xyz_scale · tanh(·), absolute posed coordinates, so the untrained
    cloud is a blob around the centre; "body" (an `ours` option for issue 21 §3): xyz = a_j + xyz_scale · tanh(·) and
    normal = normalise(n_j + tanh(·)) with (a_j, n_j) fixed canonical loose-region body points and normals, the output
    layer zero-initialised, so training starts with every generated point on the body like the deformed ones. Still
    no LBS: the anchors do not move with the pose."""

    n_primitives: int = 8
    grid: tuple[int, int] = (32, 64)
    style_dim: int = 512
    bottleneck: int = 1026
    mlp_hidden: int = 512
    use_se: bool = True
    se_reduction: int = 16
    xyz_scale: float = 1.0
    xyz_centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    anchor: str = "box"

    @property
    def points_per_primitive(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def n_points(self) -> int:
        return self.n_primitives * self.points_per_primitive


@dataclass(frozen=True)
class ModelConfig:
    """All module sizes and options of the FreeCloth model. Build with a preset (`ModelConfig.official()`, `paper()`,
    `ours()`, `tiny()`) or `model_config(name)`; `validate()` checks that the modules fit together.

    Options (see `model.net.freecloth` for what each does):
    flip: the flip augmentation. "posed-x" (official): negate x of the condition's posed xyz and posed normals only,
      generate, negate x of the output; "mirror-swap" (this project's before issue 11; `tiny`): mirror canonical and
      posed xyz and normals and swap the left/right parts, so a flipped frame is a plausible frame of the mirrored
      person (measured worse on NML than posed-x: README "Presets").
    condition_normals: posed normals of the generator's condition points: "face" (official: the posed triangle's
      normal) or "vertex" (ours: interpolated area-weighted vertex normals, smooth across triangles).
    body_normals: canonical normals of the body points (the decoder input, the unclothed normals): "face" (official:
      each point's canonical triangle normal, computed by the model) or "artifact" (the shards' bp_normal, i.e. the
      manifest's body.normals: vertex normals for demo subjects, face normals for ReSynth).
    unclothed_normals: "predicted" (official: the decoder also runs on unclothed points, their residual is zeroed
      and their normal predicted) or "body" (paper's "replicate": the posed body normal).
    condition_sampling: the generator's condition points per part: "pool" (one of the shards' pre-sampled
      area-uniform sets per item, with their grouping pre-computed: the official per-item resampling at fixed-topology
      cost; evaluation uses set 0), "first" (set 0 always) or "uv" (the legacy fixed index set drawn from the UV body
      points with replacement).
    """

    name: str = "official"
    local_encoder: LocalEncoderConfig = field(default_factory=LocalEncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    part_encoder: PartEncoderConfig = field(default_factory=PartEncoderConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    code_dim: int = 64
    code_init_std: float = 0.01
    residual_scale: float = 0.01
    flip: str = "posed-x"
    condition_normals: str = "face"
    body_normals: str = "face"
    unclothed_normals: str = "predicted"
    condition_sampling: str = "pool"

    @classmethod
    def official(cls) -> ModelConfig:
        """The released code (REFERENCE §1): N_g = 8 × 32 × 64 = 16,384 (skirts); grid (64, 64) for long dresses."""
        return cls().validate()

    @classmethod
    def paper(cls) -> ModelConfig:
        """The paper's text: M_p = 256 local pose-code channels (the last FP layer widened to 256, the decoder input
        to 390), unclothed points replicated; everything the text does not state as in `official`."""
        local = LocalEncoderConfig(fp_mlps=((256, 256), (256, 256), (256, 128), (128, 128, 256)))
        return cls(
            name="paper",
            local_encoder=local,
            decoder=DecoderConfig(pose_dim=local.out_dim),
            unclothed_normals="body",
        ).validate()

    @classmethod
    def ours(cls) -> ModelConfig:
        """The official sizes with this project's options (`model.train.presets` prints how they differ)."""
        # Chosen on demo-skirt at batch 2 (benchmarks/options.yaml, 3 seeds): the official flip beat mirror-swap on NML
        # and these three normals options beat the official ones. Rerun at batch 8 (40 steps) neither gap exceeds the
        # seed spread (README "Presets"): kept until a longer batch-8 run decides.
        return cls(
            name="ours", condition_normals="vertex", body_normals="artifact", unclothed_normals="body"
        ).validate()

    @classmethod
    def tiny(cls) -> ModelConfig:
        """Small widths and point counts for CPU tests (a training step well under a second), with the options this
        project had before issue 11 (mirror-swap flips, vertex and artifact normals, replicated unclothed points; the
        baseline of benchmarks/options.yaml)."""
        code_dim = 8
        local = LocalEncoderConfig(
            sa=(SALayerSpec(64, 0.25, 8, (16, 16, 32)), SALayerSpec(16, 0.5, 8, (32, 32, 64))),
            fp_mlps=((64, 32), (32, 32)),
        )
        part = PartEncoderConfig(
            sa=(SALayerSpec(32, 0.1, 8, (16, 16, 32)), SALayerSpec(8, 0.2, 8, (32, 32, 32))),
            global_mlp=(16, 32, 32),
            global_out=32,
            se_reduction=4,
        )
        gen = GeneratorConfig(grid=(4, 8), style_dim=part.style_dim, bottleneck=64, mlp_hidden=64, se_reduction=4)
        dec = DecoderConfig(pose_dim=local.out_dim, code_dim=code_dim, hidden=32)
        return cls(
            name="tiny",
            local_encoder=local,
            decoder=dec,
            part_encoder=part,
            generator=gen,
            code_dim=code_dim,
            flip="mirror-swap",
            condition_normals="vertex",
            body_normals="artifact",
            unclothed_normals="body",
        ).validate()

    def with_generated_points(self, n_generated: int) -> ModelConfig:
        """A copy whose generator makes `n_generated` points: grid (n / (K · 64), 64) for K primitives, e.g. 16,384 →
        (32, 64) and 32,768 → (64, 64) (the paper's skirt / long-dress counts); `FreeclothError` when not divisible."""
        k = self.generator.n_primitives
        if n_generated <= 0 or n_generated % (k * 64):
            raise FreeclothError(
                f"model config '{self.name}': generated points {n_generated} is not a multiple of "
                f"{k} primitives × 64 grid columns"
            )
        return self.replace(generator=dataclasses.replace(self.generator, grid=(n_generated // (k * 64), 64)))

    def validate(self) -> ModelConfig:
        """Raise `FreeclothError` naming the field when the modules do not fit together; return self."""
        problems: list[str] = []
        if self.decoder.pose_dim != self.local_encoder.out_dim:
            problems.append(
                f"decoder.pose_dim {self.decoder.pose_dim} != local_encoder out {self.local_encoder.out_dim}"
            )
        if self.decoder.code_dim != self.code_dim:
            problems.append(f"decoder.code_dim {self.decoder.code_dim} != code_dim {self.code_dim}")
        if self.generator.style_dim != self.part_encoder.style_dim:
            problems.append(
                f"generator.style_dim {self.generator.style_dim} != part_encoder style {self.part_encoder.style_dim}"
            )
        if self.generator.n_primitives % self.part_encoder.n_parts != 0:
            problems.append(
                f"generator.n_primitives {self.generator.n_primitives} not a multiple of n_parts "
                f"{self.part_encoder.n_parts}"
            )
        if len(self.local_encoder.fp_mlps) != len(self.local_encoder.sa):
            problems.append("local_encoder.fp_mlps: need one FP layer per SA layer")
        for enc_name, specs in (("local_encoder", self.local_encoder.sa), ("part_encoder", self.part_encoder.sa)):
            npoints = [s.npoint for s in specs]
            if any(a < b for a, b in itertools.pairwise(npoints)) or min(npoints) < 1:
                problems.append(f"{enc_name}.sa: npoint must be positive and non-increasing, got {npoints}")
        if min(self.generator.grid) < 2:
            problems.append(f"generator.grid: need at least 2 × 2, got {self.generator.grid}")
        for key, allowed in OPTION_VALUES.items():
            if getattr(self, key) not in allowed:
                problems.append(f"{key}: {getattr(self, key)!r} is not one of {', '.join(allowed)}")
        if self.part_encoder.global_norm not in GLOBAL_NORMS:
            problems.append(
                f"part_encoder.global_norm: {self.part_encoder.global_norm!r} is not one of {', '.join(GLOBAL_NORMS)}"
            )
        if self.generator.anchor not in GENERATOR_ANCHORS:
            problems.append(f"generator.anchor: {self.generator.anchor!r} is not one of {', '.join(GENERATOR_ANCHORS)}")
        if problems:
            raise FreeclothError(f"model config '{self.name}': " + "; ".join(problems))
        return self

    def replace(self, **changes: Any) -> ModelConfig:
        """A copy with top-level fields replaced (sub-configs: `dataclasses.replace` them first), validated."""
        return dataclasses.replace(self, **changes).validate()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists); inverse of `from_dict`."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Rebuild from `to_dict()` output (e.g. a checkpoint, or a --config file's `model:` overrides merged into
        one): every value is checked against its field's type (widths and counts positive integers, floats finite and
        non-negative); an unknown key or a bad value raises `FreeclothError` naming the field."""
        return cls(**_fields_of(cls, data, "")).validate()


def _fields_of(kind: type, data: Any, where: str) -> dict[str, Any]:
    """`data` checked against the fields of the dataclass `kind` (`where`: the dotted path for errors)."""
    if not isinstance(data, Mapping):
        raise FreeclothError(f"model config: {where or '(top level)'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(kind)
    unknown = sorted(str(k) for k in set(data) - set(hints))
    if unknown:
        raise FreeclothError(f"model config: {where + ': ' if where else ''}unknown key(s) {unknown}")
    return {k: _value(v, hints[k], f"{where}.{k}" if where else str(k)) for k, v in data.items()}


def _value(v: Any, hint: Any, where: str) -> Any:
    """One value of type `hint` (int, float, str, bool, a config dataclass, or tuples of those)."""

    def bad(what: str) -> FreeclothError:
        got = repr(v) if isinstance(v, int | float | str | bool) and len(repr(v)) <= 40 else type(v).__name__
        return FreeclothError(f"model config: {where}: {what}, got {got}")

    if dataclasses.is_dataclass(hint):
        return hint(**_fields_of(hint, v, where))
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if not isinstance(v, list | tuple) or not v:
            raise bad("expected a non-empty list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(x, args[0], f"{where}[{i}]") for i, x in enumerate(v))
        if len(v) != len(args):
            raise bad(f"expected {len(args)} values")
        return tuple(_value(x, a, f"{where}[{i}]") for i, (x, a) in enumerate(zip(v, args, strict=True)))
    if hint is bool:
        if not isinstance(v, bool):
            raise bad("expected true or false")
        return v
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad("expected an integer")
        if v < 1:
            raise bad("must be a positive integer")
        return v
    if hint is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise bad("expected a number")
        if math.isnan(v):
            raise FreeclothError(f"model config: {where}: not a number (NaN)")
        if not math.isfinite(v) or v < 0:
            raise bad("must be finite and >= 0")
        return float(v)
    if hint is str:
        if not isinstance(v, str):
            raise bad("expected a string")
        return v
    return v


PRESETS = {
    "official": ModelConfig.official,
    "paper": ModelConfig.paper,
    "ours": ModelConfig.ours,
    "tiny": ModelConfig.tiny,
}


def model_config(name: str) -> ModelConfig:
    """The named preset (`official`, `paper`, `ours` or `tiny`); an unknown name raises `FreeclothError`."""
    if name not in PRESETS:
        raise FreeclothError(f"model config: unknown preset '{name}' (known: {', '.join(sorted(PRESETS))})")
    return PRESETS[name]()
