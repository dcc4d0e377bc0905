"""The anny body model: cache, conventions, posing (T_i), parts, registry, the body-stage arrays."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from pipeline.body.anny import (
    AnnyBody,
    Phenotype,
    default_cache_dir,
    ensure_model_data,
    model_data_path,
    shipped_model_data,
    shipped_versions,
)
from pipeline.body.arrays import BODY_KEYS, build_body_arrays, load_body_arrays
from pipeline.body.model import BodyModel, PosedBody, load_body_model
from pipeline.body.parts import LEG_PARTS, NO_SEGMENT, UNCLOTHED_PARTS, Part, parts_png
from pipeline.errors import ArtifactError, FreeclothError
from pipeline.io import load_png, npz_bytes, save_npz


def _random_poses(body: AnnyBody, n: int, seed: int, scale: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = (rng.normal(size=(n, body.pose_dim)) * scale).astype(np.float32)
    poses[:, -3:] = rng.normal(size=(n, 3)) * 0.2
    return poses


def test_topology_and_arrays(body_model: AnnyBody) -> None:
    b = body_model
    assert isinstance(b, BodyModel)
    assert b.canonical_vertices.shape == (13348, 3) and b.canonical_vertices.dtype == np.float32
    assert b.faces.shape == (26692, 3) and b.faces.dtype == np.int32
    assert b.corner_uvs.shape == (26692, 3, 2) and b.corner_uvs.dtype == np.float32
    assert b.corner_uvs.min() >= 0.0 and b.corner_uvs.max() <= 1.0
    assert len(b.bone_names) == 104 and b.pose_dim == 3 * 104 + 3
    assert b.bone_parents[0] == -1 and np.all(b.bone_parents[1:] < np.arange(1, 104))
    mesh = trimesh.Trimesh(b.canonical_vertices, b.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2  # one genus-0 shell
    assert mesh.volume > 0.03  # outward-facing triangles, a ~50 l body
    np.testing.assert_allclose(b.skin_weights.sum(axis=1), 1.0, atol=1e-5)
    assert b.skin_indices.shape == b.skin_weights.shape == (13348, 9)
    np.testing.assert_array_equal(b.dominant_bone, b.dense_weights.argmax(axis=1))


def test_conventions_z_up_faces_minus_y_left_plus_x(body_model: AnnyBody) -> None:
    b = body_model
    v, parts = b.canonical_vertices, b.vertex_parts
    head, feet = v[parts == Part.HEAD], v[np.isin(parts, [Part.FOOT_L, Part.FOOT_R])]
    assert head[:, 2].mean() > 0.5 and feet[:, 2].mean() < -0.7  # Z up, origin near the pelvis
    toes = v[b.skin_indices[:, 0] == b.bone_index("toe1-1.L")]
    assert toes[:, 1].mean() < v[parts == Part.FOOT_L][:, 1].mean()  # toes point to -Y: the body faces -Y
    assert v[parts == Part.HAND_L][:, 0].min() > 0.2 and v[parts == Part.HAND_R][:, 0].max() < -0.2
    assert b.rest_bone_heads[b.bone_index("upperleg01.L"), 0] > 0
    # A-pose: hands well below the shoulders, well out to the side
    wrist, shoulder = b.rest_bone_heads[b.bone_index("wrist.L")], b.rest_bone_heads[b.bone_index("upperarm01.L")]
    assert shoulder[2] - wrist[2] > 0.25 and wrist[0] - shoulder[0] > 0.2


def test_rest_pose_and_vertex_transforms_are_the_skinning_blend(body_model: AnnyBody) -> None:
    b = body_model
    rest = b.pose(b.rest_pose())
    np.testing.assert_allclose(rest.vertices, b.canonical_vertices, atol=1e-6)
    np.testing.assert_allclose(rest.transforms, np.broadcast_to(np.eye(4), rest.transforms.shape), atol=1e-6)
    poses = _random_poses(b, 5, seed=0)
    batch = b.pose_batch(poses)
    assert batch.vertices.shape == (5, 13348, 3) and batch.transforms.shape == (5, 13348, 4, 4)
    assert batch.vertices.dtype == np.float32 and batch.transforms.dtype == np.float32
    verts, transforms = batch  # unpacks
    # T_i recomputed per vertex from its skin indices and weights and the bone transforms (vertices themselves are
    # checked against anny's own skinning in test_pose_matches_anny_forward)
    assert batch.bone_transforms is not None
    bones = batch.bone_transforms.astype(np.float64)[:, b.skin_indices]  # (B, V, K, 4, 4)
    blend = np.einsum("vk,bvkij->bvij", b.skin_weights.astype(np.float64), bones)
    np.testing.assert_allclose(transforms[..., :3, :], blend[..., :3, :], atol=2e-6)
    np.testing.assert_array_equal(transforms[..., 3, :], np.broadcast_to([0, 0, 0, 1], transforms[..., 3, :].shape))
    single = b.pose(poses[2])
    assert isinstance(single, PosedBody) and single.vertices.shape == (13348, 3)
    np.testing.assert_allclose(single.vertices, verts[2], atol=1e-6)


def test_pose_matches_anny_forward(body_model: AnnyBody) -> None:
    """Our kinematics (world-axis deltas about rest heads) against anny's own skinning of the same bone poses."""
    b = body_model
    poses = _random_poses(b, 3, seed=1)
    posed = b.pose_batch(poses)
    world = b.forward_kinematics(poses) @ b.rest_bone_poses.astype(np.float64)
    with torch.no_grad():
        out = b.anny_model(
            pose_parameters=torch.tensor(world, dtype=torch.float32),
            phenotype_kwargs=b.phenotype.as_dict(),
            pose_parameterization="world",
        )
    np.testing.assert_allclose(out["vertices"].numpy(), posed.vertices, atol=2e-5)


