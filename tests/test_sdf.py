"""Signed distance (warp, CPU): analytic sphere, the posed body, refits, gradients, speed (printed only)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from pipeline.body import sdf as sdf_mod
from pipeline.body.anny import AnnyBody
from pipeline.body.geometry import vertex_normals
from pipeline.body.sdf import BodySDF, signed_distance

R = 0.5


@pytest.fixture(scope="module")
def sphere() -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=4, radius=R)
    return s.vertices.astype(np.float32), s.faces.astype(np.int32)


def test_sphere_matches_analytic_sdf(sphere: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = sphere
    p = np.random.default_rng(0).uniform(-1, 1, (20000, 3)).astype(np.float32)
    sdf, closest = signed_distance(p, v, f)
    assert sdf.shape == (20000,) and closest.shape == (20000, 3) and sdf.dtype == np.float32
    exact = np.linalg.norm(p, axis=1) - R
    assert np.abs(sdf - exact).max() < 1e-3  # the icosphere's facets sit < 1 mm inside the true sphere
    clear = np.abs(exact) > 2e-3
    assert np.all(np.sign(sdf[clear]) == np.sign(exact[clear]))
    np.testing.assert_allclose(np.linalg.norm(p - closest, axis=1), np.abs(sdf), atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(closest, axis=1), R, atol=1e-3)


def test_refit_when_vertices_move(sphere: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = sphere
    p = np.random.default_rng(1).uniform(-1, 1, (2000, 3)).astype(np.float32)
    base, _ = signed_distance(p, v, f)
    mesh = sdf_mod._cached_mesh(v, f)
    shift = np.array([0.3, -0.2, 0.1], np.float32)
    moved, _ = signed_distance(p + shift, v + shift, f)
    assert sdf_mod._cached_mesh(v + shift, f) is mesh  # refitted in place, not rebuilt
    np.testing.assert_allclose(moved, base, atol=1e-5)


def test_posed_body_inside_outside(body_model: AnnyBody) -> None:
    b = body_model
    pose = b.pose_vector({"upperleg01.L": (-0.6, 0, 0), "lowerleg01.L": (0.8, 0, 0), "upperarm01.R": (0, -0.5, 0)})
    posed = b.pose(pose)
    v, f = posed.vertices, b.faces
    assert posed.bone_transforms is not None
    joints = [b.bone_index(n) for n in ("spine03", "upperleg02.L", "lowerleg02.L", "lowerarm01.R", "neck02")]
    heads = np.einsum("jik,jk->ji", posed.bone_transforms[joints, :3, :3], b.rest_bone_heads[joints])
    heads += posed.bone_transforms[joints, :3, 3]
    n = vertex_normals(v, f)
    rng = np.random.default_rng(3)
    sel = rng.choice(len(v), 300, replace=False)
    outside = np.concatenate([v.min(0) - 0.3, v.max(0) + 0.3])[None].reshape(2, 3)
    sdf_in, _ = signed_distance(heads, v, f)
    assert np.all(sdf_in < -0.01)
    sdf_out, _ = signed_distance(outside, v, f)
    assert np.all(sdf_out > 0.2)
    s_plus, _ = signed_distance(v[sel] + 0.002 * n[sel], v, f)
    s_minus, _ = signed_distance(v[sel] - 0.002 * n[sel], v, f)
    assert (s_plus > 0).mean() > 0.98 and (s_minus < 0).mean() > 0.98
    # against brute force (distance) and trimesh's ray-parity containment (sign) on a few points
    q = rng.uniform(v.min(0), v.max(0), (150, 3)).astype(np.float32)
    ours, closest = signed_distance(q, v, f)
    ref = np.array([_brute_distance(x, v.astype(np.float64)[f]) for x in q.astype(np.float64)])
    np.testing.assert_allclose(np.abs(ours), ref, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(q - closest, axis=1), ref, atol=1e-5)
    inside = trimesh.Trimesh(v, f, process=False).contains(q)
    clear = ref > 1e-3
    np.testing.assert_array_equal((ours < 0)[clear], inside[clear])
    assert inside.any() and (~inside).any()


def _brute_distance(p: np.ndarray, tri: np.ndarray) -> float:
    """Distance from p (3,) to the nearest of the triangles tri (F, 3, 3): the in-face projection or an edge."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = np.einsum("ij,ij->i", p - a, n)
    proj = p - h[:, None] * n
    inside = np.ones(len(tri), dtype=bool)
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(w - u, proj - u), n) >= 0
    best = np.where(inside, np.abs(h), np.inf)
    for u, w in ((a, b), (b, c), (c, a)):
        e = w - u
        t = np.clip(np.einsum("ij,ij->i", p - u, e) / np.einsum("ij,ij->i", e, e), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - (u + t[:, None] * e), axis=1))
    return float(best.min())


