"""Parameter counts of the FreeCloth networks, by one rule for a built model (`FreeCloth.parameter_counts`) and for a
config alone (`parameter_counts`: the paper's model at SMPL-X or anny sizes, counted without a subject's constants).

Keys of both: local_encoder, decoder, part_encoder (its part PointNet++ and global PointNet also listed as
part_pointnet2 / global_pointnet), generator (the part encoder and generator are 0 when absent: deform-only, or a cut
map without a generated region), networks (the four modules: the paper's 10.83 M at SMPL-X sizes), garment_codes
(the local codes of every vertex + one global code) and total (networks + garment_codes).
"""

from __future__ import annotations

from typing import Any

from model.net.config import SMPLX_N_VERTICES, ModelConfig

MODULES = ("local_encoder", "decoder", "part_encoder", "generator")


def count_parameters(module: Any) -> int:
    """Number of scalar parameters of a torch module (buffers excluded)."""
    return sum(p.numel() for p in module.parameters())


def module_counts(
    local_encoder: Any, decoder: Any, part_encoder: Any | None, generator: Any | None, n_codes: int
) -> dict[str, int]:
    """The counts (module docstring's keys) of the four modules (`part_encoder` / `generator` None when absent) and
    `n_codes` garment-code scalars."""
    counts = {
        "local_encoder": count_parameters(local_encoder),
        "decoder": count_parameters(decoder),
        "part_encoder": count_parameters(part_encoder) if part_encoder is not None else 0,
        "part_pointnet2": count_parameters(part_encoder.part_net) if part_encoder is not None else 0,
        "global_pointnet": count_parameters(part_encoder.global_net) if part_encoder is not None else 0,
        "generator": count_parameters(generator) if generator is not None else 0,
    }
    counts["networks"] = sum(counts[k] for k in MODULES)
    counts["garment_codes"] = n_codes
    counts["total"] = counts["networks"] + n_codes
    return counts


def parameter_counts(cfg: ModelConfig, n_vertices: int = SMPLX_N_VERTICES, deform_only: bool = False) -> dict[str, int]:
    """The counts of the model `cfg` builds for a body of `n_vertices` vertices (`deform_only`: no part encoder, no
    generator; a subject whose cut map has no generated region builds neither, so count it with
    `deform_only=True`), from freshly built modules: no subject needed."""
    from model.net.decoder import PoseDecoder
    from model.net.encoders import PartPoseEncoder, PointNet2LocalEncoder
    from model.net.generator import FoldingGenerator

    part = None if deform_only else PartPoseEncoder(cfg.part_encoder)
    generator = None if deform_only else FoldingGenerator(cfg.generator)
    n_codes = n_vertices * cfg.code_dim + cfg.code_dim
    return module_counts(PointNet2LocalEncoder(cfg.local_encoder), PoseDecoder(cfg.decoder), part, generator, n_codes)
