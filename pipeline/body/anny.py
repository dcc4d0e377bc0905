"""The anny body model (topology "anny-noeyes-notongue": 13,348 vertices, 26,692 triangles, one closed genus-0 shell).

anny's model is kept per machine as compact float32 model data (anny's ModelData, 26 MB) under
``<cache_dir>/models/anny-noeyes-notongue-<anny version>.safetensors``; loads rebuild the model from it in well under a
second, without anny's own cache. freecloth ships that file for one anny version (``pipeline/body/data/``, xz, 11 MB,
byte-identical to a local build: ``benchmarks/anny_model_data.py`` proves it), so a first run only unpacks it; another
anny version runs anny's own builder once instead (~5 min of CPU on one core).

Pose vector (``pose_dim = 3 * J + 3``, J = 104 bones, ``bone_names`` order):
    pose[3 j : 3 j + 3]  axis-angle rotation (radians) of bone j relative to its parent, *relative to the rest
                         A-pose* and expressed in world (canonical) axes, about the bone's rest head;
    pose[3 J : 3 J + 3]  root translation in metres (world axes).
The bone transforms (rest -> posed, world) are T_root = Trans(t) Rot(G_root about h_root) and
T_j = T_parent(j) Rot(G_j about h_j), h_j being the rest head of bone j; the zero vector is the rest pose, so
``pose(rest_pose()).vertices == canonical_vertices``. Per-vertex transforms are T_i = sum_j w_ij T_j (linear blend
skinning with anny's weights) and posed vertices are T_i @ [canonical_i, 1]. Example: with world axes Z up, the body
facing -Y and its left at +X, a rotation of -0.5 rad about +X on 'upperleg01.L' swings the left leg forward.
"""

from __future__ import annotations

import dataclasses
import fcntl
import numbers
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse

from pipeline.body.model import PosedBody
from pipeline.body.parts import NO_SEGMENT, Part, label_vertices, part_of_bone
from pipeline.errors import ArtifactError, FreeclothError

TOPOLOGY = "anny-noeyes-notongue"
RIG = "anny"
N_VERTICES = 13348
N_FACES = 26692

# anny's face-segmentation labels -> our unclothed parts (mouth and eye cavities are part of the head).
_SEGMENT_PARTS: dict[str, Part] = {
    "head": Part.HEAD,
    "mouth_cavity": Part.HEAD,
    "eye_cavity.L": Part.HEAD,
    "eye_cavity.R": Part.HEAD,
    "eye_back.L": Part.HEAD,
    "eye_back.R": Part.HEAD,
    "eye_front.L": Part.HEAD,
    "eye_front.R": Part.HEAD,
    "tongue": Part.HEAD,
    "hand.L": Part.HAND_L,
    "hand.R": Part.HAND_R,
    "foot.L": Part.FOOT_L,
    "foot.R": Part.FOOT_R,
}


