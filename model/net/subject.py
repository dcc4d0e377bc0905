"""The per-subject constants the FreeCloth model is built from (`SubjectConstants`): the ``shards`` artifact's
``subject.npz`` arrays as tensors — canonical body, UV body points, cut map and the generator's condition sample sets —
checked for shapes and index ranges.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pipeline.body.parts import LEG_PARTS
from pipeline.errors import ArtifactError
from pipeline.io import load_npz

__all__ = ["BRANCH_NAMES", "DEFORMED", "GENERATED", "POOL_KEYS", "SUBJECT_KEYS", "UNCLOTHED", "SubjectConstants"]

UNCLOTHED, DEFORMED, GENERATED = 0, 1, 2
BRANCH_NAMES = {UNCLOTHED: "unclothed", DEFORMED: "deformed", GENERATED: "generated"}

SUBJECT_KEYS: dict[str, tuple[type, int]] = {
    # name: (numpy kind, ndim)
    "canonical_vertices": (np.floating, 2),  # (V, 3)
    "faces": (np.integer, 2),  # (F, 3)
    "bp_face": (np.integer, 1),  # (N,)
    "bp_bary": (np.floating, 2),  # (N, 3)
    "bp_canonical": (np.floating, 2),  # (N, 3)
    "bp_normal": (np.floating, 2),  # (N, 3)
    "cutmap": (np.integer, 1),  # (N,)
    "leg_ids": (np.integer, 2),  # (4, L) legacy: body-point indices (condition_sampling "uv")
}
# The pool of condition sample sets (optional: absent in shards written before it; then the legacy ids are set 0).
POOL_KEYS: dict[str, tuple[type, int]] = {
    "leg_pool_face": (np.integer, 3),  # (K, 4, L) face ids
    "leg_pool_bary": (np.floating, 4),  # (K, 4, L, 3) barycentric coordinates
}


@dataclass(frozen=True)
class SubjectConstants:
    """The per-subject arrays of a ``shards`` artifact's ``subject.npz`` the model needs, as tensors.

    canonical_vertices (V, 3) float32; faces (F, 3) int64; bp_face (N,) int64; bp_bary (N, 3) float32;
    bp_canonical (N, 3) float32; bp_normal (N, 3) float32 (canonical unit normals); cutmap (N,) int64 (0 unclothed,
    1 deformed, 2 generated); leg_ids (4, L) int64 indices into the body points (LEG_PARTS order; the legacy
    condition); leg_pool_face (K, 4, L) int64 and leg_pool_bary (K, 4, L, 3) float32: K condition sample sets (face
    id + barycentrics per point), or None in shards without them (then `condition_sets` derives set 0 from leg_ids).
    """

    canonical_vertices: Tensor
    faces: Tensor
    bp_face: Tensor
    bp_bary: Tensor
    bp_canonical: Tensor
    bp_normal: Tensor
    cutmap: Tensor
    leg_ids: Tensor
    leg_pool_face: Tensor | None = None
    leg_pool_bary: Tensor | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.canonical_vertices.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.bp_face.shape[0])

    def condition_sets(self, sampling: str) -> tuple[Tensor, Tensor]:
        """(face (K, P, L) int64, bary (K, P, L, 3) float32) of the condition points for
        `ModelConfig.condition_sampling`: "pool" all K stored sets, "first" set 0, "uv" the legacy body points."""
        if sampling == "uv" or self.leg_pool_face is None or self.leg_pool_bary is None:  # no pool: legacy set only
            return self.bp_face[self.leg_ids][None], self.bp_bary[self.leg_ids][None]
        if sampling == "first":
            return self.leg_pool_face[:1], self.leg_pool_bary[:1]
        return self.leg_pool_face, self.leg_pool_bary

    def counts(self) -> dict[str, int]:
        """Body points per cut-map label: {"unclothed": …, "deformed": …, "generated": …}."""
        return {name: int((self.cutmap == code).sum()) for code, name in BRANCH_NAMES.items()}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], source: str = "subject arrays") -> SubjectConstants:
        """From numpy arrays / tensors keyed like ``subject.npz``; missing or malformed keys raise `ArtifactError`
        naming `source` and the key."""
        for key in SUBJECT_KEYS:
            if key not in arrays:
                raise ArtifactError(f"{source}: missing array '{key}'")
        present = [k for k in POOL_KEYS if k in arrays]
        if len(present) == 1:
            raise ArtifactError(f"{source}: '{present[0]}' without '{(set(POOL_KEYS) - set(present)).pop()}'")
        specs = {**SUBJECT_KEYS, **(POOL_KEYS if present else {})}
        out = {key: _as_tensor(arrays[key], key, kind, ndim, source) for key, (kind, ndim) in specs.items()}
        consts = cls(**out)
        consts.check(source)
        return consts

    @classmethod
    def load(cls, shards_dir: Path | str) -> SubjectConstants:
        """Read ``<shards_dir>/subject.npz``."""
        path = Path(shards_dir) / "subject.npz"
        return cls.from_arrays(load_npz(path), source=str(path))

    def check(self, source: str = "subject arrays") -> None:
        """Consistency of shapes and index ranges; `ArtifactError` naming `source` and the field."""
        v, n, f = self.n_vertices, self.n_points, int(self.faces.shape[0])
        problems = []
        for key in ("canonical_vertices", "bp_bary", "bp_canonical", "bp_normal"):
            if getattr(self, key).shape[-1] != 3:
                problems.append(f"{key}: last dimension must be 3")
        for key in ("bp_bary", "bp_canonical", "bp_normal", "cutmap"):
            if getattr(self, key).shape[0] != n:
                problems.append(f"{key}: {getattr(self, key).shape[0]} rows, bp_face has {n}")
        if self.faces.shape[-1] != 3 or int(self.faces.min()) < 0 or int(self.faces.max()) >= v:
            problems.append(f"faces: must be (F, 3) indices into {v} vertices")
        if n and (int(self.bp_face.min()) < 0 or int(self.bp_face.max()) >= f):
            problems.append(f"bp_face: indices must be in [0, {f})")
        if n and (int(self.cutmap.min()) < 0 or int(self.cutmap.max()) > 2):
            problems.append("cutmap: labels must be 0, 1 or 2")
        if self.leg_ids.shape[0] != len(LEG_PARTS) or (
            self.leg_ids.numel() and (int(self.leg_ids.min()) < 0 or int(self.leg_ids.max()) >= n)
        ):
            problems.append(f"leg_ids: must be ({len(LEG_PARTS)}, L) indices into {n} body points")
        pf, pb = self.leg_pool_face, self.leg_pool_bary
        if pf is not None and pb is not None:
            if pf.shape[1:2] != (len(LEG_PARTS),) or pb.shape != (*pf.shape, 3):
                problems.append(f"leg_pool_face/leg_pool_bary: must be (K, {len(LEG_PARTS)}, L) and (K, 4, L, 3)")
            elif pf.numel() and (int(pf.min()) < 0 or int(pf.max()) >= f):
                problems.append(f"leg_pool_face: indices must be in [0, {f})")
        if problems:
            raise ArtifactError(f"{source}: " + "; ".join(problems))


def _as_tensor(value: Any, key: str, kind: type, ndim: int, source: str) -> Tensor:
    """One subject array as a contiguous CPU tensor (int64 for integer arrays, float32 otherwise), its rank and
    dtype kind checked: `ArtifactError` naming `source` and `key`."""
    a = value.detach().cpu().numpy() if isinstance(value, Tensor) else np.asarray(value)
    if a.ndim != ndim or not np.issubdtype(a.dtype, kind):
        raise ArtifactError(f"{source}: {key}: expected {ndim}-d {kind.__name__}, got {a.dtype} {a.shape}")
    t = torch.from_numpy(np.ascontiguousarray(a))
    return t.long() if np.issubdtype(a.dtype, np.integer) else t.float()
