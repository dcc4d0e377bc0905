"""SAM ONNX runner: contracts, pre/post-processing against torch references, errors, automatic prompting.

Real SAM weights are not available, so tiny ONNX models with the exact input/output names, ranks and dtypes of the
official exports are built here. The tiny encoder is avg-pool(16) + a fixed 1x1 conv of the normalised, padded image
(so both encoder contracts must give the same embedding). The tiny decoder's low-res logits are a known function of the
prompts: (R - distance to the nearest positive) / S, capped by (distance to the nearest negative - R) / S, in the
256x256 frame with pixel centres at 4 (i + 0.5) of the 1024 frame, plus K * mask_input when has_mask_input; its
iou_predictions is mean(image_embeddings) + the number of padding (-1) points; its `masks` output reproduces the
official export's bug (crop baked to a 683x1024 dummy).
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from pipeline.errors import FreeclothError
from pipeline.stages.sam import (
    SamOnnx,
    choose_prompts,
    correction_prompts,
    run_prompt_rounds,
    sample_interior_points,
    segment_with_prompts,
)
from pipeline.stages.sam_contract import (
    PIXEL_MEAN,
    PIXEL_STD,
    apply_coords,
    postprocess_low_res,
    resize_image,
    resize_longest_side,
)

R_POS = 100.0  # radius of the tiny decoder's positive disc, in the 1024 frame
R_NEG = 60.0
S = 8.0
K_MASK = 0.5


class _Core(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 256, 1)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(256, 3, 1, 1, generator=g) * 0.5)
            self.conv.bias.copy_(torch.randn(256, generator=g) * 0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.avg_pool2d(x, 16))


class _PaddedEncoder(torch.nn.Module):
    def __init__(self, core: _Core) -> None:
        super().__init__()
        self.core = core

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.core(x)


class _PreprocessEncoder(torch.nn.Module):
    def __init__(self, core: _Core) -> None:
        super().__init__()
        self.core = core
        self.register_buffer("mean", torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(PIXEL_STD).view(1, 3, 1, 1))

    def forward(self, input_image: torch.Tensor) -> torch.Tensor:
        h, w = input_image.shape[0], input_image.shape[1]
        x = (input_image.permute(2, 0, 1)[None] - self.mean) / self.std
        x = F.pad(x, (0, 1024 - w, 0, 1024 - h))
        return self.core(x)


class _Decoder(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        c = (torch.arange(256, dtype=torch.float32) + 0.5) * 4.0
        self.register_buffer("gy", c.view(1, 1, 256, 1))
        self.register_buffer("gx", c.view(1, 1, 1, 256))

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        px = point_coords[:, :, 0].unsqueeze(-1).unsqueeze(-1)
        py = point_coords[:, :, 1].unsqueeze(-1).unsqueeze(-1)
        d = torch.sqrt((self.gx - px) ** 2 + (self.gy - py) ** 2)  # [1, N, 256, 256]
        lab = point_labels.unsqueeze(-1).unsqueeze(-1)
        pos = torch.where(lab == 1, (R_POS - d) / S, torch.full_like(d, -1e4)).amax(dim=1, keepdim=True)
        neg = torch.where(lab == 0, (d - R_NEG) / S, torch.full_like(d, 1e4)).amin(dim=1, keepdim=True)
        low = torch.minimum(pos, neg) + has_mask_input.view(1, 1, 1, 1) * K_MASK * mask_input
        iou = (image_embeddings.mean() + (point_labels == -1).float().sum()).view(1, 1)
        up = F.interpolate(low, (1024, 1024), mode="bilinear", align_corners=False)[..., :683, :1024]
        size = orig_im_size.to(torch.int64)
        masks = F.interpolate(up, size=(size[0], size[1]), mode="bilinear", align_corners=False)
        return masks, iou, low


def _export(module: torch.nn.Module, args: tuple, path: Path, names: list[str], outs: list[str], dyn: dict) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(),
            args,
            str(path),
            input_names=names,
            output_names=outs,
            dynamic_axes=dyn,
            opset_version=17,
            dynamo=False,
        )
    return path


def export_tiny_sam(folder: Path) -> tuple[Path, Path]:
    """The tiny encoder (padded 1024² contract, input 'x') and decoder as ONNX files in `folder`: what a user's
    exported SAM pair looks like to the segment stage (tests/test_sim_pipeline.py, benchmarks/sam_path.py)."""
    enc = _export(
        _PaddedEncoder(_Core()), (torch.zeros(1, 3, 1024, 1024),), folder / "enc.onnx", ["x"], ["image_embeddings"], {}
    )
    return enc, _export_decoder(folder / "dec.onnx")


def _export_decoder(path: Path) -> Path:
    dec_args = (
        torch.zeros(1, 256, 64, 64),
        torch.zeros(1, 2, 2),
        torch.tensor([[1.0, -1.0]]),
        torch.zeros(1, 1, 256, 256),
        torch.zeros(1),
        torch.tensor([1500.0, 2250.0]),
    )
    names = ["image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size"]
    dyn = {"point_coords": {1: "num_points"}, "point_labels": {1: "num_points"}}
    return _export(_Decoder(), dec_args, path, names, ["masks", "iou_predictions", "low_res_masks"], dyn)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("sam_onnx")
    core = _Core()
    enc_x = _export(
        _PaddedEncoder(core), (torch.zeros(1, 3, 1024, 1024),), d / "enc_x.onnx", ["x"], ["image_embeddings"], {}
    )
    enc_pre = _export(
        _PreprocessEncoder(core),
        (torch.zeros(683, 1024, 3),),
        d / "enc_pre.onnx",
        ["input_image"],
        ["image_embeddings"],
        {"input_image": {0: "image_height", 1: "image_width"}},
    )
    dec = _export_decoder(d / "dec.onnx")
    small = _export(
        _PaddedEncoder(core), (torch.zeros(1, 3, 512, 512),), d / "enc_512.onnx", ["x"], ["image_embeddings"], {}
    )
    enc_in4 = _export(  # samexporter without --use-preprocess: the padded contract under the name input_image
        _PaddedEncoder(core),
        (torch.zeros(1, 3, 1024, 1024),),
        d / "enc_in4.onnx",
        ["input_image"],
        ["image_embeddings"],
        {},
    )
    return {"enc_x": enc_x, "enc_pre": enc_pre, "dec": dec, "enc_512": small, "enc_in4": enc_in4}


@pytest.fixture(scope="module")
def sam(models: dict[str, Path]) -> SamOnnx:
    return SamOnnx(models["enc_x"], models["dec"], threads=2)


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC))


def _torch_postprocess(low: np.ndarray, input_hw: tuple[int, int], orig_hw: tuple[int, int]) -> np.ndarray:
    """SAM's Sam.postprocess_masks, verbatim in torch."""
    x = torch.from_numpy(low.astype(np.float32)).view(1, 1, 256, 256)
    x = F.interpolate(x, (1024, 1024), mode="bilinear", align_corners=False)
    x = x[..., : input_hw[0], : input_hw[1]]
    x = F.interpolate(x, orig_hw, mode="bilinear", align_corners=False)
    return x[0, 0].numpy()


