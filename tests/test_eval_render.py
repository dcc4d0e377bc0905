"""model.eval.cameras, model.eval.render: views, z-buffered splatting, agreement with ray-cast mesh normal maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from model.eval.cameras import VIEWS, OrthographicCamera, PinholeCamera, canonical_rotation, view_rotation
from model.eval.render import RenderResult, auto_point_radius, normal_to_rgb, render_mesh_normals, render_points
from pipeline.body.geometry import sample_surface

# Agreement bounds between the splatted point cloud and the ray-cast mesh of the same surface, in [-1, 1] normal units
# (per-pixel ‖n_points - n_mesh‖², mean over pixels covered in both) and coverage IoU. Measured at 256²:
# sphere MSE ≈ 1.1e-3 (ortho) / 3.1e-3 (pinhole), IoU ≈ 0.966; plane MSE ≈ 1e-14, IoU ≈ 0.965.
SPHERE_MSE_MAX = 6e-3
SPHERE_IOU_MIN = 0.95
PLANE_MSE_MAX = 1e-6
PLANE_IOU_MIN = 0.95


def _sphere_points(n: int, radius: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True)
    return d * radius, d


def _compare(points: RenderResult, mesh: RenderResult) -> tuple[float, float]:
    both = points.mask & mesh.mask
    mse = float((points.normal - mesh.normal)[both].square().sum(-1).mean())
    iou = float(both.sum()) / float((points.mask | mesh.mask).sum())
    return mse, iou


def _blob(n: int = 4000, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """An asymmetric cloud (ellipsoid shifted off-axis) with outward normals."""
    p, d = _sphere_points(n, 1.0, seed)
    scale = torch.tensor([0.25, 0.4, 0.15])
    pts = p * scale + torch.tensor([0.07, -0.05, 0.03])
    nrm = torch.nn.functional.normalize(d / scale, dim=1)
    return pts, nrm


# ----------------------------------------------------------------------------------------------------------- frames


@pytest.mark.parametrize("up_axis", ["y", "z"])
@pytest.mark.parametrize("view", [*VIEWS, 37.5])
def test_views_are_proper_rotations(view: str | float, up_axis: str) -> None:
    r = view_rotation(view, up_axis)  # type: ignore[arg-type]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    for cam in (PinholeCamera.resynth(64, up_axis=up_axis), OrthographicCamera.create(resolution=64, up_axis=up_axis)):  # type: ignore[arg-type]
        m, _ = cam.world_to_camera(view)
        assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-12)
        assert np.linalg.det(cam.normal_rotation(view)) == pytest.approx(1.0, abs=1e-12)


def test_canonical_rotation_maps_anny_to_resynth_frame() -> None:
    a = canonical_rotation("z")
    assert np.allclose(a @ [0, 0, 1], [0, 1, 0])  # Z up -> Y up
    assert np.allclose(a @ [0, -1, 0], [0, 0, 1])  # faces -Y -> faces +Z
    assert np.allclose(a @ [1, 0, 0], [1, 0, 0])  # left stays +X
    assert np.allclose(canonical_rotation("y"), np.eye(3))


def test_resynth_camera_preset() -> None:
    cam = PinholeCamera.resynth()
    assert (cam.width, cam.height, cam.fx, cam.cx, cam.cy) == (1024, 1024, 1200.0, 511.5, 511.5)
    assert cam.translation == (-0.029, 0.056, 2.739)
    # The world point in front of the camera centre projects to the principal point at depth t_z.
    m, b = cam.world_to_camera("front")
    pc = torch.tensor(m @ [0.029, 0.056, 0.0] + b)[None]
    uv, ok = cam.project(pc)
    assert bool(ok[0]) and torch.allclose(uv[0], torch.tensor([511.5, 511.5], dtype=uv.dtype))
    assert float(pc[0, 2]) == pytest.approx(2.739)
    half = PinholeCamera.resynth(512)
    assert (half.fx, half.cx) == (600.0, 255.5)
    assert cam.with_resolution(512) == half


@pytest.mark.parametrize("up_axis", ["y", "z"])
@pytest.mark.parametrize("ortho", [False, True])
def test_back_is_front_of_cloud_rotated_180(up_axis: str, ortho: bool) -> None:
    pts, nrm = _blob()
    cam = (
        OrthographicCamera.create(extent=1.2, resolution=96, up_axis=up_axis)  # type: ignore[arg-type]
        if ortho
        else PinholeCamera.resynth(128, up_axis=up_axis)  # type: ignore[arg-type]
    )
    # 180° about the object's vertical axis (through the origin = the views' pivot).
    rot = torch.diag(torch.tensor([-1.0, 1.0, -1.0] if up_axis == "y" else [-1.0, -1.0, 1.0]))
    back = render_points(pts, nrm, cam, "back", radius=2.0)
    front_rot = render_points(pts @ rot.T, nrm @ rot.T, cam, "front", radius=2.0)
    assert back.mask.any()
    assert torch.equal(back.mask, front_rot.mask)
    assert torch.equal(back.index, front_rot.index)
    assert torch.allclose(back.normal, front_rot.normal, atol=1e-6)
    assert torch.allclose(back.depth[back.mask], front_rot.depth[back.mask], atol=1e-6)
    # ... and back differs from front (the blob is not symmetric).
    front = render_points(pts, nrm, cam, "front", radius=2.0)
    assert not torch.equal(front.index, back.index)


def _patch(centre: list[float], normal: list[float], n: int = 2000, size: float = 0.1, seed: int = 0):
    """Points on a small square patch through `centre` with unit `normal`."""
    nrm = torch.tensor(normal, dtype=torch.float32)
    a = torch.linalg.svd(nrm[None])[2][1:]  # two tangents (2, 3)
    g = torch.Generator().manual_seed(seed)
    uv = (torch.rand(n, 2, generator=g) - 0.5) * size
    return torch.tensor(centre) + uv @ a, nrm.expand(n, 3).clone()


@pytest.mark.parametrize("up_axis", ["y", "z"])
def test_which_side_each_view_sees(up_axis: str) -> None:
    # Four patches, each facing outwards along one horizontal object axis (object frame of the convention).
    a = canonical_rotation(up_axis)  # type: ignore[arg-type]
    front_dir = a.T @ [0, 0, 1]  # +Z (ReSynth) or -Y (anny)
    left_dir = np.array([1.0, 0.0, 0.0])  # the body's left is +X in both conventions
    dirs = {"front": front_dir, "back": -front_dir, "left": left_dir, "right": -left_dir}
    parts = [_patch(list(0.3 * d), list(d), seed=i) for i, d in enumerate(dirs.values())]
    pts = torch.cat([p for p, _ in parts])
    nrm = torch.cat([n for _, n in parts])
    owner = torch.arange(4).repeat_interleave(2000)
    cam = OrthographicCamera.create(extent=1.0, resolution=64, up_axis=up_axis)  # type: ignore[arg-type]
    for i, view in enumerate(dirs):
        out = render_points(pts, nrm, cam, view, radius=1.5, colors=owner, fill=-1)
        assert out.colors is not None
        seen = out.colors[out.mask]
        counts = torch.bincount(seen, minlength=4)
        assert int(counts.argmax()) == i, (view, counts)
        # The patch faces the viewer: view-frame normal (0, 0, 1), colour (128, 128, 255).
        facing = out.normal[out.colors == i]
        assert torch.allclose(facing, torch.tensor([0.0, 0.0, 1.0]), atol=1e-5)
        assert torch.equal(out.rgb()[out.colors == i][0], torch.tensor([128, 128, 255], dtype=torch.uint8))
    # Image placement: in the front view the body's left (+X) is on the image right; up is the image top.
    up = a.T @ [0, 1, 0]
    marks = torch.tensor(np.stack([0.3 * left_dir, 0.3 * up]), dtype=torch.float32)
    uv, _ = cam.project(torch.tensor(np.stack([cam.world_to_camera("front")[0] @ p for p in marks.numpy()])))
    assert uv[0, 0] > (cam.width - 1) / 2 and uv[1, 1] < (cam.height - 1) / 2


# ----------------------------------------------------------------------------------------------------------- z-buffer


def test_zbuffer_nearest_wins_and_ties_go_to_lower_id() -> None:
    cam = OrthographicCamera.create(extent=1.0, resolution=32, up_axis="y")
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.2], [0.3, 0.0, 0.1], [0.3, 0.0, 0.1]])
    nrm = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    out = render_points(pts, nrm, cam, "front", radius=0.4)
    centre = (cam.height - 1) / 2
    row = round(centre - 0.0 / cam.pixel_size)  # y = 0
    col0 = round(centre + 0.0 / cam.pixel_size)
    col2 = round(centre + 0.3 / cam.pixel_size)
    assert int(out.index[row, col0]) == 1  # z = 0.2 is nearer to the camera at +Z than z = 0
    assert torch.allclose(out.normal[row, col0], torch.tensor([0.0, 1.0, 0.0]))
    assert float(out.depth[row, col0]) == pytest.approx(cam.distance - 0.2, abs=1e-5)
    assert int(out.index[row, col2]) == 2  # exact tie: the lower id wins
    assert int(out.mask.sum()) == 2 and int((out.index >= 0).sum()) == 2
    assert torch.isinf(out.depth[~out.mask]).all() and (out.normal[~out.mask] == 0).all()


def test_disk_radius_and_per_point_radius() -> None:
    cam = OrthographicCamera.create(extent=1.0, resolution=65, up_axis="y")
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.2, 0.0]])  # both on pixel centres (0.2 m = 13 px)
    nrm = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    for r, expect in [(0.3, 1), (1.0, 5), (2.0, 13), (3.0, 29)]:  # pixel centres within r of a pixel centre
        out = render_points(pts[:1], nrm[:1], cam, radius=r)
        assert int(out.mask.sum()) == expect, r
    out = render_points(pts, nrm, cam, radius=torch.tensor([1.0, 3.0]))
    assert int((out.index == 0).sum()) == 5 and int((out.index == 1).sum()) == 29
    with pytest.raises(ValueError, match="radius"):
        render_points(pts, nrm, cam, radius=torch.tensor([1.0, 2.0, 3.0]))


def test_rgb_convention_and_background() -> None:
    n = torch.tensor([[[0.0, 0.0, 1.0], [1.0, -1.0, 0.0], [0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, False]])
    rgb = normal_to_rgb(n, mask, background=(7, 8, 9))
    assert rgb.dtype == torch.uint8
    assert rgb[0, 0].tolist() == [128, 128, 255]
    assert rgb[0, 1].tolist() == [255, 0, 128]
    assert rgb[0, 2].tolist() == [7, 8, 9]


def test_views_batch_and_labels() -> None:
    pts, nrm = _blob(3000)
    cam = PinholeCamera.resynth(96)
    labels = torch.arange(pts.shape[0]) % 3
    out = render_points(pts, nrm, cam, VIEWS, radius=2.0, colors=labels, fill=-1)
    assert out.normal.shape == (4, 96, 96, 3) and out.mask.shape == (4, 96, 96) and out.colors is not None
    assert out.colors.shape == (4, 96, 96)
    assert torch.equal(out.colors[out.mask], labels[out.index[out.mask]])
    assert (out.colors[~out.mask] == -1).all()
    one = render_points(pts, nrm, cam, "left", radius=2.0)
    assert torch.equal(one.index, out.index[2])


def test_cull_backfaces_removes_bleed_through() -> None:
    cam = OrthographicCamera.create(extent=1.0, resolution=128, up_axis="y")
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    gt = render_mesh_normals(mesh.vertices, mesh.faces, cam)
    pts, nrm = _sphere_points(20000, 0.3)
    r = 0.8 * auto_point_radius(pts, cam)  # deliberately a little small: holes between front disks
    plain = render_points(pts, nrm, cam, radius=r)
    culled = render_points(pts, nrm, cam, radius=r, cull_backfaces=True)
    back_plain = int((plain.normal[..., 2] < 0).sum())
    assert back_plain > 0  # back-facing points show through the gaps...
    assert int((culled.normal[..., 2] < 0).sum()) == 0  # ... and culling removes them
    assert _compare(culled, gt)[0] < _compare(plain, gt)[0]


# ----------------------------------------------------------------------------------------------------------- vs mesh


@pytest.mark.parametrize("ortho", [True, False])
def test_sphere_points_match_raycast_mesh(ortho: bool) -> None:
    radius = 0.3 if ortho else 0.5
    cam = OrthographicCamera.create(extent=1.0, resolution=256, up_axis="y") if ortho else PinholeCamera.resynth(256)
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=radius)
    gt = render_mesh_normals(mesh.vertices, mesh.faces, cam, "front")
    assert gt.mask.any()
    pts, nrm = _sphere_points(100_000, radius)
    r = auto_point_radius(pts, cam)
    assert 0.5 < r < 3.0
    out = render_points(pts, nrm, cam, "front", radius="auto")
    mse, iou = _compare(out, gt)
    assert mse < SPHERE_MSE_MAX, mse
    assert iou > SPHERE_IOU_MIN, iou
    # Depth: a disk is flat at its point's depth, so it deviates from the curved surface near the silhouette only.
    both = out.mask & gt.mask
    assert float((out.depth - gt.depth)[both].abs().median()) < 0.02 * radius


@pytest.mark.parametrize("up_axis", ["y", "z"])
def test_tilted_plane_points_match_raycast_mesh(up_axis: str) -> None:
    rng = np.random.default_rng(0)
    rot = trimesh.transformations.rotation_matrix(0.6, [1.0, 0.4, 0.2])[:3, :3]
    quad = np.array([[-0.3, -0.3, 0.0], [0.3, -0.3, 0.0], [0.3, 0.3, 0.0], [-0.3, 0.3, 0.0]]) @ rot.T
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    if up_axis == "z":  # make the plane face the anny front (-Y) roughly
        quad = quad @ canonical_rotation("z")
    samples = sample_surface(quad, faces, 60_000, rng)
    cam = PinholeCamera.resynth(256, up_axis=up_axis)  # type: ignore[arg-type]
    for view in ("front", 20.0):
        gt = render_mesh_normals(quad, faces, cam, view, smooth=False)
        out = render_points(samples.points, samples.normals, cam, view, radius="auto")
        mse, iou = _compare(out, gt)
        assert mse < PLANE_MSE_MAX, (view, mse)
        assert iou > PLANE_IOU_MIN, (view, iou)
        # Both renderers express the normal in the same view frame; it faces the camera (+z in the view frame).
        assert float(gt.normal[gt.mask][:, 2].mean()) > 0.5
        both = out.mask & gt.mask
        assert float((out.depth - gt.depth)[both].abs().max()) < 0.01


def test_mesh_render_outputs() -> None:
    mesh = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    cam = OrthographicCamera.create(extent=1.0, resolution=50, up_axis="y")
    out = render_mesh_normals(mesh.vertices, mesh.faces, cam, ["front", "right"], smooth=False)
    assert out.normal.shape == (2, 50, 50, 3) and out.index.dtype == torch.int64
    assert torch.allclose(out.normal[out.mask], torch.tensor([0.0, 0.0, 1.0]), atol=1e-6)  # flat faces face camera
    assert (out.index[~out.mask] == -1).all() and torch.isinf(out.depth[~out.mask]).all()
    assert torch.allclose(out.depth[out.mask], torch.tensor(cam.distance - 0.2), atol=1e-5)
    assert int(out.mask[0].sum()) == 20 * 20  # 0.4 m at 0.02 m/px
    obj = render_mesh_normals(mesh.vertices, mesh.faces, cam, "right", smooth=False, normal_frame="object")
    assert torch.allclose(obj.normal[obj.mask], torch.tensor([-1.0, 0.0, 0.0]), atol=1e-6)  # right sees -X