@dataclasses.dataclass(frozen=True)
class Phenotype:
    """anny's phenotype parameters, each in [0, 1] (0.5 = average)."""

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0.0 <= float(v) <= 1.0:
                raise FreeclothError(f"phenotype: {f.name}: must be a number in [0, 1], got {v!r}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, float] | None) -> Phenotype:
        values = dict(values or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise FreeclothError(f"phenotype: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**{k: float(v) for k, v in values.items()})

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


def default_cache_dir() -> Path:
    """$FREECLOTH_CACHE, else ~/.cache/freecloth."""
    env = os.environ.get("FREECLOTH_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "freecloth"


def anny_version() -> str:
    import importlib.metadata

    return importlib.metadata.version("anny")


def model_data_path(cache_dir: Path | None = None) -> Path:
    """Where the compact anny model data for this anny version lives."""
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return root / "models" / f"{TOPOLOGY}-{anny_version()}.safetensors"


SHIPPED_DIR = Path(__file__).with_name("data")  # the shipped model data, its SHA256SUMS and licence notices


def shipped_model_data(name: str) -> tuple[Path, str] | None:
    """(xz file, sha256 of its unpacked bytes) of the shipped model data called `name`, or None when not shipped."""
    xz = SHIPPED_DIR / f"{name}.xz"
    sums = SHIPPED_DIR / "SHA256SUMS"
    if not xz.exists() or not sums.exists():
        return None
    for line in sums.read_text().splitlines():
        digest, _, file = line.partition("  ")
        if file == name:
            return xz, digest
    return None


def shipped_versions() -> list[str]:
    """The anny versions whose model data ships with freecloth."""
    prefix = f"{TOPOLOGY}-"
    return sorted(p.name[len(prefix) : -len(".safetensors.xz")] for p in SHIPPED_DIR.glob(f"{prefix}*.safetensors.xz"))


def _stderr_status(text: str) -> None:
    import sys

    print(text, file=sys.stderr, flush=True)


def ensure_model_data(cache_dir: Path | None = None, status: Callable[[str], None] | None = None) -> Path:
    """The model-data file, made once per machine (under a file lock, written atomically) if missing: unpacked from
    the shipped copy when it is for the installed anny version (~2 s), else built by anny's own builder (~5 min of
    CPU on one core without anny's cache in $ANNY_CACHE_DIR). `status` gets a line before each slow step (default:
    stderr); the CLI shows it on the stage's progress row."""
    path = model_data_path(cache_dir)
    if path.exists():
        return path
    say = status or _stderr_status
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.exists() and not _unpack_shipped(path, say):
            import time

            t0 = time.monotonic()
            _build_model_data(path)
            say(f"built anny {anny_version()}'s model data in {time.monotonic() - t0:.0f} s (once: {path})")
    return path


def _unpack_shipped(path: Path, say: Callable[[str], None]) -> bool:
    """Write the shipped model data for `path`'s anny version to `path`; False (having said why) when there is none
    for this version or it fails its checksum."""
    import hashlib
    import lzma

    from pipeline.io import atomic_write_bytes

    version = anny_version()
    build = f"building it once with anny's builder (~5 min of CPU on one core; cached as {path})"
    shipped = shipped_model_data(path.name)
    if shipped is None:
        versions = shipped_versions()
        ships = f"model data for anny {', '.join(versions)} only" if versions else "no anny model data"
        say(f"anny {version}: freecloth ships {ships}: {build}")
        return False
    xz, digest = shipped
    say(f"unpacking anny {version}'s shipped model data (once, ~2 s)")
    try:
        blob = lzma.decompress(xz.read_bytes())
    except lzma.LZMAError as e:
        say(f"{xz}: unreadable ({e}): {build}")
        return False
    if hashlib.sha256(blob).hexdigest() != digest:
        say(f"{xz}: unpacked bytes differ from {SHIPPED_DIR / 'SHA256SUMS'}: {build}")
        return False
    atomic_write_bytes(path, blob)
    return True


def _build_model_data(path: Path) -> None:
    import anny
    import torch

    model = anny.Anny(rig=RIG, topology=TOPOLOGY, skinning_method="lbs")
    data = model.to_model_data()
    as_f32 = {
        f.name: getattr(data, f.name).to(torch.float32)
        for f in dataclasses.fields(data)
        if isinstance(getattr(data, f.name), torch.Tensor) and getattr(data, f.name).is_floating_point()
    }
    save_model_data(dataclasses.replace(data, **as_f32), path)


def save_model_data(data: Any, path: Path) -> None:
    """Write anny's ModelData deterministically and atomically: anny's own writer (safetensors) emits the header's
    metadata map in a random order per process, so the header is re-serialised with sorted keys (the tensor bytes
    and their offsets are untouched) and the file goes through `atomic_write_bytes` (temp, fsync, rename)."""
    from pipeline.io import atomic_write_bytes

    with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.name}.") as d:
        raw = Path(d) / "model.safetensors"
        data.save_safetensors(raw)
        atomic_write_bytes(path, canonical_safetensors(raw.read_bytes()))


def canonical_safetensors(blob: bytes) -> bytes:
    """A safetensors file with its JSON header in canonical form (sorted keys, no spaces, padded with spaces to a
    multiple of 8 as the format requires); the same tensors and metadata always give the same bytes."""
    import json
    import struct

    if len(blob) < 8:
        raise ValueError("not a safetensors file (shorter than its 8-byte header length)")
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + blob[8 + n :]


def _load_anny(path: Path) -> Any:
    """Rebuild the anny model (float32) from a model-data file."""
    import anny
    from anny.models.model_data import ModelData, RigConfig

    try:
        data = ModelData.load_safetensors(path)
    except Exception as e:
        raise ArtifactError(f"{path}: unreadable anny model data ({e}); delete it to rebuild") from None
    rig = RigConfig.from_string(RIG)
    return anny.Anny.from_model_data(
        data,
        skinning_method="lbs",
        pose_parameterization="local-ref",
        bone_orientation=rig.bone_orientation,
        root_identity_orientation=rig.root_identity_orientation,
    )


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues. rotvec: (..., 3) axis-angle -> (..., 3, 3) float64 rotation matrices."""
    r = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    small = theta < 1e-12
    k = r / np.where(small, 1.0, theta)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    kmat = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], axis=-1).reshape(*r.shape[:-1], 3, 3)
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), kmat.shape)
    return eye + s * kmat + (1.0 - c) * (kmat @ kmat)


class AnnyBody:
    """anny as a `pipeline.body.model.BodyModel` (see the module docstring for the pose vector).

    Arrays (float32 unless stated): canonical_vertices (V, 3) rest A-pose; faces (F, 3) int32; corner_uvs (F, 3, 2);
    vertex_parts (V,) uint8; skin_indices (V, K) int32 and skin_weights (V, K) (K = 9, rows sum to 1);
    dominant_bone (V,) int32; bone_names (J,); bone_parents (J,) int32 (-1 for the root); rest_bone_heads (J, 3);
    rest_bone_poses (J, 4, 4) rest bone frames; face_segments (F,) uint8 (Part code of anny's shipped
    head/hand/foot segmentation, parts.NO_SEGMENT elsewhere). `status` gets a line before the one-time making of
    the model data (see `ensure_model_data`).
    """

    name = "anny"

    def __init__(
        self,
        phenotype: Phenotype | Mapping[str, float] | None = None,
        cache_dir: Path | str | None = None,
        status: Callable[[str], None] | None = None,
    ) -> None:
        import torch

        self.phenotype = phenotype if isinstance(phenotype, Phenotype) else Phenotype.from_mapping(phenotype)
        self.model_path = ensure_model_data(Path(cache_dir) if cache_dir is not None else None, status)
        model = _load_anny(self.model_path)
        self._anny = model
        # one intra-op thread: float reductions then do not depend on the machine's thread count, so the same
        # phenotype gives byte-identical canonical bodies everywhere (a reproducibility requirement of artifacts)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.no_grad():
                out = model(phenotype_kwargs=self.phenotype.as_dict())
        finally:
            torch.set_num_threads(threads)
        rest = out["rest_vertices"][0].double().numpy()
        rest_poses = out["rest_bone_poses"][0].double().numpy()

        self.canonical_vertices = rest.astype(np.float32)
        self.faces = model.faces.numpy().astype(np.int32)
        if self.canonical_vertices.shape != (N_VERTICES, 3) or self.faces.shape != (N_FACES, 3):
            raise ArtifactError(
                f"{self.model_path}: unexpected anny topology {self.canonical_vertices.shape}/{self.faces.shape}"
            )
        uv = model.texture_coordinates.double().numpy()
        self.corner_uvs = uv[model.face_texture_coordinate_indices.numpy()].astype(np.float32)

        self.bone_names: tuple[str, ...] = tuple(model.bone_labels)
        self._bone_index = {n: i for i, n in enumerate(self.bone_names)}
        self.bone_parents = np.asarray(model.bone_parents, dtype=np.int32)
        self.rest_bone_poses = rest_poses.astype(np.float32)
        self.rest_bone_heads = rest_poses[:, :3, 3].astype(np.float32)
        self._heads64 = rest_poses[:, :3, 3].copy()
        self._levels = _depth_levels(self.bone_parents)

        self.skin_indices = model.vertex_bone_indices.numpy().astype(np.int32)
        self.skin_weights = model.vertex_bone_weights.double().numpy().astype(np.float32)
        dense = np.zeros((N_VERTICES, len(self.bone_names)), dtype=np.float64)
        np.add.at(dense, (np.arange(N_VERTICES)[:, None], self.skin_indices), self.skin_weights.astype(np.float64))
        self.dense_weights = dense.astype(np.float32)  # (V, J)
        self._sparse_weights = scipy.sparse.csr_matrix(self.dense_weights)
        self.dominant_bone = dense.argmax(axis=1).astype(np.int32)

        self.face_segments = _face_segments(model)
        bone_parts = np.array([part_of_bone(n) for n in self.bone_names], dtype=np.int64)
        self.vertex_parts = label_vertices(self.faces, self.face_segments, bone_parts[self.dominant_bone])
        self.pose_dim = 3 * len(self.bone_names) + 3

    # ----------------------------------------------------------------------------------------------------------------
    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    @property
    def anny_model(self) -> Any:
        """The underlying anny model (float32), for anny-specific extras."""
        return self._anny

    def bone_index(self, name: str) -> int:
        """Index of a bone by name ('upperleg01.L'); FreeclothError naming the valid bones otherwise."""
        try:
            return self._bone_index[name]
        except KeyError:
            raise FreeclothError(f"anny: unknown bone {name!r}; bones: {', '.join(self.bone_names)}") from None

    def rest_pose(self) -> np.ndarray:
        """(pose_dim,) float32 zeros: the rest A-pose (pose(rest_pose()) reproduces canonical_vertices)."""
        return np.zeros(self.pose_dim, dtype=np.float32)

    def pose_vector(
        self, rotations: Mapping[str, np.ndarray | tuple[float, float, float]], translation: np.ndarray | None = None
    ) -> np.ndarray:
        """Build a pose vector from named bones. rotations: bone name -> (3,) axis-angle (world axes, relative to
        the rest pose); translation: (3,) root translation -> (pose_dim,) float32."""
        pose = self.rest_pose()
        for name, rv in rotations.items():
            j = self.bone_index(name)
            pose[3 * j : 3 * j + 3] = np.asarray(rv, dtype=np.float32)
        if translation is not None:
            pose[-3:] = np.asarray(translation, dtype=np.float32)
        return pose

    def split_pose(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """poses: (..., pose_dim) -> rotvecs (..., J, 3), translation (..., 3)."""
        p = np.asarray(poses)
        if p.shape[-1] != self.pose_dim:
            raise FreeclothError(f"anny: pose vector has length {p.shape[-1]}, expected {self.pose_dim}")
        return p[..., :-3].reshape(*p.shape[:-1], self.n_bones, 3), p[..., -3:]

    def forward_kinematics(self, poses: np.ndarray) -> np.ndarray:
        """Bone transforms (rest -> posed, world). poses: (B, pose_dim) -> (B, J, 4, 4) float64.

        Posed bone heads are T_j @ [rest_bone_heads_j, 1]; posed bone frames are T_j @ rest_bone_poses_j.
        """
        rotvec, trans = self.split_pose(np.atleast_2d(poses))
        g = rotvec_to_matrix(rotvec)  # (B, J, 3, 3)
        b, j = g.shape[:2]
        local = np.zeros((b, j, 4, 4), dtype=np.float64)
        local[..., :3, :3] = g
        local[..., :3, 3] = self._heads64 - np.einsum("bjik,jk->bji", g, self._heads64)
        local[..., 3, 3] = 1.0
        local[:, 0, :3, 3] += np.asarray(trans, dtype=np.float64)
        out = np.empty_like(local)
        out[:, 0] = local[:, 0]
        for idx in self._levels:
            out[:, idx] = out[:, self.bone_parents[idx]] @ local[:, idx]
        return out

    def pose_batch(self, poses: np.ndarray) -> PosedBody:
        """poses: (B, pose_dim) -> PosedBody with vertices (B, V, 3), transforms (B, V, 4, 4), bone_transforms
        (B, J, 4, 4), all float32. Iterable: ``vertices, transforms = body.pose_batch(poses)``."""
        bones = self.forward_kinematics(poses)
        b, j = bones.shape[:2]
        flat = bones.astype(np.float32).reshape(b, j, 16)
        transforms = np.empty((b, N_VERTICES, 4, 4), dtype=np.float32)
        vertices = np.empty((b, N_VERTICES, 3), dtype=np.float32)
        c = self.canonical_vertices
        for k in range(b):  # frame by frame: contiguous (V, 16) products, faster than one wide product
            t = transforms[k]
            t.reshape(N_VERTICES, 16)[:] = self._sparse_weights @ flat[k]
            t[:, 3, :3] = 0.0
            t[:, 3, 3] = 1.0  # exact, whatever the float32 sum of the weights
            vertices[k] = np.einsum("vij,vj->vi", t[:, :3, :3], c) + t[:, :3, 3]
        return PosedBody(vertices, transforms, bones.astype(np.float32))

    def pose(self, pose: np.ndarray) -> PosedBody:
        """pose: (pose_dim,) -> PosedBody with vertices (V, 3), transforms (V, 4, 4), bone_transforms (J, 4, 4)."""
        p = np.asarray(pose)
        if p.ndim != 1:
            raise FreeclothError(f"anny: pose must be a flat ({self.pose_dim},) vector, got shape {p.shape}")
        out = self.pose_batch(p[None])
        assert out.bone_transforms is not None
        return PosedBody(out.vertices[0], out.transforms[0], out.bone_transforms[0])


def _depth_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Bones grouped by depth below the root (root excluded), each level's parents lying in earlier levels."""
    depth = np.zeros(len(parents), dtype=np.int64)
    for j in range(1, len(parents)):
        if not 0 <= parents[j] < j:
            raise ValueError("bone parents must precede their children")
        depth[j] = depth[parents[j]] + 1
    return [np.flatnonzero(depth == d) for d in range(1, int(depth.max()) + 1)]


def _face_segments(model: Any) -> np.ndarray:
    """(F,) uint8 Part code of anny's shipped face segmentation (head / hands / feet), NO_SEGMENT elsewhere.

    anny's segmentation samples its part texture at each face's mean uv on *this* model's uv layout, so it applies
    to the noeyes/notongue topology directly.
    """
    from anny.face_segmentation import get_face_segmentation_mask

    seg = np.full(model.faces.shape[0], NO_SEGMENT, dtype=np.uint8)
    for part in dict.fromkeys(_SEGMENT_PARTS.values()):
        labels = [label for label, p in _SEGMENT_PARTS.items() if p == part]
        seg[get_face_segmentation_mask(model, labels).numpy()] = part
    return seg
