"""pipeline.stages.cutmap: the clothing-cut map (unclothed / deformed / generated per body point) on a synthetic skirt
scene with exact ground truth, and on the anny demo frames (skirt, dress, long dress)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.body.parts import LEG_PARTS, UNCLOTHED_PARTS, Part
from pipeline.errors import FreeclothError
from pipeline.io import load_png, save_npz, save_png
from pipeline.sources.synthetic import synthetic_scene
from pipeline.stages.cutmap import (
    DEFORMED,
    GENERATED,
    LABEL_COLORS,
    NO_POINT,
    UNCLOTHED,
    CutmapParams,
    close_labels,
    compute_cutmap,
    cutmap_accuracy,
    cutmap_arrays,
    posed_body_points,
    uv_label_image,
    visual_hull_test,
)
from pipeline.stages.cutmap_viz import cutmap_viz
from pipeline.stages.render import render_views
from pipeline.stages.segment import GeometricSegmenter, gt_loose_masks

RES = 512


@pytest.fixture(scope="module")
def scene() -> dict:
    body, frame = synthetic_scene()
    views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=RES)
    masks = GeometricSegmenter().segment(views, frame, body)
    result = compute_cutmap(views, masks, frame, body)
    return {"body": body, "frame": frame, "views": views, "masks": masks, "result": result}


def test_synthetic_scene_is_consistent() -> None:
    body, frame = synthetic_scene()
    gt = frame["bp_gt_label"]
    assert len(gt) == len(body["bp_face"]) and set(np.unique(gt)) == {0, 1, 2}
    assert set(np.unique(frame["scan_face_label"])) == {0, 1, 2}
    # the skirt covers torso and legs between the waist (0.30) and the hem (-0.35), nothing else
    z = body["bp_canonical"][:, 2]
    assert np.all((z[gt == GENERATED] < 0.30) & (z[gt == GENERATED] > -0.35))
    assert np.all(np.isin(body["bp_part"][gt == GENERATED], [int(Part.TORSO), *(int(p) for p in LEG_PARTS)]))


def test_outputs(scene: dict) -> None:
    body, res = scene["body"], scene["result"]
    n, nf = len(body["bp_face"]), len(body["faces"])
    assert res["labels"].shape == (n,) and res["labels"].dtype == np.uint8
    assert set(np.unique(res["labels"])) <= {0, 1, 2}
    assert res["face_labels"].shape == (nf,) and res["face_labels"].dtype == np.uint8
    assert res["uv_labels"].shape == (256, 256) and res["uv_labels"].dtype == np.uint8
    assert res["counts"].sum() == n and np.array_equal(res["counts"], np.bincount(res["labels"], minlength=3))
    # UV image: the labels at the body points' pixels, NO_POINT elsewhere
    px = body["bp_pixel"]
    assert np.array_equal(res["uv_labels"][px[:, 0], px[:, 1]], res["labels"])
    assert np.sum(res["uv_labels"] != NO_POINT) == n
    # unclothed parts are always unclothed
    unclothed = np.isin(body["bp_part"], [int(p) for p in UNCLOTHED_PARTS])
    assert np.all(res["labels"][unclothed] == UNCLOTHED)
    assert set(cutmap_arrays(res)) == {"labels", "face_labels", "uv_labels", "counts"}


def test_synthetic_accuracy(scene: dict) -> None:
    acc = cutmap_accuracy(scene["result"]["labels"], scene["frame"]["bp_gt_label"])
    assert acc["iou_generated"] > 0.97
    assert acc["iou_unclothed"] > 0.98
    assert acc["iou_deformed"] > 0.95
    assert acc["accuracy"] > 0.98


def test_inner_legs_are_generated(scene: dict) -> None:
    """The inner thighs under the skirt are never seen from the front or the back: the visual-hull test covers them,
    the paper's nearest-neighbour assignment alone does not."""
    body, frame, res = scene["body"], scene["frame"], scene["result"]
    p = body["bp_canonical"]
    n = body["bp_normal"]
    legs = np.isin(body["bp_part"], [int(x) for x in LEG_PARTS])
    inner = legs & (p[:, 2] < -0.02) & (p[:, 2] > -0.33) & (n[:, 0] * np.sign(p[:, 0]) < -0.7)
    assert inner.sum() > 200
    assert np.all(frame["bp_gt_label"][inner] == GENERATED)
    assert np.mean(res["labels"][inner] == GENERATED) > 0.98
    assert np.mean(res["generated_hull"][inner]) > 0.95
    assert np.mean(res["generated_nn"][inner]) < 0.9  # what the NN step alone would miss


