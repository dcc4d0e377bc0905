"""`freecloth animate` / `freecloth export-onnx` on a tiny trained run of the small demo subject: the ONNX graph
against torch, a preprocessed test frame animated equals `freecloth eval`'s prediction of it, the motion readers and
generators, the output folder's files and its safety."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from commands.animate import ANIMATE_JSON, animate_command, export_onnx_command, sheet_indices
from model.eval.protocol import evaluate_run
from model.export.onnx import OnnxPredictor, branch_labels, read_metadata
from model.train.checkpoints import load_model
from model.train.config import TrainConfig
from model.train.data import FrameDataset
from model.train.loop import train
from pipeline.errors import FreeclothError
from pipeline.io import load_npz, load_png, read_json
from pipeline.sources.motion import RANDOM_KEY_EVERY, WALK_CYCLE_FRAMES, generated_motion, read_pose_file
from pipeline.stages.frames import frame_path


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> Iterator[None]:
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture(scope="module")
def run(demo_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny hybrid run of the small demo subject, 2 training steps (its BatchNorm statistics moved off their init)."""
    root = tmp_path_factory.mktemp("animate-run")
    over = {"device": "cpu", "epochs": 1, "checkpoint_every": 0}
    train(TrainConfig.from_preset("tiny").with_overrides(over), demo_shards, root / "hybrid", stop_after=2)
    return root / "hybrid"


