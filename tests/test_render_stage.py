"""pipeline.stages.render: orthographic front/back ray casting of the scan (hit points, normals, faces, cameras)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.errors import FreeclothError
from pipeline.io import load_npz, save_npz
from pipeline.stages.render import (
    camera_arrays,
    camera_from_arrays,
    frame_cameras,
    normal_image,
    render_views,
    views_from_arrays,
    views_to_arrays,
)

AXES = np.array([0.25, 0.15, 0.8])  # ellipsoid semi-axes (x, y, z)
CENTRE = np.array([0.05, -0.02, 0.1])


@pytest.fixture(scope="module")
def ellipsoid() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=5)
    return (m.vertices * AXES + CENTRE).astype(np.float32), m.faces.astype(np.int32)


@pytest.fixture(scope="module")
def views(ellipsoid: tuple[np.ndarray, np.ndarray]) -> dict:
    v, f = ellipsoid
    return render_views(v, f, resolution=256, margin=0.05)


def _implicit(p: np.ndarray) -> np.ndarray:
    return np.sum(((p - CENTRE) / AXES) ** 2, axis=1)


def test_shapes_and_dtypes(views: dict) -> None:
    assert set(views) == {"front", "back"}
    for view in views.values():
        assert view["normal"].shape == (256, 256, 3) and view["normal"].dtype == np.float32
        assert view["hit"].shape == (256, 256) and view["hit"].dtype == bool
        assert view["point"].shape == (256, 256, 3) and view["point"].dtype == np.float32
        assert view["face"].dtype == np.int32 and view["depth"].dtype == np.float32
        hit = view["hit"]
        assert np.all(view["face"][~hit] == -1) and np.all(view["face"][hit] >= 0)
        assert np.all(np.isinf(view["depth"][~hit])) and np.all(view["depth"][hit] > 0)
        assert np.all(view["point"][~hit] == 0) and np.all(view["normal"][~hit] == 0)


def test_hit_points_lie_on_the_mesh(views: dict, ellipsoid: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = ellipsoid
    for view in views.values():
        hit = view["hit"]
        p = view["point"][hit].astype(np.float64)
        # on the hit face's plane and inside it (barycentric reconstruction)
        tri = v[f[view["face"][hit]]].astype(np.float64)
        recon = np.einsum("kj,kjd->kd", view["bary"][hit].astype(np.float64), tri)
        assert np.abs(recon - p).max() < 1e-5
        assert np.all(view["bary"][hit] >= 0) and np.allclose(view["bary"][hit].sum(axis=1), 1, atol=1e-5)
        # and on the (tessellated) ellipsoid
        assert np.abs(_implicit(p) - 1).max() < 0.01


def test_first_hit_is_the_visible_side(views: dict) -> None:
    front, back = views["front"], views["back"]
    yf = front["point"][front["hit"]][:, 1]
    yb = back["point"][back["hit"]][:, 1]
    assert np.all(yf <= CENTRE[1] + 1e-6) and np.all(yb >= CENTRE[1] - 1e-6)


def test_normals_unit_and_facing_the_camera(views: dict) -> None:
    for view in views.values():
        hit = view["hit"]
        n = view["normal"][hit]
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        direction = camera_arrays(view["camera"])["direction"]
        assert np.all(n @ direction < 0)
        # smooth normals approximate the analytic ellipsoid normals
        p = view["point"][hit].astype(np.float64)
        g = (p - CENTRE) / AXES**2
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        assert np.median(np.sum(g * n, axis=1)) > 0.999


def test_pixel_world_round_trip(views: dict) -> None:
    for view in views.values():
        cam = view["camera"]
        hit = view["hit"]
        rows, cols = np.nonzero(hit)
        p = view["point"][hit]
        rc = cam.world_to_image(p)
        assert np.abs(rc[:, 0] - (rows + 0.5)).max() < 1e-3
        assert np.abs(rc[:, 1] - (cols + 0.5)).max() < 1e-3
        assert np.array_equal(cam.project(p), np.stack([rows, cols], axis=1))
        origin = cam.pixel_centers(rows, cols)
        a = camera_arrays(cam)
        back_proj = origin + view["depth"][hit][:, None].astype(np.float64) * a["direction"].astype(np.float64)
        assert np.abs(back_proj - p).max() < 1e-5
        # pixel (0, 0) centre and the image axes
        o = cam.pixel_centers(np.array([0, 0, 1]), np.array([0, 1, 0]))
        assert np.allclose(o[0], a["origin"], atol=1e-6)
        assert np.allclose(o[1] - o[0], a["right"] * a["pixel_size"], atol=1e-6)
        assert np.allclose(o[2] - o[0], a["down"] * a["pixel_size"], atol=1e-6)


def test_silhouette_matches_the_analytic_ellipse(views: dict) -> None:
    for view in views.values():
        cam = view["camera"]
        h, w = view["hit"].shape
        rows, cols = np.divmod(np.arange(h * w), w)
        c = cam.pixel_centers(rows, cols)
        inside = (((c[:, 0] - CENTRE[0]) / AXES[0]) ** 2 + ((c[:, 2] - CENTRE[2]) / AXES[2]) ** 2).reshape(h, w)
        sure_in, sure_out = inside < 0.97, inside > 1.0
        assert np.all(view["hit"][sure_in]) and not np.any(view["hit"][sure_out])


def test_front_and_back_share_the_window(views: dict) -> None:
    front, back = views["front"]["camera"], views["back"]["camera"]
    assert front.pixel_size == back.pixel_size and front.center == back.center
    r, c = np.array([10, 128, 200]), np.array([3, 100, 250])
    pf = front.pixel_centers(r, c)
    pb = back.pixel_centers(r, front.width - 1 - c)
    assert np.allclose(pf[:, [0, 2]], pb[:, [0, 2]], atol=1e-9)
    # the hit masks mirror each other for this symmetric-in-y shape
    assert (views["front"]["hit"] == views["back"]["hit"][:, ::-1]).mean() > 0.999


def test_framing_covers_everything_with_margin(ellipsoid: tuple[np.ndarray, np.ndarray]) -> None:
    v, _ = ellipsoid
    cams = frame_cameras(v, resolution=128, margin=0.1)
    for cam in cams.values():
        rc = cam.world_to_image(v)
        assert rc.min() > 0.1 * 128 * 0.8 and rc.max() < 128 - 0.1 * 128 * 0.8


def test_open_sheet_normals_face_the_camera() -> None:
    # a single square sheet seen from both sides: one side sees its back face
    v = np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], dtype=np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    out = render_views(v, f, resolution=32)
    for view in out.values():
        d = camera_arrays(view["camera"])["direction"]
        n = view["normal"][view["hit"]]
        assert view["hit"].sum() > 0.7 * 32 * 32
        assert np.allclose(n @ d, -1.0, atol=1e-6)


def test_npz_round_trip_and_determinism(views: dict, ellipsoid: tuple[np.ndarray, np.ndarray], tmp_path) -> None:
    v, f = ellipsoid
    save_npz(tmp_path / "a.npz", **views_to_arrays(views))
    save_npz(tmp_path / "b.npz", **views_to_arrays(render_views(v, f, resolution=256, margin=0.05)))
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = views_from_arrays(load_npz(tmp_path / "a.npz"))
    for name in views:
        for key in ("normal", "hit", "point", "face", "bary", "depth"):
            assert np.array_equal(back[name][key], views[name][key])
        assert back[name]["camera"] == views[name]["camera"]
        assert camera_from_arrays(camera_arrays(views[name]["camera"])) == views[name]["camera"]
    arrays = load_npz(tmp_path / "a.npz")
    del arrays["front_depth"]
    with pytest.raises(FreeclothError, match="front_depth"):
        views_from_arrays(arrays, source="views.npz")


def test_normal_image(views: dict) -> None:
    view = views["front"]
    img = normal_image(view["normal"], view["hit"], view["camera"])
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert np.all(img[~view["hit"]] == 255)
    # camera space: surfaces facing the viewer are blue-ish (z towards the viewer > 0)
    assert np.median(img[view["hit"]][:, 2]) > 200
    world = normal_image(view["normal"], view["hit"])
    n = view["normal"][view["hit"]]
    assert np.array_equal(world[view["hit"]], np.clip(np.floor(n * 127.5 + 128), 0, 255).astype(np.uint8))


def test_errors() -> None:
    v = np.zeros((3, 3), np.float32)
    with pytest.raises(FreeclothError, match="scan_faces"):
        render_views(v, np.zeros((1, 4), np.int32))
    with pytest.raises(FreeclothError, match="scan_faces"):
        render_views(np.eye(3, dtype=np.float32), np.array([[0, 1, 5]], np.int32), resolution=16)
    with pytest.raises(FreeclothError, match="views"):
        render_views(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]], np.int32), views=("top",))
    with pytest.raises(FreeclothError, match="resolution"):
        render_views(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]], np.int32), resolution=2)
