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
from pipeline.engine.io import load_npz, load_png, read_json
from pipeline.errors import FreeclothError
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
