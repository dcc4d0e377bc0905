"""Shared geometry helpers: normals, interpolation, sampling, transforms, orthographic cameras and ray casting."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.body.geometry import (
    apply_rotations,
    apply_transforms,
    barycentric_interpolate,
    face_areas,
    face_normals,
    ortho_camera,
    ray_cast,
    sample_surface,
    vertex_normals,
)


@pytest.fixture(scope="module")
def sphere() -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    return s.vertices.astype(np.float32), s.faces.astype(np.int32)


def _random_rigid(rng: np.random.Generator, n: int) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]
    t = np.zeros((n, 4, 4))
    t[:, :3, :3] = q
    t[:, :3, 3] = rng.normal(size=(n, 3))
    t[:, 3, 3] = 1
    return t.astype(np.float32)


def test_normals_and_areas(sphere: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = sphere
    radial = v / np.linalg.norm(v, axis=1, keepdims=True)
    vn = vertex_normals(v, f)
    assert vn.dtype == np.float32 and vn.shape == v.shape
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1.0, atol=1e-6)
    assert np.einsum("ij,ij->i", vn, radial).min() > 0.999
    fn = face_normals(v, f)
    centres = v[f].mean(axis=1)
    assert np.einsum("ij,ij->i", fn, centres).min() > 0  # outward for this winding
    assert abs(face_areas(v, f).sum() - 4 * np.pi * 0.4**2) < 0.02 * 4 * np.pi * 0.4**2
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0]], np.float32)
    assert face_areas(tri, np.array([[0, 1, 2]]))[0] == pytest.approx(1.0)
    np.testing.assert_allclose(face_normals(tri, np.array([[0, 1, 2]]))[0], [0, 0, 1])


def test_barycentric_interpolation_is_exact_for_linear_fields(sphere: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = sphere
    rng = np.random.default_rng(0)
    face = rng.integers(0, len(f), 500)
    bary = rng.dirichlet([1, 1, 1], 500).astype(np.float32)
    p = barycentric_interpolate(v, f, face, bary)
    a = np.array([[1.0, -2.0, 0.5], [0.3, 0.1, 4.0]], np.float32)
    field = v @ a.T + 1.5  # linear field (V, 2)
    np.testing.assert_allclose(barycentric_interpolate(field, f, face, bary), p @ a.T + 1.5, atol=1e-5)
    corners = barycentric_interpolate(v, f, np.arange(3), np.eye(3, dtype=np.float32))
    np.testing.assert_array_equal(corners, v[f[np.arange(3), np.arange(3)]])


def test_sample_surface_is_seeded_uniform_and_on_the_mesh() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3, 3, 0], [6, 0, 0]], np.float32)
    f = np.array([[0, 1, 2], [3, 5, 4]], np.int32)  # areas 0.5 and 4.5
    s1 = sample_surface(v, f, 20000, np.random.default_rng(7))
    s2 = sample_surface(v, f, 20000, np.random.default_rng(7))
    np.testing.assert_array_equal(s1.points, s2.points)
    assert s1.points.dtype == np.float32 and s1.face.dtype == np.int32
    assert abs((s1.face == 0).mean() - 0.1) < 0.01
    np.testing.assert_allclose(barycentric_interpolate(v, f, s1.face, s1.bary), s1.points, atol=1e-5)
    assert s1.bary.min() >= 0
    np.testing.assert_allclose(np.abs(s1.normals[:, 2]), 1.0)


def test_sample_surface_smooth_normals(sphere: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = sphere
    s = sample_surface(v, f, 2000, np.random.default_rng(1), smooth_normals=True)
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
    radial = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", s.normals, radial).min() > 0.998
    np.testing.assert_allclose(np.linalg.norm(s.points, axis=1), 0.4, atol=0.01)


def test_apply_transforms_and_rotations() -> None:
    rng = np.random.default_rng(2)
    t = _random_rigid(rng, 100)
    p = rng.normal(size=(100, 3)).astype(np.float32)
    homo = np.einsum("nij,nj->ni", t, np.concatenate([p, np.ones((100, 1), np.float32)], axis=1))[:, :3]
    np.testing.assert_allclose(apply_transforms(t, p), homo, atol=1e-5)
    n = rng.normal(size=(100, 3)).astype(np.float32)
    r = apply_rotations(t, n)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(apply_rotations(t, n, unit=False), np.einsum("nij,nj->ni", t[:, :3, :3], n), 1e-5)
    # broadcasting one transform over many points
    np.testing.assert_allclose(apply_transforms(t[0], p), p @ t[0, :3, :3].T + t[0, :3, 3], atol=1e-5)


def test_ortho_camera_mapping_and_orientation() -> None:
    lo, hi = np.array([-0.5, -0.3, -0.9]), np.array([0.5, 0.1, 0.9])
    front = ortho_camera(lo, hi, "front", 200, 120)
    back = ortho_camera(lo, hi, "back", 200, 120)
    rows, cols = np.divmod(np.arange(200 * 120), 120)
    for cam in (front, back):
        c = cam.pixel_centers(rows, cols)
        np.testing.assert_array_equal(cam.project(c), np.stack([rows, cols], axis=1))
        assert c[:, 0].min() >= lo[0] - 0.1 and c[:, 2].max() <= hi[2] + 0.2
    left, up = np.array([[0.3, 0, 0], [0, 0, 0.5]]), np.array([[0, 0, 0]])
    assert front.project(left)[0, 1] > front.project(up)[0, 1]  # body's left (+X) on the image right, front view
    assert back.project(left)[0, 1] < back.project(up)[0, 1]  # and on the image left from the back
    assert front.project(left)[1, 0] < front.project(up)[0, 0]  # +Z is up (smaller row)
    assert front.origin_y < lo[1] and front.direction_y == 1.0
    assert back.origin_y > hi[1] and back.direction_y == -1.0


def test_ray_cast_sphere(sphere: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = sphere
    for view, sign in (("front", -1.0), ("back", 1.0)):
        cam = ortho_camera(v.min(0), v.max(0), view, 96)
        hits = ray_cast(v, f, cam)
        m = hits.mask
        assert hits.face[~m].max() == -1 and hits.face[m].min() >= 0
        pts = hits.points[m]
        assert np.all(np.sign(pts[:, 1]) == sign)  # first hit on the side facing the camera
        assert np.all(np.sign(hits.normal[m][:, 1]) == sign)
        np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 0.4, atol=0.01)
        np.testing.assert_allclose(barycentric_interpolate(v, f, hits.face[m], hits.bary[m]), pts, atol=1e-5)
        rr, cc = np.nonzero(m)
        np.testing.assert_array_equal(cam.project(pts), np.stack([rr, cc], axis=1))
        disc = np.pi * 0.4**2 / cam.pixel_size**2
        assert abs(m.sum() - disc) < 0.05 * disc
