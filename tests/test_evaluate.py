"""Evaluation (`model.eval.protocol`, `freecloth eval`): metrics.json keys and values on a real (tiny, briefly trained)
run of the small demo subject, PLY round trips, the side-by-side picture, `--compare`, one-line errors, FID with the
real Inception weights."""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from commands.eval import eval_command
from model.eval.cameras import OrthographicCamera
from model.eval.exports import BRANCH_COLORS, ply_bytes, write_ply
from model.eval.metrics import (
    FID_WEIGHTS_ENV,
    InceptionFID,
    chamfer_distance,
    feature_statistics,
    fid_from_features,
    frechet_distance,
    locate_fid_weights,
    normal_consistency,
    normal_map_mse,
)
from model.eval.plan import eval_dir, load_run, up_axis_of
from model.eval.protocol import METRICS_JSON, METRICS_MD, evaluate_run
from model.eval.render import render_points
from model.eval.report import compare_markdown
from model.net.freecloth import SubjectConstants
from model.train.checkpoints import CHECKPOINT, load_checkpoint, save_checkpoint
from model.train.config import TrainConfig
from model.train.data import FrameDataset
from model.train.loop import train
from pipeline.errors import FreeclothError
from pipeline.io import load_png

RES = 128
VIEWS2 = ("front", "back")


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> Iterator[None]:
    """Single-threaded torch for this module (splatting, FPS and Inception run faster so on a busy 2-core box)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


def _console() -> Any:
    from rich.console import Console

    return Console(file=io.StringIO(), width=200, color_system=None)


@pytest.fixture(scope="module")
def runs(demo_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two tiny runs on the small demo subject, 2 training steps each: hybrid and deform-only."""
    root = tmp_path_factory.mktemp("eval-runs")
    out = {}
    for name, deform_only in (("hybrid", False), ("deform-only", True)):
        over = {"device": "cpu", "epochs": 1, "checkpoint_every": 0, "deform_only": deform_only}
        train(TrainConfig.from_preset("tiny").with_overrides(over), demo_shards, root / name, stop_after=2)
        out[name] = root / name
    return out


@pytest.fixture(scope="module")
def evaluated(runs: dict[str, Path]) -> dict[str, Any]:
    """The hybrid run evaluated on both test frames under both protocols (official primary), 2 views at 128², one
    picture, a Poisson mesh, real FID."""
    return evaluate_run(runs["hybrid"], "test", views=VIEWS2, resolution=RES, pictures=1, mesh=True)


# --------------------------------------------------------------------------------------------------- metrics


