"""pipeline.stages.segment: geometric and SAM loose-garment segmentation of the front/back renders (synthetic scene)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import FreeclothError
from pipeline.io import load_npz, save_npz
from pipeline.sources.synthetic import synthetic_scene
from pipeline.stages.render import render_views
from pipeline.stages.segment import (
    GeometricParams,
    GeometricSegmenter,
    SamParams,
    SamSegmenter,
    Segmenter,
    gt_loose_masks,
    make_segmenter,
    mask_iou,
    masks_from_arrays,
    masks_to_arrays,
    surface_components,
)

RES = 512
EVAL_ONLY = ("scan_face_label", "scan_label", "bp_gt_label")


@pytest.fixture(scope="module")
def scene() -> tuple[dict, dict, dict]:
    body, frame = synthetic_scene()
    views = render_views(frame["scan_vertices"], frame["scan_faces"], resolution=RES)
    return body, frame, views


def _no_gt(frame: dict) -> dict:
    """The frame without its ground-truth arrays: a segmenter must not need them."""
    return {k: v for k, v in frame.items() if k not in EVAL_ONLY}


def _weld(frame: dict) -> dict:
    """The same scan as ONE connected surface (a thin bridge face joins every component to the first), as a fused
    real scan would be: no layer information left."""
    v, f = frame["scan_vertices"], frame["scan_faces"]
    comp = surface_components(f, len(v))
    extra = []
    anchor = int(f[comp == 0][0, 0])
    for c in range(1, int(comp.max()) + 1):
        a, b = f[comp == c][0, :2]
        extra.append([anchor, int(a), int(b)])
    out = dict(frame)
    out["scan_faces"] = np.concatenate([f, np.asarray(extra, np.int32)]).astype(np.int32)
    return out


def test_interface() -> None:
    assert isinstance(GeometricSegmenter(), Segmenter)
    assert isinstance(SamSegmenter(object()), Segmenter)


def test_surface_components() -> None:
    faces = np.array([[0, 1, 2], [2, 3, 0], [4, 5, 6], [7, 8, 9], [9, 10, 7]], np.int32)
    lab = surface_components(faces, 11)
    assert lab[0] == lab[1] and lab[3] == lab[4]
    assert len({lab[0], lab[2], lab[3]}) == 3


def test_geometric_mask_matches_the_skirt(scene: tuple[dict, dict, dict]) -> None:
    body, frame, views = scene
    gt = gt_loose_masks(views, frame["scan_face_label"])
    seg = GeometricSegmenter()
    masks = seg.segment(views, _no_gt(frame), body)
    assert set(masks) == {"front", "back"}
    for name, m in masks.items():
        assert m.shape == (RES, RES) and m.dtype == bool
        assert not np.any(m & ~views[name]["hit"])
        assert mask_iou(m, gt[name]) > 0.99
    # the near-body top (7 mm) was detected as a layer, the seeds start above it
    t = seg.last_thresholds
    assert abs(t["near_layer"] - 0.007) < 0.0015 and t["seed_distance"] >= 0.02


def test_geometric_on_a_fused_scan(scene: tuple[dict, dict, dict]) -> None:
    """Without separate surfaces the waistband that hugs the body (5-9 mm) is ambiguous with the 7 mm top: the mask
    stops where the skirt leaves the top's layer, a few centimetres below the waist, and nothing above the waist is
    taken."""
    body, frame, views = scene
    fused = _weld(frame)
    assert surface_components(fused["scan_faces"], len(fused["scan_vertices"])).max() == 0
    gt = gt_loose_masks(views, frame["scan_face_label"])
    masks = GeometricSegmenter().segment(views, _no_gt(fused), body)
    for name, m in masks.items():
        assert mask_iou(m, gt[name]) > 0.93
        assert np.sum(m & ~gt[name]) < 0.005 * gt[name].sum()  # no leak into the top or the legs


def test_thresholds_are_parameters(scene: tuple[dict, dict, dict]) -> None:
    body, frame, views = scene
    gt = gt_loose_masks(views, frame["scan_face_label"])
    # a seed threshold beyond the whole skirt finds no seeds: nothing is loose
    far = GeometricSegmenter(GeometricParams(seed_distance=0.3, adaptive=False)).segment(views, frame, body)
    assert not any(m.any() for m in far.values())
    # without layer detection and with a growth bound below the top's offset, a fused scan leaks into the top
    leaky = GeometricSegmenter(GeometricParams(use_surfaces=False, adaptive=False, grow_distance=0.004))
    m = leaky.segment(views, _weld(frame), body)["front"]
    assert np.sum(m & ~gt["front"]) > 0.05 * gt["front"].sum()
    with pytest.raises(ValueError):
        GeometricParams(skin_distance=-1.0)
    with pytest.raises(ValueError):
        GeometricParams(distance_mode="fast")


def test_distance_modes_agree(scene: tuple[dict, dict, dict]) -> None:
    body, frame, views = scene
    ev_p = GeometricSegmenter(GeometricParams(distance_mode="pixel")).evidence(views, frame, body)
    ev_v = GeometricSegmenter(GeometricParams(distance_mode="vertex")).evidence(views, frame, body)
    for name in views:
        hit = views[name]["hit"]
        diff = np.abs(ev_p[name].distance[hit] - ev_v[name].distance[hit])
        assert np.percentile(diff, 99) < 0.002
        assert mask_iou(ev_p[name].mask, ev_v[name].mask) > 0.99
    # skin pixels are the visible body (legs, arms, head): ~0 mm
    e = ev_p["front"]
    assert np.all(np.abs(e.distance[e.skin]) <= 0.003)
    assert e.seeds.any() and not np.any(e.seeds & ~e.mask)


def test_geometric_is_deterministic(scene: tuple[dict, dict, dict]) -> None:
    body, frame, views = scene
    a = GeometricSegmenter().segment(views, frame, body)
    b = GeometricSegmenter().segment(views, frame, body)
    for name in a:
        assert np.array_equal(a[name], b[name])


def test_missing_inputs_name_the_array(scene: tuple[dict, dict, dict]) -> None:
    body, frame, views = scene
    bad = {k: v for k, v in frame.items() if k != "posed_vertices"}
    with pytest.raises(FreeclothError, match="posed_vertices"):
        GeometricSegmenter().segment(views, bad, body)


class FakeSam:
    """Stands in for pipeline.stages.sam.SamOnnx: records the prompts and answers with a fixed mask."""

    def __init__(self, answer: dict[str, np.ndarray]) -> None:
        self.answer = answer
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []
        self._current = ""

    def embed(self, image: np.ndarray) -> object:
        from pipeline.stages.sam import ImageEmbedding

        assert image.dtype == np.uint8 and image.ndim == 3
        # front and back renders differ (mirrored): tell them apart by the image itself
        self._current = "front" if image.tobytes() == self.front_image.tobytes() else "back"
        return ImageEmbedding(np.zeros((1, 256, 64, 64), np.float32), image.shape[:2], (1024, 1024))

    def predict(self, embedding, points_xy, labels, mask_input=None, box_xyxy=None):  # type: ignore[no-untyped-def]
        from pipeline.stages.sam import SamPrediction

        self.calls.append((np.asarray(points_xy), np.asarray(labels)))
        m = self.answer[self._current]
        return SamPrediction(m, np.where(m, 5.0, -5.0).astype(np.float32), 0.9, np.zeros((256, 256), np.float32))


def test_sam_segmenter_prompts_and_result(scene: tuple[dict, dict, dict]) -> None:
    from pipeline.stages.render import view_image

    body, frame, views = scene
    gt = gt_loose_masks(views, frame["scan_face_label"])
    fake = FakeSam(gt)
    fake.front_image = view_image(views["front"])
    seg = SamSegmenter(fake, SamParams(rounds=1, n_pos=3, n_neg=4))
    masks = seg.segment(views, _no_gt(frame), body)
    for name in views:
        assert np.array_equal(masks[name], gt[name])
        assert seg.last_info[name]["used_sam"]
    prior = GeometricSegmenter().segment(views, frame, body)
    ev = GeometricSegmenter().evidence(views, frame, body)
    pts, lab = fake.calls[0]
    xy = np.round(pts).astype(int)
    pos, neg = xy[lab == 1], xy[lab == 0]
    assert len(pos) == 3 and len(neg) >= 1
    assert np.all(prior["front"][pos[:, 1], pos[:, 0]])
    negative = seg.negative_mask(ev["front"])
    assert np.all(negative[neg[:, 1], neg[:, 0]]) and not np.any(prior["front"][neg[:, 1], neg[:, 0]])


def test_sam_segmenter_keeps_the_prior_when_sam_disagrees(scene: tuple[dict, dict, dict]) -> None:
    from pipeline.stages.render import view_image

    body, frame, views = scene
    wrong = {
        name: v["hit"] & ~gt
        for (name, v), gt in zip(views.items(), gt_loose_masks(views, frame["scan_face_label"]).values(), strict=True)
    }
    fake = FakeSam(wrong)
    fake.front_image = view_image(views["front"])
    seg = SamSegmenter(fake, SamParams(rounds=1))
    masks = seg.segment(views, frame, body)
    prior = GeometricSegmenter().segment(views, frame, body)
    for name in views:
        assert not seg.last_info[name]["used_sam"] and seg.last_info[name]["iou_with_prior"] < 0.5
        assert np.array_equal(masks[name], prior[name])


def test_make_segmenter() -> None:
    assert make_segmenter("auto").name == "geometric"
    assert make_segmenter("geometric").name == "geometric"
    with pytest.raises(FreeclothError, match="sam_encoder"):
        make_segmenter("sam")
    with pytest.raises(FreeclothError, match="backend"):
        make_segmenter("magic")
    with pytest.raises(FreeclothError, match="encoder"):
        make_segmenter("auto", sam_encoder="/nonexistent/enc.onnx", sam_decoder="/nonexistent/dec.onnx")


def test_masks_npz_round_trip(scene: tuple[dict, dict, dict], tmp_path) -> None:
    body, frame, views = scene
    masks = GeometricSegmenter().segment(views, frame, body)
    save_npz(tmp_path / "masks.npz", **masks_to_arrays(masks))
    back = masks_from_arrays(load_npz(tmp_path / "masks.npz"))
    assert set(back) == set(masks) and all(np.array_equal(back[k], masks[k]) for k in masks)
    with pytest.raises(FreeclothError, match=r"masks\.npz"):
        masks_from_arrays({"x": np.zeros(3)})


def test_no_loose_garment_gives_empty_masks(scene: tuple[dict, dict, dict]) -> None:
    from pipeline.stages.cutmap import GENERATED, compute_cutmap

    body, frame, _ = scene
    keep = frame["scan_face_label"] != 2
    bare = dict(frame)
    bare["scan_faces"] = frame["scan_faces"][keep]
    bare["scan_face_label"] = frame["scan_face_label"][keep]
    views = render_views(bare["scan_vertices"], bare["scan_faces"], resolution=256)
    masks = GeometricSegmenter().segment(views, bare, body)
    assert not any(m.any() for m in masks.values())
    res = compute_cutmap(views, masks, bare, body)
    assert res["counts"][GENERATED] == 0


def test_loose_surface_fused_with_the_top(scene: tuple[dict, dict, dict]) -> None:
    """A dress made as ONE mesh (bodice + skirt): the bodice joins the loose surface, but only a band of it next to
    the skirt's far part can enter the mask."""
    body, frame, views = scene
    f, lab = frame["scan_faces"], frame["scan_face_label"]
    top_face, skirt_face = f[lab == 1][0], f[lab == 2][0]
    joined = dict(frame)
    joined["scan_faces"] = np.concatenate([f, [[top_face[0], skirt_face[0], skirt_face[1]]]]).astype(np.int32)
    gt = gt_loose_masks(views, lab)
    masks = GeometricSegmenter().segment(views, _no_gt(joined), body)
    for name, m in masks.items():
        assert mask_iou(m, gt[name]) > 0.85
        z = views[name]["point"][..., 2]
        assert not np.any(m & views[name]["hit"] & (z > 0.30 + 0.09))  # the waist is at z = 0.30


