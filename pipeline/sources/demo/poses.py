"""Pose sequences for the demo source, as arrays of the anny body's flat pose vectors.

Three kinds, each given by a small spec (kind, frames, seed):

- ``rest``: the canonical A-pose (zeros), repeated.
- ``walk``: anny's shipped MPFB walk cycle retargeted with leg IK (``pipeline.sources.demo.walk``).
- ``random``: seeded, independent poses within joint limits, redrawn when limbs would touch or reach into the
  garment (``pipeline.sources.demo.random_poses``).

This module holds the sequence level and re-exports the public names of both.

Pose vector (see ``pipeline.body.anny``): ``pose[3j:3j+3]`` axis-angle of bone j relative to its parent, relative
to the rest A-pose, in world axes, about the bone's rest head; ``pose[-3:]`` root translation. World axes: Z up, the
body faces -Y, its left is +X. Rotations about +X by a negative angle swing a leg/arm forward.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.errors import FreeclothError
from pipeline.sources.demo.random_poses import (
    JOINT_LIMITS,
    SUPPORT_LIMITS,
    JointLimit,
    pose_rejection_reason,
    pose_within_limits,
    random_poses,
    sample_random_pose,
)
from pipeline.sources.demo.rotations import matrix_to_rotvec, rotvec_to_matrix
from pipeline.sources.demo.walk import (
    WALK_ARM_SWING,
    WALK_LATERAL_SCALE,
    MpfbWalk,
    WalkCycle,
    ankle_positions,
    load_mpfb_walk,
    walk_cycle,
    walk_cycle_file,
)

if TYPE_CHECKING:
    from pipeline.body.anny import AnnyBody

__all__ = [
    "JOINT_LIMITS",
    "SUPPORT_LIMITS",
    "WALK_ARM_SWING",
    "WALK_LATERAL_SCALE",
    "JointLimit",
    "MpfbWalk",
    "PoseKind",
    "PoseSequenceSpec",
    "WalkCycle",
    "ankle_positions",
    "canonical_distance",
    "load_mpfb_walk",
    "matrix_to_rotvec",
    "nearest_canonical",
    "pose_rejection_reason",
    "pose_within_limits",
    "random_poses",
    "rotvec_to_matrix",
    "sample_random_pose",
    "sequence_poses",
    "walk_cycle",
    "walk_cycle_file",
]

PoseKind = Literal["walk", "random", "rest"]


class PoseSequenceSpec(BaseModel):
    """A pose sequence: kind, number of frames, seed (ignored by ``rest`` and ``walk``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: PoseKind
    frames: int = Field(ge=1, le=100_000)
    seed: int = 0


class _SequenceLike(Protocol):
    kind: str
    frames: int
    seed: int


# ------------------------------------------------------------------------------------------------------------------
# Sequences


def sequence_poses(model: AnnyBody, spec: _SequenceLike | PoseSequenceSpec, garment: Any = None) -> np.ndarray:
    """The poses of a sequence spec (anything with kind, frames, seed, e.g. ``subject.SequenceSpec``).

    -> (frames, pose_dim) float32. `garment` (a GarmentSpec) only matters for ``random``: poses whose arms would
    reach into that garment are redrawn (default: the loosest preset, so one seed gives the same poses for every
    demo outfit).
    """
    kind, frames, seed = spec.kind, int(spec.frames), int(spec.seed)
    if kind == "rest":
        return np.tile(model.rest_pose()[None], (frames, 1)).astype(np.float32)
    if kind == "walk":
        return walk_cycle(model, frames).poses
    if kind == "random":
        return random_poses(model, frames, seed, garment)
    raise FreeclothError(f"pose sequence: unknown kind {kind!r} (walk, random, rest)")


def canonical_distance(pose: np.ndarray) -> float:
    """Distance of a pose from the canonical rest pose: the root-sum-square of all bones' rotation angles (radians;
    the root translation is ignored). pose: (pose_dim,) -> float (0 for the rest pose)."""
    p = np.asarray(pose, dtype=np.float64)
    rv = p[:-3].reshape(-1, 3)
    return float(np.sqrt(np.sum(rv * rv)))


def nearest_canonical(poses: np.ndarray) -> int:
    """Index of the pose nearest the canonical pose (the first on ties). poses: (N, pose_dim) -> int."""
    d = [canonical_distance(p) for p in np.atleast_2d(poses)]
    return int(np.argmin(d))
