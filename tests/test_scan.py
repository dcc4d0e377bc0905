"""GT scans: the frames stage's per-frame arrays, hidden-surface removal, labels, determinism, the contact sheet."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.body.anny import AnnyBody
from pipeline.body.arrays import build_body_arrays
from pipeline.body.geometry import barycentric_interpolate, face_areas
from pipeline.body.parts import UNCLOTHED_PARTS, Part
from pipeline.body.sdf import signed_distance
from pipeline.io import npz_bytes
from pipeline.sources.demo.garments import GarmentSpec, garment_rig
from pipeline.sources.demo.poses import random_poses, walk_cycle
from pipeline.sources.demo.scan import (
    FRAME_ARRAYS,
    FRAME_KEYS,
    _clip_at_plane,
    build_frame,
    dress_body,
    fast_vertex_normals,
    frames_contact_sheet,
)

TYPES = ("skirt", "dress", "longdress")
N_POINTS = 20000


@pytest.fixture(scope="module")
def body_arrays(body_model: AnnyBody) -> dict[str, np.ndarray]:
    return build_body_arrays(body_model)


@pytest.fixture(scope="module")
def poses(body_model: AnnyBody) -> np.ndarray:
    return np.concatenate([walk_cycle(body_model, 12).poses[[2]], random_poses(body_model, 1, seed=5)])


@pytest.fixture(scope="module")
def frames(body_model: AnnyBody, body_arrays: dict[str, np.ndarray], poses: np.ndarray) -> dict[str, list[dict]]:
    return {
        t: [
            build_frame(body_model, body_arrays, p, GarmentSpec.preset(t), N_POINTS, seed=i)
            for i, p in enumerate(poses)
        ]
        for t in TYPES
    }


def test_frame_arrays_have_the_declared_keys_dtypes_and_shapes(
    body_model: AnnyBody, body_arrays: dict[str, np.ndarray], frames: dict[str, list[dict]]
) -> None:
    n_v, n_bp = len(body_model.canonical_vertices), len(body_arrays["bp_face"])
    for fr in (f for fs in frames.values() for f in fs):
        assert tuple(fr) == FRAME_KEYS
        for k, (dtype, _) in FRAME_ARRAYS.items():
            assert fr[k].dtype == dtype, k
        assert fr["pose"].shape == (body_model.pose_dim,)
        assert fr["posed_vertices"].shape == (n_v, 3) and fr["vertex_transforms"].shape == (n_v, 4, 4)
        assert fr["scan_faces"].shape[1] == 3 and fr["scan_faces"].max() < len(fr["scan_vertices"])
        assert fr["scan_face_label"].shape == (len(fr["scan_faces"]),)
        assert fr["scan_points"].shape == (N_POINTS, 3) and fr["scan_normals"].shape == (N_POINTS, 3)
        assert fr["scan_label"].shape == (N_POINTS,) and fr["bp_gt_label"].shape == (n_bp,)
        assert fr["clearance"].shape == (1,)
        np.testing.assert_allclose(np.linalg.norm(fr["scan_normals"], axis=1), 1.0, atol=1e-4)
        # The posed body is the model's, and T_i maps the canonical vertices onto it.
        v = np.einsum("vij,vj->vi", fr["vertex_transforms"][:, :3, :3], body_model.canonical_vertices)
        np.testing.assert_allclose(v + fr["vertex_transforms"][:, :3, 3], fr["posed_vertices"], atol=1e-5)


def test_build_frame_is_deterministic(
    body_model: AnnyBody, body_arrays: dict[str, np.ndarray], poses: np.ndarray, frames: dict[str, list[dict]]
) -> None:
    spec = GarmentSpec.preset("dress")
    again = build_frame(body_model, body_arrays, poses[1], spec.model_dump(), N_POINTS, seed=1)
    assert npz_bytes(again) == npz_bytes(frames["dress"][1])
    other = build_frame(body_model, body_arrays, poses[1], spec, N_POINTS, seed=2)
    assert not np.array_equal(other["scan_points"], again["scan_points"])
    np.testing.assert_array_equal(other["scan_vertices"], again["scan_vertices"])  # only the sampling changed


def test_clearance(body_model: AnnyBody, frames: dict[str, list[dict]]) -> None:
    for fs in frames.values():
        for fr in fs:
            assert fr["clearance"][0] >= 0.005
            loose = fr["scan_points"][fr["scan_label"] == 2]
            sdf, _ = signed_distance(loose, fr["posed_vertices"], body_model.faces)
            assert sdf.min() >= fr["clearance"][0] - 1e-6


def _outfit(body_model: AnnyBody, body_arrays: dict[str, np.ndarray], fr: dict, kind: str):
    return dress_body(garment_rig(body_arrays), fr["posed_vertices"], GarmentSpec.preset(kind))


def _first_hit(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance along each ray to the first hit (inf where none). (N, 3) -> (N,)."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), faces, process=False, validate=False)
    loc, ray, _ = RayMeshIntersector(mesh).intersects_location(origins, dirs, multiple_hits=False)
    out = np.full(len(origins), np.inf)
    out[ray] = np.linalg.norm(loc - origins[ray], axis=1)
    return out


@pytest.mark.parametrize("kind", TYPES)
def test_scan_has_no_hidden_body_surface(
    kind: str, body_model: AnnyBody, body_arrays: dict[str, np.ndarray], frames: dict[str, list[dict]]
) -> None:
    for fr in frames[kind]:
        outfit = _outfit(body_model, body_arrays, fr, kind)
        pts, nrm, lab = fr["scan_points"], fr["scan_normals"], fr["scan_label"]
        # (a) No skin or top point lies inside the loose garment's volume (shrunk by 1 mm).
        assert not outfit.garment.contains(pts[lab < 2], margin=-0.001).any()
        # (b) Skin that is in the scan is not covered: a ray along its normal meets no cloth within 2 cm.
        cloth_v = np.concatenate([outfit.top.vertices, outfit.garment.vertices])
        cloth_f = np.concatenate([outfit.top.faces, outfit.garment.faces + len(outfit.top.vertices)])
        skin = lab == 0
        hit = _first_hit(cloth_v, cloth_f, pts[skin] + 1e-4 * nrm[skin], nrm[skin])
        assert np.mean(hit < 0.02) < 0.01
        # (c) Skin under the top is not in the scan: body points under it (GT 1) meet the top along their normal,
        # and no scan skin point lies on a covered face (all of them are farther than 3 mm from those faces).
        bp_pos = barycentric_interpolate(
            fr["posed_vertices"], body_model.faces, body_arrays["bp_face"], body_arrays["bp_bary"]
        )
        vn = fast_vertex_normals(fr["posed_vertices"], body_model.faces)
        bp_n = barycentric_interpolate(vn, body_model.faces, body_arrays["bp_face"], body_arrays["bp_bary"])
        bp_n /= np.linalg.norm(bp_n, axis=1, keepdims=True)
        under = fr["bp_gt_label"] == 1
        hit_top = _first_hit(outfit.top.vertices, outfit.top.faces, bp_pos[under] + 1e-4 * bp_n[under], bp_n[under])
        assert np.mean(hit_top < 0.02) > 0.98
        covered_pts = bp_pos[under]
        d, _ = cKDTree(covered_pts).query(pts[skin], k=1)
        assert np.mean(d < 0.003) < 0.005
        # (d) The loose garment hides what it holds: from every body point inside it (GT 2), a horizontal ray away
        # from the garment's axis meets the garment.
        gen = fr["bp_gt_label"] == 2
        g = outfit.garment
        k = np.clip(np.round((g.z[0] - bp_pos[gen, 2]) / (g.z[0] - g.z[1])).astype(int), 0, g.rows - 1)
        out_dir = np.concatenate([bp_pos[gen, :2] - g.centers[k], np.zeros((gen.sum(), 1))], axis=1)
        out_dir /= np.maximum(np.linalg.norm(out_dir, axis=1, keepdims=True), 1e-9)
        assert np.all(np.isfinite(_first_hit(g.vertices, g.faces, bp_pos[gen], out_dir)))


@pytest.mark.parametrize("kind", TYPES)
def test_gt_labels_are_plausible(
    kind: str, body_model: AnnyBody, body_arrays: dict[str, np.ndarray], frames: dict[str, list[dict]]
) -> None:
    bp_part = body_arrays["bp_part"]
    unclothed = np.isin(bp_part, [int(p) for p in UNCLOTHED_PARTS])
    for fr in frames[kind]:
        gt = fr["bp_gt_label"]
        counts = np.bincount(gt, minlength=3)
        assert np.all(counts > 0.05 * len(gt)), counts
        assert np.all(gt[unclothed] == 0)
        assert set(np.unique(bp_part[gt == 1])) <= {Part.TORSO, Part.ARM_L, Part.ARM_R}
        assert set(np.unique(bp_part[gt == 2])) <= {Part.TORSO, *map(Part, (6, 7, 8, 9))}
        # Every uncovered body point (GT 0, not head/hands/feet) is near visible skin in the scan.
        skin_pts = fr["scan_points"][fr["scan_label"] == 0]
        bp_pos = barycentric_interpolate(
            fr["posed_vertices"], body_model.faces, body_arrays["bp_face"], body_arrays["bp_bary"]
        )
        shown = (gt == 0) & ~unclothed
        d, _ = cKDTree(skin_pts).query(bp_pos[shown], k=1)
        assert np.mean(d < 0.02) > 0.99
        # And the scan's labels agree with the regions: all three present.
        assert np.all(np.bincount(fr["scan_label"], minlength=3) > 0.03 * N_POINTS)


def test_looser_garments_cover_more(frames: dict[str, list[dict]]) -> None:
    for i in range(2):
        gen = [np.mean(frames[t][i]["bp_gt_label"] == 2) for t in TYPES]
        loose = [np.mean(frames[t][i]["scan_label"] == 2) for t in TYPES]
        assert gen[0] < gen[1] < gen[2]
        assert loose[0] < loose[1] < loose[2]


def test_scan_normals_point_outward(body_model: AnnyBody, body_arrays: dict[str, np.ndarray], frames) -> None:
    fr = frames["skirt"][0]
    outfit = _outfit(body_model, body_arrays, fr, "skirt")
    pts, nrm, lab = fr["scan_points"], fr["scan_normals"], fr["scan_label"]
    g = outfit.garment
    loose = lab == 2
    k = np.clip(np.round((g.z[0] - pts[loose, 2]) / (g.z[0] - g.z[1])).astype(int), 0, g.rows - 1)
    radial = pts[loose, :2] - g.centers[k]
    band = np.abs(pts[loose, 2] - g.z[0]) < 1e-5  # the waistband faces up
    ok = np.where(band, nrm[loose, 2] > 0.9, np.einsum("ij,ij->i", radial, nrm[loose, :2]) > 0)
    assert ok.mean() > 0.999
    # Skin and top normals agree with the body's outward normal at the nearest body vertex.
    vn = fast_vertex_normals(fr["posed_vertices"], body_model.faces)
    _, j = cKDTree(fr["posed_vertices"]).query(pts[lab < 2], k=1)
    assert np.mean(np.einsum("ij,ij->i", vn[j], nrm[lab < 2]) > 0.5) > 0.99
    # Skin points lie on the body, top points ~top_offset off it.
    sdf, _ = signed_distance(pts[lab < 2], fr["posed_vertices"], body_model.faces)
    assert np.abs(sdf[lab[lab < 2] == 0]).max() < 1e-4
    assert np.median(sdf[lab[lab < 2] == 1]) == pytest.approx(GarmentSpec.preset("skirt").top_offset, abs=0.002)


def test_clip_at_plane_keeps_the_right_part() -> None:
    v = np.array([[0, 0, 0], [1, 0, 1], [0, 1, 1], [2, 0, 0], [3, 0, 0], [2, 1, 2]], np.float32)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    for keep_above in (True, False):
        nv, nf = _clip_at_plane(v, f, 0.5, keep_above)
        z = nv[nf][..., 2]
        assert np.all(z >= 0.5 - 1e-6) if keep_above else np.all(z <= 0.5 + 1e-6)
        assert np.all(face_areas(nv, nf) > 0)
    above, below = (_clip_at_plane(v, f[:1], 0.5, k) for k in (True, False))
    total = face_areas(v, f[:1]).sum()
    assert face_areas(*above).sum() + face_areas(*below).sum() == pytest.approx(total, rel=1e-5)
    assert face_areas(*below).sum() == pytest.approx(total / 4, rel=1e-5)  # similar triangle at half height
    # Orientation is kept.
    n0 = np.cross(v[1] - v[0], v[2] - v[0])
    t = above[0][above[1]]
    assert np.all(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]) @ n0 > 0)


def test_contact_sheet(frames: dict[str, list[dict]]) -> None:
    fs = frames["longdress"]
    img = frames_contact_sheet(fs, height=96)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[0] == 2 * 96 + 4
    front, back = img[:96], img[100:]
    assert (front < 250).any(axis=2).mean() > 0.15  # the body covers a good part of the tile
    assert not np.array_equal(front, back)
    lab = frames_contact_sheet(fs, height=96, color="label")
    assert lab.shape == img.shape and not np.array_equal(lab, img)
    with pytest.raises(ValueError, match="color"):
        frames_contact_sheet(fs, color="depth")
    # Frames without a mesh (e.g. point-cloud sources) are splatted from their points.
    pts_only = [{k: f[k] for k in ("scan_points", "scan_normals", "scan_label")} for f in fs]
    splat = frames_contact_sheet(pts_only, height=96)
    assert splat.shape[0] == img.shape[0] and (splat[:96] < 250).any(axis=2).mean() > 0.05