def _expected_low_res(pts_resized: np.ndarray, labels: np.ndarray) -> np.ndarray:
    c = (np.arange(256, dtype=np.float64) + 0.5) * 4.0
    gx, gy = np.meshgrid(c, c)
    pos = np.full((256, 256), -1e4)
    neg = np.full((256, 256), 1e4)
    for (x, y), lab in zip(pts_resized, labels, strict=True):
        d = np.hypot(gx - x, gy - y)
        if lab == 1:
            pos = np.maximum(pos, (R_POS - d) / S)
        elif lab == 0:
            neg = np.minimum(neg, (d - R_NEG) / S)
    return np.minimum(pos, neg).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------------


def test_resize_longest_side_and_apply_coords() -> None:
    assert resize_longest_side(768, 512) == (1024, 683)
    assert resize_longest_side(600, 900) == (683, 1024)
    assert resize_longest_side(1024, 1024) == (1024, 1024)
    assert resize_longest_side(333, 2000) == (int(333 * 1024 / 2000 + 0.5), 1024)
    xy = np.array([[512.0, 768.0], [256.0, 100.0]], dtype=np.float32)
    out = apply_coords(xy, (768, 512), (1024, 683))
    assert out.dtype == np.float32 and out.shape == (2, 2)
    np.testing.assert_allclose(out[:, 0], xy[:, 0] * 683 / 512, rtol=1e-6)
    np.testing.assert_allclose(out[:, 1], xy[:, 1] * 1024 / 768, rtol=1e-6)
    assert abs(out[0, 0] / 512 - 1.33398) < 1e-5  # not 4/3
    np.testing.assert_allclose(out[0], [683.0, 1024.0], atol=1e-4)


