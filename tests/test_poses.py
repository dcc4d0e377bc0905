"""Pose sequences: the IK walk cycle, seeded random poses within limits, the rest pose, canonical distance."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.body.anny import AnnyBody
from pipeline.errors import FreeclothError
from pipeline.sources.demo.garments import GarmentSpec
from pipeline.sources.demo.poses import (
    JOINT_LIMITS,
    PoseSequenceSpec,
    ankle_positions,
    canonical_distance,
    load_mpfb_walk,
    matrix_to_rotvec,
    nearest_canonical,
    pose_rejection_reason,
    pose_within_limits,
    random_poses,
    rotvec_to_matrix,
    sequence_poses,
    walk_cycle,
)


@pytest.fixture(scope="module")
def walk(body_model: AnnyBody):
    return walk_cycle(body_model, 24)


def test_mpfb_walk_parses_one_cycle() -> None:
    w = load_mpfb_walk()
    assert w.period == 40.0
    assert ("left_foot_ik", "location") in w.tracks and ("root", "rotation_euler") in w.tracks
    # Blender bone frames are rotations whose Y axis runs head -> tail.
    for name in ("root", "foot.L", "upperleg01.R"):
        r = w.rest_frames[name]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_walk_ik_reaches_ankle_targets(body_model: AnnyBody, walk) -> None:
    assert walk.poses.shape == (24, body_model.pose_dim) and walk.poses.dtype == np.float32
    reached = ankle_positions(body_model, walk.poses)
    err = np.linalg.norm(reached - walk.ankle_targets, axis=-1)
    assert err.max() < 1e-4, err.max()


def test_walk_is_a_plausible_gait(body_model: AnnyBody, walk) -> None:
    rv, trans = body_model.split_pose(walk.poses)
    knee_l = rv[:, body_model.bone_index("lowerleg01.L")]
    knee_r = rv[:, body_model.bone_index("lowerleg01.R")]
    for knee in (knee_l, knee_r):
        angle = np.degrees(np.linalg.norm(knee, axis=1))
        assert angle.max() < 80 and angle.max() - angle.min() > 15  # the knee flexes during the swing
    # The feet alternate: the left ankle is in front when the right one is behind.
    y = walk.ankle_targets[:, :, 1]
    corr = np.corrcoef(y[:, 0], y[:, 1])[0, 1]
    assert corr < -0.5
    stride = y[:, 0].max() - y[:, 0].min()
    assert 0.2 < stride < 0.8
    # In place: the pelvis stays within a few cm of the rest position; the feet stay near the floor.
    assert np.abs(trans).max() < 0.05
    floor = body_model.canonical_vertices[:, 2].min()
    low = body_model.pose_batch(walk.poses).vertices[:, :, 2].min(axis=1)
    assert np.abs(low - floor).max() < 0.05
    # The arms stay near the A-pose.
    for side in "LR":
        arm = rv[:, body_model.bone_index(f"upperarm01.{side}")]
        assert np.degrees(np.linalg.norm(arm, axis=1)).max() < 20


def test_walk_cycle_is_periodic(body_model: AnnyBody) -> None:
    a = walk_cycle(body_model, 10).poses
    b = walk_cycle(body_model, 20).poses
    np.testing.assert_allclose(a, b[::2], atol=1e-5)  # the same cycle, resampled


def test_rotation_helpers_round_trip() -> None:
    rv = np.array([[0.3, -0.2, 0.1], [0.0, 0.0, 0.0], [1.0, 2.0, -0.5]])
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(rv)), rv, atol=1e-12)


def test_random_poses_are_deterministic_and_within_limits(body_model: AnnyBody) -> None:
    a = random_poses(body_model, 4, seed=7)
    b = random_poses(body_model, 4, seed=7)
    c = random_poses(body_model, 4, seed=8)
    assert a.shape == (4, body_model.pose_dim) and a.dtype == np.float32
    assert a.tobytes() == b.tobytes()
    assert not np.allclose(a, c)
    assert len({p.tobytes() for p in a}) == 4  # every frame differs
    for p in a:
        assert pose_within_limits(body_model, p)
    # Every pose stands on the floor and moves limited bones only.
    limited = {lim.bone for lim in JOINT_LIMITS} | {
        lim.bone[:-2] + ".R" for lim in JOINT_LIMITS if lim.bone.endswith(".L")
    }
    rv, trans = body_model.split_pose(a)
    assert np.all(trans[:, :2] == 0) and np.all(np.abs(trans[:, 2]) < 0.1)  # only lowered/raised onto the floor
    floor = body_model.canonical_vertices[:, 2].min()
    lowest = body_model.pose_batch(a).vertices[:, :, 2].min(axis=1)
    assert np.abs(lowest - floor).max() < 0.03
    moved = {body_model.bone_names[j] for j in np.flatnonzero(np.abs(rv).sum(axis=(0, 2)) > 0)}
    assert moved <= limited
    # A longer sequence starts with the same frames (each frame has its own seeded stream).
    np.testing.assert_array_equal(random_poses(body_model, 5, seed=7)[:4], a)


def test_limits_reject_an_out_of_range_pose(body_model: AnnyBody) -> None:
    p = body_model.pose_vector({"upperleg01.L": (-1.5, 0.0, 0.0)})  # 86 degrees of hip flexion
    assert not pose_within_limits(body_model, p)
    assert not pose_within_limits(body_model, body_model.pose_vector({"finger1-1.L": (0.2, 0, 0)}))
    assert pose_within_limits(body_model, body_model.rest_pose())
    # Limits are checked per axis, in the drawing order: 15 degrees of turn with 3 of pitch is fine, 30 is not.
    turn = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(15)]))
    pitch = rotvec_to_matrix(np.array([np.radians(3), 0.0, 0.0]))
    ok = body_model.pose_vector({"root": matrix_to_rotvec(pitch @ turn)})
    assert pose_within_limits(body_model, ok)
    assert not pose_within_limits(body_model, body_model.pose_vector({"root": (0.0, 0.0, np.radians(30))}))
    # The knee only flexes; the right hip abducts to -X (mirrored limits).
    hinge = body_model.rest_bone_poses[body_model.bone_index("lowerleg01.L"), :3, 0]  # the knee's rest X axis
    knee = body_model.pose_vector({"lowerleg01.L": 0.3 * hinge / np.linalg.norm(hinge)})
    assert pose_within_limits(body_model, knee) != pose_within_limits(body_model, -knee)
    assert pose_within_limits(body_model, body_model.pose_vector({"upperleg01.R": (0.0, np.radians(10), 0.0)}))
    assert not pose_within_limits(body_model, body_model.pose_vector({"upperleg01.R": (0.0, np.radians(-10), 0.0)}))


def test_rejection_catches_arms_in_the_skirt_and_touching_legs(body_model: AnnyBody) -> None:
    rest = body_model.rest_pose()
    assert pose_rejection_reason(body_model, rest) is None
    # Arms lowered along the body: the hands hang inside the long dress.
    down = body_model.pose_vector({"upperarm01.L": (0, 0.6, 0), "upperarm01.R": (0, -0.6, 0)})
    assert pose_rejection_reason(body_model, down, GarmentSpec.preset("longdress")) in (
        "arm in the garment",
        "arm touches the torso",
    )
    # Legs crossed.
    crossed = body_model.pose_vector({"upperleg01.L": (0, 0.25, 0), "upperleg01.R": (0, -0.25, 0)})
    assert pose_rejection_reason(body_model, crossed) == "legs touch"


def test_sequences_and_canonical_distance(body_model: AnnyBody, walk) -> None:
    rest = sequence_poses(body_model, PoseSequenceSpec(kind="rest", frames=3))
    assert rest.shape == (3, body_model.pose_dim) and not rest.any()
    assert canonical_distance(rest[0]) == 0.0
    w = sequence_poses(body_model, PoseSequenceSpec(kind="walk", frames=24))
    np.testing.assert_array_equal(w, walk.poses)
    assert min(canonical_distance(p) for p in w) > 0.1
    r = sequence_poses(body_model, PoseSequenceSpec(kind="random", frames=2, seed=3))
    np.testing.assert_array_equal(r, random_poses(body_model, 2, 3))
    mixed = np.concatenate([w[:3], rest[:1], r])
    assert nearest_canonical(mixed) == 3
    # canonical_distance grows with the rotation.
    small = body_model.pose_vector({"upperleg01.L": (-0.1, 0, 0)})
    big = body_model.pose_vector({"upperleg01.L": (-0.4, 0, 0)})
    assert canonical_distance(small) == pytest.approx(0.1, rel=1e-6)
    assert canonical_distance(big) > canonical_distance(small)


def test_unknown_sequence_kind(body_model: AnnyBody) -> None:
    class Spec:
        kind, frames, seed = "dance", 2, 0

    with pytest.raises(FreeclothError, match="unknown kind 'dance'"):
        sequence_poses(body_model, Spec())