def test_without_closing_and_with_the_nn_step_only(scene: dict) -> None:
    body, frame, views, masks = scene["body"], scene["frame"], scene["views"], scene["masks"]
    full = cutmap_accuracy(scene["result"]["labels"], frame["bp_gt_label"])["iou_generated"]
    raw = compute_cutmap(views, masks, frame, body, CutmapParams(closing=False))
    assert cutmap_accuracy(raw["labels"], frame["bp_gt_label"])["iou_generated"] > 0.95
    nn_only = compute_cutmap({"front": views["front"]}, {"front": masks["front"]}, frame, body)
    assert cutmap_accuracy(nn_only["labels"], frame["bp_gt_label"])["iou_generated"] < full


def test_gt_masks_give_the_same_cutmap(scene: dict) -> None:
    body, frame, views = scene["body"], scene["frame"], scene["views"]
    res = compute_cutmap(views, gt_loose_masks(views, frame["scan_face_label"]), frame, body)
    assert cutmap_accuracy(res["labels"], scene["result"]["labels"])["accuracy"] > 0.995


def test_deterministic_bytes(scene: dict, tmp_path) -> None:
    body, frame, views, masks = scene["body"], scene["frame"], scene["views"], scene["masks"]
    again = compute_cutmap(views, masks, frame, body)
    save_npz(tmp_path / "a.npz", **cutmap_arrays(scene["result"]))
    save_npz(tmp_path / "b.npz", **cutmap_arrays(again))
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_viz_png(scene: dict, tmp_path) -> None:
    body, frame = scene["body"], scene["frame"]
    img = cutmap_viz(scene["views"], scene["masks"], scene["result"], body, frame["posed_vertices"], tile=256)
    assert img.shape == (2 * 256 + 28, 3 * 256, 3) and img.dtype == np.uint8
    for color in LABEL_COLORS:  # every label colour appears (UV panel and legend)
        assert np.any(np.all(img == color, axis=-1))
    save_png(tmp_path / "cutmap.png", img)
    assert np.array_equal(load_png(tmp_path / "cutmap.png"), img)


def test_visual_hull_test() -> None:
    # a box skirt |x| < 0.2, |y| < 0.1, |z| < 0.3 seen front/back
    import trimesh

    box = trimesh.creation.box(extents=(0.4, 0.2, 0.6))
    views = render_views(box.vertices.astype(np.float32), box.faces.astype(np.int32), resolution=128)
    masks = {k: v["hit"] for k, v in views.items()}
    pts = np.array([[0, 0, 0], [0.15, 0.05, 0.2], [0, 0.15, 0], [0.3, 0, 0], [0, -0.105, 0]], np.float32)
    inside = visual_hull_test(pts, views, masks, tolerance=0.01)
    assert inside.tolist() == [True, True, False, False, True]
    with pytest.raises(FreeclothError, match="back"):
        visual_hull_test(pts, {"front": views["front"]}, masks)


def test_close_labels_fills_holes_and_drops_specks() -> None:
    g = np.stack(np.meshgrid(np.arange(60), np.arange(60), indexing="ij"), -1).reshape(-1, 2) * 0.005
    pts = np.concatenate([g, np.zeros((len(g), 1))], axis=1)
    centre = np.array([0.15, 0.15, 0.0])
    r = np.linalg.norm(pts - centre, axis=1)
    sel = (r < 0.1) & (r > 0.008)  # a disc with a pinhole
    far = np.argmin(np.linalg.norm(pts - [0.28, 0.28, 0], axis=1))
    sel[far] = True  # an isolated speck
    out = close_labels(pts, sel, closing_radius=0.02, vote_radius=0.011, allowed=np.ones(len(pts), bool))
    assert np.all(out[r < 0.008]) and not out[far]
    assert abs(int(out.sum()) - int(np.sum(r < 0.1))) < 0.05 * np.sum(r < 0.1)
    blocked = close_labels(pts, sel, 0.02, 0.011, allowed=pts[:, 0] < 0.15)
    assert not np.any(blocked & (pts[:, 0] >= 0.15))


