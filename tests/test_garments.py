"""Procedural garments: spec validation, clearance (exact SDF), no self-intersection, following the legs, the top."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.body.anny import AnnyBody
from pipeline.body.arrays import build_body_arrays
from pipeline.body.geometry import face_normals, sample_surface
from pipeline.body.parts import Part
from pipeline.body.sdf import signed_distance
from pipeline.sources.demo.garments import (
    GarmentRig,
    GarmentSpec,
    LooseGarment,
    build_loose_garment,
    build_top,
    garment_rig,
    top_region,
)
from pipeline.sources.demo.poses import random_poses, walk_cycle

TYPES = ("skirt", "dress", "longdress")


@pytest.fixture(scope="module")
def body_arrays(body_model: AnnyBody) -> dict[str, np.ndarray]:
    return build_body_arrays(body_model)


@pytest.fixture(scope="module")
def rig(body_arrays: dict[str, np.ndarray]) -> GarmentRig:
    return garment_rig(body_arrays)


@pytest.fixture(scope="module")
def posed_frames(body_model: AnnyBody) -> list[np.ndarray]:
    """Posed vertices of 3 walk frames (double support, both swings) and 2 random poses."""
    walk = walk_cycle(body_model, 24).poses[[0, 7, 15]]
    rand = random_poses(body_model, 2, seed=11)
    return [body_model.pose(p).vertices for p in np.concatenate([walk, rand])]


def test_presets_and_validation() -> None:
    specs = {t: GarmentSpec.preset(t) for t in TYPES}
    assert all(s.type == t for t, s in specs.items())
    # From loose to very loose, from short to long.
    assert specs["skirt"].length < specs["dress"].length < specs["longdress"].length
    assert specs["skirt"].flare < specs["dress"].flare < specs["longdress"].flare
    assert specs["skirt"].top == "tshirt" and specs["dress"].top == "bodice"
    with pytest.raises(ValueError, match="unknown garment type 'cape'"):
        GarmentSpec.preset("cape")
    with pytest.raises(ValidationError, match="extra"):
        GarmentSpec.model_validate({**specs["skirt"].model_dump(), "colour": "red"})
    with pytest.raises(ValidationError, match="flare"):
        GarmentSpec.model_validate({**specs["skirt"].model_dump(), "flare": 5.0})
    # A dump round-trips (the lead's manifests override presets field by field).
    assert GarmentSpec.model_validate(specs["dress"].model_dump()) == specs["dress"]


def test_rig_landmarks(rig: GarmentRig) -> None:
    assert rig.z_ankle < rig.z_crotch < rig.z_waist < rig.z_neck
    assert 0.15 < rig.z_waist - rig.z_crotch < 0.5
    assert 0.6 < rig.z_crotch - rig.z_ankle < 1.0
    assert rig.arm_roots[0, 0] > 0.1 and rig.arm_roots[1, 0] < -0.1  # left arm at +X
    assert rig.arm_axes[0, 2] < 0  # the A-pose arms point down and out


@pytest.mark.parametrize("kind", TYPES)
def test_clearance_is_at_least_5mm(kind: str, rig: GarmentRig, posed_frames: list[np.ndarray]) -> None:
    spec = GarmentSpec.preset(kind)
    rng = np.random.default_rng(0)
    for verts in posed_frames:
        g = build_loose_garment(rig, verts, spec)
        assert g.min_construction_clearance >= spec.clearance
        dense = sample_surface(g.vertices, g.faces, 20000, rng).points
        pts = np.concatenate([g.vertices, dense])
        sdf, _ = signed_distance(pts, verts, rig.faces)  # exact, winding-number sign
        assert sdf.min() >= 0.005, sdf.min()


@pytest.mark.parametrize("kind", TYPES)
def test_sheet_is_star_shaped_and_oriented(kind: str, rig: GarmentRig, posed_frames: list[np.ndarray]) -> None:
    spec = GarmentSpec.preset(kind)
    g = build_loose_garment(rig, posed_frames[1], spec)
    r, c = g.rows, g.cols
    assert g.vertices.shape == (r * c + 2 * c, 3) and g.faces.dtype == np.int32
    assert np.all(np.diff(g.z) < 0)  # rows strictly descending
    grid = g.vertices[: r * c].reshape(r, c, 3)
    np.testing.assert_allclose(grid[..., 2], np.broadcast_to(g.z[:, None], (r, c)), atol=1e-5)
    assert g.radii.min() > 0.05 and np.all(g.inner_radii < g.radii[0])
    # Angles around each level's centre increase monotonically with the column (one turn per row).
    d = grid[..., :2] - g.centers[:, None, :]
    ang = np.unwrap(np.arctan2(d[..., 0], -d[..., 1]), axis=1)
    assert np.all(np.diff(ang, axis=1) > 0)
    np.testing.assert_allclose(ang[:, -1] - ang[:, 0], 2 * np.pi * (c - 1) / c, atol=0.05)
    # The hem hangs `length` of the waist-to-ankle height below the waist.
    assert g.z[0] - g.z[-1] == pytest.approx(rig.drop(spec), rel=1e-6)
    # Sheet normals point away from the axis, the waistband's up.
    fn = face_normals(g.vertices, g.faces)
    n_strip = 2 * (r - 1) * c
    cent = g.vertices[g.faces[:n_strip]].mean(axis=1)
    level = np.clip(np.round((g.z[0] - cent[:, 2]) / (g.z[0] - g.z[1])).astype(int), 0, r - 1)
    radial = cent[:, :2] - g.centers[level]
    assert np.all(np.einsum("ij,ij->i", radial, fn[:n_strip, :2]) > 0)
    assert np.all(fn[n_strip:, 2] > 0.99)


def _welded_faces(g: LooseGarment) -> np.ndarray:
    """The garment's faces with the waist row's copy mapped back onto row 0 (one vertex per position)."""
    f = g.faces.astype(np.int64).copy()
    copy0 = (g.rows + 1) * g.cols
    m = f >= copy0
    f[m] -= copy0
    return f


def _edge_crossings(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Number of (edge, triangle) pairs where an edge passes through a triangle it does not touch (embree rays)."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(vertices.astype(np.float64), faces, process=False, validate=False)
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    a, b = vertices[edges[:, 0]].astype(np.float64), vertices[edges[:, 1]].astype(np.float64)
    length = np.linalg.norm(b - a, axis=1)
    loc, ray, tri = RayMeshIntersector(mesh).intersects_location(a, (b - a) / length[:, None], multiple_hits=True)
    t = np.linalg.norm(loc - a[ray], axis=1)
    within = (t > 1e-6) & (t < length[ray] - 1e-6)
    touches = (faces[tri] == edges[ray, 0:1]).any(axis=1) | (faces[tri] == edges[ray, 1:2]).any(axis=1)
    return int(np.count_nonzero(within & ~touches))


@pytest.mark.parametrize("kind", TYPES)
def test_no_self_intersection(kind: str, rig: GarmentRig, posed_frames: list[np.ndarray]) -> None:
    spec = GarmentSpec.preset(kind)
    for verts in (posed_frames[0], posed_frames[3]):
        g = build_loose_garment(rig, verts, spec)
        assert _edge_crossings(g.vertices, _welded_faces(g)) == 0


def test_edge_crossing_check_detects_an_intersection() -> None:
    # Two triangles piercing each other: the check must see it.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5]], np.float32)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    assert _edge_crossings(v, f) > 0


def test_skirt_follows_the_legs(body_model: AnnyBody, rig: GarmentRig) -> None:
    spec = GarmentSpec.preset("skirt")
    rest = build_loose_garment(rig, body_model.canonical_vertices, spec)
    fwd = body_model.pose(body_model.pose_vector({"upperleg01.L": (-0.6, 0, 0), "upperleg01.R": (0.3, 0, 0)}))
    g = build_loose_garment(rig, fwd.vertices, spec)
    low = slice(int(0.6 * g.rows), g.rows)

    def front(gg: LooseGarment) -> np.ndarray:  # column 0 faces the body's front (-Y)
        return gg.vertices[: gg.rows * gg.cols].reshape(gg.rows, gg.cols, 3)[low, 0, 1]

    assert np.all(front(g) < front(rest) - 0.03)  # pushed forward by the left thigh
    # The cloth stays taut from the hips to the thigh that holds it out: below the hips the front profile (y, the
    # front being -Y) never bends inward (a dent would have a negative second difference of the support).
    prof = g.vertices[: g.rows * g.cols].reshape(g.rows, g.cols, 3)[:, 0, 1]
    assert np.all(np.diff(prof[g.rows // 3 : -1], 2) >= -1e-4)
    # The inner thighs are bridged: the point between the thighs is inside the garment.
    thighs = fwd.vertices[np.isin(body_model.vertex_parts, [Part.UPPERLEG_L, Part.UPPERLEG_R])]
    mid = np.median(thighs, axis=0, keepdims=True)
    mid[0, 0] = 0.0
    assert g.contains(mid)[0]


def test_contains_matches_ray_parity(rig: GarmentRig, posed_frames: list[np.ndarray]) -> None:
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    g = build_loose_garment(rig, posed_frames[2], GarmentSpec.preset("dress"))
    strip = g.faces[: 2 * (g.rows - 1) * g.cols]
    mesh = trimesh.Trimesh(g.vertices.astype(np.float64), strip, process=False, validate=False)
    rng = np.random.default_rng(1)
    lo, hi = g.vertices.min(axis=0), g.vertices.max(axis=0)
    pts = rng.uniform(lo, hi, size=(4000, 3))
    inside = g.contains(pts)
    dirs = np.tile([1.0, 0.0, 0.0], (len(pts), 1))
    _, ray, _ = RayMeshIntersector(mesh).intersects_location(pts, dirs, multiple_hits=True)
    parity = np.bincount(ray, minlength=len(pts)) % 2 == 1
    assert inside.mean() > 0.2
    assert np.mean(inside == parity) > 0.995
    # Above the waist and below the hem nothing is inside.
    c = g.centers[0]
    assert not g.contains(np.array([[c[0], c[1], g.z[0] + 0.01], [c[0], c[1], g.z[-1] - 0.01]])).any()
    assert g.contains(np.array([[c[0], c[1], g.z[0] + 0.01]]), margin=0.02)[0]


def test_garment_is_deterministic(rig: GarmentRig, posed_frames: list[np.ndarray]) -> None:
    spec = GarmentSpec.preset("longdress")
    a = build_loose_garment(rig, posed_frames[4], spec)
    b = build_loose_garment(rig, posed_frames[4], spec)
    assert a.vertices.tobytes() == b.vertices.tobytes() and a.faces.tobytes() == b.faces.tobytes()
    other = build_loose_garment(rig, posed_frames[4], spec.model_copy(update={"seed": 3}))
    assert not np.array_equal(a.vertices, other.vertices)  # the seed moves the folds


def test_folds_and_flare_change_the_shape(rig: GarmentRig, body_model: AnnyBody) -> None:
    base = GarmentSpec.preset("dress")
    v = body_model.canonical_vertices
    plain = build_loose_garment(rig, v, base.model_copy(update={"fold_count": 0, "fold_amplitude": 0.0}))
    folded = build_loose_garment(rig, v, base)
    wide = build_loose_garment(rig, v, base.model_copy(update={"flare": 0.6}))
    hem = slice(-3, None)
    ripple = folded.radii[hem] - plain.radii[hem]
    assert ripple.min() >= -1e-9 and ripple.max() > 0.5 * base.fold_amplitude
    # The folds alternate around the hem: about fold_count maxima.
    row = ripple[-1]
    peaks = np.count_nonzero((row > np.roll(row, 1)) & (row >= np.roll(row, -1)) & (row > 0.5 * row.max()))
    assert abs(peaks - base.fold_count) <= 2
    assert wide.radii[-1].mean() > plain.radii[-1].mean() + 0.1


@pytest.mark.parametrize("top", ["tank", "tshirt", "bodice"])
def test_top_lies_on_the_torso(top: str, rig: GarmentRig, body_model: AnnyBody, posed_frames: list[np.ndarray]) -> None:
    spec = GarmentSpec.preset("skirt").model_copy(update={"top": top})
    verts = posed_frames[1]
    t = build_top(rig, verts, spec)
    parts = body_model.vertex_parts
    assert len(t.faces) > 500
    covered = np.unique(rig.faces[t.body_faces])
    assert set(np.unique(parts[covered])) <= {Part.TORSO, Part.ARM_L, Part.ARM_R}
    sdf, _ = signed_distance(t.vertices, verts, rig.faces)
    assert np.median(sdf) == pytest.approx(spec.top_offset, abs=0.002)
    assert np.mean(np.abs(sdf - spec.top_offset) < 0.003) > 0.95
    sleeves = np.isin(parts[covered], [Part.ARM_L, Part.ARM_R]).any()
    assert sleeves == (top == "tshirt")
    # The top reaches below the waist line (tucked under the loose garment) and not up to the head.
    wz = rig.waist_z(spec)
    zc = body_model.canonical_vertices[covered, 2]
    assert zc.min() < wz - 0.03 and zc.max() < rig.z_neck - 0.02


def test_top_regions_nest(rig: GarmentRig) -> None:
    wz = rig.z_waist
    tank, bodice, tshirt = (top_region(rig, t, wz) for t in ("tank", "bodice", "tshirt"))  # type: ignore[arg-type]
    assert not top_region(rig, "none", wz).any()
    assert np.all(tank <= bodice) and tank.sum() < bodice.sum()  # the tank leaves the shoulders bare
    assert tshirt.sum() > bodice.sum()


def test_push_out_restores_the_clearance(
    rig: GarmentRig, posed_frames: list[np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    import pipeline.sources.demo.garments as garments

    real = garments._slice_support

    def shrunk(
        *args: object, **kwargs: object
    ) -> np.ndarray:  # a construction error: the cross-sections 2.2 cm too small
        return real(*args, **kwargs) - 0.022  # type: ignore[arg-type]

    monkeypatch.setattr(garments, "_slice_support", shrunk)
    spec = GarmentSpec.preset("skirt")
    verts = posed_frames[0]
    g0 = build_loose_garment(rig, verts, spec, max_push_rounds=0)
    assert g0.min_construction_clearance < 0  # the garment cuts into the body
    g = build_loose_garment(rig, verts, spec)
    assert g.min_construction_clearance >= spec.clearance
    sdf, _ = signed_distance(g.vertices, verts, rig.faces)
    assert sdf.min() >= spec.clearance
    np.testing.assert_allclose(g.checked_points[: len(g.vertices)], g.vertices)  # measured on what is returned