@pytest.fixture(scope="module")
def onnx_file(run: Path, demo_pipeline: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("onnx") / "avatar.onnx"
    export_onnx_command(run, path, demo_pipeline["cache"], frames=2)
    return path


def read_ply(path: Path) -> np.ndarray:
    """The vertex table of a binary little-endian PLY written by `model.eval.exports.ply_bytes` (structured array)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    kinds = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    fields, n = [], 0
    for line in data[:end].decode("ascii").splitlines():
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[0] == "property" and parts[1] != "list":
            fields.append((parts[2], kinds[parts[1]]))
    return np.frombuffer(data, dtype=np.dtype(fields), count=n, offset=end)


def xyz(table: np.ndarray, prefix: str = "") -> np.ndarray:
    names = ("x", "y", "z") if not prefix else ("nx", "ny", "nz")
    return np.stack([table[c] for c in names], axis=1)


# ------------------------------------------------------------------------------------------------------------ ONNX


def test_onnx_export_equals_torch_on_held_out_frames(run: Path, onnx_file: Path, demo_shards: Path) -> None:
    meta = read_metadata(onnx_file)
    assert meta["opset"] == "17" and meta["freecloth.format"] == "1"
    import onnxruntime

    assert meta["onnxruntime_version"] == onnxruntime.__version__
    model = load_model(run, demo_shards)
    assert np.array_equal(branch_labels(meta), model.branch.numpy())
    ort = OnnxPredictor(onnx_file, n_vertices=model.n_vertices)
    ds = FrameDataset(demo_shards, split="test")
    for i in range(len(ds)):  # every test frame, not only the export's check frames
        v = np.array(ds[i]["verts_xyz"], np.float32)
        t = np.array(ds[i]["verts_transform"], np.float32)
        ref = model.predict(torch.from_numpy(v)[None], torch.from_numpy(t)[None])
        pts, nrm = ort(v, t)
        assert pts.shape == ref.points.shape[1:] and nrm.shape == ref.normals.shape[1:]
        assert np.abs(pts - ref.points[0].numpy()).max() <= 1e-4
        assert np.abs(nrm - ref.normals[0].numpy()).max() <= 1e-3
    check = read_json_str(meta["freecloth.check"])
    assert check["max_abs_diff_points_m"] <= 1e-4 and len(check["frames"]) == 2


def read_json_str(text: str) -> dict[str, Any]:
    import json

    return json.loads(text)


def test_onnx_export_is_deterministic_and_refuses_foreign_files(
    run: Path, onnx_file: Path, demo_pipeline: dict[str, Any], tmp_path: Path
) -> None:
    again = tmp_path / "again.onnx"
    export_onnx_command(run, again, demo_pipeline["cache"], frames=2)
    assert again.read_bytes() == onnx_file.read_bytes()
    export_onnx_command(run, again, demo_pipeline["cache"], frames=2)  # its own export may be replaced
    foreign = tmp_path / "notes.onnx"
    foreign.write_text("mine")
    with pytest.raises(FreeclothError, match="not a freecloth ONNX export"):
        export_onnx_command(run, foreign, demo_pipeline["cache"])
    assert foreign.read_text() == "mine"
    with pytest.raises(FreeclothError, match=r"notes\.onnx: not an ONNX model"):
        OnnxPredictor(foreign)


# --------------------------------------------------------------------------------------------- animate == eval


@pytest.mark.parametrize("runtime", ["torch", "onnx"])
def test_animating_a_test_frame_gives_evals_prediction(
    runtime: str, run: Path, onnx_file: Path, demo_pipeline: dict[str, Any], tmp_path: Path
) -> None:
    """The pose of a preprocessed test frame (the frames artifact's own npz) animated gives the points `freecloth
    eval` predicts for that frame: exactly with torch, within 1e-4 m through onnxruntime."""
    res = evaluate_run(
        run, "test", frames=1, views=("front",), resolution=64, pictures=1, fid=False, gt_mesh=False,
        out_dir=tmp_path / "eval", protocols="official",
    )  # fmt: skip
    frame_id = int(res["per_frame"][0]["frame"])
    ev = read_ply(tmp_path / "eval" / f"pred-{frame_id:04d}.ply")
    frames_dir = demo_pipeline["results"]["frames"].artifact.path
    motion = frame_path(frames_dir, frame_id)
    assert "pose" in load_npz(motion)
    out = animate_command(
        run, str(motion), demo_pipeline["cache"], out=tmp_path / "anim", runtime=runtime,
        onnx_file=onnx_file if runtime == "onnx" else None, points="eval", video=False,
    )  # fmt: skip
    an = read_ply(tmp_path / "anim" / "frame-00000.ply")
    assert out["motion"]["frames"] == 1 and len(an) == len(ev)
    if runtime == "torch":
        assert np.array_equal(xyz(an), xyz(ev)) and np.array_equal(xyz(an, "n"), xyz(ev, "n"))
        assert np.array_equal(an["branch"], ev["branch"])
    else:  # the same cloud up to float rounding: compare each point with its nearest eval point
        from scipy.spatial import cKDTree

        d, j = cKDTree(xyz(ev)).query(xyz(an))
        assert d.max() <= 1e-4
        assert np.array_equal(an["branch"], ev["branch"][j])


# ------------------------------------------------------------------------------------------------------ motions


def test_pose_files_stream_in_chunks_and_errors_name_the_field(body_model: Any, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    poses = (rng.normal(size=(7, body_model.pose_dim)) * 0.05).astype(np.float32)
    np.savez_compressed(tmp_path / "seq.npz", poses=poses, fps=np.float64(24.0))
    m = read_pose_file(tmp_path / "seq.npz", body_model.pose_dim)
    assert (m.n_frames, m.fps, m.name) == (7, 24.0, "seq")
    blocks = list(m.chunks(3))
    assert [len(b) for b in blocks] == [3, 3, 1]
    assert np.array_equal(np.concatenate(blocks), poses)
    np.save(tmp_path / "seq.npy", poses.astype(np.float64))
    assert np.array_equal(
        np.concatenate(list(read_pose_file(tmp_path / "seq.npy", body_model.pose_dim).chunks(2))), poses
    )
    np.savez(tmp_path / "one.npz", pose=poses[4])
    one = read_pose_file(tmp_path / "one.npz", body_model.pose_dim)
    assert one.n_frames == 1 and np.array_equal(next(one.chunks())[0], poses[4])

    np.savez(tmp_path / "short.npz", poses=poses[:, :-1])
    with pytest.raises(FreeclothError, match=r"short\.npz: poses: expected \(T, \d+\) float"):
        read_pose_file(tmp_path / "short.npz", body_model.pose_dim)
    bad = poses.copy()
    bad[5, 2] = np.nan
    np.savez(tmp_path / "nan.npz", poses=bad)
    with pytest.raises(FreeclothError, match=r"nan\.npz: poses: row 5 contains NaN"):
        list(read_pose_file(tmp_path / "nan.npz", body_model.pose_dim).chunks(2))
    np.savez(tmp_path / "other.npz", trans=poses[:, :3])
    with pytest.raises(FreeclothError, match=r"other\.npz: poses: missing"):
        read_pose_file(tmp_path / "other.npz", body_model.pose_dim)
    np.savez(tmp_path / "rate.npz", poses=poses, fps=np.float64(-1))
    with pytest.raises(FreeclothError, match=r"rate\.npz: fps"):
        read_pose_file(tmp_path / "rate.npz", body_model.pose_dim)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FreeclothError, match=r"junk\.npz: not a readable \.npz"):
        read_pose_file(tmp_path / "junk.npz", body_model.pose_dim)


def test_generators_are_seeded_and_shaped(body_model: Any) -> None:
    from pipeline.sources.demo.poses import random_poses, walk_cycle

    walk = np.concatenate(list(generated_motion(body_model, "walk", 2 * WALK_CYCLE_FRAMES + 3, 0).chunks(16)))
    assert walk.shape == (2 * WALK_CYCLE_FRAMES + 3, body_model.pose_dim)
    assert np.array_equal(walk[:WALK_CYCLE_FRAMES], walk_cycle(body_model, WALK_CYCLE_FRAMES).poses)
    assert np.array_equal(walk[WALK_CYCLE_FRAMES:], walk[: WALK_CYCLE_FRAMES + 3])  # periodic
    n = 2 * RANDOM_KEY_EVERY + 1
    a = np.concatenate(list(generated_motion(body_model, "random", n, 7).chunks()))
    b = np.concatenate(list(generated_motion(body_model, "random", n, 7).chunks()))
    c = np.concatenate(list(generated_motion(body_model, "random", n, 8).chunks()))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    keys = random_poses(body_model, 3, 7)
    for k in range(3):  # the key poses are the demo's random poses (rotations up to the rotvec round trip)
        assert np.allclose(a[k * RANDOM_KEY_EVERY], keys[k], atol=1e-5)
    step = np.abs(np.diff(a, axis=0)).max()
    jump = np.abs(keys[1] - keys[0]).max()
    assert step < jump  # in-between frames move smoothly, not from key to key
    with pytest.raises(FreeclothError, match="unknown generator"):
        generated_motion(body_model, "dance", 3)


# ---------------------------------------------------------------------------------------------------- the folder


def test_animate_writes_frames_sheet_video_and_guards_the_folder(
    run: Path, demo_pipeline: dict[str, Any], tmp_path: Path
) -> None:
    cache = demo_pipeline["cache"]
    out = tmp_path / "walk"
    res = animate_command(run, "walk", cache, out=out, frames=5)
    doc = read_json(out / ANIMATE_JSON)
    names = [f"frame-{i:05d}.ply" for i in range(5)]
    assert doc["files"][:5] == names and "contact.png" in doc["files"]
    assert doc["motion"]["frames"] == 5 and doc["runtime"] == "torch"
    model = load_model(run)
    for name in names:
        t = read_ply(out / name)
        assert len(t) == model.n_output_points == doc["points_per_frame"]
        assert np.array_equal(t["branch"], model.branch.numpy())
        assert np.allclose(np.linalg.norm(xyz(t, "n"), axis=1), 1.0, atol=1e-5)
    first = [(out / n).read_bytes() for n in names]
    assert not np.array_equal(xyz(read_ply(out / names[0])), xyz(read_ply(out / names[2])))  # it moves
    sheet = load_png(out / "contact.png")
    assert sheet.ndim == 3 and sheet.shape[0] > 100 and len(sheet_indices(5)) == 5
    if "animation.mp4" in doc["files"]:
        import cv2

        cap = cv2.VideoCapture(str(out / "animation.mp4"))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
        cap.release()
    assert res["timings"]["frames_per_second"] > 0

    animate_command(run, "walk", cache, out=out, frames=3, video=False)  # its own folder: replaced
    assert [(out / n).read_bytes() for n in names[:3]] == first[:3]  # the same inputs, the same bytes
    assert not (out / names[4]).exists() and not (out / "animation.mp4").exists()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FreeclothError, match="did not write"):
        animate_command(run, "walk", cache, out=out, frames=3)
    assert (out / "notes.txt").read_text() == "mine"
    with pytest.raises(FreeclothError, match="--points"):
        animate_command(run, "walk", cache, out=tmp_path / "p", frames=1, points="many")
    with pytest.raises(FreeclothError, match="--runtime onnx: needs --onnx"):
        animate_command(run, "walk", cache, out=tmp_path / "o", frames=1, runtime="onnx")


# ------------------------------------------------------------------------------------------------- AMASS, SMPL-X


def _fake_smplx(tmp_path: Path, n_v: int = 120) -> tuple[Path, np.ndarray, np.ndarray]:
    """A small SMPL-X-like model file (random body, every vertex on one joint, J_regressor = mean of its vertices'
    positions per joint) and the canonical body in freecloth axes. Returns (file, canonical_f (V, 3), joint (V,))."""
    from pipeline.body.smplx import SMPLX_JOINTS, SMPLX_PARENTS, SMPLX_TO_FREECLOTH

    rng = np.random.default_rng(0)
    canon_s = rng.normal(size=(n_v, 3)).astype(np.float32) * 0.3
    joint = np.concatenate([np.arange(SMPLX_JOINTS), rng.integers(0, SMPLX_JOINTS, n_v - SMPLX_JOINTS)])
    weights = np.zeros((n_v, SMPLX_JOINTS), np.float32)
    weights[np.arange(n_v), joint] = 1.0
    jr = weights.T / weights.sum(0)[:, None]
    kintree = np.stack([SMPLX_PARENTS, np.arange(SMPLX_JOINTS)]).astype(np.int64)
    path = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(path, J_regressor=jr, weights=weights, kintree_table=kintree, v_template=canon_s)
    return path, (canon_s.astype(np.float64) @ SMPLX_TO_FREECLOTH.T).astype(np.float32), joint


def test_amass_files_read_in_every_layout(tmp_path: Path) -> None:
    from pipeline.sources.motion import read_amass_motion

    rng = np.random.default_rng(1)
    poses = rng.normal(size=(5, 165)).astype(np.float32) * 0.2
    trans = rng.normal(size=(5, 3)).astype(np.float32)
    np.savez(tmp_path / "full.npz", poses=poses, trans=trans, mocap_frame_rate=np.float64(120), betas=np.zeros(16))
    m = read_amass_motion(tmp_path / "full.npz")
    full = np.concatenate(list(m.chunks(2)))
    assert (m.n_frames, m.fps) == (5, 120.0) and full.shape == (5, 168)
    assert np.array_equal(full[:, :165], poses) and np.array_equal(full[:, 165:], trans)
    split = {
        "root_orient": poses[:, :3], "pose_body": poses[:, 3:66], "pose_jaw": poses[:, 66:69],
        "pose_eye": poses[:, 69:75], "pose_hand": poses[:, 75:],
    }  # fmt: skip
    np.savez(tmp_path / "split.npz", trans=trans, mocap_framerate=np.float64(60), **split)
    s = read_amass_motion(tmp_path / "split.npz")
    assert s.fps == 60.0 and np.array_equal(np.concatenate(list(s.chunks(3))), full)
    smplh = np.concatenate([poses[:, :66], poses[:, 75:]], axis=1)  # (T, 156): no jaw / eyes
    np.savez(tmp_path / "smplh.npz", poses=smplh)
    h = np.concatenate(list(read_amass_motion(tmp_path / "smplh.npz").chunks()))
    assert np.array_equal(h[:, :66], poses[:, :66]) and np.array_equal(h[:, 75:165], poses[:, 75:])
    assert not h[:, 66:75].any() and not h[:, 165:].any()
    np.savez(tmp_path / "wide.npz", poses=np.zeros((3, 160), np.float32))
    with pytest.raises(FreeclothError, match=r"wide\.npz: poses: expected \(T, 165\)"):
        read_amass_motion(tmp_path / "wide.npz")
    np.savez(tmp_path / "ragged.npz", poses=poses, trans=trans[:4])
    with pytest.raises(FreeclothError, match=r"ragged\.npz: frames: the arrays disagree"):
        read_amass_motion(tmp_path / "ragged.npz")


def test_smplx_posing_is_lbs_about_the_joints(tmp_path: Path) -> None:
    from pipeline.body.smplx import SMPLX_TO_FREECLOTH
    from pipeline.body.smplx_pose import SMPLX_POSE_DIM, load_smplx_poser
    from pipeline.sources.demo.rotations import rotvec_to_matrix

    path, canon_f, joint = _fake_smplx(tmp_path)
    poser = load_smplx_poser(path, canon_f)
    a = SMPLX_TO_FREECLOTH
    canon_s = canon_f.astype(np.float64) @ a  # rows: A^T c_f
    joints = np.stack([canon_s[joint == j].mean(0) for j in range(55)])
    rest = poser.pose(np.zeros(SMPLX_POSE_DIM))
    assert np.allclose(rest.vertices, canon_s, atol=1e-6)  # AMASS's zero pose: the Y-up body lying in a Z-up world
    pose = np.zeros(SMPLX_POSE_DIM)
    pose[:3] = (np.pi / 2, 0, 0)  # stands it up: R_x(90°) = A, about the root joint
    pose[3 * 4 : 3 * 4 + 3] = (0.4, -0.2, 0.1)  # and bends the left knee
    pose[-3:] = (0.1, 0.2, 0.3)
    out = poser.pose(pose)
    root, knee = joints[0], joints[4]
    up = canon_s @ a.T - root @ a.T + root + pose[-3:]
    on_root = joint == 0
    assert np.allclose(out.vertices[on_root], up[on_root], atol=1e-5)
    r_knee = a @ rotvec_to_matrix(pose[12:15])  # its ancestors (hip) do not rotate: it turns about its rest joint
    on_knee = joint == 4
    expect = (canon_s[on_knee] - knee) @ r_knee.T + (knee - root) @ a.T + root + pose[-3:]
    assert np.allclose(out.vertices[on_knee], expect, atol=1e-5)
    homo = np.concatenate([canon_f, np.ones((len(canon_f), 1))], axis=1)
    assert np.allclose(np.einsum("vij,vj->vi", out.transforms, homo)[:, :3], out.vertices, atol=1e-5)
    y_up = load_smplx_poser(path, canon_f, world_up="y").pose(np.zeros(SMPLX_POSE_DIM))
    assert np.allclose(y_up.vertices, canon_f, atol=1e-6)  # in the model's own frame the zero pose is the canonical
    (tmp_path / "bad").mkdir()
    np.savez(tmp_path / "bad" / "SMPLX_NEUTRAL.npz", weights=np.zeros((3, 55)))
    with pytest.raises(FreeclothError, match="missing key 'J_regressor'"):
        load_smplx_poser(tmp_path / "bad", canon_f)
