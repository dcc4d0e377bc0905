"""Rotation helpers of the demo's pose sequences (float64, scipy): axis-angle <-> matrix, rotations about an axis."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """rotvec: (..., 3) axis-angle -> (..., 3, 3) float64."""
    r = np.asarray(rotvec, dtype=np.float64)
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(*r.shape[:-1], 3, 3)


def matrix_to_rotvec(matrix: np.ndarray) -> np.ndarray:
    """matrix: (..., 3, 3) rotations -> (..., 3) float64 axis-angle (angle in [0, pi])."""
    m = np.asarray(matrix, dtype=np.float64)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec().reshape(*m.shape[:-2], 3)


def axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation about a unit axis (3,) by angles (...,) -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    return rotvec_to_matrix(a[..., None] * np.asarray(axis, dtype=np.float64))