def test_contract_detection(models: dict[str, Path]) -> None:
    assert SamOnnx(models["enc_x"], models["dec"]).contract == "padded"
    assert SamOnnx(models["enc_pre"], models["dec"]).contract == "preprocess"
    assert SamOnnx(models["enc_in4"], models["dec"]).contract == "padded"


@pytest.mark.parametrize(("h", "w"), [(400, 300), (300, 400)])  # upscale; padding right / bottom
def test_preprocessing_matches_reference(sam: SamOnnx, h: int, w: int) -> None:
    img = _image(h, w, seed=1)
    x, hw = sam.encoder_input(img)
    assert hw == resize_longest_side(h, w) and max(hw) == 1024
    assert x.shape == (1, 3, 1024, 1024) and x.dtype == np.float32
    # independent reference: torch bilinear (half-pixel centres), then normalise and pad
    t = torch.from_numpy(img).permute(2, 0, 1)[None].float()
    t = F.interpolate(t, hw, mode="bilinear", align_corners=False, antialias=False).round().clamp(0, 255)
    ref = (t - torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1)) / torch.tensor(PIXEL_STD).view(1, 3, 1, 1)
    ref = F.pad(ref, (0, 1024 - hw[1], 0, 1024 - hw[0])).numpy()
    one_level = 1.0 / PIXEL_STD.min() + 1e-5  # PIL's fixed-point uint8 bilinear may differ by one grey level
    diff = np.abs(x - ref)[0, :, : hw[0], : hw[1]]
    assert diff.max() <= one_level
    assert (diff > 1e-5).mean() < 0.2
    assert not x[..., hw[0] :, :].any() and not x[..., :, hw[1] :].any()  # zero padding bottom/right
    # exact normalisation of the pixels that were passed on (SAM's ResizeLongestSide: a PIL bilinear resize)
    resized = np.asarray(Image.fromarray(img).resize(hw[::-1], Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(x[0, :, : hw[0], : hw[1]], ((resized - PIXEL_MEAN) / PIXEL_STD).transpose(2, 0, 1))


@pytest.mark.parametrize(("h", "w"), [(2048, 1536), (1300, 2600)])  # renders above 1024 px: a downscale
def test_downscale_matches_sams_antialiased_resize(h: int, w: int) -> None:
    """SAM resizes with PIL bilinear (antialiased when downscaling); OpenCV's INTER_LINEAR samples 4 pixels only."""
    img = _image(h, w, seed=4)
    rng = np.random.default_rng(5)  # fine detail (a checkerboard + noise) is where aliasing shows
    img[::2, ::2] = rng.integers(0, 256, img[::2, ::2].shape, dtype=np.uint8)
    hw = resize_longest_side(h, w)
    got = resize_image(img).astype(np.int16)
    assert got.shape == (*hw, 3)
    pil = np.asarray(Image.fromarray(img).resize(hw[::-1], Image.Resampling.BILINEAR)).astype(np.int16)
    np.testing.assert_array_equal(got, pil)
    # independent reference: torch's antialiased bilinear (the triangle filter widened by the scale, as PIL's)
    t = torch.from_numpy(img).permute(2, 0, 1)[None].float()
    ref = F.interpolate(t, hw, mode="bilinear", align_corners=False, antialias=True).round().clamp(0, 255)
    ref = ref[0].permute(1, 2, 0).numpy().astype(np.int16)
    assert np.abs(got - ref).max() <= 1
    alias = cv2.resize(img, hw[::-1], interpolation=cv2.INTER_LINEAR).astype(np.int16)
    assert np.abs(alias - ref).max() > 20  # what the OpenCV resize gave: far off SAM's input


def test_both_encoder_contracts_give_the_same_embedding(models: dict[str, Path]) -> None:
    a = SamOnnx(models["enc_x"], models["dec"])
    b = SamOnnx(models["enc_pre"], models["dec"])
    for h, w in [(600, 900), (900, 600)]:
        img = _image(h, w, seed=h)
        xb, hw = b.encoder_input(img)
        assert xb.shape == (*hw, 3) and xb.dtype == np.float32 and xb.max() <= 255.0
        ea, eb = a.embed(img), b.embed(img)
        assert ea.features.shape == (1, 256, 64, 64) and ea.orig_hw == (h, w) and ea.input_hw == hw
        np.testing.assert_allclose(ea.features, eb.features, atol=1e-5)


@pytest.mark.parametrize("hw", [(600, 900), (900, 600), (1500, 1000), (333, 2000)])
def test_postprocess_matches_torch_reference(hw: tuple[int, int]) -> None:
    rng = np.random.default_rng(hw[0])
    low = cv2.GaussianBlur(rng.standard_normal((256, 256)).astype(np.float32), (0, 0), 3) * 40
    low = np.clip(low, -13, 13).astype(np.float32)
    input_hw = resize_longest_side(*hw)
    out = postprocess_low_res(low, input_hw, hw)
    ref = _torch_postprocess(low, input_hw, hw)
    assert out.shape == hw and out.dtype == np.float32
    assert np.abs(out - ref).max() < 5e-4
    sure = np.abs(ref) > 1e-3
    np.testing.assert_array_equal(out[sure] > 0, ref[sure] > 0)
    assert ((out > 0) == (ref > 0)).mean() > 0.9999


def test_predict_uses_low_res_not_buggy_masks(sam: SamOnnx, models: dict[str, Path]) -> None:
    import onnxruntime as ort

    h, w = 900, 600  # portrait: the baked 683x1024 crop of the decoder's `masks` output is wrong here
    emb = sam.embed(_image(h, w))
    pts = np.array([[300.0, 450.0], [150.0, 200.0], [450.0, 800.0]], dtype=np.float32)
    lbl = np.array([1.0, 1.0, 0.0], dtype=np.float32)
    pred = sam.predict(emb, pts, lbl)
    assert pred.mask.shape == (h, w) and pred.mask.dtype == bool
    assert pred.logits.shape == (h, w) and pred.logits.dtype == np.float32
    assert pred.low_res.shape == (256, 256) and pred.low_res.dtype == np.float32
    res = apply_coords(pts, (h, w), emb.input_hw)
    np.testing.assert_allclose(pred.low_res, _expected_low_res(res, lbl), atol=1e-4)
    ref = _torch_postprocess(pred.low_res, emb.input_hw, (h, w))
    assert np.abs(pred.logits - ref).max() < 5e-4
    assert ((pred.logits > 0) == (ref > 0)).mean() > 0.9999
    np.testing.assert_array_equal(pred.mask, pred.logits > 0)
    for x, y in pts[:2].astype(int):
        assert pred.mask[y, x]
    assert not pred.mask[800, 450]  # the negative click
    # iou_predictions flows through: mean(embedding) + one padding point
    assert abs(pred.iou - (float(emb.features.mean()) + 1.0)) < 1e-4
    # the decoder's own `masks` output is the buggy one: far from the reference for this aspect ratio
    sess = ort.InferenceSession(str(models["dec"]), providers=["CPUExecutionProvider"])
    padded = np.concatenate([pts, [[0.0, 0.0]]]).astype(np.float32)
    (bug,) = sess.run(
        ["masks"],
        {
            "image_embeddings": emb.features,
            "point_coords": apply_coords(padded, (h, w), emb.input_hw)[None],
            "point_labels": np.array([[1, 1, 0, -1]], np.float32),
            "mask_input": np.zeros((1, 1, 256, 256), np.float32),
            "has_mask_input": np.zeros(1, np.float32),
            "orig_im_size": np.array([h, w], np.float32),
        },
    )
    assert bug.shape == (1, 1, h, w)
    assert ((bug[0, 0] > 0) == pred.mask).mean() < 0.97


def test_iterative_refinement_and_box(sam: SamOnnx) -> None:
    emb = sam.embed(_image(600, 900, seed=3))
    pts = np.array([[450.0, 300.0]], dtype=np.float32)
    lbl = np.ones(1, np.float32)
    p1 = sam.predict(emb, pts, lbl)
    p2 = sam.predict(emb, pts, lbl, mask_input=p1.low_res)
    np.testing.assert_allclose(p2.low_res, p1.low_res * (1.0 + K_MASK), rtol=1e-5, atol=1e-4)
    # same prompts and embedding -> identical output (embedding re-used across rounds)
    np.testing.assert_array_equal(sam.predict(emb, pts, lbl).low_res, p1.low_res)
    # a box replaces the padding point: no -1 label reaches the decoder
    pb = sam.predict(emb, pts, lbl, box_xyxy=np.array([100, 100, 800, 500], np.float32))
    assert abs(pb.iou - float(emb.features.mean())) < 1e-4
    with pytest.raises(ValueError):
        sam.predict(emb, np.zeros((0, 2), np.float32), np.zeros(0, np.float32))


def _assert_one_line_error(exc: pytest.ExceptionInfo[FreeclothError], path: Path, *needles: str) -> None:
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg
    for n in needles:
        assert n in msg, msg


def test_bad_files_raise_one_line_errors(models: dict[str, Path], tmp_path: Path) -> None:
    missing = tmp_path / "nope.onnx"
    with pytest.raises(FreeclothError) as e:
        SamOnnx(missing, models["dec"])
    _assert_one_line_error(e, missing, "not found", "'x'", "'input_image'")
    junk = tmp_path / "junk.onnx"
    junk.write_text("this is not\nan onnx model\n")
    with pytest.raises(FreeclothError) as e:
        SamOnnx(junk, models["dec"])
    _assert_one_line_error(e, junk, "encoder", "'x'", "'input_image'")
    with pytest.raises(FreeclothError) as e:  # a decoder given as encoder
        SamOnnx(models["dec"], models["dec"])
    _assert_one_line_error(e, models["dec"], "encoder inputs", "point_coords", "'x'")
    with pytest.raises(FreeclothError) as e:  # right name, wrong static size
        SamOnnx(models["enc_512"], models["dec"])
    _assert_one_line_error(e, models["enc_512"], "[1, 3, 512, 512]", "[1,3,1024,1024]")
    with pytest.raises(FreeclothError) as e:  # an encoder given as decoder
        SamOnnx(models["enc_x"], models["enc_x"])
    _assert_one_line_error(e, models["enc_x"], "decoder inputs", "point_coords", "low_res_masks")
    with pytest.raises(FreeclothError) as e:
        SamOnnx(models["enc_x"], junk)
    _assert_one_line_error(e, junk, "decoder", "point_coords")
    with pytest.raises(FreeclothError) as e:
        SamOnnx(models["enc_x"], tmp_path)
    _assert_one_line_error(e, tmp_path, "not a file")


def _scene(h: int = 600, w: int = 900) -> tuple[np.ndarray, np.ndarray]:
    """A skirt-like trapezoid prior; negatives = two legs below it, the torso above it and the background."""
    prior = np.zeros((h, w), np.uint8)
    cv2.fillPoly(prior, [np.array([[380, 200], [520, 200], [600, 420], [300, 420]], np.int32)], 1)
    body = np.zeros((h, w), np.uint8)
    cv2.rectangle(body, (390, 60), (510, 199), 1, -1)  # torso
    cv2.rectangle(body, (360, 421), (420, 590), 1, -1)  # left leg
    cv2.rectangle(body, (480, 421), (540, 590), 1, -1)  # right leg
    person = cv2.dilate(prior | body, np.ones((25, 25), np.uint8))
    negative = body.astype(bool) | ~person.astype(bool)
    return prior.astype(bool), negative & ~prior.astype(bool)


def test_prompt_chooser_places_points_in_the_right_regions() -> None:
    prior, negative = _scene()
    pts, lbl = choose_prompts(prior, negative, n_pos=3, n_neg=5, seed=0)
    assert pts.dtype == np.float32 and lbl.dtype == np.float32 and pts.shape == (8, 2) and lbl.shape == (8,)
    assert (lbl[:3] == 1).all() and (lbl[3:] == 0).all()
    xi, yi = pts[:, 0].astype(int), pts[:, 1].astype(int)
    np.testing.assert_array_equal(pts, np.round(pts))  # pixel positions
    assert prior[yi[:3], xi[:3]].all()
    assert negative[yi[3:], xi[3:]].all()
    # positives are deep inside the prior and spread out
    depth = cv2.distanceTransform(np.pad(prior.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    assert (depth[yi[:3], xi[:3]] >= 0.5 * depth.max() - 1).all()
    d = np.linalg.norm(pts[:3, None] - pts[None, :3], axis=2)
    assert d[np.triu_indices(3, 1)].min() > 40
    # every negative component (background, torso, both legs, the gap between the legs) gets a click
    n_cc, cc = cv2.connectedComponents(negative.astype(np.uint8))
    assert n_cc - 1 == 5
    assert set(cc[yi[3:], xi[3:]].tolist()) == set(range(1, n_cc))
    # deterministic
    pts2, lbl2 = choose_prompts(prior, negative, n_pos=3, n_neg=5, seed=0)
    np.testing.assert_array_equal(pts, pts2)
    np.testing.assert_array_equal(lbl, lbl2)
    # empty / tiny masks give no points
    assert sample_interior_points(np.zeros((50, 50), bool), 3).shape == (0, 2)
    tiny = np.zeros((50, 50), bool)
    tiny[10:13, 10:13] = True
    assert sample_interior_points(tiny, 3, min_area=64).shape == (0, 2)


def test_seed_drives_candidate_subsampling_deterministically() -> None:
    mask = np.zeros((400, 400), bool)
    mask[20:380, 20:380] = True
    a = sample_interior_points(mask, 6, seed=1, max_candidates=500)
    b = sample_interior_points(mask, 6, seed=1, max_candidates=500)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (6, 2) and mask[a[:, 1].astype(int), a[:, 0].astype(int)].all()


def test_correction_prompts() -> None:
    prior = np.zeros((300, 300), bool)
    prior[50:250, 50:250] = True
    neg = ~prior
    mask = prior.copy()
    mask[50:250, 50:53] = False  # an L-shaped sliver along the boundary: large area but thin, ignored
    mask[50:53, 50:250] = False
    assert (prior & ~mask).sum() > 0.02 * prior.sum()
    pts, lbl = correction_prompts(mask, prior, neg)
    assert pts.shape == (0, 2) and lbl.shape == (0,)
    mask[150:250, 150:250] = False  # a big hole -> positive inside it
    mask[260:300, 0:200] = True  # a big leak -> negative inside it
    pts, lbl = correction_prompts(mask, prior, neg)
    assert lbl.tolist() == [1.0, 0.0]
    (x0, y0), (x1, y1) = pts.astype(int)
    assert prior[y0, x0] and not mask[y0, x0]
    assert mask[y1, x1] and not prior[y1, x1]
    # a leak outside the prior but off negative_mask is kept when fp_only_in_negative
    pts, lbl = correction_prompts(mask, prior, neg & ~mask, fp_only_in_negative=True)
    assert lbl.tolist() == [1.0]


def test_segment_with_prompts_rounds(sam: SamOnnx) -> None:
    prior, negative = _scene()
    img = _image(*prior.shape, seed=7)
    emb = sam.embed(img)
    pts0, lbl0 = choose_prompts(prior, negative, n_pos=2, n_neg=4, seed=0)
    first = sam.predict(emb, pts0, lbl0)
    out = run_prompt_rounds(sam, img, prior, negative, rounds=2, n_pos=2, n_neg=4, seed=0, embedding=emb)
    assert len(out.ious) == 2 and len(out.points) > len(pts0)
    np.testing.assert_array_equal(out.points[: len(pts0)], pts0)
    added = out.points[len(pts0) :].astype(int)
    for (x, y), lab in zip(added, out.labels[len(pts0) :], strict=True):
        if lab == 1:  # at the largest missed part of the prior
            assert prior[y, x] and not first.mask[y, x]
        else:
            assert first.mask[y, x] and not prior[y, x]

    def iou(m: np.ndarray) -> float:
        return float((m & prior).sum() / (m | prior).sum())

    assert iou(out.mask) > iou(first.mask)
    mask = segment_with_prompts(sam, img, prior, negative, rounds=2, n_pos=2, n_neg=4, seed=0)
    np.testing.assert_array_equal(mask, out.mask)  # same with its own embedding
    again = segment_with_prompts(sam, img, prior, negative, rounds=2, n_pos=2, n_neg=4, seed=0)
    np.testing.assert_array_equal(mask, again)
    one = segment_with_prompts(sam, img, prior, negative, rounds=1, n_pos=2, n_neg=4, seed=0)
    np.testing.assert_array_equal(one, first.mask)
    empty = segment_with_prompts(sam, img, np.zeros_like(prior), negative)
    assert empty.shape == prior.shape and not empty.any()


def test_sam_backend_through_the_dag_and_cli(models: dict[str, Path], demo_pipeline, tmp_path: Path) -> None:
    """`freecloth cutmap --segmenter sam` with (tiny) ONNX files: the segment stage runs SAM and keys on the files."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = dict(
        os.environ,
        FREECLOTH_CACHE=str(demo_pipeline["cache"].root),
        FREECLOTH_MANIFESTS=str(demo_pipeline["manifest"].parent),
    )
    args = ["cutmap", "test-skirt", "--segmenter", "sam"]
    files = ["--sam-encoder", str(models["enc_x"]), "--sam-decoder", str(models["dec"])]
    r = subprocess.run([sys.executable, str(root / "cli.py"), *args, *files], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "(sam segmenter)" in r.stdout and "IoU generated" in r.stdout
    refs = demo_pipeline["cache"].refs()["test-skirt"]
    assert refs["segment"] != demo_pipeline["results"]["segment"].key  # a different artifact than the geometric one
    seg = demo_pipeline["cache"].get("segment", refs["segment"])
    assert seg.manifest["params"]["sam_encoder_sha256"] and seg.manifest["stats"]["backend"] == "sam"
    # missing ONNX file: one line naming the flag
    bad = ["--sam-encoder", str(tmp_path / "nope.onnx"), "--sam-decoder", str(models["dec"])]
    r = subprocess.run([sys.executable, str(root / "cli.py"), *args, *bad], capture_output=True, text=True, env=env)
    assert r.returncode == 1 and "nope.onnx: file not found (--sam-encoder)" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_segment_key_is_the_files_content_not_their_path(models: dict[str, Path], tmp_path: Path) -> None:
    """The same ONNX files elsewhere plan the same segment key; different bytes a different one; paths stay out of
    the key (and of the manifest's params) but reach the stage."""
    import shutil

    from pipeline.dag import PIPELINE, segment_params
    from pipeline.subject import find_subject, resolve_segment

    elsewhere = tmp_path / "moved"
    elsewhere.mkdir()
    enc, dec = shutil.copy(models["enc_x"], elsewhere / "e.onnx"), shutil.copy(models["dec"], elsewhere / "d.onnx")
    base = find_subject("demo-skirt")

    def key(e: Path, d: Path) -> str:
        planned = {p.stage.name: p.key for p in PIPELINE.plan(resolve_segment(base, "sam", e, d), ["segment"])}
        return planned["segment"]

    assert key(models["enc_x"], models["dec"]) == key(Path(enc), Path(dec))
    assert key(models["enc_pre"], models["dec"]) != key(models["enc_x"], models["dec"])
    params = segment_params(resolve_segment(base, "sam", Path(enc), Path(dec)))
    assert params.sam_encoder == str(enc)  # the stage still knows where to read them
    dump = params.model_dump(mode="json")
    assert dump["sam_encoder"] is None and dump["sam_decoder"] is None
    assert dump["sam_encoder_sha256"] == hashlib.sha256(Path(enc).read_bytes()).hexdigest()


def test_damaged_onnx_files_fail_in_one_line_and_print_nothing(tmp_path: Path, capsys) -> None:
    """Found by the fuzzer: a damaged model whose names are not UTF-8 raised a bare UnicodeDecodeError, and one that
    fails inside session creation made onnxruntime print its 'EP Error' banner (4 lines) on stdout."""
    import contextlib
    import io

    import onnxruntime as ort
    from test_fuzz_readers import _valid_decoder, _valid_encoder

    enc = tmp_path / "enc.onnx"
    enc.write_bytes(_valid_encoder())
    bad_name = tmp_path / "bad_name.onnx"
    bad_name.write_bytes(_valid_encoder().replace(b"image_embeddings", b"image_embedding\xd6"))
    with pytest.raises(FreeclothError) as e:
        SamOnnx(bad_name, enc)
    _assert_one_line_error(e, bad_name, "encoder", "not a loadable ONNX model")
    raw = _valid_decoder()
    banner = None
    for i in range(len(raw)):  # the first flip that makes onnxruntime print its banner
        b = bytearray(raw)
        b[i] ^= 0xA5
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.suppress(Exception):
            ort.InferenceSession(bytes(b), providers=["CPUExecutionProvider"])
        if "EP Error" in out.getvalue():
            banner = bytes(b)
            break
    assert banner is not None
    dec = tmp_path / "dec.onnx"
    dec.write_bytes(banner)
    capsys.readouterr()
    with pytest.raises(FreeclothError) as e:
        SamOnnx(enc, dec)
    _assert_one_line_error(e, dec, "decoder")
    assert capsys.readouterr().out == ""