def test_metrics_json_keys_and_values(evaluated: dict[str, Any], runs: dict[str, Path], demo_shards: Path) -> None:
    out = eval_dir(runs["hybrid"], "test")
    m = json.loads((out / METRICS_JSON).read_text())
    assert (out / METRICS_MD).is_file() and (out / "timings.json").is_file()
    for key in ("subject", "variant", "split", "frames", "overall", "views", "branches", "regions", "per_frame", "fid"):
        assert key in m, key
    assert m["variant"] == "hybrid" and m["split"] == "test" and m["n_frames"] == 2 == len(m["per_frame"])
    consts = SubjectConstants.load(demo_shards)
    assert m["n_eval_points"] == consts.n_points
    assert m["primary_protocol"] == "official" and list(m["protocols"]) == ["official", "paper"]
    assert m["overall"] == m["protocols"]["official"]["overall"] and m["render"]["normal_frame"] == "world"
    assert m["protocols"]["paper"]["render"]["normal_frame"] == "view"
    assert m["protocols"]["official"]["render"]["splat_shape"] == "square"
    assert m["protocols"]["official"]["render"]["radius_px"] == 2.5
    o = m["overall"]
    for key in ("cd", "cd_1e-4", "cd_pred_to_gt", "cd_gt_to_pred", "nml", "nml_1e-1", "mse", "mse_1e-2", "fid"):
        assert o[key] is not None and math.isfinite(o[key]), key
    assert o["cd"] > 0 and o["cd"] == pytest.approx(o["cd_pred_to_gt"] + o["cd_gt_to_pred"])
    assert o["cd_1e-4"] == pytest.approx(o["cd"] * 1e4) and o["nml_1e-1"] == pytest.approx(o["nml"] * 10)
    assert 0 < o["nml"] <= 2.0
    paper = m["protocols"]["paper"]["overall"]
    assert paper["cd_gt_to_pred"] == pytest.approx(o["cd_gt_to_pred"])  # scan → model is the same in both
    assert paper["cd_pred_to_gt"] > o["cd_pred_to_gt"]  # the point distance bounds its normal component
    assert paper["nml"] == pytest.approx(3 * o["nml"])  # ‖·‖₁ vs its mean over the 3 components
    assert o["fid_images"] == 2 * len(VIEWS2) and o["fid"] > 0
    assert set(m["views"]) == set(VIEWS2)
    for v, s in m["views"].items():
        assert 0.0 <= s["mse"] <= 4.0, v
        assert s["mse"] <= s["mse_fg"] <= 4.0  # the error lives inside the union of the two foregrounds
        assert s["mse_1e-2"] == pytest.approx(100 * s["mse"])
        assert s["fid_images"] == 2
        assert s["mse_mesh"] is not None and 0 <= s["mse_gt_points_vs_mesh"] < s["mse_mesh"]  # GT mesh found
    for row in m["per_frame"]:
        counts = row["branch_counts"]
        assert sum(counts.values()) == row["n_eval"] <= m["n_eval_points"]
        assert row["cd"] > 0 and set(row["views"]) == set(VIEWS2)
    # per branch: generated vs the loose-garment scan points, deformed vs the near-body garment
    assert m["branches"]["generated"]["scan_label"] == 2 and m["branches"]["deformed"]["scan_label"] == 1
    assert m["branches"]["generated"]["cd"] > 0
    assert m["regions"]["generated"] == m["branches"]["generated"]  # hybrid: regions are the branches

    # the exported PLY is the evaluated cloud: its CD against the GT scan is the per-frame CD
    import trimesh

    ply = out / evaluated["files"]["ply"][0]
    frame = int(ply.stem.split("-")[1])
    row = next(r for r in m["per_frame"] if r["frame"] == frame)
    ds = FrameDataset(demo_shards, "test", {"scan": ("xyz", "normal")})
    gt = ds[row["index"]]
    cloud = trimesh.load(ply, process=False)
    assert len(cloud.vertices) == row["n_eval"]
    assert chamfer_distance(cloud.vertices, gt["scan_xyz"]) == pytest.approx(row["protocols"]["paper"]["cd"], rel=1e-6)
    # the official CD, from scratch in float64: point-to-plane pred → GT + squared GT → pred
    from scipy.spatial import cKDTree

    pv, gp, gn = np.asarray(cloud.vertices, np.float64), gt["scan_xyz"].astype(np.float64), gt["scan_normal"]
    _, j = cKDTree(gp).query(pv)
    d_back, _ = cKDTree(pv).query(gp)
    plane = np.mean(np.einsum("ij,ij->i", gp[j] - pv, gn[j].astype(np.float64)) ** 2) + np.mean(d_back**2)
    assert row["cd"] == row["protocols"]["official"]["cd"] == pytest.approx(plane, rel=1e-6)
    # Poisson mesh of the pictured frame
    mesh = trimesh.load(out / evaluated["files"]["meshes"][0], process=False)
    assert len(mesh.faces) > 1000


