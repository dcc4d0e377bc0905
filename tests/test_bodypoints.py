"""UV-raster body points: one point per valid pixel, inside its face; interpolation, transforms and images."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.body.anny import AnnyBody
from pipeline.body.geometry import apply_transforms, face_normals
from pipeline.body.points import (
    BodyPoints,
    interpolate,
    lbs_blend_error,
    pixel_centers_uv,
    point_normals,
    point_transforms,
    rasterize_uv,
    sample_uv_image,
    uv_image,
)


def _square_uvs() -> np.ndarray:
    """Two triangles tiling the unit uv square, sharing the diagonal."""
    return np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], np.float32)


def test_raster_of_a_full_square_covers_every_pixel_once() -> None:
    bp = rasterize_uv(_square_uvs(), 8)
    assert len(bp) == 64 and bp.resolution == 8
    assert len({(r, c) for r, c in bp.pixel}) == 64
    # pixel-major order, and diagonal pixel centres (ties) go to the lowest face id
    np.testing.assert_array_equal(bp.pixel[:, 0] * 8 + bp.pixel[:, 1], np.arange(64))
    diag = np.isclose(bp.bary.min(axis=1), 0.0) & (bp.pixel[:, 0] + bp.pixel[:, 1] == 7)
    assert diag.sum() == 8 and np.all(bp.face[diag] == 0)
    assert bp.face.dtype == np.int32 and bp.bary.dtype == np.float32 and bp.pixel.dtype == np.int32


def test_raster_counts_pixel_centres_inside_a_triangle() -> None:
    uv = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]], np.float32)  # lower-left half
    res = 16
    bp = rasterize_uv(uv, res)
    cu = pixel_centers_uv(np.stack(np.divmod(np.arange(res * res), res), axis=1), res)
    expected = int(((cu[:, 0] + cu[:, 1]) <= 1.0 + 1e-12).sum())
    assert len(bp) == expected
    assert rasterize_uv(np.zeros((1, 3, 2), np.float32), res).face.size == 0  # degenerate: no pixels


def test_anny_body_points(body_model: AnnyBody, body_points: BodyPoints) -> None:
    bp = body_points
    n_d = len(bp)
    print(f"\nN_d (anny, 256^2) = {n_d} over {np.unique(bp.face).size} of {len(body_model.faces)} faces")
    assert 30000 < n_d < 65536
    assert bp.face.min() >= 0 and bp.face.max() < len(body_model.faces)
    assert bp.bary.min() >= 0.0
    np.testing.assert_allclose(bp.bary.sum(axis=1), 1.0, atol=1e-6)
    flat = bp.pixel[:, 0] * 256 + bp.pixel[:, 1]
    assert np.all(np.diff(flat) > 0)  # one point per pixel, pixel-major
    # every valid pixel's point lies inside its face, at the pixel centre in uv
    uv_pt = np.einsum("nk,nkd->nd", bp.bary.astype(np.float64), body_model.corner_uvs[bp.face].astype(np.float64))
    np.testing.assert_allclose(uv_pt, pixel_centers_uv(bp.pixel, 256), atol=2e-6)
    again = rasterize_uv(body_model.corner_uvs, 256)
    for a, b in ((again.face, bp.face), (again.bary, bp.bary), (again.pixel, bp.pixel)):
        np.testing.assert_array_equal(a, b)


def test_pixel_point_round_trip(body_model: AnnyBody, body_points: BodyPoints) -> None:
    bp = body_points
    idx = bp.index_image()
    np.testing.assert_array_equal(idx[bp.pixel[:, 0], bp.pixel[:, 1]], np.arange(len(bp)))
    assert (idx >= 0).sum() == len(bp)
    canon = interpolate(body_model.canonical_vertices, body_model.faces, bp)
    img = uv_image(canon, bp, fill=np.nan)
    assert img.shape == (256, 256, 3) and np.isnan(img[idx < 0]).all()
    np.testing.assert_array_equal(sample_uv_image(img, bp), canon)
    np.testing.assert_array_equal(sample_uv_image(bp.face_image(), bp), bp.face)


def test_points_lie_on_their_faces_with_outward_normals(body_model: AnnyBody, body_points: BodyPoints) -> None:
    v, f, bp = body_model.canonical_vertices, body_model.faces, body_points
    p = interpolate(v, f, bp)
    fn = face_normals(v, f)[bp.face]
    off_plane = np.einsum("ij,ij->i", p - v[f[bp.face, 0]], fn)
    assert np.abs(off_plane).max() < 1e-6
    n = point_normals(v, f, bp)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert (np.einsum("ij,ij->i", n, fn) > 0).mean() > 0.999


def _subtree(parents: np.ndarray, root: int) -> np.ndarray:
    """Bone ids of `root` and all its descendants."""
    inside = np.zeros(len(parents), bool)
    inside[root] = True
    for j in range(len(parents)):  # parents precede their children
        if parents[j] >= 0 and inside[parents[j]]:
            inside[j] = True
    return np.flatnonzero(inside)


def _one_bone_pose(b: AnnyBody, rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate only upperleg01.L (world axis-angle): every bone of its subtree turns by R(rotvec), every other bone
    stays. Returns (the posed vertex transforms (V, 4, 4), a (V,) = each vertex's skin weight on that subtree)."""
    sub = _subtree(b.bone_parents, b.bone_index("upperleg01.L"))
    posed = b.pose(b.pose_vector({"upperleg01.L": rotvec}))
    w = np.where(np.isin(b.skin_indices, sub), b.skin_weights, 0.0).sum(axis=1) / b.skin_weights.sum(axis=1)
    return posed.transforms, w


