"""The demo's random poses: seeded, independent poses within joint limits that suit a skirt (no splits, moderate hip
flexion), rejected and redrawn when the legs would touch, an arm would reach into the torso, or an arm/hand would come
within a margin of (or inside) the loose garment's volume. Pose-vector conventions: see ``pipeline.sources.demo.poses``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import FreeclothError
from pipeline.sources.demo.rotations import axis_rotation, matrix_to_rotvec, rotvec_to_matrix

if TYPE_CHECKING:
    from pipeline.body.anny import AnnyBody
    from pipeline.sources.demo.garments import GarmentSpec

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
            g = axis_rotation(axis, np.asarray(rng.uniform(low, high))) @ g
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
