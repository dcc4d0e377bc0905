"""Motion for `freecloth animate`: pose sequences read from the user's files or generated, streamed in chunks.

anny subjects take anny's own flat pose vectors (``pipeline.sources.demo.poses``: ``pose[3j:3j+3]`` axis-angle of
bone j relative to its parent and to the rest A-pose, in world axes (Z up, facing -Y), ``pose[-3:]`` the root
translation in metres; P = 3 · 104 bones + 3 = 315 for anny's default rig):

* an ``.npz`` with ``poses`` (T, P) float — the sequence — and optionally ``fps`` (scalar; default 30); or with
  ``pose`` (P,): one frame, which is the layout of the frames artifact's ``frames/<id>.npz`` (so a preprocessed frame
  can be animated as it is);
* an ``.npy`` (T, P) float array (memory-mapped);
* the built-in generators ``walk`` (anny's shipped MPFB walk, one gait cycle per `WALK_CYCLE_FRAMES` frames, in
  place) and ``random`` (the demo's seeded random poses as key poses every `RANDOM_KEY_EVERY` frames, joined by
  per-bone slerp and linear root translation).

SMPL-X subjects take AMASS-style npz files (`read_amass_motion`): ``poses`` (T, 165) — 55 joints × 3 axis-angles in
SMPL-X joint order: root, 21 body joints, jaw, left / right eye, 15 left-hand and 15 right-hand joints — or (T, 156)
(SMPL-H: root, 21 body, 30 hand joints; jaw and eyes stay at rest), or the split keys ``root_orient`` (T, 3),
``pose_body`` (T, 63) and optionally ``pose_hand`` (T, 90), ``pose_jaw`` (T, 3), ``pose_eye`` (T, 6); ``trans`` (T, 3)
(optional: zeros); ``mocap_frame_rate`` or ``mocap_framerate`` (optional: 30). ``betas`` and ``gender`` are ignored:
the trained subject's body shape is fixed. Each frame becomes the 168-d vector of `pipeline.body.smplx_pose`.

A file's poses are read `chunk` rows at a time straight from the (possibly deflated) npz member, so a sequence longer
than memory is never held whole. Errors are one line naming the file and the field.
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from pipeline.errors import FreeclothError
from pipeline.io import NPY_ERRORS

if TYPE_CHECKING:
    from pipeline.body.anny import AnnyBody

__all__ = [
    "DEFAULT_FPS",
    "GENERATORS",
    "RANDOM_KEY_EVERY",
    "WALK_CYCLE_FRAMES",
    "Motion",
    "generated_motion",
    "npy_rows",
    "read_amass_motion",
    "read_pose_file",
]

DEFAULT_FPS = 30.0
WALK_CYCLE_FRAMES = 30  # one gait cycle per second at 30 fps
RANDOM_KEY_EVERY = 15  # a random key pose every half second at 30 fps
GENERATORS = ("walk", "random")
CHUNK = 256


@dataclass(frozen=True)
class Motion:
    """A pose sequence: name, n_frames, fps, source (a line for the report) and `chunks(size)` → iterator of
    (≤ size, P) float32 pose blocks in frame order (P = the body's pose length)."""

    name: str
    n_frames: int
    fps: float
    source: str
    read: Callable[[int], Iterator[np.ndarray]]

    def chunks(self, size: int = CHUNK) -> Iterator[np.ndarray]:
        return self.read(max(1, int(size)))


# ------------------------------------------------------------------------------------------------------ npz members


@dataclass(frozen=True)
class _Member:
    """Where an array lies in a file: an npz member (name) or a whole .npy (member None); its shape and dtype."""

    path: Path
    member: str | None
    shape: tuple[int, ...]
    dtype: np.dtype[Any]
    fortran: bool


@contextmanager
def _open(path: Path, member: str | None) -> Iterator[IO[bytes]]:
    """The raw bytes of a whole .npy (member None) or of one npz member (inflated as read)."""
    if member is None:
        with open(path, "rb") as f:
            yield f
        return
    with zipfile.ZipFile(path) as zf, zf.open(member) as f:
        yield f


def _header(path: Path, member: str | None) -> _Member:
    with _open(path, member) as f:
        version = np.lib.format.read_magic(f)
        reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = reader(f)
    return _Member(path, member, tuple(int(s) for s in shape), np.dtype(dtype), bool(fortran))


def _npz_members(path: Path) -> dict[str, str]:
    """Array name → member name of an .npz (a FreeclothError for a file that is not one)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return {n[:-4]: n for n in zf.namelist() if n.endswith(".npy")}
    except FileNotFoundError:
        raise FreeclothError(f"{path}: file not found") from None
    except NPY_ERRORS as e:
        raise FreeclothError(f"{path}: not a readable .npz file ({' '.join(str(e).split())[:120]})") from None


def _member(path: Path, members: dict[str, str], key: str) -> _Member:
    try:
        return _header(path, members[key])
    except NPY_ERRORS as e:
        raise FreeclothError(f"{path}: {key}: unreadable ({' '.join(str(e).split())[:120]})") from None


def npy_rows(m: _Member, chunk: int) -> Iterator[np.ndarray]:
    """Rows of a C-order (T, ...) array `chunk` at a time, read sequentially (npz members are inflated as read)."""
    if m.fortran or m.dtype.hasobject:
        raise FreeclothError(f"{m.path}: {m.member or 'array'}: expected a C-order numeric array")
    row = int(np.prod(m.shape[1:], dtype=np.int64)) * m.dtype.itemsize
    with _open(m.path, m.member) as f:
        version = np.lib.format.read_magic(f)
        (np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0)(f)
        done = 0
        while done < m.shape[0]:
            n = min(chunk, m.shape[0] - done)
            data = f.read(n * row)
            if len(data) != n * row:
                raise FreeclothError(f"{m.path}: {m.member or 'array'}: truncated at row {done}")
            yield np.frombuffer(data, dtype=m.dtype).reshape(n, *m.shape[1:])
            done += n


def _checked(rows: Iterator[np.ndarray], path: Path, field: str) -> Iterator[np.ndarray]:
    """float32 copies of pose blocks, each checked finite (the error names the first bad row)."""
    start = 0
    for block in rows:
        b = np.asarray(block, dtype=np.float32)
        bad = ~np.isfinite(b).all(axis=tuple(range(1, b.ndim)))
        if bad.any():
            raise FreeclothError(f"{path}: {field}: row {start + int(np.argmax(bad))} contains NaN or infinite values")
        start += len(b)
        yield b


def _scalar(path: Path, members: dict[str, str], keys: tuple[str, ...], default: float) -> float:
    """The first of `keys` present as a positive finite scalar; `default` when none is present."""
    for key in keys:
        if key in members:
            with np.load(path, allow_pickle=False) as z:
                try:
                    v = float(np.asarray(z[key]).reshape(-1)[0])
                except (ValueError, IndexError, TypeError):
                    raise FreeclothError(f"{path}: {key}: expected a number") from None
            if not (np.isfinite(v) and v > 0):
                raise FreeclothError(f"{path}: {key}: expected a positive frame rate, got {v}")
            return v
    return default


# ------------------------------------------------------------------------------------------------------ anny poses


def read_pose_file(path: Path | str, pose_dim: int) -> Motion:
    """An anny pose sequence from `path` (see the module docstring): .npz with ``poses`` (T, P) [+ ``fps``] or
    ``pose`` (P,), or .npy (T, P); P must equal `pose_dim`."""
    p = Path(path)
    if not p.is_file():
        raise FreeclothError(f"{p}: motion file not found")
    if p.suffix == ".npy":
        try:
            m = _header(p, None)
        except NPY_ERRORS as e:
            raise FreeclothError(f"{p}: not a readable .npy file ({' '.join(str(e).split())[:120]})") from None
        _check_poses(m, p, "array", pose_dim)
        return Motion(p.stem, m.shape[0], DEFAULT_FPS, str(p), lambda c: _checked(npy_rows(m, c), p, "array"))
    members = _npz_members(p)
    if "poses" in members:
        m = _member(p, members, "poses")
        _check_poses(m, p, "poses", pose_dim)
        fps = _scalar(p, members, ("fps", "mocap_frame_rate"), DEFAULT_FPS)
        return Motion(p.stem, m.shape[0], fps, str(p), lambda c: _checked(npy_rows(m, c), p, "poses"))
    if "pose" in members:  # one frame, e.g. a frames artifact's frames/<id>.npz
        m = _member(p, members, "pose")
        if m.shape != (pose_dim,) or m.dtype.kind != "f":
            raise FreeclothError(f"{p}: pose: expected ({pose_dim},) float, got {m.dtype} {m.shape}")
        return Motion(p.stem, 1, DEFAULT_FPS, str(p), lambda c: _checked(npy_rows(_as_rows(m), c), p, "pose"))
    raise FreeclothError(f"{p}: poses: missing (expected 'poses' (T, {pose_dim}) or 'pose' ({pose_dim},))")


def _as_rows(m: _Member) -> _Member:
    return _Member(m.path, m.member, (1, *m.shape), m.dtype, m.fortran)


def _check_poses(m: _Member, path: Path, field: str, pose_dim: int) -> None:
    if len(m.shape) != 2 or m.shape[1] != pose_dim or m.dtype.kind != "f" or m.shape[0] < 1:
        raise FreeclothError(f"{path}: {field}: expected (T, {pose_dim}) float with T >= 1, got {m.dtype} {m.shape}")


# ------------------------------------------------------------------------------------------------------ generators


def generated_motion(model: AnnyBody, kind: str, frames: int, seed: int = 0) -> Motion:
    """A built-in motion of `frames` frames at 30 fps: "walk" (seed unused) or "random" (seeded)."""
    if frames < 1:
        raise FreeclothError(f"--frames: must be >= 1, got {frames}")
    if kind == "walk":
        poses = walk_poses(model, frames)
        source = f"walk: anny's MPFB walk cycle, {WALK_CYCLE_FRAMES} frames per cycle"
    elif kind == "random":
        poses = random_motion(model, frames, seed)
        source = f"random: seed {seed}, a key pose every {RANDOM_KEY_EVERY} frames, per-bone slerp"
    else:
        raise FreeclothError(f"--motion: unknown generator '{kind}' (known: {', '.join(GENERATORS)}, or a file)")

    def read(chunk: int) -> Iterator[np.ndarray]:
        for s in range(0, len(poses), chunk):
            yield poses[s : s + chunk]

    name = kind if kind == "walk" else f"random-{seed}"
    return Motion(name, frames, DEFAULT_FPS, source, read)


def walk_poses(model: AnnyBody, frames: int) -> np.ndarray:
    """(frames, P) float32: the walk cycle (`WALK_CYCLE_FRAMES` frames long) repeated."""
    from pipeline.sources.demo.poses import walk_cycle

    cycle = walk_cycle(model, WALK_CYCLE_FRAMES).poses
    return np.ascontiguousarray(cycle[np.arange(frames) % len(cycle)], np.float32)


def random_motion(model: AnnyBody, frames: int, seed: int) -> np.ndarray:
    """(frames, P) float32: seeded key poses (`random_poses`, the demo's joint limits and collision checks) at
    frames 0, K, 2K, ... (K = `RANDOM_KEY_EVERY`), each bone slerped and the root translation interpolated linearly
    between them. The in-between poses are not re-checked against the limits (a slerp of two valid rotations of one
    bone stays between them)."""
    from scipy.spatial.transform import Rotation, Slerp

    from pipeline.sources.demo.poses import random_poses

    n_keys = (frames - 1) // RANDOM_KEY_EVERY + 2
    keys = random_poses(model, n_keys, seed).astype(np.float64)
    t_keys = np.arange(n_keys, dtype=np.float64) * RANDOM_KEY_EVERY
    t = np.arange(frames, dtype=np.float64)
    rot, trans = model.split_pose(keys)  # (K, J, 3), (K, 3)
    out = np.empty((frames, model.pose_dim), np.float64)
    for j in range(rot.shape[1]):
        out[:, 3 * j : 3 * j + 3] = Slerp(t_keys, Rotation.from_rotvec(rot[:, j]))(t).as_rotvec()
    for c in range(3):
        out[:, model.pose_dim - 3 + c] = np.interp(t, t_keys, trans[:, c])
    return out.astype(np.float32)


# ------------------------------------------------------------------------------------------------------ AMASS (SMPL-X)

_SPLIT = (("root_orient", 3), ("pose_body", 63), ("pose_jaw", 3), ("pose_eye", 6), ("pose_hand", 90))


def read_amass_motion(path: Path | str) -> Motion:
    """An AMASS-style SMPL-X motion (see the module docstring) → `Motion` of (n, 168) float32 blocks: 55 × 3
    axis-angles in SMPL-X joint order, then the root translation."""
    p = Path(path)
    if not p.is_file():
        raise FreeclothError(f"{p}: motion file not found")
    members = _npz_members(p)
    fields: dict[str, _Member] = {}
    if "poses" in members:
        m = _member(p, members, "poses")
        if len(m.shape) != 2 or m.shape[1] not in (165, 156) or m.dtype.kind != "f" or m.shape[0] < 1:
            raise FreeclothError(f"{p}: poses: expected (T, 165) (SMPL-X) or (T, 156) (SMPL-H) float, got {m.shape}")
        fields["poses"] = m
    elif "root_orient" in members and "pose_body" in members:
        for key, width in _SPLIT:
            if key in members:
                fields[key] = _member(p, members, key)
                if fields[key].shape[1:] != (width,) or fields[key].dtype.kind != "f":
                    raise FreeclothError(f"{p}: {key}: expected (T, {width}) float, got {fields[key].shape}")
    else:
        raise FreeclothError(f"{p}: poses: missing (expected 'poses' (T, 165) or 'root_orient' + 'pose_body')")
    if "trans" in members:
        fields["trans"] = _member(p, members, "trans")
        if fields["trans"].shape[1:] != (3,) or fields["trans"].dtype.kind != "f":
            raise FreeclothError(f"{p}: trans: expected (T, 3) float, got {fields['trans'].shape}")
    lengths = {k: m.shape[0] for k, m in fields.items()}
    if len(set(lengths.values())) != 1:
        raise FreeclothError(f"{p}: frames: the arrays disagree in length ({lengths})")
    n = next(iter(lengths.values()))
    fps = _scalar(p, members, ("mocap_frame_rate", "mocap_framerate", "fps"), DEFAULT_FPS)

    def read(chunk: int) -> Iterator[np.ndarray]:
        streams = {k: _checked(npy_rows(m, chunk), p, k) for k, m in fields.items()}
        for _ in range(0, n, chunk):
            blocks = {k: next(it) for k, it in streams.items()}
            yield _smplx_vectors(blocks, len(next(iter(blocks.values()))))

    return Motion(p.stem, n, fps, f"{p} (AMASS-style SMPL-X)", read)


def _smplx_vectors(blocks: dict[str, np.ndarray], n: int) -> np.ndarray:
    """(n, 168) float32 SMPL-X pose vectors from one block of each field."""
    out = np.zeros((n, 168), np.float32)
    if "poses" in blocks:
        q = blocks["poses"]
        if q.shape[1] == 165:
            out[:, :165] = q
        else:  # SMPL-H: root + 21 body joints, then 15 + 15 hand joints (SMPL-X joints 25-54)
            out[:, :66] = q[:, :66]
            out[:, 75:165] = q[:, 66:156]
    else:
        out[:, 0:3] = blocks["root_orient"]
        out[:, 3:66] = blocks["pose_body"]
        for key, start in (("pose_jaw", 66), ("pose_eye", 69), ("pose_hand", 75)):
            if key in blocks:
                out[:, start : start + blocks[key].shape[1]] = blocks[key]
    if "trans" in blocks:
        out[:, 165:] = blocks["trans"]
    return out
