"""The resynth source's real loaders, on small files the tests write in the real formats (the licensed ReSynth data,
UV assets and SMPL-X model files are never available here)."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.body.arrays import BODY_ARRAYS, BODY_KEYS
from pipeline.body.parts import Part
from pipeline.body.points import BodyPoints, pixel_centers_uv, rasterize_uv
from pipeline.body.reconstruct import scan_mesh_from_points
from pipeline.body.smplx import (
    SMPLX_JOINT_PARTS,
    SMPLX_PARENTS,
    SMPLX_TO_FREECLOTH,
    load_obj_vertices,
    load_smplx_model,
)
from pipeline.errors import FreeclothError
from pipeline.sources.resynth.assets import (
    UV_FACES_FILE,
    body_arrays_from_smplx,
    corner_uvs_from_raster,
    load_uv_assets,
    orient_corner_uvs,
    resynth_body_arrays,
)
from pipeline.sources.resynth.cutmap import load_cut_map
from pipeline.sources.resynth.frames import (
    FRAME_KEYS,
    ResynthFrame,
    frame_canonical_distance,
    list_resynth_frames,
    load_resynth_frame,
    minimal_body_shape_path,
    nearest_canonical,
    part_rotations,
    resynth_frame_arrays,
    resynth_index,
    rotation_distance,
)
from pipeline.sources.resynth.layout import uv_file_names

SUBJECT = "rp_test_posed_001"
RES = 128
UV_MASK_FILE, UV_BARY_FILE = uv_file_names(RES)  # the file names carry the raster side, as POP's do
A = SMPLX_TO_FREECLOTH


# --------------------------------------------------------------------------------------------------------------------
# Fake SMPL-X assets in the real formats


def _fake_body() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An ellipsoid 'body' in SMPL-X axes (Y up, facing +Z): vertices (V, 3), faces (F, 3), dominant joint (V,)."""
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(sphere.vertices) * np.array([0.25, 0.9, 0.12])
    f = np.asarray(sphere.faces)
    x, y = v[:, 0], v[:, 1]
    j = np.zeros(len(v), dtype=np.int64)  # pelvis
    j[(y > 0.2) & (y <= 0.6)] = 9  # spine3
    j[(y > 0.2) & (y <= 0.6) & (x > 0.12)] = 16  # l_shoulder
    j[(y > 0.2) & (y <= 0.6) & (x < -0.12)] = 17
    j[(y > -0.2) & (y <= 0.2) & (x > 0.15)] = 20  # l_wrist
    j[(y > -0.2) & (y <= 0.2) & (x > 0.2)] = 30  # a left finger joint
    j[(y > -0.2) & (y <= 0.2) & (x < -0.15)] = 21
    j[(y > -0.5) & (y <= -0.2)] = np.where(x[(y > -0.5) & (y <= -0.2)] > 0, 1, 2)  # hips
    j[(y > -0.8) & (y <= -0.5)] = np.where(x[(y > -0.8) & (y <= -0.5)] > 0, 4, 5)  # knees
    j[y <= -0.8] = np.where(x[y <= -0.8] > 0, 7, 8)  # ankles
    j[y > 0.6] = 15  # head
    return v, f, j


def _atlas_uvs(n_faces: int, tiny_every: int = 0) -> np.ndarray:
    """One isolated uv triangle per face in a grid of cells (every `tiny_every`-th face: too small for a pixel)."""
    g = int(np.ceil(np.sqrt(n_faces)))
    cell = 1.0 / g
    i = np.arange(n_faces)
    r, c = i // g, i % g
    base = np.stack([c * cell, r * cell], axis=1)
    tri = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]])
    uvs = base[:, None, :] + tri[None] * cell
    if tiny_every:
        tiny = i % tiny_every == 0
        uvs[tiny] = base[tiny, None, :] + (0.5 + 0.002 * tri[None]) * cell
    return uvs.astype(np.float32)


