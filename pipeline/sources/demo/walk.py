"""The demo's walk: anny's shipped MPFB walk cycle (``anny/data/mpfb2/walkcycles/*.json``, one gait cycle, 9 keys).

Its FK channels (root, spine, neck, head, clavicles, toes) are converted from the MPFB bones' local axes to the pose
vector's world axes; its legs are driven by IK helper bones anny lacks, so the feet's targets are turned into world
ankle targets and reached with an analytic two-bone IK (hip ball joint + knee hinge, pole = forward). Arms stay near
the A-pose with a small swing opposite to the legs. The cycle is made periodic (in place: the forward progression
is removed), interpolated with periodic cubic splines and resampled to N frames. Pose-vector conventions: see
``pipeline.sources.demo.poses``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from pipeline.errors import FreeclothError
from pipeline.sources.demo.rotations import axis_rotation, matrix_to_rotvec, rotvec_to_matrix

if TYPE_CHECKING:
    from pipeline.body.anny import AnnyBody

# Bones the walk's FK channels drive (MPFB name == anny name).
_WALK_FK_BONES = ("root", "spine01", "spine02", "spine03", "spine04", "spine05", "neck01", "head")
_WALK_CLAVICLES = ("clavicle.L", "clavicle.R")
_TOE_ROOTS = ("toe1-1", "toe2-1", "toe3-1", "toe4-1", "toe5-1")
# The MPFB IK targets put each foot ~12 cm medial of its rest position (a catwalk gait on a wider rest stance):
# the lateral part of the hip->ankle offset keeps this fraction of its change from the rest stance.
WALK_LATERAL_SCALE = 0.5
# Arm swing: shoulder flexion = gain x the opposite leg's hip flexion.
WALK_ARM_SWING = 0.35


def _blender_bone_matrix(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """Blender's rest orientation of a bone (vec_roll_to_mat3): columns = the bone's local X, Y (head -> tail), Z."""
    nor = (tail - head) / np.linalg.norm(tail - head)
    target = np.array([0.0, 1.0, 0.0])
    axis = np.cross(target, nor)
    if axis @ axis > 1e-12:
        theta = np.arccos(np.clip(target @ nor, -1.0, 1.0))
        b = rotvec_to_matrix(axis / np.linalg.norm(axis) * theta)
    else:
        updown = 1.0 if target @ nor > 0 else -1.0
        b = np.diag([updown, updown, 1.0])
    return rotvec_to_matrix(nor * roll) @ b


# ------------------------------------------------------------------------------------------------------------------
# The MPFB walk cycle


def _anny_data_dir() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("anny")
    if spec is None or spec.origin is None:
        raise FreeclothError("anny is not installed: the walk cycle ships with it")
    return Path(spec.origin).parent / "data" / "mpfb2"


def walk_cycle_file() -> Path:
    """The walk cycle shipped with anny (the first ``walkcycles/*.json``)."""
    files = sorted((_anny_data_dir() / "walkcycles").glob("*.json"))
    if not files:
        raise FreeclothError(f"{_anny_data_dir() / 'walkcycles'}: no walk cycle (*.json) found")
    return files[0]


@dataclass(frozen=True)
class _Track:
    """One animated channel: key frames (K,) and values (K, 3)."""

    frames: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class MpfbWalk:
    """The parsed walk: per-bone tracks, the cycle length in frames, the MPFB rest frames of the bones.

    tracks: (bone, attribute) -> _Track with attribute 'location' or 'rotation_euler' (XYZ Euler, bone-local axes);
    rest_heads / rest_frames: bone -> (3,) head and (3, 3) rest orientation (columns = bone axes).
    """

    tracks: dict[tuple[str, str], _Track]
    period: float
    rest_heads: dict[str, np.ndarray]
    rest_frames: dict[str, np.ndarray]


@lru_cache(maxsize=2)
def load_mpfb_walk(path: str | None = None) -> MpfbWalk:
    """Parse an MPFB walk-cycle JSON and the MPFB rig it was made for (``metadata.rig``)."""
    p = Path(path) if path is not None else walk_cycle_file()
    try:
        data = json.loads(p.read_text())
        anim = data["animation_data"]
        rig_name = data["metadata"]["rig"]
    except (OSError, ValueError, KeyError) as e:
        raise FreeclothError(f"{p}: unreadable walk cycle ({e})") from None
    rig_path = _anny_data_dir() / "rigs" / "standard" / f"rig.{rig_name}.json"
    try:
        rig = json.loads(rig_path.read_text())
    except (OSError, ValueError) as e:
        raise FreeclothError(f"{rig_path}: unreadable MPFB rig ({e})") from None
    tracks: dict[tuple[str, str], _Track] = {}
    last = 0
    for bone, keys in anim.items():
        per_attr: dict[str, list[tuple[int, list[float]]]] = {}
        for frame, attrs in keys.items():
            for attr, val in attrs.items():
                per_attr.setdefault(attr, []).append((int(frame), val["values"]))
                last = max(last, int(frame))
        for attr, kv in per_attr.items():
            kv.sort(key=lambda t: t[0])
            tracks[(bone, attr)] = _Track(
                np.array([k for k, _ in kv], dtype=np.float64), np.array([v for _, v in kv], dtype=np.float64)
            )
    heads: dict[str, np.ndarray] = {}
    frames: dict[str, np.ndarray] = {}
    for name, b in rig.items():
        h = np.array(b["head"]["default_position"], dtype=np.float64)
        t = np.array(b["tail"]["default_position"], dtype=np.float64)
        heads[name] = h
        frames[name] = _blender_bone_matrix(h, t, float(b.get("roll", 0.0)))
    return MpfbWalk(tracks, float(last), heads, frames)


def _sample_periodic(track: _Track, period: float, t: np.ndarray, detrend: bool) -> np.ndarray:
    """Periodic cubic interpolation of a track at times t (N,) -> (N, 3).

    With `detrend`, the drift over one cycle (value at the period minus value at 0, e.g. the walk's forward
    progression) is removed linearly first, so the channel is periodic.
    """
    f, v = track.frames, track.values
    if f[-1] < period:  # the cycle's last key is missing: it equals the first one, shifted by the drift (none here)
        f = np.append(f, period)
        v = np.vstack([v, v[:1]])
    if len(f) < 3:
        return np.broadcast_to(v[0], (len(t), 3)).copy()
    v = v.copy()
    if detrend:
        v -= np.outer(f / period, v[-1] - v[0])
    else:
        v[-1] = v[0]
    spline = CubicSpline(f, v, axis=0, bc_type="periodic")
    return np.asarray(spline(np.mod(t, period)))


def _euler_world(walk: MpfbWalk, bone: str, euler: np.ndarray) -> np.ndarray:
    """MPFB pose rotation (XYZ Euler in the bone's rest axes) -> world-axes rotation R E R^T. (N, 3) -> (N, 3, 3)."""
    e = Rotation.from_euler("xyz", euler).as_matrix()
    r = walk.rest_frames[bone]
    return np.einsum("ij,njk,lk->nil", r, e, r)


@dataclass(frozen=True)
class WalkCycle:
    """A resampled walk cycle for one body.

    poses: (N, pose_dim) float32; ankle_targets: (N, 2, 3) float32 world targets of the left/right ankle (the head of
    bone 'foot.L' / 'foot.R') that the leg IK reached; phase: (N,) float32 in [0, 1).
    """

    poses: np.ndarray
    ankle_targets: np.ndarray
    phase: np.ndarray


def walk_cycle(model: AnnyBody, frames: int, walk_path: str | None = None) -> WalkCycle:
    """One gait cycle resampled to `frames` evenly spaced frames, in place (the body does not travel)."""
    if frames < 1:
        raise FreeclothError(f"walk: frames must be >= 1, got {frames}")
    walk = load_mpfb_walk(walk_path)
    phase = np.arange(frames, dtype=np.float64) / frames
    t = phase * walk.period
    n = frames

    def track(bone: str, attr: str, detrend: bool = False) -> np.ndarray | None:
        tr = walk.tracks.get((bone, attr))
        return None if tr is None else _sample_periodic(tr, walk.period, t, detrend)

    # FK channels: world-axes deltas, parent-relative, like the pose vector.
    rot: dict[str, np.ndarray] = {}
    for bone in (*_WALK_FK_BONES, *_WALK_CLAVICLES):
        e = track(bone, "rotation_euler")
        if e is not None:
            rot[bone] = _euler_world(walk, bone, e)
    root_world, root_t, scale = _walk_root(model, walk, t, n)
    root_rot = rot.get("root", np.broadcast_to(np.eye(3), (n, 3, 3)))
    rel, foot_rot = _ankle_offsets(walk, track, rot, root_world, root_rot, scale, n)

    # Pose without legs -> posed hips -> ankle targets.
    heads = model.rest_bone_heads.astype(np.float64)
    base = np.zeros((n, model.pose_dim), dtype=np.float64)
    for bone, g in rot.items():
        j = model.bone_index(bone)
        base[:, 3 * j : 3 * j + 3] = matrix_to_rotvec(g)
    base[:, -3:] = root_t
    bones = model.forward_kinematics(base)
    targets = np.zeros((n, 2, 3))
    for s, side in enumerate("LR"):
        jh = model.bone_index(f"upperleg01.{side}")
        hip_posed = np.einsum("nij,j->ni", bones[:, jh, :3, :3], heads[jh]) + bones[:, jh, :3, 3]
        targets[:, s] = hip_posed + rel[:, s]

    poses = base.copy()
    flex = np.zeros((n, 2))
    for s, side in enumerate("LR"):
        poses, flex[:, s] = _leg_ik(model, poses, side, targets[:, s], foot_rot[:, s])
    # Small arm swing, opposite to the legs (left arm with the right leg).
    for s, side in enumerate("LR"):
        j = model.bone_index(f"upperarm01.{side}")
        poses[:, 3 * j : 3 * j + 3] = matrix_to_rotvec(
            axis_rotation(np.array([1.0, 0, 0]), -WALK_ARM_SWING * flex[:, 1 - s])
        )
    return WalkCycle(poses.astype(np.float32), targets.astype(np.float32), phase.astype(np.float32))


def _walk_root(model: AnnyBody, walk: MpfbWalk, t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The walk's root at times t (n,): (MPFB world positions (n, 3), anny root translations (n, 3), the MPFB -> anny
    leg-length scale). In place: the forward progression removed, the pelvis oscillating about the rest position
    sideways and front/back (its height keeps the gait's dip)."""
    root_track = walk.tracks.get(("root", "location"))
    root_loc = np.zeros((n, 3)) if root_track is None else _sample_periodic(root_track, walk.period, t, True)
    root_world = walk.rest_heads["root"] + root_loc @ walk.rest_frames["root"].T
    # The cycle mean of the root (from a fixed dense sampling, so that it does not depend on `frames`).
    dense = np.linspace(0.0, walk.period, 400, endpoint=False)
    root_mean = (
        walk.rest_heads["root"]
        + (np.zeros(3) if root_track is None else _sample_periodic(root_track, walk.period, dense, True).mean(axis=0))
        @ walk.rest_frames["root"].T
    )
    heads = model.rest_bone_heads.astype(np.float64)
    mp_leg = np.linalg.norm(walk.rest_heads["foot.L"] - walk.rest_heads["upperleg01.L"])
    an_leg = np.linalg.norm(heads[model.bone_index("foot.L")] - heads[model.bone_index("upperleg01.L")])
    scale = an_leg / mp_leg
    root_t = scale * (root_world - walk.rest_heads["root"])
    root_t[:, :2] -= scale * (root_mean - walk.rest_heads["root"])[:2]
    return root_world, root_t, float(scale)


def _ankle_offsets(
    walk: MpfbWalk,
    track: Callable[..., np.ndarray | None],
    rot: dict[str, np.ndarray],
    root_world: np.ndarray,
    root_rot: np.ndarray,
    scale: float,
    n: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Ankle targets relative to the (moving) hips in world axes, scaled to anny: (n, 2, 3), and the feet's world
    rotations (n, 2, 3, 3), left then right. Also sets the toes' rotations in `rot` (one per side for all toes)."""
    rel = np.zeros((n, 2, 3))
    foot_rot = np.zeros((n, 2, 3, 3))
    for s, (side, ik) in enumerate((("L", "left_foot_ik"), ("R", "right_foot_ik"))):
        foot, hip = f"foot.{side}", f"upperleg01.{side}"
        loc = track(ik, "location", detrend=True)
        loc = np.zeros((n, 3)) if loc is None else loc
        foot_world = walk.rest_heads[foot] + loc @ walk.rest_frames[foot].T
        hip_world = root_world + np.einsum("nij,j->ni", root_rot, walk.rest_heads[hip] - walk.rest_heads["root"])
        r = foot_world - hip_world
        rest_dx = walk.rest_heads[foot][0] - walk.rest_heads[hip][0]
        r[:, 0] = rest_dx + WALK_LATERAL_SCALE * (r[:, 0] - rest_dx)
        rel[:, s] = scale * r
        e = track(ik, "rotation_euler")
        foot_rot[:, s] = np.eye(3) if e is None else _euler_world(walk, foot, e)
        toe = track(f"toe1-1.{side}", "rotation_euler")
        if toe is not None:
            g = _euler_world(walk, f"toe1-1.{side}", toe)
            for name in _TOE_ROOTS:
                rot[f"{name}.{side}"] = g
    return rel, foot_rot


def _leg_ik(
    model: AnnyBody, poses: np.ndarray, side: str, target: np.ndarray, foot_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic two-bone IK for one leg on a batch of poses.

    poses: (N, P) float64 (the leg's bones are overwritten); target: (N, 3) world ankle targets; foot_world: (N, 3, 3)
    desired world rotation of the foot relative to its rest orientation. The knee is a hinge about its rest bone X
    axis (flexion moves the ankle backward); the hip rotation aligns hip->ankle with the target and keeps the knee's
    bending plane facing the pelvis' forward direction. Returns the new poses and the hip flexion angle (N,)
    (positive = thigh forward).
    """
    out = poses.copy()
    heads = model.rest_bone_heads.astype(np.float64)
    j_hip, j_knee = model.bone_index(f"upperleg01.{side}"), model.bone_index(f"lowerleg01.{side}")
    j_foot = model.bone_index(f"foot.{side}")
    h0, k0, a0 = heads[j_hip], heads[j_knee], heads[j_foot]
    a, b = k0 - h0, a0 - k0
    n_axis = model.rest_bone_poses[j_knee, :3, 0].astype(np.float64)
    n_axis /= np.linalg.norm(n_axis)
    # Flexion direction: a small positive rotation must move the ankle backward (+Y).
    if (np.cross(n_axis, b))[1] < 0:
        n_axis = -n_axis
    for jj in (j_hip, j_knee, j_foot, model.bone_index(f"upperleg02.{side}"), model.bone_index(f"lowerleg02.{side}")):
        out[:, 3 * jj : 3 * jj + 3] = 0.0
    bones = model.forward_kinematics(out)
    t_par = bones[:, model.bone_parents[j_hip]]  # the pelvis bone, (N, 4, 4)
    r_par = t_par[:, :3, :3]
    # Target in the parent's rest frame.
    local = np.einsum("nji,nj->ni", r_par, target - t_par[:, :3, 3])
    d_vec = local - h0
    d = np.linalg.norm(d_vec, axis=1)

    an, bn = a @ n_axis, b @ n_axis
    p_coef = a @ b - an * bn
    q_coef = a @ np.cross(n_axis, b)
    c_coef = an * bn
    amp = np.hypot(p_coef, q_coef)
    phi = np.arctan2(q_coef, p_coef)
    s = (d**2 - a @ a - b @ b) / 2.0 - c_coef
    theta = phi + np.arccos(np.clip(s / amp, -1.0, 1.0))
    r_knee = axis_rotation(n_axis, theta)  # (N, 3, 3)
    v = a + np.einsum("nij,j->ni", r_knee, b)  # hip -> ankle in the rest frame

    pole = np.array([0.0, -1.0, 0.0])

    def frame(x: np.ndarray) -> np.ndarray:
        e1 = x / np.linalg.norm(x, axis=-1, keepdims=True)
        e2 = pole - (e1 @ pole)[:, None] * e1
        e2 /= np.linalg.norm(e2, axis=-1, keepdims=True)
        return np.stack([e1, e2, np.cross(e1, e2)], axis=-1)  # columns

    g_hip = frame(d_vec) @ np.swapaxes(frame(v), -1, -2)
    g_foot = np.einsum("nji,njk->nik", np.einsum("nij,njk->nik", r_par, g_hip) @ r_knee, foot_world)
    out[:, 3 * j_hip : 3 * j_hip + 3] = matrix_to_rotvec(g_hip)
    out[:, 3 * j_knee : 3 * j_knee + 3] = theta[:, None] * n_axis
    out[:, 3 * j_foot : 3 * j_foot + 3] = matrix_to_rotvec(g_foot)
    # Hip flexion: forward angle of the thigh in the sagittal plane (world -Y forward).
    thigh = np.einsum("nij,njk,k->ni", r_par, g_hip, a)
    flex = np.arctan2(-thigh[:, 1], -thigh[:, 2]) - np.arctan2(-a[1], -a[2])
    return out, flex


def ankle_positions(model: AnnyBody, poses: np.ndarray) -> np.ndarray:
    """World positions of the left/right ankle (heads of 'foot.L'/'foot.R'). poses: (N, P) -> (N, 2, 3) float64."""
    bones = model.forward_kinematics(np.atleast_2d(poses))
    heads = model.rest_bone_heads.astype(np.float64)
    out = []
    for side in "LR":
        j = model.bone_index(f"foot.{side}")
        out.append(np.einsum("nij,j->ni", bones[:, j, :3, :3], heads[j]) + bones[:, j, :3, 3])
    return np.stack(out, axis=1)
