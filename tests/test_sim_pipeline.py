"""A small simulated-garment subject through the DAG: per-frame quality in the manifest, ground truth from the
simulation, the cut map (geometric and SAM backends) on its fused scans, kill -9 mid-simulation then a re-run."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import make_cache

from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache
from pipeline.errors import FreeclothError
from pipeline.io import load_npz, read_json
from pipeline.subject import load_subject

TINY = """
id: {id}
source: demo
body:
  phenotype: {{gender: 1.0, age: 0.67}}
garment:
  type: skirt
  mode: simulated
  sim:
    columns: 32
    row_spacing: 0.04
    substeps: 10
    drape_s: 0.3
    blend_s: 0.2
    move_s: 0.2
    hold_s: 0.1
    walk_period_s: 0.6
    checks: {{max_body_crossings: {crossings}}}
frames:
  scan_points: 4000
  scan: {{mode: fused, capture_points: 30000, poisson_depth: 7}}
  sequences:
    - {{name: rest, kind: rest, frames: 1, split: train}}
    - {{name: walk, kind: walk, frames: 3, split: train}}
    - {{name: random-t, kind: random, frames: 2, seed: 5, split: test}}
stages:
  render: {{resolution: 384}}
"""


def _manifest(d: Path, sid: str = "sim-tiny", crossings: float = 0.05, only_rest: bool = False) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"{sid}.yaml"
    text = TINY.format(id=sid, crossings=crossings)
    if only_rest:
        text = "".join(
            line for line in text.splitlines(True) if "kind: walk" not in line and "kind: random" not in line
        )
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory, body_model) -> dict:
    root = tmp_path_factory.mktemp("sim")
    manifest = _manifest(root / "m")
    cache = make_cache(root / "cache")
    results = PIPELINE.run(load_subject(manifest), cache, ["cutmap"], workers=2)
    return {"cache": cache, "results": results, "manifest": manifest}


def test_frames_manifest_holds_the_quality_of_every_frame(sim_run: dict) -> None:
    art = sim_run["results"]["frames"].artifact
    stats = art.manifest["stats"]
    assert stats["frames"] == 6 and set(stats["quality"]) == {str(i) for i in range(6)}
    for q in stats["quality"].values():
        assert q["finite"] == 1 and q["penetrating"] == 0 and q["stretch_p99"] < 0.2
    sim = stats["sim"]
    assert sim["cloth_vertices"] > 300 and sim["s_per_frame_per_core"] > 0 and sim["resumed_sequences"] == 0
    assert sim["bounds"]["max_body_crossings"] == 0.05 and sim["worst"]["penetrating"] == 0
    index = read_json(art.file("index.json"))
    assert all("cloth_quality" in r for r in index["frames"])
    assert not (Path(sim_run["cache"].root) / "sim-checkpoints").exists() or not any(
        (Path(sim_run["cache"].root) / "sim-checkpoints").iterdir()
    )  # checkpoints are gone once the artifact exists
    # warp compiled newton's kernels under the freecloth cache (shared with the machine's cache in tests)
    assert any((Path(sim_run["cache"].root) / "warp").glob("*/wp_newton*"))


def test_ground_truth_comes_from_the_simulated_cloth(sim_run: dict) -> None:
    from pipeline.body.geometry import barycentric_interpolate
    from pipeline.stages.body import load_body

    art = sim_run["results"]["frames"].artifact
    body = load_body(sim_run["results"]["body"].artifact)
    walk = [load_npz(art.path / "frames" / f"{i:04d}.npz") for i in (1, 2)]
    for f in walk:
        g = f["garment_vertices"]
        assert g.shape[1] == 3 and np.isfinite(g).all()
        lab = f["bp_gt_label"]
        assert set(np.unique(lab)) == {0, 1, 2}
        pos = barycentric_interpolate(f["posed_vertices"], body["faces"], body["bp_face"], body["bp_bary"])
        gen = pos[lab == 2]
        assert gen[:, 2].max() <= g[:, 2].max() + 0.01 and gen[:, 2].min() >= g[:, 2].min() - 0.01
        # the scan is one welded surface whose labels are GT for evaluation
        assert set(np.unique(f["scan_face_label"])) == {0, 1, 2} and len(f["scan_points"]) == 4000
    assert not np.array_equal(walk[0]["garment_vertices"], walk[1]["garment_vertices"])


def test_cut_map_of_a_simulated_subject(sim_run: dict) -> None:
    seg = sim_run["results"]["segment"].artifact.manifest["stats"]
    assert min(seg["mask_iou"].values()) > 0.9
    acc = sim_run["results"]["cutmap"].artifact.manifest["stats"]["accuracy"]
    assert acc["iou_generated"] > 0.85 and acc["iou_deformed"] > 0.75


def test_contact_growth_finds_the_cloth_lying_on_the_body(sim_run: dict) -> None:
    """The draped skirt rests on the hips and buttocks as close as a near-body top: without the contact growth the
    welded-scan mask misses those parts."""
    from pipeline.stages.body import load_body
    from pipeline.stages.render import canonical_frame, load_views
    from pipeline.stages.segment import GeometricParams, GeometricSegmenter, gt_loose_masks, mask_iou

    res = sim_run["results"]
    body = load_body(res["body"].artifact)
    _, frame = canonical_frame(res["frames"].artifact)
    views = load_views(res["render"].artifact)
    gt = gt_loose_masks(views, frame["scan_face_label"])
    ious = {}
    for contact in (True, False):
        seg = GeometricSegmenter(GeometricParams(contact=contact))
        masks = seg.segment(views, frame, body)
        assert not seg.last_layers  # one welded surface
        ious[contact] = min(mask_iou(masks[n], gt[n]) for n in views)
    print(f"welded-scan mask IoU (worse view): contact growth {ious[True]:.4f}, without {ious[False]:.4f}")
    # measured on this tiny subject: 0.967 with, 0.877 without (on the full sim-skirt rest frame: 0.980 with, 0.653
    # without, before the rim rule of segment v2)
    assert ious[True] > 0.9 and ious[True] > ious[False] + 0.05


def test_sam_backend_runs_on_a_simulated_subject(sim_run: dict, tmp_path: Path) -> None:
    from test_sam import export_tiny_sam

    enc, dec = export_tiny_sam(tmp_path)
    text = (
        sim_run["manifest"]
        .read_text()
        .replace(
            "  render: {resolution: 384}\n",
            f"  render: {{resolution: 384}}\n  segment: {{backend: sam, sam_encoder: {enc}, sam_decoder: {dec}}}\n",
        )
    )
    p = tmp_path / "sim-tiny.yaml"
    p.write_text(text)
    res = PIPELINE.run(load_subject(p), sim_run["cache"], ["cutmap"])
    assert res["frames"].status == "cached"  # the simulation is not redone for another segmenter
    stats = res["segment"].artifact.manifest["stats"]
    assert stats["backend"] == "sam" and set(stats["mask_iou"]) == {"front", "back"}
    assert "accuracy" in res["cutmap"].artifact.manifest["stats"]


def test_out_of_bounds_frames_fail_the_stage_naming_the_frame(tmp_path: Path, body_model) -> None:
    manifest = _manifest(tmp_path / "m", "sim-strict", crossings=0.0, only_rest=True)
    bad = manifest.read_text().replace("checks: {max_body_crossings: 0.0}", "checks: {max_stretch_p99: 0.0001}")
    manifest.write_text(bad)
    cache = make_cache(tmp_path / "cache")
    with pytest.raises(FreeclothError, match=r"frames: frame 0 \(sequence rest, #0\): stretch_p99 [0-9.]+ out of bou"):
        PIPELINE.run(load_subject(manifest), cache, ["frames"])
    assert all(a.stage != "frames" for a in cache.artifacts())


def _run_in_new_session(manifest: Path, cache_root: Path) -> None:
    os.setsid()  # its own process group: the kill below reaches the pool's workers too
    PIPELINE.run(load_subject(manifest), Cache(cache_root), ["frames"], workers=2)


def test_kill_9_mid_simulation_then_rerun_matches_the_clean_run(sim_run: dict, tmp_path: Path) -> None:
    import multiprocessing as mp

    manifest = _manifest(tmp_path / "m")
    cache = make_cache(tmp_path / "c")
    p = mp.get_context("fork").Process(target=_run_in_new_session, args=(manifest, cache.root))
    p.start()
    deadline = time.time() + 300
    while time.time() < deadline and p.is_alive() and not list((cache.root / "sim-checkpoints").glob("*/seq*.npz")):
        time.sleep(0.05)
    assert p.is_alive(), "the run ended before it could be killed"
    os.killpg(p.pid, signal.SIGKILL)  # kill -9, with at least one sequence simulated and the stage unfinished
    p.join()
    assert all(a.stage != "frames" for a in cache.artifacts())
    res = PIPELINE.run(load_subject(manifest), Cache(cache.root), ["frames"], workers=2)
    clean = sim_run["results"]["frames"]
    assert res["frames"].key == clean.key
    assert res["frames"].artifact.manifest["stats"]["sim"]["resumed_sequences"] >= 1
    got = {k: v["sha256"] for k, v in res["frames"].artifact.manifest["files"].items()}
    assert got == {k: v["sha256"] for k, v in clean.artifact.manifest["files"].items()}


def test_simulated_manifests_validate() -> None:
    from pipeline.subject import find_subject

    for sid in ("sim-skirt", "sim-longdress"):
        s = find_subject(sid)
        g = s.garment_spec()
        assert g.mode == "simulated" and s.frames.scan.mode == "fused" and sum(s.splits().values()) >= 64
        assert [q.split for q in s.frames.sequences] == [q.split for q in find_subject("demo-skirt").frames.sequences]
    assert json.dumps(find_subject("demo-skirt").garment_spec().model_dump()).find("simulated") < 0