def test_gradient_is_unit_and_matches_finite_differences(sphere: tuple[np.ndarray, np.ndarray]) -> None:
    v, f = sphere
    rng = np.random.default_rng(4)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = (d * rng.uniform(0.2, 0.9, (300, 1))).astype(np.float32)  # inside and outside, away from the surface
    x = torch.tensor(p, requires_grad=True)
    model = BodySDF(v, f)
    s = model(x)
    s.sum().backward()
    assert x.grad is not None
    g = x.grad.numpy()
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-5)
    h = 2e-4
    fd = np.stack(
        [
            (signed_distance(p + h * e, v, f)[0] - signed_distance(p - h * e, v, f)[0]) / (2 * h)
            for e in np.eye(3, dtype=np.float32)
        ],
        axis=1,
    )
    err = np.abs(fd - g).max(axis=1)
    # the mesh SDF has kinks (where the closest facet changes); a few points may sit within h of one
    assert (err < 2e-3).mean() > 0.97 and err.max() < 0.1
    np.testing.assert_allclose(s.detach().numpy(), signed_distance(p, v, f)[0])


def test_batched_body_sdf(body_model: AnnyBody) -> None:
    b = body_model
    rng = np.random.default_rng(5)
    poses = (rng.normal(size=(2, b.pose_dim)) * 0.1).astype(np.float32)
    verts = b.pose_batch(poses).vertices
    pts = rng.uniform(verts.min((0, 1)), verts.max((0, 1)), (2, 500, 3)).astype(np.float32)
    model = BodySDF(torch.from_numpy(verts), b.faces)
    x = torch.from_numpy(pts).requires_grad_(True)
    s = model(x)
    assert s.shape == (2, 500)
    for k in range(2):
        np.testing.assert_allclose(s[k].detach().numpy(), signed_distance(pts[k], verts[k], b.faces)[0], atol=1e-6)
    torch.nn.functional.relu(0.005 - s).sum().backward()  # the collision loss shape
    assert x.grad is not None and torch.isfinite(x.grad).all()
    model.set_vertices(verts[::-1].copy())
    np.testing.assert_allclose(model(x)[0].detach().numpy(), signed_distance(pts[0], verts[1], b.faces)[0], atol=1e-6)
    with pytest.raises(ValueError, match="points must be"):
        model(x[0])


def test_sdf_on_body_is_finite(body_model: AnnyBody) -> None:
    """Both sign modes on the whole body give finite distances (throughput: benchmarks/preprocess.py)."""
    v, f = body_model.canonical_vertices, body_model.faces
    p = np.random.default_rng(6).uniform(v.min(0) - 0.05, v.max(0) + 0.05, (100_000, 3)).astype(np.float32)
    for sign in ("winding", "normal"):
        sdf, _ = signed_distance(p, v, f, sign=sign)
        assert np.isfinite(sdf).all()


def test_normal_sign_agrees_on_the_rest_body(body_model: AnnyBody) -> None:
    v, f = body_model.canonical_vertices, body_model.faces
    p = np.random.default_rng(7).uniform(v.min(0) - 0.05, v.max(0) + 0.05, (20_000, 3)).astype(np.float32)
    winding, _ = signed_distance(p, v, f)
    normal, _ = signed_distance(p, v, f, sign="normal")
    np.testing.assert_allclose(np.abs(normal), np.abs(winding), atol=1e-6)
    clear = np.abs(winding) > 1e-3
    np.testing.assert_array_equal(np.sign(normal[clear]), np.sign(winding[clear]))


def test_load_kernels_loads_all_three_and_says_so_only_when_slow(
    sphere: tuple[np.ndarray, np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    import time

    from pipeline.sources.demo import clearance

    lines: list[str] = []
    clearance.load_kernels(status=lines.append, quiet_s=600.0)  # compiles here if this machine never did
    assert lines == []
    wp = sdf_mod.warp_module()
    loaded: list[object] = []

    def slow_load(module: object, device: str) -> None:
        assert device == "cpu"
        loaded.append(module)
        time.sleep(0.2)

    monkeypatch.setattr(wp, "load_module", slow_load)
    clearance.load_kernels(status=lines.append, quiet_s=0.05)
    assert lines == ["compiling warp's distance kernels (once per machine, ~20 s)"]
    # the near-surface kernel's module and the two SDF kernels' (one module each)
    assert len(loaded) == 3 and len({id(m) for m in loaded}) == 3

    def broken(module: object, device: str) -> None:
        raise RuntimeError("no compiler")

    monkeypatch.setattr(wp, "load_module", broken)
    with pytest.raises(RuntimeError, match="no compiler"):
        clearance.load_kernels()
    monkeypatch.undo()
    v, f = sphere
    d = clearance.signed_distance_capped(np.array([[R - 0.01, 0, 0], [0, 0, 0]], np.float32), v, f, 0.02)
    assert d[0] == pytest.approx(-0.01, abs=1e-3) and d[1] == pytest.approx(0.02)  # 1 cm inside; beyond the cap
