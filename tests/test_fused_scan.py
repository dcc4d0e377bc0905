"""Capture-like (fused) scans: visibility holes, noise, one welded surface, GT transfer; the segmenter on welded scans;
the manifest switch keeps the keys of manifests that do not use it."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.body.geometry import RayCaster
from pipeline.body.sdf import signed_distance
from pipeline.params import ScanSpec
from pipeline.sources.demo.capture import Surface, camera_rig, capture_samples, fused_scan
from pipeline.sources.synthetic import synthetic_scene
from pipeline.stages.render import render_views
from pipeline.stages.segment import GeometricParams, GeometricSegmenter, gt_loose_masks, mask_iou, surface_components

SPEC = ScanSpec(mode="fused", capture_points=60_000, poisson_depth=7, noise=0.001)


@pytest.fixture(scope="module")
def scene() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], list[Surface]]:
    """The synthetic skirt scene and its separate surfaces: the whole body (skin), the top, the skirt."""
    body, frame = synthetic_scene()
    lab = frame["scan_face_label"]
    sv, sf = frame["scan_vertices"], frame["scan_faces"]
    surfaces = [
        Surface(body["canonical_vertices"], body["faces"], 0),
        Surface(sv, sf[lab == 1], 1),
        Surface(sv, sf[lab == 2], 2),
    ]
    return body, frame, surfaces


@pytest.fixture(scope="module")
def fused(scene: tuple) -> dict[str, np.ndarray]:
    return fused_scan(scene[2], SPEC, 8000, seed=3)


def test_capture_keeps_only_what_a_camera_sees(scene: tuple) -> None:
    surfaces = scene[2]
    cap = capture_samples(surfaces, SPEC.model_copy(update={"noise": 0.0}), seed=1)
    assert cap.drawn == SPEC.capture_points and 0.2 * cap.drawn < len(cap.points) < 0.9 * cap.drawn
    # Independent check of every kept sample: some rig camera faces it and nothing lies between them.
    allv = np.concatenate([s.vertices for s in surfaces])
    off = np.cumsum([0] + [len(s.vertices) for s in surfaces[:-1]])
    allf = np.concatenate([s.faces + o for s, o in zip(surfaces, off, strict=True)])
    caster = RayCaster(allv, allf)
    cams = camera_rig(allv, SPEC.cameras_per_ring)
    pick = np.random.default_rng(0).choice(len(cap.points), 400, replace=False)
    p, n = cap.points[pick].astype(np.float64), cap.normals[pick].astype(np.float64)
    seen = np.zeros(len(p), dtype=bool)
    for c in cams:
        v = c - p
        ok = np.einsum("ij,ij->i", v, n) > SPEC.min_cos * np.linalg.norm(v, axis=1)
        face, _ = caster.cast_rays(p + 2e-4 * n, v)
        seen |= ok & (face < 0)
    assert seen.mean() > 0.99
    # The skin under the skirt (inner thighs between the legs, z between hem and waist) is never captured.
    legs_under = (
        (cap.label == 0) & (np.abs(cap.points[:, 0]) < 0.05) & (cap.points[:, 2] > -0.3) & (cap.points[:, 2] < 0.25)
    )
    assert legs_under.sum() == 0


def test_capture_noise_is_along_the_normal_with_the_stated_sigma(scene: tuple) -> None:
    surfaces = scene[2]
    clean = capture_samples(surfaces, SPEC.model_copy(update={"noise": 0.0}), seed=2)
    noisy = capture_samples(surfaces, SPEC.model_copy(update={"noise": 0.002}), seed=2)
    assert len(clean.points) == len(noisy.points)  # same draws, same visibility: noise comes after
    d = np.einsum("ij,ij->i", noisy.points - clean.points, clean.normals)
    assert abs(float(np.std(d)) - 0.002) < 2e-4 and abs(float(np.mean(d))) < 2e-4
    tangential = np.linalg.norm(noisy.points - clean.points - d[:, None] * clean.normals, axis=1)
    assert tangential.max() < 1e-5


def test_fused_scan_is_one_welded_surface_with_transferred_labels(scene: tuple, fused: dict[str, np.ndarray]) -> None:
    _, _, surfaces = scene
    comp = surface_components(fused["scan_faces"], len(fused["scan_vertices"]))
    lab = fused["scan_face_label"]
    # welded: the skirt and the top it touches are one component (the synthetic body's free-standing tubes: others)
    main = np.bincount(comp[lab == 2]).argmax()
    for k in (1, 2):
        assert np.mean(comp[lab == k] == main) > 0.95
    assert fused["scan_points"].shape == (8000, 3) and fused["scan_normals"].dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(fused["scan_normals"], axis=1), 1.0, atol=1e-4)
    # GT of a scan point = the surface it lies on, measured independently against the separate surfaces.
    dists = [np.abs(signed_distance(fused["scan_points"], s.vertices, s.faces)[0]) for s in surfaces]
    nearest = np.array([s.label for s in surfaces])[np.argmin(np.stack(dists), axis=0)]
    assert np.mean(nearest == fused["scan_label"]) > 0.95
    assert set(np.unique(fused["scan_face_label"])) == {0, 1, 2}


def test_fused_scan_is_deterministic(scene: tuple, fused: dict[str, np.ndarray]) -> None:
    again = fused_scan(scene[2], SPEC, 8000, seed=3)
    for k, v in fused.items():
        np.testing.assert_array_equal(v, again[k])


def test_the_segmenter_treats_a_welded_scan_as_one_surface(scene: tuple, fused: dict[str, np.ndarray]) -> None:
    body, frame, _ = scene
    welded = {**frame, **{k: v for k, v in fused.items() if k.startswith("scan_")}}
    views = render_views(welded["scan_vertices"], welded["scan_faces"], resolution=256)
    gt = gt_loose_masks(views, welded["scan_face_label"])
    seg = GeometricSegmenter()
    masks = seg.segment(views, welded, body)
    assert not seg.last_layers
    ious = [mask_iou(masks[n], gt[n]) for n in views]
    assert min(ious) > 0.95, ious
    # The old rule took the welded body for a loose layer and kept a band of the top around the skirt.
    old = GeometricSegmenter(GeometricParams(welded_skin_frac=1.0))
    old_masks = old.segment(views, welded, body)
    assert old.last_layers
    assert max(mask_iou(old_masks[n], gt[n]) for n in views) < min(ious) - 0.03
    # On the exact scan (separate meshes) the layers are still used, and the mask is exact.
    ex_views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=256)
    exact = GeometricSegmenter()
    ex_masks = exact.segment(ex_views, frame, body)
    assert exact.last_layers
    ex_gt = gt_loose_masks(ex_views, frame["scan_face_label"])
    assert min(mask_iou(ex_masks[n], ex_gt[n]) for n in ex_views) > 0.98


def test_new_defaults_stay_out_of_the_keys() -> None:
    from pipeline.params import FramesSpec
    from pipeline.sources.demo.garments import GarmentSpec

    assert "scan" not in FramesSpec().model_dump() and "scan" in FramesSpec(scan=SPEC).model_dump()
    assert "welded_skin_frac" not in GeometricParams().model_dump()
    assert GeometricParams(welded_skin_frac=0.5).model_dump()["welded_skin_frac"] == 0.5
    g = GarmentSpec.preset("skirt")
    assert not {"mode", "sim"} & set(g.model_dump())
    sim = g.model_copy(update={"mode": "simulated"})
    assert sim.model_dump()["mode"] == "simulated"
    assert GarmentSpec.model_validate(sim.model_dump()) == sim  # round trip


def test_the_scan_switch_changes_frames_and_downstream_keys_only(tmp_path) -> None:
    from pipeline.dag import PIPELINE
    from pipeline.errors import ManifestError
    from pipeline.subject import load_subject

    base = (
        "id: {id}\nsource: demo\ngarment: {{type: skirt{mode}}}\nframes:\n  sequences:\n"
        "    - {{name: rest, kind: rest, frames: 1, split: train}}\n{scan}"
    )

    def keys(name: str, scan: str = "", mode: str = "") -> dict[str, str]:
        p = tmp_path / f"{name}.yaml"
        p.write_text(base.format(id=name, scan=scan, mode=mode))
        return {ps.stage.name: ps.key for ps in PIPELINE.plan(load_subject(p), ["cutmap"])}

    plain = keys("plain")
    assert keys("explicit", "  scan: {mode: exact}\n") == plain  # the default, written out, is the same subject
    fused_keys = keys("fused", "  scan: {mode: fused}\n")
    assert fused_keys["body"] == plain["body"]
    assert all(fused_keys[s] != plain[s] for s in ("frames", "render", "segment", "cutmap"))
    with pytest.raises(ManifestError, match=r"frames\.scan\.mode"):
        keys("simexact", "", ", mode: simulated")


def _poisson_job(points: np.ndarray) -> int:
    from pipeline.body.reconstruct import scan_mesh_from_points

    return len(scan_mesh_from_points(points, points, depth=6)[1])


def test_poisson_in_a_forked_worker_after_openmp_in_the_parent() -> None:
    """libgomp's pool does not survive fork: Poisson's OpenMP loops in a forked worker whose parent ran torch on two
    threads used to wait forever (the frames stage forks its scan workers)."""
    import multiprocessing as mp

    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        x = torch.randn(1_000_000)
        torch.exp(x).sum()  # an OpenMP region with two threads in this (parent) process
        p = np.random.default_rng(0).normal(size=(5000, 3))
        p = (p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32)
        with mp.get_context("fork").Pool(1) as pool:
            assert pool.apply_async(_poisson_job, (p,)).get(timeout=60) > 1000
    finally:
        torch.set_num_threads(n)


def test_the_welded_rim_of_a_fused_dress_sits_at_half_its_step(body_model) -> None:  # type: ignore[no-untyped-def]
    """A small fused demo dress at the rest pose (the issue's goal: generated IoU >= 0.95, deformed >= 0.90 against the
    GT the segmenter never reads). Without the half-step rule the mask keeps the weld's fillet between the skirt's
    rim and the bodice (measured: deformed IoU 0.886, mask IoU 0.987 / 0.986; with it 0.914, 0.992 / 0.991)."""
    from pipeline.body.arrays import build_body_arrays
    from pipeline.sources.demo.garments import GarmentSpec
    from pipeline.sources.demo.scan import build_frame
    from pipeline.stages.cutmap import compute_cutmap, cutmap_accuracy

    body = build_body_arrays(body_model, 256)
    spec = ScanSpec(mode="fused", capture_points=40_000, poisson_depth=7)
    frame = build_frame(body_model, body, body_model.rest_pose(), GarmentSpec.preset("dress"), 4000, 0, spec)
    views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=384)
    gt = gt_loose_masks(views, frame["scan_face_label"])
    no_gt = {k: v for k, v in frame.items() if k not in ("bp_gt_label", "scan_face_label", "scan_label")}
    scores = {}
    for step_edge in (True, False):
        seg = GeometricSegmenter(GeometricParams(step_edge=step_edge))
        masks = seg.segment(views, no_gt, body)
        assert not seg.last_layers  # one welded surface
        acc = cutmap_accuracy(compute_cutmap(views, masks, no_gt, body)["labels"], frame["bp_gt_label"])
        scores[step_edge] = (min(mask_iou(masks[n], gt[n]) for n in views), acc["iou_generated"], acc["iou_deformed"])
    mask, gen, dfm = scores[True]
    assert gen >= 0.95 and dfm >= 0.90 and mask > 0.99, scores
    old_mask, old_gen, old_dfm = scores[False]
    assert dfm > old_dfm + 0.015 and mask > old_mask + 0.003 and gen > old_gen, scores