def test_official_protocol_defaults_render_1024_squares_in_the_world_frame(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    kw: dict[str, Any] = {"frames": 1, "views": ("front",), "pictures": 0, "fid": False, "gt_mesh": False}
    m = evaluate_run(runs["deform-only"], "test", out_dir=tmp_path, protocols="official", **kw)
    assert list(m["protocols"]) == ["official"]
    r = m["render"]
    assert (r["resolution"], r["radius_px"], r["splat_shape"], r["normal_frame"]) == (1024, 2.5, "square", "world")
    assert r["camera"] == "pinhole (official)"
    assert 0 < m["views"]["front"]["coverage_gt"] < 1  # the official camera frames the demo body
    with pytest.raises(FreeclothError, match="--protocol"):
        evaluate_run(runs["deform-only"], "test", out_dir=tmp_path, protocols="ours", **kw)
    with pytest.raises(FreeclothError, match="--splat"):
        evaluate_run(runs["deform-only"], "test", out_dir=tmp_path, splat="big", **kw)


def test_square_splats_and_world_frame_normals() -> None:
    from model.eval.cameras import canonical_rotation

    cam = OrthographicCamera.create(center=(0.0, 0.0, 0.0), extent=1.0, resolution=65, up_axis="z")
    p = np.zeros((1, 3), np.float32)  # projects onto the centre of pixel (32, 32)
    n = np.asarray([[0.6, 0.0, 0.8]], np.float32)  # anny frame (Z up)
    disk = render_points(p, n, cam, "front", radius=2.5)
    square = render_points(p, n, cam, "front", radius=2.5, shape="square")
    assert int(disk.mask.sum()) == 21 and int(square.mask.sum()) == 25  # a pixel-centred point: r² ≤ 6.25 vs 5 × 5
    # world frame: the canonical (Y up) normal whatever the view; view frame: rotated with the view
    world = canonical_rotation("z") @ n[0]
    for view in ("front", "back", "left"):
        w = render_points(p, n, cam, view, radius=2.5, normal_frame="world")
        np.testing.assert_allclose(w.normal[w.mask][0].numpy(), world, atol=1e-6)
    back = render_points(p, n, cam, "back", radius=2.5)
    assert not np.allclose(back.normal[back.mask][0].numpy(), world, atol=1e-3)


def test_deform_only_regions_and_determinism(runs: dict[str, Path], tmp_path: Path) -> None:
    kw: dict[str, Any] = {"frames": 1, "views": ("front",), "resolution": 64, "pictures": 0, "fid": False}
    a = evaluate_run(runs["deform-only"], "test", out_dir=tmp_path / "a", **kw)
    b = evaluate_run(runs["deform-only"], "test", out_dir=tmp_path / "b", **kw)
    assert (tmp_path / "a" / METRICS_JSON).read_bytes() == (tmp_path / "b" / METRICS_JSON).read_bytes()
    assert a["variant"] == "deform-only" and "generated" not in a["branches"]
    # the loose region is scored through the deformed points that cover it
    assert a["regions"]["generated"]["n_pred"] > 0 and a["regions"]["generated"]["scan_label"] == 2
    assert a["n_output_points"] == a["n_eval_points"]  # N body points: nothing to FPS away
    cmp = compare_markdown(a, b)
    assert "+0.000 | = |" in cmp and "not comparable" not in cmp
    assert a["overall"]["fid"] is None and "FID skipped" in a["fid"]["note"]


def test_identical_clouds_and_maps_score_zero(demo_shards: Path) -> None:
    ds = FrameDataset(demo_shards, "test", {"scan": ("xyz", "normal")})
    p, n = np.array(ds[0]["scan_xyz"]), np.array(ds[0]["scan_normal"])
    assert chamfer_distance(p, p) == 0.0 and normal_consistency(p, n, p, n) == 0.0
    q = p + np.array([0.01, 0.0, 0.0], np.float32)
    assert chamfer_distance(q, p) > 0
    cam = OrthographicCamera.create(center=p.mean(0), extent=2.0, resolution=64, up_axis="z")
    r = render_points(p, n, cam, VIEWS2, radius=2.0)
    assert normal_map_mse(r.normal, r.normal, pred_fg=r.mask, gt_fg=r.mask) == 0.0
    flipped = render_points(p, -n, cam, VIEWS2, radius=2.0)
    assert 0 < normal_map_mse(flipped.normal, r.normal, pred_fg=flipped.mask, gt_fg=r.mask) <= 4.0
    assert up_axis_of(SubjectConstants.load(demo_shards).canonical_vertices) == "z"


# ------------------------------------------------------------------------------------------------------- PLY


def _ply_vertex_data(path: Path) -> dict[str, np.ndarray]:
    from trimesh.exchange.ply import load_ply

    with open(path, "rb") as fh:
        kw = load_ply(fh)
    return kw["metadata"]["_ply_raw"]["vertex"]["data"]


def test_ply_round_trip(tmp_path: Path) -> None:
    import trimesh

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)).astype(np.float32)
    nrm = rng.normal(size=(500, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    branch = rng.integers(0, 3, 500).astype(np.uint8)
    colors = np.asarray([BRANCH_COLORS[b] for b in range(3)], np.uint8)[branch]
    path = write_ply(tmp_path / "cloud.ply", pts, nrm, colors=colors, scalars={"branch": branch})
    assert path.read_bytes() == ply_bytes(pts, nrm, colors=colors, scalars={"branch": branch})  # deterministic
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    cloud = trimesh.load(path, process=False)
    np.testing.assert_array_equal(np.asarray(cloud.vertices, np.float32), pts)
    raw = _ply_vertex_data(path)
    np.testing.assert_array_equal(np.stack([raw["nx"], raw["ny"], raw["nz"]], 1), nrm)
    np.testing.assert_array_equal(raw["branch"], branch)
    np.testing.assert_array_equal(np.stack([raw["red"], raw["green"], raw["blue"]], 1), colors)
    # a mesh: same vertices and faces back, normals as written
    box = trimesh.creation.box()
    v = np.asarray(box.vertices, np.float32)
    vn = np.asarray(box.vertex_normals, np.float32)
    write_ply(tmp_path / "mesh.ply", v, vn, faces=box.faces)
    back = trimesh.load(tmp_path / "mesh.ply", process=False)
    np.testing.assert_array_equal(np.asarray(back.vertices, np.float32), v)
    np.testing.assert_array_equal(back.faces, box.faces)
    raw = _ply_vertex_data(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(np.stack([raw["nx"], raw["ny"], raw["nz"]], 1), vn)
    with pytest.raises(ValueError, match="normals"):
        ply_bytes(pts, nrm[:10])


def test_side_by_side_picture(evaluated: dict[str, Any], runs: dict[str, Path]) -> None:
    out = eval_dir(runs["hybrid"], "test")
    assert len(evaluated["files"]["pictures"]) == 1
    img = load_png(out / evaluated["files"]["pictures"][0])
    assert img.shape == (RES, 3 * RES, 3) and img.dtype == np.uint8
    mid = img[24:, RES : 2 * RES].reshape(-1, 3).astype(np.float64)  # below the caption
    fg = mid[(mid < 250).any(1)]
    assert len(fg) > 100
    # every foreground pixel of the branch panel is a shaded branch colour s·c, s in [0.45, 1]
    cols = np.asarray(list(BRANCH_COLORS.values()), np.float64)  # (3, 3)
    s = (fg @ cols.T) / (cols * cols).sum(1)  # (P, 3) best scale per colour
    resid = np.linalg.norm(fg[:, None, :] - s[..., None] * cols[None], axis=-1)
    best = resid.argmin(1)
    assert np.quantile(resid.min(1), 0.99) < 3.0
    assert (s[np.arange(len(fg)), best] > 0.4).all()
    assert {0, 1} <= set(best.tolist())  # unclothed and deformed points are both visible from the front


# ---------------------------------------------------------------------------------------------- CLI / errors


def test_compare_prints_both_runs(runs: dict[str, Path]) -> None:
    con = _console()
    res = eval_command(
        run=runs["hybrid"],
        split="test",
        compare=runs["deform-only"],
        frames=1,
        console=con,
        views=("front",),
        resolution=64,
        pictures=0,
        fid=False,
    )
    text = con.file.getvalue()
    assert "hybrid (hybrid)" in text and "deform-only (deform-only)" in text and "B − A" in text
    assert "| CD (1e-4 m²) |" in text and text.count("## ") == 3  # two reports + the comparison
    assert "FID skipped: disabled" in text
    assert res["compare"]["variant"] == "deform-only"
    assert (eval_dir(runs["hybrid"], "test") / "compare-deform-only.md").is_file()
    d = res["compare"]["overall"]["cd_1e-4"] - res["results"]["overall"]["cd_1e-4"]
    assert f"{d:+.3f}" in text


def _one_line(excinfo: pytest.ExceptionInfo[FreeclothError]) -> str:
    msg = str(excinfo.value)
    assert msg and "\n" not in msg
    return msg


def test_errors_are_one_line(runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(FreeclothError) as e:
        eval_command(run=tmp_path / "missing", console=_console())
    assert "missing: run directory not found" in _one_line(e)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FreeclothError) as e:
        eval_command(run=tmp_path / "empty", console=_console())
    assert f"{CHECKPOINT}: checkpoint not found" in _one_line(e)
    with pytest.raises(FreeclothError) as e:
        eval_command(run=runs["hybrid"], split="val", console=_console())
    assert "unknown split 'val'" in _one_line(e)
    with pytest.raises(FreeclothError) as e:
        evaluate_run(runs["hybrid"], "validation")
    _one_line(e)
    with pytest.raises(FreeclothError) as e:
        eval_command(run=runs["hybrid"], compare=tmp_path / "empty", console=_console())
    assert "checkpoint not found" in _one_line(e)
    # a run whose shards artifact is gone
    ck = load_checkpoint(runs["hybrid"] / CHECKPOINT)
    ck["shards"] = str(tmp_path / "gone")
    (tmp_path / "moved").mkdir()
    save_checkpoint(tmp_path / "moved" / CHECKPOINT, ck)
    with pytest.raises(FreeclothError) as e:
        load_run(tmp_path / "moved")
    assert "gone not found" in _one_line(e)


def test_missing_fid_weights_skip_fid_with_a_note(runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(FID_WEIGHTS_ENV, "/nonexistent/default_1.pt")
    con = _console()
    res = eval_command(
        run=runs["deform-only"], frames=1, console=con, views=VIEWS2, resolution=64, pictures=0, gt_mesh=False
    )
    assert res["results"]["overall"]["fid"] is None
    notes = [ln for ln in con.file.getvalue().splitlines() if ln.startswith("FID skipped")]
    assert len(notes) >= 1 and "/nonexistent/default_1.pt" in notes[-1]


# ------------------------------------------------------------------------------------------------------- FID


def test_fid_from_features_matches_the_standard_formula() -> None:
    rng = np.random.default_rng(0)
    for n, d in ((200, 16), (12, 64)):
        a, b = rng.normal(size=(n, d)), rng.normal(size=(n, d)) + 0.2
        ref = frechet_distance(*feature_statistics(a), *feature_statistics(b))
        assert fid_from_features(a, b) == pytest.approx(ref, rel=1e-6)
        assert abs(fid_from_features(a, a)) < 1e-9


def test_fid_with_real_weights(demo_shards: Path) -> None:
    try:
        weights = locate_fid_weights()
    except FreeclothError as e:
        pytest.skip(str(e))
    ds = FrameDataset(demo_shards, "train", {"scan": ("xyz", "normal")})
    p, n = np.array(ds[1]["scan_xyz"]), np.array(ds[1]["scan_normal"])
    cam = OrthographicCamera.create(center=(p.min(0) + p.max(0)) / 2, extent=2.0, resolution=RES, up_axis="z")
    imgs = render_points(p, n, cam, [0, 60, 120, 180, 240, 300], radius=2.0).rgb().numpy()  # (6, H, W, 3)
    other = render_points(p, n, cam, [30, 90, 150, 210, 270, 330], radius=2.0, cull_backfaces=True).rgb().numpy()
    net = InceptionFID(weights, batch_size=6)
    fa, fb = net.features(imgs), net.features(imgs.copy())  # two independent passes
    same = fid_from_features(fa, fb)
    diff = fid_from_features(fa, net.features(other))
    print(f"\nFID identical sets (6 vs 6): {same:.3g}; different sets: {diff:.2f}")
    assert abs(same) < 1e-3
    assert diff > 1.0