def test_half_step_places_a_blurred_rim_at_half_its_height() -> None:
    """A garment rim 20 mm off a near-body layer at 8 mm, blurred into a linear ramp over rows 40..60: the edge lands
    at the middle of the ramp; away from the layer (the garment's own folds) nothing is dropped."""
    from pipeline.stages.segment_geometric import half_step

    rows = np.arange(100, dtype=np.float32)[:, None] * np.ones((1, 30), np.float32)
    d = np.clip(0.008 + (rows - 40) / 20 * 0.012, 0.008, 0.020).astype(np.float32)  # layer above row 40
    d[80:, :] -= 0.006 * (np.arange(30) % 2)[None, :]  # folds far from the layer: kept whatever their distance
    hit = np.ones_like(d, dtype=bool)
    region = d >= 0.0095  # what growth over the bound keeps: most of the ramp
    out = half_step(region, hit, d, 0.008, window=15)
    first = int(np.argmax(out.any(axis=1)))
    assert abs(first - 50) <= 1 and np.all(out[first:]) and not out[:first].any()
    assert np.array_equal(half_step(region, hit, d, 0.008, window=0), region)


def test_continuous_holes_fill_contact_spots_not_occluders() -> None:
    """Two holes in a mask on a plane: one the same surface (cloth resting on the body, too close to count as cloth),
    one a hand 5 cm in front of it (an occlusion edge all around): only the first is filled."""
    from pipeline.stages.segment_geometric import continuous_holes

    depth = np.full((60, 80), 1.0, np.float32) + np.linspace(0, 0.002, 80, dtype=np.float32)[None]
    region = np.ones(depth.shape, dtype=bool)
    region[10:20, 10:20] = False  # contact spot
    region[30:45, 40:60] = False  # hand
    depth[30:45, 40:60] -= 0.05
    out = continuous_holes(~region, region, depth, step=0.01)
    assert out[10:20, 10:20].all() and not out[30:45, 40:60].any()
    assert continuous_holes(~region, region, depth, step=0.1)[30:45, 40:60].all()  # 5 cm is no edge at a 10 cm step