def test_pose_vector_semantics(body_model: AnnyBody) -> None:
    b = body_model
    v0, parts = b.canonical_vertices, b.vertex_parts
    lifted = b.pose(b.pose_vector({"upperleg01.L": (-0.5, 0.0, 0.0)})).vertices
    foot_l, foot_r = parts == Part.FOOT_L, parts == Part.FOOT_R
    assert lifted[foot_l, 1].mean() < v0[foot_l, 1].mean() - 0.2  # -X rotation swings the left leg forward (-Y)
    np.testing.assert_allclose(lifted[foot_r], v0[foot_r], atol=1e-6)
    t = np.array([0.1, -0.2, 0.3], np.float32)
    moved = b.pose(b.pose_vector({}, translation=t)).vertices
    np.testing.assert_allclose(moved, v0 + t, atol=1e-6)
    # a child's rotation follows its parent: bending the knee after lifting the hip
    bent = b.pose(b.pose_vector({"upperleg01.L": (-0.5, 0, 0), "lowerleg01.L": (1.0, 0, 0)})).vertices
    assert bent[foot_l, 1].mean() > lifted[foot_l, 1].mean()
    assert b.bone_index("head") == b.bone_names.index("head")
    with pytest.raises(FreeclothError, match="unknown bone 'nope'"):
        b.bone_index("nope")
    with pytest.raises(FreeclothError, match="pose vector has length 7"):
        b.pose_batch(np.zeros((1, 7), np.float32))


def test_bone_transforms_move_joints(body_model: AnnyBody) -> None:
    b = body_model
    posed = b.pose(b.pose_vector({"upperarm01.L": (0.0, 0.7, 0.0)}))
    assert posed.bone_transforms is not None and posed.bone_transforms.shape == (104, 4, 4)
    j, w = b.bone_index("upperarm01.L"), b.bone_index("wrist.L")
    head = posed.bone_transforms[:, :3, :3] @ b.rest_bone_heads[:, :, None]
    head = head[..., 0] + posed.bone_transforms[:, :3, 3]
    np.testing.assert_allclose(head[j], b.rest_bone_heads[j], atol=1e-6)  # rotates about its own head
    assert np.linalg.norm(head[w] - b.rest_bone_heads[w]) > 0.1


def test_phenotype(body_model: AnnyBody) -> None:
    tall = AnnyBody({"height": 1.0}, cache_dir=default_cache_dir())
    short = AnnyBody(Phenotype(height=0.0), cache_dir=default_cache_dir())
    extent = [np.ptp(m.canonical_vertices[:, 2]) for m in (short, body_model, tall)]
    assert extent[0] < extent[1] < extent[2]
    np.testing.assert_array_equal(tall.faces, body_model.faces)
    with pytest.raises(FreeclothError, match="height: must be a number in"):
        Phenotype(height=1.5)
    with pytest.raises(FreeclothError, match="unknown key"):
        AnnyBody({"heigth": 0.3})