def test_point_rotation_is_the_lbs_blend_of_the_bone_rotations(body_model: AnnyBody, body_points: BodyPoints) -> None:
    """R_i against an independent computation: with one bone subtree turned by R (scipy), the per-point rotation is
    a R + (1 - a) I, a = the point's barycentric blend of its corners' skin weight on that subtree."""
    b, bp = body_model, body_points
    rotvec = np.array([-0.7, 0.25, 0.1])
    transforms, w = _one_bone_pose(b, rotvec)
    t = point_transforms(transforms, b.faces, bp, b.canonical_vertices)
    assert t.shape == (len(bp), 4, 4) and t.dtype == np.float32
    a = np.einsum("nk,nk->n", bp.bary.astype(np.float64), w[b.faces[bp.face]])
    expected = a[:, None, None] * Rotation.from_rotvec(rotvec).as_matrix() + (1 - a)[:, None, None] * np.eye(3)
    np.testing.assert_allclose(t[:, :3, :3], expected, atol=2e-6)
    # all three regimes are exercised: rigidly on the leg, off it, and blended across the hip
    assert (a > 1 - 1e-6).sum() > 1000 and (a < 1e-6).sum() > 10000 and ((a > 0.05) & (a < 0.95)).sum() > 200
    # the translation correction leaves the rotation the plain blend
    plain = point_transforms(transforms, b.faces, bp)
    np.testing.assert_array_equal(plain[:, :3, :3], t[:, :3, :3])


def test_lbs_blend_error_is_second_order_and_millimetric(body_model: AnnyBody, body_points: BodyPoints) -> None:
    """The plain blend T_i [p_c, 1] misses the posed surface point only where a face's corner transforms differ."""
    b, bp = body_model, body_points
    transforms, w = _one_bone_pose(b, np.array([-0.9, 0.0, 0.0]))
    err = lbs_blend_error(transforms, b.faces, bp, b.canonical_vertices)
    assert err.shape == (len(bp),) and err.dtype == np.float32
    # definition, from the posed mesh: the plain blend applied to p_c vs the barycentric point of the posed vertices
    posed_v = np.einsum("vij,vj->vi", transforms[:, :3, :3], b.canonical_vertices) + transforms[:, :3, 3]
    plain = point_transforms(transforms, b.faces, bp)
    moved = apply_transforms(plain, interpolate(b.canonical_vertices, b.faces, bp))
    np.testing.assert_allclose(err, np.linalg.norm(moved - interpolate(posed_v, b.faces, bp), axis=1), atol=2e-6)
    corner_w = w[b.faces[bp.face]]
    rigid = (corner_w.max(axis=1) - corner_w.min(axis=1)) < 1e-7  # corners share one transform: no error
    assert rigid.sum() > 10000 and err[rigid].max() < 1e-6
    assert 1e-4 < err.max() < 0.02  # across the hip: a mm-scale second-order term, not a gross one