def _write_model(folder: Path, v: np.ndarray, f: np.ndarray, j: np.ndarray, uvs: np.ndarray | None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    w = np.full((len(v), 55), 0.3 / 54)
    w[np.arange(len(v)), j] = 0.7
    kin = np.zeros((2, 55), dtype=np.uint32)
    kin[0] = np.where(SMPLX_PARENTS < 0, 2**32 - 1, SMPLX_PARENTS)  # the root stored as uint32 max, as SMPL-X does
    kin[1] = np.arange(55)
    extra: dict[str, Any] = {}
    if uvs is not None:
        extra["vt"] = uvs.reshape(-1, 2).astype(np.float64)
        extra["ft"] = np.arange(3 * len(f)).reshape(-1, 3).astype(np.uint32)
    path = folder / "SMPLX_NEUTRAL.npz"
    np.savez(
        path,
        v_template=v.astype(np.float64),
        f=f.astype(np.uint32),
        weights=w,
        kintree_table=kin,
        shapedirs=np.zeros((len(v), 3, 10)),
        J_regressor=np.full((55, len(v)), 1.0 / len(v)),
        **extra,
    )
    return path


def _write_uv_assets(folder: Path, f: np.ndarray, uvs: np.ndarray) -> BodyPoints:
    folder.mkdir(parents=True, exist_ok=True)
    bp = rasterize_uv(uvs, RES)
    mask = np.full((RES, RES), -1, dtype=np.int32)
    mask[bp.pixel[:, 0], bp.pixel[:, 1]] = bp.face
    bary = np.zeros((RES * RES, 3), dtype=np.float32)
    bary[bp.pixel[:, 0] * RES + bp.pixel[:, 1]] = bp.bary
    np.save(folder / UV_MASK_FILE, mask)
    np.save(folder / UV_BARY_FILE, bary)
    np.save(folder / UV_FACES_FILE, f.astype(np.int64))
    return bp


def _sphere_points(n: int, radius: float, seed: int, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.zeros(3) if center is None else center
    return c + radius * d, d


def _frame_file(path: Path, cano: np.ndarray, rot: np.ndarray, shift: np.ndarray, seed: int, four: bool) -> None:
    rng = np.random.default_rng(seed)
    posed = np.einsum("vij,vj->vi", rot, cano) + shift
    pc, n = _sphere_points(600, 0.3, seed)
    vt = rot
    if four:
        vt = np.zeros((len(rot), 4, 4))
        vt[:, :3, :3] = rot
        vt[:, :3, 3] = rng.normal(size=(len(rot), 3))  # ignored by the loader
        vt[:, 3, 3] = 1.0
    np.savez(
        path,
        body_verts=posed.astype(np.float64),
        vtransf=vt.astype(np.float64),
        scan_pc=pc.astype(np.float64),
        scan_n=(2.0 * n).astype(np.float64),  # not unit: the loader renormalises
        posmap256=np.zeros((256, 256, 3), np.float32),
        posmap128=np.zeros((128, 128, 3), np.float32),
        scan_name=np.array(path.stem),
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("resynth")
    v, f, j = _fake_body()
    uvs = _atlas_uvs(len(f), tiny_every=9)
    model_dir = tmp / "models"
    _write_model(model_dir / "smplx", v, f, j, uvs)  # found as <model_path>/smplx/SMPLX_NEUTRAL.npz
    bp = _write_uv_assets(tmp / "assets", f, uvs)
    root = tmp / "resynth"
    (root / "minimal_body_shape").mkdir(parents=True)
    cano = v * 1.02 + np.array([0.0, 0.01, 0.0])  # the subject's own canonical body, distinct from v_template
    with open(root / "minimal_body_shape" / f"{SUBJECT}.obj", "w") as fh:
        fh.write("# minimal body\n")
        fh.writelines(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in cano)
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    cano = np.loadtxt(root / "minimal_body_shape" / f"{SUBJECT}.obj", comments=("#", "f"), usecols=(1, 2, 3))
    for split in ("train", "test"):
        (root / SUBJECT / split).mkdir(parents=True)
    rng = np.random.default_rng(0)
    big = Rotation.random(len(v), random_state=1).as_matrix()
    eye = np.broadcast_to(np.eye(3), (len(v), 3, 3)).copy()
    small = Rotation.from_rotvec(0.3 * rng.normal(size=(len(v), 3))).as_matrix()
    train = root / SUBJECT / "train"
    _frame_file(train / f"{SUBJECT}.96_jerseyShort_squat.000001.npz", cano, big, rng.normal(size=(len(v), 3)), 1, False)
    _frame_file(train / f"{SUBJECT}.96_jerseyShort_squat.000002.npz", cano, eye, np.array([0.01, 0.02, 0.03]), 2, True)
    _frame_file(root / SUBJECT / "test" / f"{SUBJECT}.96_walk.000001.npz", cano, small, 0.1, 3, False)
    (train / "notes.txt").write_text("not a frame")
    return {
        "tmp": tmp,
        "v": v,
        "f": f,
        "j": j,
        "uvs": uvs,
        "bp": bp,
        "model_dir": model_dir,
        "assets": tmp / "assets",
        "root": root,
        "cano": cano,
    }


def _one_line(e: pytest.ExceptionInfo[FreeclothError]) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# --------------------------------------------------------------------------------------------------------------------
# 1. UV assets


def test_uv_assets_round_trip(world: dict[str, Any]) -> None:
    uv = load_uv_assets(world["assets"], resolution=RES)
    bp, ref = uv.points, world["bp"]
    assert uv.layout == "freecloth" and uv.faces_path == world["assets"] / UV_FACES_FILE
    mask = np.load(world["assets"] / UV_MASK_FILE)
    assert len(bp) == int((mask >= 0).sum()) == len(ref)
    assert bp.face.dtype == np.int32 and bp.bary.dtype == np.float32 and bp.pixel.dtype == np.int32
    assert uv.faces.dtype == np.int32 and uv.faces.shape == world["f"].shape and uv.resolution == RES
    np.testing.assert_array_equal(bp.pixel, ref.pixel)
    np.testing.assert_array_equal(bp.face, ref.face)
    np.testing.assert_allclose(bp.bary, ref.bary, atol=1e-6)
    # pixel -> face id through the raster, pixel-major order, barycentrics on the simplex
    np.testing.assert_array_equal(uv.face_image[bp.pixel[:, 0], bp.pixel[:, 1]], bp.face)
    flat = bp.pixel[:, 0] * RES + bp.pixel[:, 1]
    assert np.all(np.diff(flat) > 0)
    np.testing.assert_allclose(bp.bary.sum(1), 1.0, atol=1e-6)
    # the barycentrics put each point at its pixel centre in the face's uv triangle
    uv_pts = np.einsum("nk,nkd->nd", bp.bary.astype(np.float64), world["uvs"][bp.face].astype(np.float64))
    np.testing.assert_allclose(uv_pts, pixel_centers_uv(bp.pixel, RES), atol=1e-5)
    # faces with a point: the tiny uv triangles hold none
    assert not np.isin(np.arange(0, len(world["f"]), 9), bp.face).any()


def test_uv_assets_errors(world: dict[str, Any], tmp_path: Path) -> None:
    src = world["assets"]

    def copy_with(**arrays: np.ndarray) -> Path:
        d = tmp_path / f"assets{len(list(tmp_path.iterdir()))}"
        d.mkdir()
        for name in (UV_MASK_FILE, UV_BARY_FILE, UV_FACES_FILE):
            np.save(d / name, arrays.get(name, np.load(src / name)))
        return d

    with pytest.raises(FreeclothError) as e:
        load_uv_assets(copy_with(**{UV_BARY_FILE: np.zeros((RES * RES - 1, 3), np.float32)}), RES)
    msg = _one_line(e)
    assert UV_BARY_FILE in msg and f"({RES * RES}, 3)" in msg
    with pytest.raises(FreeclothError) as e:
        load_uv_assets(copy_with(**{UV_MASK_FILE: np.zeros((RES, RES), np.float32)}), RES)
    assert UV_MASK_FILE in _one_line(e) and "(256, 256)" in str(e.value)
    with pytest.raises(FreeclothError) as e:
        load_uv_assets(copy_with(**{UV_FACES_FILE: np.zeros((10, 4), np.int64)}), RES)
    assert UV_FACES_FILE in _one_line(e) and "(F, 3)" in str(e.value)
    bad_mask = np.load(src / UV_MASK_FILE)
    bad_mask[0, 0] = len(world["f"]) + 5
    with pytest.raises(FreeclothError) as e:
        load_uv_assets(copy_with(**{UV_MASK_FILE: bad_mask}), RES)
    assert UV_MASK_FILE in _one_line(e) and "outside" in str(e.value)
    # the file named for R = 64 holds a 128 raster: the shape names body.uv_resolution
    d = copy_with()
    m64, b64 = uv_file_names(64)
    (d / UV_MASK_FILE).rename(d / m64)
    (d / UV_BARY_FILE).rename(d / b64)
    with pytest.raises(FreeclothError) as e:
        load_uv_assets(d, resolution=64)
    assert "(64, 64)" in _one_line(e) and "uv_resolution" in str(e.value) and m64 in str(e.value)
    with pytest.raises(FreeclothError) as e:  # no raster of that side: every path searched is named
        load_uv_assets(src, resolution=256)
    msg = _one_line(e)
    assert str(src / "uv_masks" / uv_file_names(256)[0]) in msg and str(src / uv_file_names(256)[1]) in msg
    with pytest.raises(FreeclothError) as e:
        load_uv_assets(tmp_path / "nowhere")
    assert "nowhere" in _one_line(e)
    d = copy_with()
    (d / UV_FACES_FILE).unlink()
    with pytest.raises(FreeclothError) as e:  # FreeCloth's layout: the faces come from the model, which is needed
        load_uv_assets(d, RES)
    assert UV_FACES_FILE in _one_line(e) and "body.model_path" in str(e.value)


# --------------------------------------------------------------------------------------------------------------------
# 2. SMPL-X model file, parts, body arrays


def test_smplx_model_and_parts(world: dict[str, Any]) -> None:
    m = load_smplx_model(world["model_dir"])  # folder -> smplx/SMPLX_NEUTRAL.npz
    assert m.path.name == "SMPLX_NEUTRAL.npz"
    assert m.v_template.dtype == np.float32 and m.v_template.shape == world["v"].shape
    assert m.faces.dtype == np.int32 and m.weights.dtype == np.float32 and m.weights.shape == (len(world["v"]), 55)
    assert m.parents is not None and np.array_equal(m.parents, SMPLX_PARENTS) and m.parents[0] == -1
    assert m.corner_uvs is not None and m.corner_uvs.shape == (len(world["f"]), 3, 2)
    np.testing.assert_array_equal(m.dominant_joint(), world["j"])
    parts = m.vertex_parts()
    j = world["j"]
    expect = {
        15: Part.HEAD,
        9: Part.TORSO,
        0: Part.TORSO,
        16: Part.ARM_L,
        17: Part.ARM_R,
        20: Part.HAND_L,
        30: Part.HAND_L,
        21: Part.HAND_R,
        1: Part.UPPERLEG_L,
        2: Part.UPPERLEG_R,
        4: Part.LOWERLEG_L,
        5: Part.LOWERLEG_R,
        7: Part.FOOT_L,
        8: Part.FOOT_R,
    }
    for joint, part in expect.items():
        assert (j == joint).any(), joint
        assert np.all(parts[j == joint] == part), joint
    # the REFERENCE's hand/foot joints, and the full table's coverage
    for joint in (7, 8, 10, 11, 20, 21):
        assert Part(int(SMPLX_JOINT_PARTS[joint])).name.startswith(("HAND", "FOOT"))
    for joint in (12, 15, 22, 23, 24):
        assert SMPLX_JOINT_PARTS[joint] == Part.HEAD
    assert set(np.unique(SMPLX_JOINT_PARTS[25:40])) == {int(Part.HAND_L)}
    assert set(np.unique(SMPLX_JOINT_PARTS[40:55])) == {int(Part.HAND_R)}


def test_smplx_model_errors(world: dict[str, Any], tmp_path: Path) -> None:
    v, f, j = world["v"], world["f"], world["j"]
    path = _write_model(tmp_path / "a", v, f, j, None)
    z = dict(np.load(path))
    del z["weights"]
    np.savez(path, **z)
    with pytest.raises(FreeclothError) as e:
        load_smplx_model(path)
    msg = _one_line(e)
    assert str(path) in msg and "'weights'" in msg
    z["weights"] = np.ones((len(v), 52)) / 52
    np.savez(path, **z)
    with pytest.raises(FreeclothError) as e:
        load_smplx_model(path)
    msg = _one_line(e)
    assert str(path) in msg and "weights" in msg and f"({len(v)}, 55)" in msg
    with pytest.raises(FreeclothError) as e:
        load_smplx_model(tmp_path / "empty_folder_missing")
    assert "empty_folder_missing" in _one_line(e)
    (tmp_path / "b").mkdir()
    with pytest.raises(FreeclothError) as e:
        load_smplx_model(tmp_path / "b")
    assert "SMPLX_NEUTRAL.npz" in _one_line(e)


def test_body_arrays(world: dict[str, Any]) -> None:
    arrays = resynth_body_arrays(world["root"], SUBJECT, world["assets"], world["model_dir"], resolution=RES)
    assert tuple(arrays) == BODY_KEYS
    for k, (dtype, ndim) in BODY_ARRAYS.items():
        assert arrays[k].dtype == dtype and arrays[k].ndim == ndim, k
    # canonical = minimal_body_shape (not v_template), in freecloth axes (Z up, facing -Y)
    np.testing.assert_allclose(arrays["canonical_vertices"], world["cano"] @ A.T, atol=1e-6)
    v = arrays["canonical_vertices"]
    head = arrays["vertex_parts"] == Part.HEAD
    feet = np.isin(arrays["vertex_parts"], [Part.FOOT_L, Part.FOOT_R])
    assert v[head, 2].mean() > 0.6 > -0.6 > v[feet, 2].mean()
    left = np.isin(arrays["vertex_parts"], [Part.UPPERLEG_L, Part.LOWERLEG_L, Part.ARM_L, Part.HAND_L])
    assert np.all(v[left, 0] > 0)
    n = len(world["bp"])
    assert arrays["bp_face"].shape == (n,) and arrays["bp_canonical"].shape == (n, 3)
    tri = v[arrays["faces"][arrays["bp_face"]]].astype(np.float64)
    np.testing.assert_allclose(arrays["bp_canonical"], np.einsum("nk,nkd->nd", arrays["bp_bary"], tri), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(arrays["bp_normal"], axis=1), 1.0, atol=1e-5)
    # the model file's vt/ft are used as they are (they match the raster's orientation)
    np.testing.assert_allclose(arrays["corner_uvs"], world["uvs"], atol=1e-6)
    # without minimal_body_shape: v_template; axes kept when asked
    uv = load_uv_assets(world["assets"], RES)
    m = load_smplx_model(world["model_dir"])
    raw = body_arrays_from_smplx(m, uv, to_freecloth_axes=False)
    np.testing.assert_allclose(raw["canonical_vertices"], world["v"], atol=1e-6)


def test_corner_uvs_from_raster(world: dict[str, Any]) -> None:
    bp, uvs = world["bp"], world["uvs"]
    out = corner_uvs_from_raster(world["f"], bp)
    assert out.shape == uvs.shape and out.dtype == np.float32
    assert out.min() >= 0 and out.max() <= 1
    counts = np.bincount(bp.face, minlength=len(world["f"]))
    solved = counts >= 3
    assert solved.sum() > 0.8 * len(world["f"])
    np.testing.assert_allclose(out[solved], uvs[solved], atol=1e-4)
    # re-rasterising the derived layout gives the same points on the solved faces
    again = rasterize_uv(out, RES)
    keep = np.isin(bp.face, np.flatnonzero(solved))
    got = {(int(r), int(c)): int(fc) for (r, c), fc in zip(again.pixel, again.face, strict=True)}
    match = [got.get((int(r), int(c))) == int(fc) for (r, c), fc in zip(bp.pixel[keep], bp.face[keep], strict=True)]
    assert np.mean(match) > 0.99
    # a flipped model-file layout is turned back to the raster's orientation
    flipped = uvs.copy()
    flipped[..., 1] = 1.0 - flipped[..., 1]
    np.testing.assert_allclose(orient_corner_uvs(flipped, bp), uvs, atol=1e-6)
    np.testing.assert_allclose(orient_corner_uvs(uvs, bp), uvs, atol=1e-6)


def test_obj_vertices_errors(world: dict[str, Any], tmp_path: Path) -> None:
    obj = minimal_body_shape_path(world["root"], SUBJECT)
    with pytest.raises(FreeclothError) as e:
        load_obj_vertices(obj, n_vertices=10475)
    msg = _one_line(e)
    assert str(obj) in msg and "10475" in msg
    with pytest.raises(FreeclothError) as e:
        load_obj_vertices(tmp_path / "missing.obj")
    assert "missing.obj" in _one_line(e)


# --------------------------------------------------------------------------------------------------------------------
# 3. Frames


def test_list_and_load_frames(world: dict[str, Any]) -> None:
    refs = list_resynth_frames(world["root"], SUBJECT)
    assert [r.split for r in refs] == ["train", "train", "test"]
    assert [r.sequence for r in refs] == ["96_jerseyShort_squat", "96_jerseyShort_squat", "96_walk"]
    assert refs[0].name.endswith("000001") and refs[1].name.endswith("000002")
    n_v = len(world["v"])
    frames = [load_resynth_frame(r.path, n_vertices=n_v) for r in refs]
    for fr, ref in zip(frames, refs, strict=True):
        assert fr.body_verts.dtype == np.float32 and fr.body_verts.shape == (n_v, 3)
        assert fr.rotations.dtype == np.float32 and fr.rotations.shape == (n_v, 3, 3)  # from (V,3,3) and (V,4,4)
        assert fr.scan_points.dtype == np.float32 and fr.scan_normals.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(fr.scan_normals, axis=1), 1.0, atol=1e-6)
        assert fr.scan_name == ref.name
    # the near-canonical frame is the identity-rotation one (the second file), whatever the order
    dists = [frame_canonical_distance(r.path, n_v) for r in refs]
    assert dists == [rotation_distance(fr.rotations) for fr in frames]
    assert nearest_canonical(dists) == 1
    assert dists[1] == pytest.approx(0.0, abs=1e-3) and min(dists[0], dists[2]) > 0.1
    index = resynth_index(world["root"], SUBJECT, n_v)
    assert index["canonical_frame"] == 1
    assert [r["id"] for r in index["frames"]] == [0, 1, 2]
    assert [r["canonical_distance"] for r in index["frames"]] == dists
    assert [world["root"] / r["file"] for r in index["frames"]] == [r.path for r in refs]
    with pytest.raises(FreeclothError) as e:
        resynth_index(world["root"], SUBJECT, n_v + 1)
    assert "vtransf" in _one_line(e) and f"({n_v + 1}, 3, 3)" in str(e.value)


def test_frame_arrays_exact_transforms(world: dict[str, Any]) -> None:
    body = resynth_body_arrays(world["root"], SUBJECT, world["assets"], world["model_dir"], resolution=RES)
    cano, parts, n = body["canonical_vertices"], body["vertex_parts"], len(body["bp_face"])
    for ref in list_resynth_frames(world["root"], SUBJECT):
        fr = load_resynth_frame(ref.path, n_vertices=len(cano))
        out = resynth_frame_arrays(fr, cano, parts, n)
        assert tuple(out) == FRAME_KEYS
        t = out["vertex_transforms"]
        assert t.dtype == np.float32 and t.shape == (len(cano), 4, 4)
        np.testing.assert_array_equal(t[:, 3], np.broadcast_to([0, 0, 0, 1], (len(cano), 4)))
        homog = np.concatenate([cano, np.ones((len(cano), 1), np.float32)], axis=1)
        np.testing.assert_allclose(np.einsum("vij,vj->vi", t, homog)[:, :3], out["posed_vertices"], atol=1e-5)
        np.testing.assert_allclose(out["posed_vertices"], fr.body_verts.astype(np.float64) @ A.T, atol=1e-6)
        np.testing.assert_allclose(t[:, :3, :3], A @ fr.rotations.astype(np.float64) @ A.T, atol=1e-6)
        np.testing.assert_allclose(out["scan_points"], fr.scan_points.astype(np.float64) @ A.T, atol=1e-6)
        for k in ("posed_vertices", "scan_points", "scan_normals", "pose", "clearance"):
            assert out[k].dtype == np.float32, k
        assert out["pose"].shape == (3 * len(Part),)
        assert out["scan_label"].dtype == np.uint8 and np.all(out["scan_label"] == 255)
        assert out["bp_gt_label"].shape == (n,) and np.all(out["bp_gt_label"] == 255)
        assert out["clearance"].shape == (1,) and np.isnan(out["clearance"][0])
        assert out["scan_vertices"].shape == (0, 3) and out["scan_faces"].shape == (0, 3)
        assert out["scan_faces"].dtype == np.int32 and out["scan_face_label"].shape == (0,)
    # SMPL-X axes kept: the same exactness
    raw_body = body_arrays_from_smplx(
        load_smplx_model(world["model_dir"]), load_uv_assets(world["assets"], RES), world["cano"], False
    )
    fr = load_resynth_frame(ref.path)
    out = resynth_frame_arrays(fr, raw_body["canonical_vertices"], parts, n, to_freecloth_axes=False)
    posed = np.einsum("vij,vj->vi", out["vertex_transforms"][:, :3, :3], raw_body["canonical_vertices"])
    np.testing.assert_allclose(posed + out["vertex_transforms"][:, :3, 3], fr.body_verts, atol=1e-5)


def test_pose_summary() -> None:
    rng = np.random.default_rng(4)
    parts = np.repeat(np.arange(12), 20)
    truth = Rotation.from_rotvec(0.8 * rng.normal(size=(12, 3)) / np.sqrt(3))
    r = truth.as_matrix()[parts]
    pose = part_rotations(r, parts)
    np.testing.assert_allclose(pose.reshape(12, 3), truth.as_rotvec(), atol=1e-5)
    eye = np.broadcast_to(np.eye(3), (len(parts), 3, 3))
    np.testing.assert_allclose(part_rotations(eye, parts), 0.0, atol=1e-7)
    # a part without vertices gets zeros
    assert np.all(part_rotations(r[parts != 3], parts[parts != 3]).reshape(12, 3)[3] == 0)


def test_cut_map(world: dict[str, Any], tmp_path: Path) -> None:
    n = len(world["bp"])
    labels = np.random.default_rng(0).integers(0, 3, n)
    path = tmp_path / "cut_map.pkl"
    with open(path, "wb") as fh:
        pickle.dump({SUBJECT: labels, "rp_other_posed_002": labels[:5]}, fh, protocol=2)
    got = load_cut_map(path, SUBJECT, n)
    assert got.dtype == np.uint8 and np.array_equal(got, labels)
    with open(path, "wb") as fh:
        pickle.dump({SUBJECT: labels}, fh, protocol=5)
    assert np.array_equal(load_cut_map(path, SUBJECT, n), labels)
    body = resynth_body_arrays(world["root"], SUBJECT, world["assets"], world["model_dir"], resolution=RES)
    fr = load_resynth_frame(list_resynth_frames(world["root"], SUBJECT)[0].path)
    out = resynth_frame_arrays(fr, body["canonical_vertices"], body["vertex_parts"], n, bp_gt_label=got)
    assert np.array_equal(out["bp_gt_label"], labels)

    with pytest.raises(FreeclothError) as e:
        load_cut_map(path, "rp_nobody_posed_000", n)
    assert "rp_nobody_posed_000" in _one_line(e) and SUBJECT in str(e.value)
    with pytest.raises(FreeclothError) as e:
        load_cut_map(path, SUBJECT, n + 1)
    assert f"({n + 1},)" in _one_line(e)
    with open(path, "wb") as fh:
        pickle.dump({SUBJECT: labels + 3}, fh)
    with pytest.raises(FreeclothError) as e:
        load_cut_map(path, SUBJECT, n)
    assert "0, 1 or 2" in _one_line(e)

    sentinel = tmp_path / "pwned"

    class Evil:
        def __reduce__(self) -> tuple[Any, ...]:
            return (Path.touch, (sentinel,))

    with open(path, "wb") as fh:
        pickle.dump({SUBJECT: Evil()}, fh)
    with pytest.raises(FreeclothError) as e:
        load_cut_map(path, SUBJECT, n)
    assert str(path) in _one_line(e) and "refusing" in str(e.value)
    assert not sentinel.exists()


def test_frame_errors(world: dict[str, Any], tmp_path: Path) -> None:
    src = list_resynth_frames(world["root"], SUBJECT)[0].path
    z = dict(np.load(src))
    n_v = len(world["v"])

    def write(name: str, **changes: Any) -> Path:
        d = dict(z)
        for k, val in changes.items():
            if val is None:
                d.pop(k)
            else:
                d[k] = val
        p = tmp_path / name
        np.savez(p, **d)
        return p

    p = write("no_n.npz", scan_n=None)
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(p, n_v)
    msg = _one_line(e)
    assert str(p) in msg and "'scan_n'" in msg
    s = len(z["scan_pc"])
    p = write("short_n.npz", scan_n=z["scan_n"][:-1])
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(p, n_v)
    msg = _one_line(e)
    assert str(p) in msg and "scan_n" in msg and f"({s}, 3)" in msg
    p = write("vt34.npz", vtransf=np.zeros((n_v, 3, 4)))
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(p, n_v)
    msg = _one_line(e)
    assert "vtransf" in msg and f"({n_v}, 3, 3) or ({n_v}, 4, 4)" in msg
    p = write("verts.npz")
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(p, n_v + 1)
    assert "body_verts" in _one_line(e) and f"({n_v + 1}, 3)" in str(e.value)
    p = write("nan.npz", scan_pc=np.full_like(z["scan_pc"], np.nan))
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(p, n_v)
    assert "scan_pc" in _one_line(e)
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(tmp_path / "broken.npz")
    assert "broken.npz" in _one_line(e)


def test_missing_folders(world: dict[str, Any], tmp_path: Path) -> None:
    with pytest.raises(FreeclothError) as e:
        list_resynth_frames(tmp_path / "no_root", SUBJECT)
    assert "no_root" in _one_line(e)
    with pytest.raises(FreeclothError) as e:
        list_resynth_frames(world["root"], "rp_missing_posed_000")
    assert str(world["root"] / "rp_missing_posed_000") in _one_line(e)
    (tmp_path / SUBJECT / "train").mkdir(parents=True)
    with pytest.raises(FreeclothError) as e:
        list_resynth_frames(tmp_path, SUBJECT)
    assert str(tmp_path / SUBJECT / "train") in _one_line(e) and "no " in str(e.value)
    np.savez(tmp_path / SUBJECT / "train" / f"{SUBJECT}.x.000001.npz", a=np.zeros(1))
    with pytest.raises(FreeclothError) as e:
        list_resynth_frames(tmp_path, SUBJECT)
    assert str(tmp_path / SUBJECT / "test") in _one_line(e)
    assert len(list_resynth_frames(tmp_path, SUBJECT, splits=("train",))) == 1


# --------------------------------------------------------------------------------------------------------------------
# The scan mesh


def test_poisson_sphere() -> None:
    center = np.array([0.1, -0.2, 1.0])
    pts, nrm = _sphere_points(8000, 0.3, seed=5, center=center)
    v, f = scan_mesh_from_points(pts.astype(np.float32), nrm.astype(np.float32), depth=7)
    assert v.dtype == np.float32 and f.dtype == np.int32 and len(f) > 1000
    assert f.min() == 0 and f.max() == len(v) - 1
    r = np.linalg.norm(v.astype(np.float64) - center, axis=1)
    assert np.abs(r - 0.3).max() < 3e-3
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight  # nothing trimmed on a closed, densely sampled surface
    v2, f2 = scan_mesh_from_points(pts.astype(np.float32), nrm.astype(np.float32), depth=7)
    assert np.array_equal(v, v2) and np.array_equal(f, f2)  # deterministic (single-threaded Poisson)


def test_poisson_trims_membranes() -> None:
    pts, nrm = _sphere_points(12000, 0.3, seed=6)
    keep = pts[:, 2] > 0.0  # an open hemisphere: Poisson closes it, the trim removes what no point supports
    v, f = scan_mesh_from_points(pts[keep], nrm[keep], depth=7)
    dist, _ = cKDTree(pts[keep]).query(v[f].mean(axis=1).astype(np.float64))
    spacing = np.median(cKDTree(pts[keep]).query(pts[keep], k=2)[0][:, 1])
    assert dist.max() <= max(0.01, 6 * spacing) + 1e-6  # the default trim distance
    assert v[:, 2].min() > -0.05  # the closing half (down to z = -0.3) is gone
    r = np.linalg.norm(v.astype(np.float64), axis=1)
    assert np.abs(r - 0.3)[v[:, 2] > 0.05].max() < 3e-3  # away from the open rim: on the sphere
    with pytest.raises(FreeclothError):
        scan_mesh_from_points(pts[:5], nrm[:5])


def test_frame_with_mesh(world: dict[str, Any]) -> None:
    body = resynth_body_arrays(world["root"], SUBJECT, world["assets"], world["model_dir"], resolution=RES)
    refs = list_resynth_frames(world["root"], SUBJECT)
    fr = load_resynth_frame(refs[1].path)
    c_smplx = np.array([0.0, 0.5, 0.2])
    pts, nrm = _sphere_points(4000, 0.3, seed=7, center=c_smplx)
    fr = ResynthFrame(
        fr.body_verts, fr.rotations, pts.astype(np.float32), nrm.astype(np.float32), fr.scan_name, fr.path
    )
    out = resynth_frame_arrays(
        fr, body["canonical_vertices"], body["vertex_parts"], len(body["bp_face"]), with_mesh=True, mesh_depth=6
    )
    sv, sf = out["scan_vertices"], out["scan_faces"]
    assert sv.dtype == np.float32 and sf.dtype == np.int32 and len(sf) > 100
    assert out["scan_face_label"].shape == (len(sf),) and np.all(out["scan_face_label"] == 255)
    # built from the axis-mapped points: a sphere about A @ centre
    c = A @ c_smplx
    assert np.abs(np.linalg.norm(sv.astype(np.float64) - c, axis=1) - 0.3).max() < 0.01


def test_artifact_round_trip_and_preview(world: dict[str, Any], tmp_path: Path) -> None:
    """The body arrays go through the body artifact's writer/reader and preview; frames through point_transforms."""
    from pipeline.body.arrays import body_points_of, load_body_arrays
    from pipeline.body.parts import parts_image
    from pipeline.body.points import point_transforms
    from pipeline.io import save_npz

    assert np.isclose(np.linalg.det(A), 1.0) and np.allclose(A @ A.T, np.eye(3))
    arrays = resynth_body_arrays(world["root"], SUBJECT, world["assets"], world["model_dir"], resolution=RES)
    save_npz(tmp_path / "body.npz", **arrays)
    back = load_body_arrays(tmp_path / "body.npz")
    for k in BODY_KEYS:
        np.testing.assert_array_equal(back[k], arrays[k])
    img = parts_image(back["canonical_vertices"], back["faces"], back["corner_uvs"], back["vertex_parts"], size=64)
    assert img.dtype == np.uint8 and img.shape[1] == 3 * 64
    ref = list_resynth_frames(world["root"], SUBJECT)[0]
    fr = resynth_frame_arrays(
        load_resynth_frame(ref.path), back["canonical_vertices"], back["vertex_parts"], len(back["bp_face"])
    )
    bp = body_points_of(back, resolution=RES)
    t = point_transforms(fr["vertex_transforms"], back["faces"], bp, back["canonical_vertices"])
    posed_pts = np.einsum("nij,nj->ni", t[:, :3, :3], back["bp_canonical"]) + t[:, :3, 3]
    tri = fr["posed_vertices"][back["faces"][back["bp_face"]]].astype(np.float64)
    np.testing.assert_allclose(posed_pts, np.einsum("nk,nkd->nd", back["bp_bary"], tri), atol=1e-4)


def test_resynth_subject_through_the_dag(world: dict[str, Any], tmp_path: Path) -> None:
    """A ReSynth manifest runs body -> frames -> render -> segment -> cutmap -> shards on files in the real formats."""
    import yaml

    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache, verify
    from pipeline.subject import load_subject

    manifest = {
        "id": "rs-test",
        "source": "resynth",
        "body": {"model": "smplx", "model_path": str(world["model_dir"]), "uv_resolution": RES},
        "frames": {"scan_points": 1000},
        "resynth": {"root": str(world["root"]), "subject": SUBJECT, "uv_assets": str(world["assets"])},
        "stages": {"render": {"resolution": 128}, "shards": {"frames_per_shard": 2, "leg_samples": 16}},
    }
    p = tmp_path / "rs-test.yaml"
    p.write_text(yaml.safe_dump(manifest))
    subject = load_subject(p)
    res = PIPELINE.run(subject, Cache(tmp_path / "cache"), ["shards"])
    for r in res.values():
        assert verify(r.artifact) == []
    stats = res["shards"].artifact.manifest["stats"]["rows"]
    assert stats["train"]["frames"] == 2 and stats["test"]["frames"] == 1
    assert res["frames"].artifact.manifest["stats"]["canonical_frame"] == 1  # the identity-rotation frame
