"""Pose sequences for the demo source, as arrays of the anny body's flat pose vectors.

Three kinds, each given by a small spec (kind, frames, seed):

- ``rest``: the canonical A-pose (zeros), repeated.
- ``walk``: anny's shipped MPFB walk cycle (``anny/data/mpfb2/walkcycles/*.json``, one gait cycle, 9 keys). Its
  FK channels (root, spine, neck, head, clavicles, toes) are converted from the MPFB bones' local axes to the pose
  vector's world axes; its legs are driven by IK helper bones anny lacks, so the feet's targets are turned into world
  ankle targets and reached with an analytic two-bone IK (hip ball joint + knee hinge, pole = forward). Arms stay near
  the A-pose with a small swing opposite to the legs. The cycle is made periodic (in place: the forward progression
  is removed), interpolated with periodic cubic splines and resampled to N frames.
- ``random``: seeded, independent poses within joint limits that suit a skirt (no splits, moderate hip flexion),
  rejected and redrawn when the legs would touch, an arm would reach into the torso, or an arm/hand would come
  within a margin of (or inside) the loose garment's volume.

Pose vector (see ``pipeline.body.anny``): ``pose[3j:3j+3]`` axis-angle of bone j relative to its parent, relative
to the rest A-pose, in world axes, about the bone's rest head; ``pose[-3:]`` root translation. World axes: Z up, the
body faces -Y, its left is +X. Rotations about +X by a negative angle swing a leg/arm forward.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from pipeline.errors import FreeclothError

if TYPE_CHECKING:
    from pipeline.body.anny import AnnyBody
    from pipeline.sources.demo.garments import GarmentSpec

PoseKind = Literal["walk", "random", "rest"]

# Bones the walk's FK channels drive (MPFB name == anny name).
_WALK_FK_BONES = ("root", "spine01", "spine02", "spine03", "spine04", "spine05", "neck01", "head")
_WALK_CLAVICLES = ("clavicle.L", "clavicle.R")
_TOE_ROOTS = ("toe1-1", "toe2-1", "toe3-1", "toe4-1", "toe5-1")
# The MPFB IK targets put each foot ~12 cm medial of its rest position (a catwalk gait on a wider rest stance):
# the lateral part of the hip->ankle offset keeps this fraction of its change from the rest stance.
WALK_LATERAL_SCALE = 0.5
# Arm swing: shoulder flexion = gain x the opposite leg's hip flexion.
WALK_ARM_SWING = 0.35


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
# Rotation helpers (float64)


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """rotvec: (..., 3) axis-angle -> (..., 3, 3) float64."""
    r = np.asarray(rotvec, dtype=np.float64)
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(*r.shape[:-1], 3, 3)


def matrix_to_rotvec(matrix: np.ndarray) -> np.ndarray:
    """matrix: (..., 3, 3) rotations -> (..., 3) float64 axis-angle (angle in [0, pi])."""
    m = np.asarray(matrix, dtype=np.float64)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec().reshape(*m.shape[:-2], 3)


def _axis_rot(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation about a unit axis (3,) by angles (...,) -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    return rotvec_to_matrix(a[..., None] * np.asarray(axis, dtype=np.float64))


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
    rot: dict[str, np.ndarray] = {}

    def track(bone: str, attr: str, detrend: bool = False) -> np.ndarray | None:
        tr = walk.tracks.get((bone, attr))
        return None if tr is None else _sample_periodic(tr, walk.period, t, detrend)

    # FK channels: world-axes deltas, parent-relative, like the pose vector.
    for bone in (*_WALK_FK_BONES, *_WALK_CLAVICLES):
        e = track(bone, "rotation_euler")
        if e is not None:
            rot[bone] = _euler_world(walk, bone, e)
    # The root: in place (forward progression removed, centred over the cycle), scaled to anny's legs.
    root_track = walk.tracks.get(("root", "location"))
    root_loc = np.zeros((n, 3)) if root_track is None else _sample_periodic(root_track, walk.period, t, True)
    root_world = walk.rest_heads["root"] + root_loc @ walk.rest_frames["root"].T
    root_rot = rot.get("root", np.broadcast_to(np.eye(3), (n, 3, 3)))
    # The cycle mean of the root (from a fixed dense sampling, so that it does not depend on `frames`).
    dense = np.linspace(0.0, walk.period, 400, endpoint=False)
    root_mean = (
        walk.rest_heads["root"]
        + (np.zeros(3) if root_track is None else _sample_periodic(root_track, walk.period, dense, True).mean(axis=0))
        @ walk.rest_frames["root"].T
    )

    heads = model.rest_bone_heads.astype(np.float64)
    ids = {name: model.bone_index(name) for name in ("root", "upperleg01.L", "upperleg01.R", "foot.L", "foot.R")}
    mp_leg = np.linalg.norm(walk.rest_heads["foot.L"] - walk.rest_heads["upperleg01.L"])
    an_leg = np.linalg.norm(heads[ids["foot.L"]] - heads[ids["upperleg01.L"]])
    scale = an_leg / mp_leg

    root_t = scale * (root_world - walk.rest_heads["root"])
    # The pelvis oscillates about the rest position sideways and front/back (its height keeps the gait's dip).
    root_t[:, :2] -= scale * (root_mean - walk.rest_heads["root"])[:2]

    # Ankle targets relative to the (moving) hips, in world axes.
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

    # Pose without legs -> posed hips -> ankle targets.
    base = np.zeros((n, model.pose_dim), dtype=np.float64)
    for bone, g in rot.items():
        j = model.bone_index(bone)
        base[:, 3 * j : 3 * j + 3] = matrix_to_rotvec(g)
    base[:, -3:] = root_t
    bones = model.forward_kinematics(base)
    targets = np.zeros((n, 2, 3))
    for s, side in enumerate("LR"):
        jh = ids[f"upperleg01.{side}"]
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
            _axis_rot(np.array([1.0, 0, 0]), -WALK_ARM_SWING * flex[:, 1 - s])
        )
    return WalkCycle(poses.astype(np.float32), targets.astype(np.float32), phase.astype(np.float32))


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
    r_knee = _axis_rot(n_axis, theta)  # (N, 3, 3)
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


# ------------------------------------------------------------------------------------------------------------------
# Random poses


@dataclass(frozen=True)
class JointLimit:
    """Uniform range (radians) of a rotation about a world axis of one bone (mirrored for the right side)."""

    bone: str
    axis: tuple[float, float, float]
    low: float
    high: float


_D = np.pi / 180.0
# Left side (and centre) limits; right-side bones mirror them (x -> -x: rotations about Y and Z change sign).
JOINT_LIMITS: tuple[JointLimit, ...] = (
    JointLimit("root", (0, 0, 1), -20 * _D, 20 * _D),  # turn
    JointLimit("root", (1, 0, 0), -4 * _D, 4 * _D),
    JointLimit("root", (0, 1, 0), -4 * _D, 4 * _D),
    JointLimit("spine04", (1, 0, 0), -5 * _D, 8 * _D),  # bend back (-) / forward (+), per spine bone
    JointLimit("spine03", (1, 0, 0), -5 * _D, 8 * _D),
    JointLimit("spine02", (1, 0, 0), -4 * _D, 6 * _D),
    JointLimit("spine04", (0, 1, 0), -5 * _D, 5 * _D),  # side bend
    JointLimit("spine03", (0, 1, 0), -5 * _D, 5 * _D),
    JointLimit("spine03", (0, 0, 1), -10 * _D, 10 * _D),  # twist
    JointLimit("spine02", (0, 0, 1), -8 * _D, 8 * _D),
    JointLimit("neck01", (1, 0, 0), -12 * _D, 12 * _D),
    JointLimit("head", (0, 0, 1), -25 * _D, 25 * _D),
    JointLimit("upperleg01.L", (1, 0, 0), -45 * _D, 18 * _D),  # hip flexion (-: forward) / extension
    JointLimit("upperleg01.L", (0, 1, 0), -15 * _D, 4 * _D),  # hip abduction (-: outward for the left leg)
    JointLimit("upperleg01.L", (0, 0, 1), -15 * _D, 15 * _D),  # hip rotation
    JointLimit("lowerleg01.L", (1, 0, 0), 0.0, 65 * _D),  # knee flexion
    JointLimit("foot.L", (1, 0, 0), -15 * _D, 20 * _D),
    JointLimit("upperarm01.L", (0, 1, 0), -45 * _D, 15 * _D),  # arm raise (-) / lower (+) from the A-pose
    JointLimit("upperarm01.L", (1, 0, 0), -50 * _D, 30 * _D),  # arm forward (-) / back (+)
    JointLimit("upperarm01.L", (0, 0, 1), -20 * _D, 20 * _D),
    JointLimit("lowerarm01.L", (1, 0, 0), 0.0, 60 * _D),  # elbow flexion (about the elbow's hinge, see below)
)
# Bones whose "(1, 0, 0)" limit is a hinge about their own rest X axis, flexing the way given by `_hinge_axis`.
_HINGES = ("lowerleg01", "lowerarm01")


def _mirror(bone: str) -> str | None:
    if bone.endswith(".L"):
        return bone[:-2] + ".R"
    return None


def _hinge_axis(model: AnnyBody, bone: str) -> np.ndarray:
    """The rest X axis of a hinge bone, signed so that positive angles flex (knee: ankle backward; elbow: the
    wrist towards the shoulder)."""
    j = model.bone_index(bone)
    axis = model.rest_bone_poses[j, :3, 0].astype(np.float64)
    axis /= np.linalg.norm(axis)
    heads = model.rest_bone_heads.astype(np.float64)
    child = int(np.flatnonzero(model.bone_parents == j)[0])
    grandchild = np.flatnonzero(model.bone_parents == child)
    end = heads[int(grandchild[0])] if len(grandchild) else heads[child]
    seg = end - heads[j]
    moved = rotvec_to_matrix(axis * 0.1) @ seg
    if bone.startswith("lowerleg"):
        good = moved[1] > seg[1]
    else:
        parent_head = heads[int(model.bone_parents[model.bone_parents[j]])]
        good = np.linalg.norm(heads[j] + moved - parent_head) < np.linalg.norm(heads[j] + seg - parent_head)
    return axis if good else -axis


# The support leg of a random pose stays nearly straight (it stands on the floor): tighter ranges for its
# (bone, limit index): hip flexion/extension and knee flexion.
SUPPORT_LIMITS: dict[tuple[str, int], tuple[float, float]] = {
    ("upperleg01", 0): (-12 * _D, 8 * _D),
    ("lowerleg01", 0): (0.0, 15 * _D),
}
_FLOOR_BONES = ("foot", "toe1-1", "toe2-1", "toe3-1", "toe4-1", "toe5-1", "toe1-2", "toe3-3", "toe5-3")


def sample_random_pose(model: AnnyBody, rng: np.random.Generator) -> np.ndarray:
    """One pose drawn uniformly within JOINT_LIMITS (each side independently; per bone, the limits' rotations are
    applied in their order), one leg (drawn at random) being the support leg (SUPPORT_LIMITS). The root is then
    lowered or raised so that the lowest foot/toe joint is at its rest height (the body stands on the rest floor).
    -> (pose_dim,) float64."""
    pose = np.zeros(model.pose_dim, dtype=np.float64)
    support = "LR"[int(rng.integers(2))]
    for bone, lims in _bone_limits(model).items():
        g = np.eye(3)
        base, _, side = bone.partition(".")
        for i, (axis, low, high) in enumerate(lims):
            if side == support and (base, i) in SUPPORT_LIMITS:
                low, high = SUPPORT_LIMITS[(base, i)]
            g = _axis_rot(axis, np.asarray(rng.uniform(low, high))) @ g
        j = model.bone_index(bone)
        pose[3 * j : 3 * j + 3] = matrix_to_rotvec(g)
    floor = [model.bone_index(f"{b}.{s}") for b in _FLOOR_BONES for s in "LR"]
    heads = model.rest_bone_heads.astype(np.float64)[floor]
    t = model.forward_kinematics(pose[None])[0, floor]
    posed_z = np.einsum("jk,jk->j", t[:, 2, :3], heads) + t[:, 2, 3]
    pose[-1] = heads[:, 2].min() - posed_z.min()
    return pose


def _bone_limits(model: AnnyBody) -> dict[str, list[tuple[np.ndarray, float, float]]]:
    """Per bone, its limits in the order they are applied: (axis (3,), low, high); right-side bones mirrored."""
    out: dict[str, list[tuple[np.ndarray, float, float]]] = {}
    for lim in JOINT_LIMITS:
        for bone, sign in ((lim.bone, 1.0), (_mirror(lim.bone), -1.0)):
            if bone is None:
                continue
            if bone.split(".")[0] in _HINGES:
                axis = _hinge_axis(model, bone)
            else:
                axis = np.array(lim.axis, dtype=np.float64)
                if sign < 0:
                    axis = axis * np.array([1.0, -1.0, -1.0])
            out.setdefault(bone, []).append((axis, lim.low, lim.high))
    return out


def pose_within_limits(model: AnnyBody, pose: np.ndarray, tol: float = 1e-4) -> bool:
    """Whether a pose lies in the random-pose envelope: every limited bone's rotation decomposes into rotations about
    its limit axes (in the order they are drawn) with each angle within its range, and every other bone is at rest.
    pose: (pose_dim,). The root translation is not checked."""
    rv, _ = model.split_pose(np.asarray(pose, dtype=np.float64))
    limits = _bone_limits(model)
    for j, name in enumerate(model.bone_names):
        r = rv[j]
        if name not in limits:
            if np.linalg.norm(r) > tol:
                return False
            continue
        lims = limits[name]
        if len(lims) == 1:
            axis, low, high = lims[0]
            angle = float(r @ axis)
            if np.linalg.norm(r - angle * axis) > tol or not low - tol <= angle <= high + tol:
                return False
            continue
        # World axes: extrinsic Euler angles in the drawing order (the first limit is applied first).
        letters, signs = [], []
        for axis, _, _ in lims:
            k = int(np.argmax(np.abs(axis)))
            letters.append("xyz"[k])
            signs.append(float(np.sign(axis[k])))
        seq = "".join(letters) + "".join(c for c in "xyz" if c not in letters)
        angles = Rotation.from_rotvec(r).as_euler(seq)
        if np.any(np.abs(angles[len(lims) :]) > tol):
            return False
        for (_, low, high), sign, angle in zip(lims, signs, angles[: len(lims)], strict=True):
            if not low - tol <= sign * angle <= high + tol:
                return False
    return True


@dataclass(frozen=True)
class _BodyChecks:
    """Vertex groups for the random-pose rejection tests."""

    legs_l: np.ndarray
    legs_r: np.ndarray
    arms: np.ndarray
    torso: np.ndarray


def _body_checks(model: AnnyBody, body_arrays: dict[str, np.ndarray]) -> _BodyChecks:
    """Lower legs + feet per side; the distal arms (forearms and hands: farther than 18 cm from the arm's root);
    the trunk (torso and thighs, farther than 12 cm from both arm roots)."""
    from pipeline.body.parts import Part
    from pipeline.sources.demo.garments import garment_rig

    p = model.vertex_parts
    v = model.canonical_vertices
    roots = garment_rig(body_arrays).arm_roots
    d_root = np.min(np.linalg.norm(v[:, None, :] - roots[None], axis=2), axis=1)
    below_knee_l = np.isin(p, [Part.LOWERLEG_L, Part.FOOT_L])
    below_knee_r = np.isin(p, [Part.LOWERLEG_R, Part.FOOT_R])
    arms = (np.isin(p, [Part.ARM_L, Part.ARM_R]) & (d_root > 0.18)) | np.isin(p, [Part.HAND_L, Part.HAND_R])
    torso = np.isin(p, [Part.TORSO, Part.UPPERLEG_L, Part.UPPERLEG_R]) & (d_root > 0.12)
    return _BodyChecks(
        np.flatnonzero(below_knee_l), np.flatnonzero(below_knee_r), np.flatnonzero(arms), np.flatnonzero(torso)
    )


def pose_rejection_reason(
    model: AnnyBody,
    pose: np.ndarray,
    garment: GarmentSpec | None = None,
    body_arrays: dict[str, np.ndarray] | None = None,
    arm_margin: float = 0.03,
) -> str | None:
    """Why a pose is unsuitable for the demo (None if it is fine).

    Checks: the lower legs/feet stay >= 2 cm apart; hands/forearms stay >= 4 cm from the torso and thighs; the
    garment construction reaches its clearance; no forearm or hand vertex comes within `arm_margin` of the loose
    garment's volume (built from `garment`, default the loosest preset, 'longdress', so that the poses suit every
    demo outfit).
    """
    from scipy.spatial import cKDTree

    from pipeline.sources.demo.garments import GarmentSpec, build_loose_garment, garment_rig

    arrays = body_arrays if body_arrays is not None else _arrays_of(model)
    chk = _body_checks(model, arrays)
    verts = model.pose(np.asarray(pose, dtype=np.float32)).vertices
    d_legs, _ = cKDTree(verts[chk.legs_r]).query(verts[chk.legs_l], k=1, distance_upper_bound=0.02)
    if np.isfinite(d_legs).any():
        return "legs touch"
    d_arm, _ = cKDTree(verts[chk.torso]).query(verts[chk.arms], k=1, distance_upper_bound=0.04)
    if np.isfinite(d_arm).any():
        return "arm touches the torso"
    spec = garment if garment is not None else GarmentSpec.preset("longdress")
    rig = garment_rig(arrays)
    g = build_loose_garment(rig, verts, spec)
    if g.min_construction_clearance < spec.clearance:
        return "garment clearance"
    if g.contains(verts[chk.arms], margin=arm_margin).any():
        return "arm in the garment"
    return None


def _arrays_of(model: AnnyBody) -> dict[str, np.ndarray]:
    from pipeline.body.geometry import vertex_normals

    return {
        "canonical_vertices": model.canonical_vertices,
        "faces": model.faces,
        "vertex_parts": model.vertex_parts,
        "vertex_normals": vertex_normals(model.canonical_vertices, model.faces),
    }


def random_poses(
    model: AnnyBody,
    frames: int,
    seed: int,
    garment: GarmentSpec | None = None,
    max_tries: int = 200,
) -> np.ndarray:
    """`frames` independent random poses (each frame has its own seeded stream, so one rejection never shifts the
    others). -> (frames, pose_dim) float32. FreeclothError if a frame finds no valid pose in `max_tries` draws."""
    arrays = _arrays_of(model)
    out = np.zeros((frames, model.pose_dim), dtype=np.float32)
    for i in range(frames):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, i, 0x706F7365]))
        for _ in range(max_tries):
            pose = sample_random_pose(model, rng).astype(np.float32)
            if pose_rejection_reason(model, pose, garment, arrays) is None:
                out[i] = pose
                break
        else:
            raise FreeclothError(f"random poses: no valid pose for frame {i} (seed {seed}) in {max_tries} draws")
    return out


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