def test_cutmap_accuracy() -> None:
    gt = np.array([0, 0, 1, 1, 2, 2, 2, 2], np.uint8)
    pred = np.array([0, 1, 1, 1, 2, 2, 2, 0], np.uint8)
    acc = cutmap_accuracy(pred, gt)
    assert acc["iou_unclothed"] == pytest.approx(1 / 3)
    assert acc["iou_deformed"] == pytest.approx(2 / 3)
    assert acc["iou_generated"] == pytest.approx(3 / 4)
    assert acc["accuracy"] == pytest.approx(6 / 8)
    assert cutmap_accuracy(np.zeros(3), np.zeros(3))["iou_generated"] == 1.0
    with pytest.raises(FreeclothError, match="labels"):
        cutmap_accuracy(np.zeros(3), np.zeros(4))


def test_uv_label_image_and_errors(scene: dict) -> None:
    img = uv_label_image(np.array([2, 0], np.uint8), np.array([[0, 1], [255, 3]], np.int32))
    assert img[0, 1] == 2 and img[255, 3] == 0 and np.sum(img != NO_POINT) == 2
    with pytest.raises(FreeclothError, match="bp_pixel"):
        uv_label_image(np.array([1], np.uint8), np.array([[256, 0]], np.int32))
    views, frame, body = scene["views"], scene["frame"], scene["body"]
    with pytest.raises(FreeclothError, match="back"):
        compute_cutmap(views, {"front": scene["masks"]["front"]}, frame, body)


def test_face_labels_follow_the_points(scene: dict) -> None:
    body, res = scene["body"], scene["result"]
    # a face whose points all agree carries their label
    counts = np.zeros((len(body["faces"]), 3), np.int64)
    np.add.at(counts, (body["bp_face"], res["labels"]), 1)
    pure = (counts.max(axis=1) == counts.sum(axis=1)) & (counts.sum(axis=1) > 0)
    assert np.array_equal(res["face_labels"][pure], counts[pure].argmax(axis=1))
    # faces without points: unclothed parts stay unclothed
    empty = counts.sum(axis=1) == 0
    corner_parts = body["vertex_parts"][body["faces"]]
    head = empty & np.all(corner_parts == int(Part.HEAD), axis=1)
    assert np.all(res["face_labels"][head] == UNCLOTHED)
    agree = np.mean(res["face_labels"][body["bp_face"]] == res["labels"])
    assert agree > 0.97


# ----------------------------------------------------------------------------------------------------------------
# The anny demo frames


@pytest.fixture(scope="module")
def demo_body(body_model) -> dict:  # type: ignore[no-untyped-def]
    from pipeline.body.arrays import build_body_arrays

    return build_body_arrays(body_model, 256)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["skirt", "dress", "longdress"])
def test_demo_frames(kind: str, body_model, demo_body: dict) -> None:  # type: ignore[no-untyped-def]
    from pipeline.sources.demo.garments import GarmentSpec
    from pipeline.sources.demo.scan import build_frame

    frame = build_frame(body_model, demo_body, body_model.rest_pose(), GarmentSpec.preset(kind), 20000, 0)
    views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=1024)
    no_gt = {k: v for k, v in frame.items() if k not in ("bp_gt_label", "scan_face_label", "scan_label")}
    masks = GeometricSegmenter().segment(views, no_gt, demo_body)
    res = compute_cutmap(views, masks, no_gt, demo_body)
    acc = cutmap_accuracy(res["labels"], frame["bp_gt_label"])
    assert acc["iou_generated"] >= 0.90
    assert acc["accuracy"] >= 0.95
    counts = res["counts"]
    assert counts[GENERATED] > 0 and counts[DEFORMED] > 0 and counts[UNCLOTHED] > 0
    # the generated region stays on the torso and legs and covers the thighs between the legs
    pts = posed_body_points(demo_body, frame["posed_vertices"])
    gen = res["labels"] == GENERATED
    assert np.all(np.isin(demo_body["bp_part"][gen], [int(Part.TORSO), *(int(p) for p in LEG_PARTS)]))
    inner = (
        np.isin(demo_body["bp_part"], [int(Part.UPPERLEG_L), int(Part.UPPERLEG_R)])
        & (frame["bp_gt_label"] == GENERATED)
        & (np.abs(pts[:, 0]) < 0.06)
    )
    assert inner.sum() > 50 and np.mean(gen[inner]) > 0.95