def test_parts(body_model: AnnyBody, tmp_path: Path) -> None:
    b = body_model
    parts, v = b.vertex_parts, b.canonical_vertices
    assert parts.dtype == np.uint8 and set(np.unique(parts)) == {int(p) for p in Part}
    assert {Part.HEAD, Part.HAND_L, Part.HAND_R, Part.FOOT_L, Part.FOOT_R} == UNCLOTHED_PARTS
    assert LEG_PARTS == (Part.UPPERLEG_L, Part.UPPERLEG_R, Part.LOWERLEG_L, Part.LOWERLEG_R)
    for p in Part:
        if p.name.endswith("_L"):
            assert v[parts == p, 0].min() > -0.01
        if p.name.endswith("_R"):
            assert v[parts == p, 0].max() < 0.01
    for upper, lower in ((Part.UPPERLEG_L, Part.LOWERLEG_L), (Part.UPPERLEG_R, Part.LOWERLEG_R)):
        assert v[parts == upper, 2].mean() > v[parts == lower, 2].mean()
    # unclothed labels are anny's segmentation: vertices whose faces are all segmented keep that label ...
    seg = b.face_segments
    for p in UNCLOTHED_PARTS:
        all_in = np.ones(len(v), bool)
        np.logical_and.at(all_in, b.faces.ravel(), np.repeat(seg == p, 3))
        assert all_in.sum() > 100 and np.all(parts[all_in] == p)
    # ... and no vertex outside the segmentation is unclothed
    touched = np.zeros(len(v), bool)
    touched[b.faces[seg != NO_SEGMENT].ravel()] = True
    assert not np.isin(parts[~touched], list(UNCLOTHED_PARTS)).any()
    parts_png(tmp_path / "a.png", v, b.faces, b.corner_uvs, parts, size=128)
    parts_png(tmp_path / "b.png", v, b.faces, b.corner_uvs, parts, size=128)
    img = load_png(tmp_path / "a.png")
    assert img.shape[1] == 3 * 128 and img.shape[2] == 3 and img.shape[0] > 128
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


def test_model_data_cache_is_used_without_annys_cache(body_model: AnnyBody, monkeypatch: pytest.MonkeyPatch) -> None:
    import anny.paths

    path = model_data_path(default_cache_dir())
    assert path == body_model.model_path and path.exists()
    assert path.name == f"anny-noeyes-notongue-{anny.__version__}.safetensors"
    assert 20e6 < path.stat().st_size < 35e6  # compact float32

    def no_build(*_a: object, **_k: object) -> None:
        raise AssertionError("anny's builder must not run when the model data is cached")

    monkeypatch.setattr("anny.Anny.__init__", no_build)
    monkeypatch.setattr(anny.paths, "_ANNY_CACHE_DIR", [Path("/nonexistent/anny-cache")])
    again = AnnyBody(cache_dir=default_cache_dir())
    np.testing.assert_array_equal(again.canonical_vertices, body_model.canonical_vertices)


