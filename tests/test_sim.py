"""Simulated garments (newton VBD on the CPU): drives, drape and motion on a small cloth, the per-frame quality
checks, the proof of dynamics, determinism. The first run on a machine compiles warp's kernels into the freecloth
cache (once)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.body.anny import AnnyBody, default_cache_dir
from pipeline.body.arrays import build_body_arrays
from pipeline.errors import FreeclothError
from pipeline.params import SimChecks, SimSpec
from pipeline.sources.demo.cloth_checks import check_quality, cloth_quality, edge_crossings, mesh_edges
from pipeline.sources.demo.garments import GarmentSpec, garment_rig
from pipeline.sources.demo.poses import walk_cycle
from pipeline.sources.demo.simulate import (
    ClothSim,
    closed_garment,
    cloth_rest,
    configure_warp_cache,
    drape,
    hem_rms,
    interpolate_poses,
    run_drive,
    sequence_drive,
)

# A few hundred cloth vertices, 10 solver steps per frame: the production path at a size CI affords.
SMALL = SimSpec(
    columns=32, row_spacing=0.04, substeps=10, drape_s=0.3, blend_s=0.2, walk_period_s=0.6, move_s=0.2, hold_s=0.1
)


@pytest.fixture(scope="module")
def setup(body_model: AnnyBody) -> dict:
    configure_warp_cache(default_cache_dir())
    arrays = build_body_arrays(body_model)
    rig = garment_rig(arrays)
    spec = GarmentSpec.preset("skirt").model_copy(update={"mode": "simulated", "sim": SMALL})
    rp = body_model.rest_pose()
    posed = body_model.pose(rp)
    rest = cloth_rest(rig, posed.vertices, posed.transforms, spec)
    sim = ClothSim(rest, posed.vertices, arrays["faces"], SMALL)
    drape(sim, posed.vertices, rest.pins(posed.transforms), SMALL.drape_s)
    edges = mesh_edges(rest.faces)
    rest_len = np.linalg.norm(rest.vertices[edges[:, 0]] - rest.vertices[edges[:, 1]], axis=1)
    return {
        "arrays": arrays,
        "spec": spec,
        "rest_pose": rp,
        "rest_body": posed.vertices,
        "rest": rest,
        "draped": (sim.positions, sim.velocities),
        "edges": edges,
        "rest_len": rest_len,
    }


def _pose_fn(model: AnnyBody):
    def fn(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = model.pose(p)
        return r.vertices, r.transforms

    return fn


def _run(body_model: AnnyBody, setup: dict, kind: str, kept: np.ndarray) -> np.ndarray:
    sim = ClothSim(setup["rest"], setup["rest_body"], setup["arrays"]["faces"], SMALL)
    sim.set_state(*setup["draped"])
    return run_drive(sim, sequence_drive(kind, kept, setup["rest_pose"], SMALL), _pose_fn(body_model))


@pytest.fixture(scope="module")
def walk_run(body_model: AnnyBody, setup: dict) -> dict:
    walk = walk_cycle(body_model, 4).poses
    return {"poses": walk, "cloth": _run(body_model, setup, "walk", walk)}


def test_sequence_drives(body_model: AnnyBody) -> None:
    rest = body_model.rest_pose()
    walk = walk_cycle(body_model, 6).poses
    d = sequence_drive("walk", walk, rest, SMALL)
    n_blend = round(SMALL.blend_s * SMALL.fps)
    assert len(d.poses) == n_blend + 6 * (SMALL.walk_warmup_cycles + 1)
    np.testing.assert_array_equal(d.poses[d.kept], walk)  # the recorded cycle is the sequence's poses, in order
    np.testing.assert_allclose(d.durations[d.kept], SMALL.walk_period_s / 6)
    np.testing.assert_allclose(d.poses[n_blend - 1], walk[0], atol=1e-6)  # the blend ends at the first gait frame
    rnd = np.stack([walk[1], walk[4]])
    r = sequence_drive("random", rnd, rest, SMALL)
    assert len(r.kept) == 2 and np.all(np.diff(r.kept) > 0)
    np.testing.assert_array_equal(r.poses[r.kept], rnd)
    n_hold = round(SMALL.hold_s * SMALL.fps)
    assert np.all(r.poses[r.kept[0] - n_hold + 1 : r.kept[0] + 1] == walk[1])  # held before it is kept
    s = sequence_drive("rest", np.stack([rest, rest]), rest, SMALL)
    assert len(s.poses) == 2 and list(s.kept) == [0, 1]
    with pytest.raises(FreeclothError, match="kind"):
        sequence_drive("dance", rnd, rest, SMALL)


def test_pose_interpolation_is_a_per_bone_slerp() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    a = np.concatenate([rng.normal(0, 0.8, 6), [0.0, 0.0, 0.0]]).astype(np.float32)
    b = np.concatenate([rng.normal(0, 0.8, 6), [0.1, 0.2, 0.3]]).astype(np.float32)
    out = interpolate_poses(a, b, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(out[0], a, atol=1e-6)
    for j in range(2):  # the end is the same rotation (axis-angle may differ by 2 pi)
        d = Rotation.from_rotvec(out[2, 3 * j : 3 * j + 3]).inv() * Rotation.from_rotvec(b[3 * j : 3 * j + 3])
        assert d.magnitude() < 1e-5
    np.testing.assert_allclose(out[1, 6:], b[6:] / 2, atol=1e-6)
    for j in range(2):  # halfway: the geodesic midpoint, ra * (ra^-1 rb)^(1/2)
        ra, rb = Rotation.from_rotvec(a[3 * j : 3 * j + 3]), Rotation.from_rotvec(b[3 * j : 3 * j + 3])
        half = ra.inv() * Rotation.from_rotvec(out[1, 3 * j : 3 * j + 3])
        assert ((half * half).inv() * (ra.inv() * rb)).magnitude() < 1e-5
        assert abs(half.magnitude() - 0.5 * (ra.inv() * rb).magnitude()) < 1e-5


def test_the_draped_and_walking_cloth_pass_the_checks(body_model: AnnyBody, setup: dict, walk_run: dict) -> None:
    rest, faces = setup["rest"], setup["arrays"]["faces"]
    checks = SimChecks(max_body_crossings=0.02)  # a 4 cm cloth grid: a few long edges cut a curved body
    for i, (pose, cloth) in enumerate(zip(walk_run["poses"], walk_run["cloth"], strict=True)):
        body_v = body_model.pose(pose).vertices
        q = cloth_quality(cloth, rest.faces, setup["rest_len"], setup["edges"], body_v, faces, 0.005)
        check_quality(q, checks, f"walk frame {i}")
        assert q["finite"] == 1 and q["penetrating"] == 0 and q["self_crossings"] == 0
        assert q["stretch_p99"] < 0.1 and q["max_distance"] < 0.4
        # attached: the waist row sits where the LBS of its body vertices puts it
        np.testing.assert_allclose(cloth[rest.pinned], rest.pins(body_model.pose(pose).transforms), atol=1e-4)
    # the cloth hangs under gravity: the draped hem is lower than the rest shape's A-line hem, and it moves
    hem = slice((rest.rows - 1) * rest.cols, rest.rows * rest.cols)
    draped = setup["draped"][0]
    assert draped[hem, 2].mean() < rest.vertices[hem, 2].mean() - 0.005
    assert hem_rms(walk_run["cloth"][0], walk_run["cloth"][2], rest) > 0.005


def test_the_checks_catch_bad_frames(body_model: AnnyBody, setup: dict) -> None:
    rest, faces = setup["rest"], setup["arrays"]["faces"]
    body_v = setup["rest_body"]
    good = setup["draped"][0].copy()

    def quality(cloth: np.ndarray) -> dict:
        return cloth_quality(cloth, rest.faces, setup["rest_len"], setup["edges"], body_v, faces, 0.005)

    check_quality(quality(good), SimChecks(max_body_crossings=0.02), "draped")
    inside = good.copy()
    front = np.arange(5 * rest.cols, 6 * rest.cols)
    inside[front, :2] *= 0.3  # a row pulled into the thighs
    q = quality(inside)
    assert q["penetrating"] >= rest.cols // 2 and q["body_crossings"] > 0
    with pytest.raises(FreeclothError, match=r"frame 7: penetrating"):
        check_quality(q, SimChecks(), "frame 7")
    folded = good.copy()
    folded[front] = good[front + 3 * rest.cols] + np.array([0.0, 0.0, 0.001])  # a row through the cloth below
    assert quality(folded)["self_crossings"] > 0
    stretched = good * np.array([1.0, 1.0, 1.6])
    with pytest.raises(FreeclothError, match="stretch_p99"):
        check_quality(quality(stretched), SimChecks(max_body_crossings=1.0, max_penetrating=1.0), "frame 3")
    nan = good.copy()
    nan[10] = np.nan
    with pytest.raises(FreeclothError, match="frame 9: cloth vertices are not finite"):
        check_quality(quality(nan), SimChecks(), "frame 9")


def test_edge_crossings_against_a_brute_force_count() -> None:
    rng = np.random.default_rng(0)
    v = rng.uniform(-1, 1, (60, 3))
    f = rng.integers(0, 60, (40, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    a, b = rng.uniform(-1, 1, (300, 3)), rng.uniform(-1, 1, (300, 3))

    def hits(p: np.ndarray, q: np.ndarray) -> bool:
        for tri in v[f]:
            n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
            dp, dq = (p - tri[0]) @ n, (q - tri[0]) @ n
            if dp * dq >= 0:
                continue
            x = p + dp / (dp - dq) * (q - p)
            c = [np.cross(tri[(i + 1) % 3] - tri[i], x - tri[i]) @ n for i in range(3)]
            if all(ci >= 0 for ci in c) or all(ci <= 0 for ci in c):
                return True
        return False

    expected = np.array([hits(p, q) for p, q in zip(a, b, strict=True)])
    np.testing.assert_array_equal(edge_crossings(a, b, v, f), expected)


def test_the_same_pose_along_two_motions_gives_two_shapes(body_model: AnnyBody, setup: dict, walk_run: dict) -> None:
    """Dynamics: walk frame 2 reached by walking vs reached from rest by a slow blend: the hem differs; a procedural
    garment is a function of the pose alone (both would be the same mesh)."""
    pose = walk_run["poses"][2]
    slow = _run(body_model, setup, "random", pose[None])  # blend from rest over move_s, hold, keep
    rms = hem_rms(walk_run["cloth"][2], slow[0], setup["rest"])
    print(f"hem RMS, same pose by two motions: {rms * 1000:.1f} mm")
    assert rms > 0.003


def test_a_simulation_is_bit_exact(body_model: AnnyBody, setup: dict, walk_run: dict) -> None:
    again = _run(body_model, setup, "walk", walk_run["poses"])
    np.testing.assert_array_equal(again, walk_run["cloth"])


def test_the_closed_garment_volume(setup: dict) -> None:
    from pipeline.sources.demo.sim_frames import inside_volume

    rest = setup["rest"]
    cv, cf = closed_garment(setup["draped"][0], rest.rows, rest.cols)
    edges = mesh_edges(cf)
    counts = np.bincount(
        np.searchsorted(edges[:, 0] * len(cv) + edges[:, 1], _pairs(cf, len(cv))), minlength=len(edges)
    )
    assert np.all(counts == 2)  # closed: every edge has two faces
    tri = cv[cf].astype(np.float64)
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    assert volume > 0.01  # outward orientation everywhere (a flipped cap would cancel part of it)
    # every directed edge once: consistently oriented
    d = np.concatenate([cf[:, [0, 1]], cf[:, [1, 2]], cf[:, [2, 0]]]).astype(np.int64)
    assert len(np.unique(d[:, 0] * len(cv) + d[:, 1])) == len(d)
    centre = cv[: rest.cols].mean(axis=0) * 0.5 + cv[-rest.cols - 2 : -2].mean(axis=0) * 0.5
    inside = inside_volume(np.stack([centre, centre + np.array([0.0, 0.0, 2.0])]), cv, cf)
    assert inside.tolist() == [True, False]


def _pairs(faces: np.ndarray, n: int) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1).astype(np.int64)
    return e[:, 0] * n + e[:, 1]
