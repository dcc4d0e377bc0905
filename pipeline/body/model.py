"""The body-model interface every stage uses, and its registry.

A body model gives a canonical (rest-pose) triangle mesh with per-corner UVs, linear-blend skinning, part labels and a
pose function that returns posed vertices *and* the per-vertex LBS transforms T_i, so that
``posed = T_i @ [canonical, 1]``. The default implementation is anny (``pipeline.body.anny``); SMPL-X is used only
when the user supplies model files.

Conventions (all bodies): float32, metres, Z up, the body faces -Y, its left is +X.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from pipeline.errors import FreeclothError


@dataclass(frozen=True)
class PosedBody:
    """One posed body (or a batch: every array then has a leading B axis).

    vertices:        (V, 3) float32 posed vertex positions.
    transforms:      (V, 4, 4) float32 per-vertex LBS transforms; transforms[i] @ [canonical_i, 1] = [vertices_i, 1].
    bone_transforms: (J, 4, 4) float32 per-bone rest -> posed transforms (None if the model does not expose bones).

    Unpacks as ``vertices, transforms = posed``.
    """

    vertices: np.ndarray
    transforms: np.ndarray
    bone_transforms: np.ndarray | None = None

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.vertices, self.transforms))


@runtime_checkable
class BodyModel(Protocol):
    """A skinned parametric body with a fixed topology.

    Attributes:
        name: model id, e.g. "anny".
        canonical_vertices: (V, 3) float32 rest-pose vertices (the space the deformation network works in).
        faces: (F, 3) int32 triangles; the mesh is one closed shell (usable for signed distance).
        corner_uvs: (F, 3, 2) float32 per-face-corner UVs in [0, 1] (seams handled by per-corner storage).
        vertex_parts: (V,) uint8 part label per vertex (codes in ``pipeline.body.parts``).
        pose_dim: length of the flat pose vector accepted by ``pose``.
        bone_names: (J,) bone names, in pose-vector order.
    """

    name: str
    canonical_vertices: np.ndarray
    faces: np.ndarray
    corner_uvs: np.ndarray
    vertex_parts: np.ndarray
    pose_dim: int
    bone_names: tuple[str, ...]

    def pose(self, pose: np.ndarray) -> PosedBody:
        """pose: (pose_dim,) float32 -> the posed body (vertices and per-vertex transforms)."""
        ...

    def pose_batch(self, poses: np.ndarray) -> PosedBody:
        """poses: (B, pose_dim) -> PosedBody with vertices (B, V, 3) and transforms (B, V, 4, 4)."""
        ...

    def rest_pose(self) -> np.ndarray:
        """The (pose_dim,) pose vector of the canonical (rest) pose: pose(rest_pose()) reproduces canonical_vertices."""
        ...

    def bone_index(self, name: str) -> int:
        """Index of a bone in ``bone_names``; FreeclothError for an unknown name."""
        ...


BODY_MODELS = ("anny", "smplx")


def load_body_model(
    name: str = "anny",
    phenotype: Mapping[str, float] | None = None,
    cache_dir: Path | str | None = None,
    model_path: Path | str | None = None,
    status: Callable[[str], None] | None = None,
) -> BodyModel:
    """The registry: a body model by name.

    name: "anny" (default; phenotype keys gender, age, muscle, weight, height, proportions in [0, 1]; its model data
    is cached under cache_dir, default $FREECLOTH_CACHE or ~/.cache/freecloth) or "smplx" (needs `model_path`, the
    user's SMPL-X model files). `status` gets a line before slow one-time work (anny: making its model data).
    """
    if name == "anny":
        from pipeline.body.anny import AnnyBody

        return AnnyBody(phenotype=phenotype, cache_dir=cache_dir, status=status)
    if name == "smplx":
        if model_path is None:
            raise FreeclothError(
                "SMPL-X needs user model files: set body.model_path to the folder holding SMPLX_NEUTRAL.npz "
                "(licensed from smpl-x.is.tue.mpg.de; nothing is downloaded)"
            )
        path = Path(model_path)
        if not path.exists():
            raise FreeclothError(f"{path}: SMPL-X model files not found (body.model_path)")
        raise FreeclothError(f"{path}: the SMPL-X body model is not implemented yet; use body model 'anny'")
    raise FreeclothError(f"body model: unknown name {name!r}; known: {', '.join(BODY_MODELS)}")
