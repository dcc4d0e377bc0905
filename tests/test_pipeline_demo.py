"""The whole preprocessing DAG on a small real demo subject: artifacts, cache behaviour, determinism, CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from conftest import make_cache, write_small_manifest

from pipeline.dag import PIPELINE
from pipeline.engine.cache import verify
from pipeline.io import load_npz
from pipeline.subject import load_subject

ROOT = Path(__file__).resolve().parents[1]


def test_every_stage_ran_and_is_intact(demo_pipeline) -> None:
    res = demo_pipeline["results"]
    assert list(res) == ["body", "frames", "render", "segment", "cutmap", "shards"]
    for r in res.values():
        assert verify(r.artifact) == [], r.stage


def test_frames_and_body_contents(demo_pipeline) -> None:
    res = demo_pipeline["results"]
    body = load_npz(res["body"].artifact.file("body.npz"))
    index = json.loads(res["frames"].artifact.file("index.json").read_text())
    assert len(index["frames"]) == 8 and index["canonical_frame"] == 0  # the rest frame
    assert [r["split"] for r in index["frames"]].count("test") == 2
    f = load_npz(res["frames"].artifact.path / "frames" / "0003.npz")
    assert f["scan_points"].shape == (8000, 3) and f["bp_gt_label"].shape == body["bp_face"].shape
    assert f["clearance"][0] >= 0.005 - 1e-6
    stats = res["frames"].artifact.manifest["stats"]
    assert stats["min_clearance_m"] >= 0.005 - 1e-6


def test_cutmap_accuracy_against_ground_truth(demo_pipeline) -> None:
    acc = demo_pipeline["results"]["cutmap"].artifact.manifest["stats"]["accuracy"]
    assert acc["iou_generated"] >= 0.9 and acc["iou_unclothed"] >= 0.9


def test_shards_hold_every_frame_and_the_cutmap(demo_pipeline) -> None:
    res = demo_pipeline["results"]
    art = res["shards"].artifact
    rows = art.manifest["stats"]["rows"]
    n = len(load_npz(res["body"].artifact.file("body.npz"))["bp_face"])
    assert rows["train"]["frames"] == 6 and rows["test"]["frames"] == 2
    assert rows["train"]["body"] == 6 * n and rows["test"]["scan"] == 2 * 8000
    sub = load_npz(art.file("subject.npz"))
    cut = load_npz(res["cutmap"].artifact.file("cutmap.npz"))
    np.testing.assert_array_equal(sub["cutmap"], cut["labels"])
    assert sub["leg_ids"].shape == (4, 256)
    meta = json.loads(art.file("subject.json").read_text())
    assert meta["cutmap_key"] == res["cutmap"].key
    # the per-point transforms in the shards take canonical body points to the posed ones (T_i p_c = x)
    t = pq.read_table(art.path / "train" / "body-000.parquet", filters=[("frame", "=", 2)])
    T = np.stack([t[f"transform_{k}"].to_numpy() for k in range(12)], axis=1).reshape(-1, 3, 4)  # shard schema 3
    xyz = np.stack([t[f"xyz_{k}"].to_numpy() for k in range(3)], axis=1)
    pc = sub["bp_canonical"]
    np.testing.assert_allclose(np.einsum("nij,nj->ni", T[:, :, :3], pc) + T[:, :, 3], xyz, atol=1e-5)


def test_rerun_is_cached_and_one_param_invalidates_downstream_only(demo_pipeline, tmp_path) -> None:
    s, cache = demo_pipeline["subject"], demo_pipeline["cache"]
    again = PIPELINE.run(s, cache, ["shards"])
    assert all(r.status == "cached" for r in again.values())
    cutmap = s.stages.cutmap.model_validate({**s.stages.cutmap.model_dump(), "vote_radius": 0.02})
    changed = s.model_copy(update={"stages": s.stages.model_copy(update={"cutmap": cutmap})})
    plan_old = {p.stage.name: p.key for p in PIPELINE.plan(s, ["shards"])}
    plan_new = {p.stage.name: p.key for p in PIPELINE.plan(changed, ["shards"])}
    same = [n for n in plan_old if plan_old[n] == plan_new[n]]
    assert same == ["body", "frames", "render", "segment"]


def test_same_inputs_give_byte_identical_artifacts(demo_pipeline, tmp_path) -> None:
    """A second, independent cache rebuilds body, frames and render with identical file hashes."""
    subject = load_subject(demo_pipeline["manifest"])
    cache2 = make_cache(tmp_path / "cache2")
    res2 = PIPELINE.run(subject, cache2, ["render"], workers=1)  # serial vs the fixture's 2 workers
    for stage in ("body", "frames", "render"):
        a = demo_pipeline["results"][stage].artifact.manifest["files"]
        b = res2[stage].artifact.manifest["files"]
        assert {k: v["sha256"] for k, v in a.items()} == {k: v["sha256"] for k, v in b.items()}, stage


def _cli(args: list[str], cache: Path, manifests: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests))
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=env)


def test_cli_warm_run_inspect_verify(demo_pipeline) -> None:
    cache = demo_pipeline["cache"].root
    manifests = demo_pipeline["manifest"].parent
    r = _cli(["preprocess", "subject", "test-skirt"], cache, manifests)
    assert r.returncode == 0, r.stderr
    assert "nothing to do" in r.stdout
    assert sum(line.split()[1:2] == ["cached"] for line in r.stdout.splitlines()) == 6
    r = _cli(["inspect", "--json"], cache, manifests)
    rows = json.loads(r.stdout)
    assert {row["stage"] for row in rows} >= {"body", "frames", "render", "segment", "cutmap", "shards"}
    r = _cli(["inspect", "test-skirt/shards"], cache, manifests)
    assert r.returncode == 0 and "row groups" in r.stdout and "xyz_0: float not null" in r.stdout
    r = _cli(["cutmap", "test-skirt", "--viz"], cache, manifests)
    assert r.returncode == 0 and "IoU generated" in r.stdout
    png = Path(r.stdout.strip().splitlines()[-1].split(": ", 1)[1])
    assert png.is_file() and png.read_bytes()[:4] == b"\x89PNG"
    assert _cli(["inspect", "--verify"], cache, manifests).returncode == 0
    for target in ("test-skirt/frames", "test-skirt/shards"):  # the stage's own PNG / one made on demand
        r = _cli(["inspect", target, "--viz"], cache, manifests)
        assert r.returncode == 0, r.stderr
        png = Path(r.stdout.strip().split(": ", 1)[1])
        assert png.is_file() and png.read_bytes()[:4] == b"\x89PNG"
    r = _cli(["inspect", "test-skirt/frames", "--json"], cache, manifests)
    info = json.loads(r.stdout)
    assert info["manifest"]["stats"]["frames"] == 8 and "contact.png" in info["images"]


def test_verify_names_a_tampered_file(demo_pipeline, tmp_path) -> None:
    subject = load_subject(demo_pipeline["manifest"])
    cache = make_cache(tmp_path / "c")
    res = PIPELINE.run(subject, cache, ["render"])
    target = res["render"].artifact.path / "front.png"
    data = bytearray(target.read_bytes())
    data[100] ^= 0xFF
    target.write_bytes(bytes(data))
    r = _cli(["inspect", "--verify"], cache.root, demo_pipeline["manifest"].parent)
    assert r.returncode == 1 and "front.png" in r.stdout


def test_kill_9_midway_then_rerun_matches_clean_run(demo_pipeline, tmp_path) -> None:
    manifests = tmp_path / "m"
    manifests.mkdir()
    write_small_manifest(manifests)
    cache = make_cache(tmp_path / "c").root
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests))
    p = subprocess.Popen(
        [sys.executable, str(ROOT / "cli.py"), "-q", "preprocess", "subject", "test-skirt", "--until", "render"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list((cache / "tmp").glob("frames-*/frames/0002.npz")):
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)  # the CLI and its worker processes
    p.wait()
    assert not (cache / "artifacts" / "frames").exists() or not any((cache / "artifacts" / "frames").iterdir())
    r = _cli(["preprocess", "subject", "test-skirt", "--until", "render"], cache, manifests)
    assert r.returncode == 0, r.stderr
    clean = demo_pipeline["results"]
    for stage in ("body", "frames", "render"):
        key = (cache / "refs" / "test-skirt" / f"{stage}.json").read_text()
        assert clean[stage].key in key
        art = clean[stage].artifact.manifest["files"]
        got = json.loads((cache / "artifacts" / stage / clean[stage].key / "manifest.json").read_text())["files"]
        assert {k: v["sha256"] for k, v in art.items()} == {k: v["sha256"] for k, v in got.items()}
    assert list((cache / "tmp").iterdir()) == []


def test_bones_reproduce_vertex_transforms_on_the_training_path(demo_pipeline) -> None:
    """The per-frame bones + skinning weights in the shards give the stored per-vertex transforms and vertices, so
    training reads only the scan table per step."""
    import torch

    from model.train.data import ShardReader, dense_skin_weights, load_subject_constants, skin_vertices, train_columns

    art = demo_pipeline["results"]["shards"].artifact
    assert art.manifest["stats"]["bones_lbs_max_error"] < 1e-5
    assert train_columns(art.path) == {"scan": ("xyz", "normal")}
    sub = load_subject_constants(art.path)
    r = ShardReader(art.path, "train")
    f = r.read(3)
    weights = dense_skin_weights(sub["skin_indices"], sub["skin_weights"], r.bones.shape[1])
    bones = torch.from_numpy(f["bones"][None].copy())
    xyz, t = skin_vertices(bones, weights, torch.from_numpy(sub["canonical_vertices"]))
    np.testing.assert_allclose(t[0].numpy(), f["verts_transform"], atol=1e-5)
    np.testing.assert_allclose(xyz[0].numpy(), f["verts_xyz"], atol=1e-5)
