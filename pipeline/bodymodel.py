"""The body-model interface every stage uses, and its registry.

A body model gives a canonical (rest-pose) triangle mesh with per-corner UVs, linear-blend skinning, part labels and a
pose function that returns posed vertices *and* the per-vertex LBS transforms T_i, so that
``posed = T_i @ [canonical, 1]``. The default implementation is anny (``pipeline.anny_body``); SMPL-X is used only
when the user supplies model files.

Conventions (all bodies): float32, metres, Z up, the body faces -Y, its left is +X.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class PosedBody:
    """One posed body.

    vertices:   (V, 3) float32 posed vertex positions.
    transforms: (V, 4, 4) float32 per-vertex LBS transforms; transforms[i] @ [canonical_i, 1] = [vertices_i, 1].
    """

    vertices: np.ndarray
    transforms: np.ndarray


@runtime_checkable
class BodyModel(Protocol):
    """A skinned parametric body with a fixed topology.

    Attributes:
        name: model id, e.g. "anny".
        canonical_vertices: (V, 3) float32 rest-pose vertices (the space the deformation network works in).
        faces: (F, 3) int32 triangles; the mesh is one closed shell (usable for signed distance).
        corner_uvs: (F, 3, 2) float32 per-face-corner UVs in [0, 1] (seams handled by per-corner storage).
        vertex_parts: (V,) uint8 part label per vertex (codes in ``pipeline.parts``).
        pose_dim: length of the flat pose vector accepted by ``pose``.
    """

    name: str
    canonical_vertices: np.ndarray
    faces: np.ndarray
    corner_uvs: np.ndarray
    vertex_parts: np.ndarray
    pose_dim: int

    def pose(self, pose: np.ndarray) -> PosedBody:
        """pose: (pose_dim,) float32 -> the posed body (vertices and per-vertex transforms)."""
        ...

    def rest_pose(self) -> np.ndarray:
        """The (pose_dim,) pose vector of the canonical (rest) pose: pose(rest_pose()) reproduces canonical_vertices."""
        ...