def test_corrupt_model_data_is_an_artifact_error(tmp_path: Path) -> None:
    path = model_data_path(tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a safetensors file")
    with pytest.raises(ArtifactError, match="unreadable anny model data"):
        AnnyBody(cache_dir=tmp_path)


def _no_builder(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_build(*_a: object, **_k: object) -> None:
        raise AssertionError("anny's builder must not run when the shipped model data fits")

    monkeypatch.setattr("pipeline.body.anny._build_model_data", no_build)


def test_shipped_model_data_unpacks_byte_identical(
    body_model: AnnyBody, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hashlib

    import anny

    shipped = shipped_model_data(model_data_path(tmp_path).name)
    assert shipped is not None, f"no shipped model data for the installed anny {anny.__version__}"
    _no_builder(monkeypatch)
    lines: list[str] = []
    path = ensure_model_data(tmp_path, status=lines.append)
    assert lines == [f"unpacking anny {anny.__version__}'s shipped model data (once, ~2 s)"]
    assert hashlib.sha256(path.read_bytes()).hexdigest() == shipped[1]
    # the machine's model data (built here by anny's builder, or unpacked) has the same bytes
    assert path.read_bytes() == body_model.model_path.read_bytes()
    assert sorted(q.name for q in path.parent.iterdir()) == [path.name, path.name + ".lock"]  # no temp left
    again = AnnyBody(cache_dir=tmp_path, status=lines.append)
    assert len(lines) == 1  # made once
    np.testing.assert_array_equal(again.canonical_vertices, body_model.canonical_vertices)


def test_another_anny_version_builds_and_says_so(
    body_model: AnnyBody, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pipeline.body.anny as mod

    built: list[Path] = []

    def fake_build(path: Path) -> None:  # anny's builder would take ~5 min: copy the machine's data instead
        built.append(path)
        path.write_bytes(body_model.model_path.read_bytes())

    monkeypatch.setattr(mod, "anny_version", lambda: "0.0.1")
    monkeypatch.setattr(mod, "_build_model_data", fake_build)
    lines: list[str] = []
    path = ensure_model_data(tmp_path, status=lines.append)
    assert built == [path] and path.name == "anny-noeyes-notongue-0.0.1.safetensors"
    assert len(lines) == 2, lines
    ships = ", ".join(shipped_versions())
    assert lines[0].startswith(f"anny 0.0.1: freecloth ships model data for anny {ships} only: building it once")
    assert "~5 min of CPU on one core" in lines[0] and str(path) in lines[0]
    assert lines[1].startswith("built anny 0.0.1's model data in ")


def test_shipped_model_data_failing_its_checksum_is_rebuilt(
    body_model: AnnyBody, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import lzma

    import pipeline.body.anny as mod

    name = model_data_path(tmp_path).name
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    (shipped / f"{name}.xz").write_bytes(lzma.compress(b"not the model data"))
    (shipped / "SHA256SUMS").write_text(f"{'0' * 64}  {name}\n")
    monkeypatch.setattr(mod, "SHIPPED_DIR", shipped)
    monkeypatch.setattr(mod, "_build_model_data", lambda p: p.write_bytes(body_model.model_path.read_bytes()))
    lines: list[str] = []
    path = ensure_model_data(tmp_path / "cache", status=lines.append)
    assert path.read_bytes() == body_model.model_path.read_bytes()
    assert lines[1] == f"{shipped / (name + '.xz')}: unpacked bytes differ from {shipped / 'SHA256SUMS'}: " + (
        f"building it once with anny's builder (~5 min of CPU on one core; cached as {path})"
    )


def test_body_stage_shows_the_unpacking_on_its_row(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import anny

    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache, NullReporter
    from pipeline.subject import find_subject

    class Recorder(NullReporter):
        def __init__(self) -> None:
            self.status: list[tuple[str, str]] = []

        def stage_status(self, stage: str, text: str) -> None:
            self.status.append((stage, text))

    _no_builder(monkeypatch)
    rep = Recorder()
    PIPELINE.run(find_subject("demo-skirt"), Cache(tmp_path), ["body"], reporter=rep)  # an empty cache: no models/
    assert rep.status == [("body", f"unpacking anny {anny.__version__}'s shipped model data (once, ~2 s)")]


def test_no_network_during_load_and_pose(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    body = load_body_model("anny", cache_dir=default_cache_dir())
    assert isinstance(body, AnnyBody)
    body.pose_batch(_random_poses(body, 2, seed=3))


def test_registry_errors() -> None:
    with pytest.raises(FreeclothError, match="SMPL-X needs user model files"):
        load_body_model("smplx")
    with pytest.raises(FreeclothError, match="not found"):
        load_body_model("smplx", model_path="/nonexistent/smplx")
    with pytest.raises(FreeclothError, match="unknown name 'smpl'"):
        load_body_model("smpl")


def test_body_arrays_round_trip(body_model: AnnyBody, tmp_path: Path) -> None:
    arrays = build_body_arrays(body_model)
    assert tuple(arrays) == BODY_KEYS
    assert set(arrays) == {
        "canonical_vertices", "faces", "corner_uvs", "vertex_parts", "vertex_normals",
        "bp_face", "bp_bary", "bp_pixel", "bp_canonical", "bp_normal", "bp_part",
    }  # fmt: skip
    n = len(arrays["bp_face"])
    assert arrays["bp_bary"].shape == (n, 3) and arrays["bp_pixel"].shape == (n, 2)
    assert arrays["bp_canonical"].shape == arrays["bp_normal"].shape == (n, 3)
    assert arrays["bp_part"].dtype == np.uint8 and set(np.unique(arrays["bp_part"])) <= {int(p) for p in Part}
    assert npz_bytes(arrays) == npz_bytes(build_body_arrays(body_model))  # deterministic
    save_npz(tmp_path / "body.npz", **arrays)
    back = load_body_arrays(tmp_path / "body.npz")
    for k in BODY_KEYS:
        np.testing.assert_array_equal(back[k], arrays[k])
    broken = dict(arrays)
    del broken["bp_part"]
    save_npz(tmp_path / "broken.npz", **broken)
    with pytest.raises(ArtifactError, match=r"broken\.npz: missing array"):
        load_body_arrays(tmp_path / "broken.npz")
