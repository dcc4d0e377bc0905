"""``freecloth sam export`` (issue 26 item 11) on a randomly initialised SAM built by the segment-anything package
itself (no download): the image encoder at reduced width and depth, the prompt encoder and mask decoder at vit_b
sizes. The exported pair, run by the segment stage's ONNX runner, must give the masks of SamPredictor's computation
on the same weights: here the package's torch modules run directly (`TorchPredictor`; SamPredictor itself imports
torchvision through its resize transform, whose PIL-bilinear resize is done here with PIL)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import subprocess
import sys
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from pipeline.stages.sam import ImageEmbedding, SamOnnx, SamPrediction

pytestmark = pytest.mark.skipif(  # find_spec: importing the package itself needs torchvision
    importlib.util.find_spec("segment_anything") is None, reason="the sam extra (segment-anything) is not installed"
)

ROOT = Path(__file__).resolve().parents[1]
ARCH = {"embed_dim": 32, "depth": 2, "num_heads": 2, "global_attn_indexes": [1], "window_size": 14}


def _tiny_sam(seed: int = 0) -> Any:
    """The package's Sam, written out as its build_sam does, with a small image encoder."""
    from pipeline.stages.sam_export import segment_anything_modules

    m = segment_anything_modules().modeling
    torch.manual_seed(seed)
    sam = m.Sam(
        image_encoder=m.ImageEncoderViT(
            depth=ARCH["depth"], embed_dim=ARCH["embed_dim"], img_size=1024, mlp_ratio=4,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), num_heads=ARCH["num_heads"], patch_size=16,
            qkv_bias=True, use_rel_pos=True, global_attn_indexes=ARCH["global_attn_indexes"], window_size=14,
            out_chans=256,
        ),
        prompt_encoder=m.PromptEncoder(
            embed_dim=256, image_embedding_size=(64, 64), input_image_size=(1024, 1024), mask_in_chans=16
        ),
        mask_decoder=m.MaskDecoder(
            num_multimask_outputs=3,
            transformer=m.TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8),
            transformer_dim=256, iou_head_depth=3, iou_head_hidden_dim=256,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )  # fmt: skip
    return sam.eval()


class TorchPredictor:
    """SamPredictor's set_image / predict on the package's modules, behind SamOnnx's embed / predict interface.
    With three or more prompt points (the padding point included) the single-mask output (multimask_output=False);
    with fewer, the best-scored of the multimask outputs: what the official ONNX decoder's return_single_mask picks."""

    def __init__(self, sam: Any) -> None:
        self.sam = sam

    def embed(self, image: np.ndarray) -> ImageEmbedding:
        h, w = image.shape[:2]
        s = 1024 / max(h, w)
        nh, nw = int(h * s + 0.5), int(w * s + 0.5)  # ResizeLongestSide.get_preprocess_shape
        resized = np.asarray(Image.fromarray(image).resize((nw, nh), Image.Resampling.BILINEAR))
        x = torch.as_tensor(np.array(resized)).permute(2, 0, 1)[None].float()
        with torch.no_grad():
            feats = self.sam.image_encoder(self.sam.preprocess(x))
        return ImageEmbedding(feats.numpy(), (h, w), (nh, nw))

    def predict(
        self,
        embedding: ImageEmbedding,
        points_xy: np.ndarray,
        labels: np.ndarray,
        mask_input: np.ndarray | None = None,
        box_xyxy: np.ndarray | None = None,
    ) -> SamPrediction:
        assert box_xyxy is None
        (h, w), (nh, nw) = embedding.orig_hw, embedding.input_hw
        xy = np.array(points_xy, dtype=np.float64).reshape(-1, 2) * np.array([nw / w, nh / h])  # apply_coords
        coords = torch.as_tensor(xy, dtype=torch.float32)[None]
        lab = torch.as_tensor(np.asarray(labels, dtype=np.float32).reshape(-1))[None]
        masks = None if mask_input is None else torch.as_tensor(mask_input, dtype=torch.float32).reshape(1, 1, 256, 256)
        multi = len(xy) + 1 < 2.5  # the prompt encoder appends the padding point itself (no box)
        with torch.no_grad():
            sparse, dense = self.sam.prompt_encoder(points=(coords, lab), boxes=None, masks=masks)
            low, iou = self.sam.mask_decoder(
                image_embeddings=torch.as_tensor(embedding.features),
                image_pe=self.sam.prompt_encoder.get_dense_pe(),
                sparse_prompt_embeddings=sparse,
                dense_prompt_embeddings=dense,
                multimask_output=multi,
            )
            best = int(torch.argmax(iou[0])) if multi else 0
            low = low[:, best : best + 1]
            logits = self.sam.postprocess_masks(low, (nh, nw), (h, w))[0, 0].numpy()
        return SamPrediction(logits > 0, logits, float(iou[0, best]), low[0, 0].numpy())


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    full = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=full)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("sam_export")
    sam = _tiny_sam()
    ckpt = tmp / "sam_tiny.pth"
    torch.save(sam.state_dict(), ckpt)
    out = _cli("sam", "export", str(ckpt), str(tmp / "onnx"))
    assert out.returncode == 0, out.stderr
    return {"sam": sam, "ckpt": ckpt, "dir": tmp / "onnx", "stdout": out.stdout, "tmp": tmp}


def _agreement(a: SamPrediction, b: SamPrediction) -> tuple[float, float]:
    return float(np.mean(a.mask == b.mask)), float(np.abs(a.logits - b.logits).max())


def test_export_writes_the_contract_and_records_it(exported: dict[str, Any]) -> None:
    d = exported["dir"]
    assert sorted(p.name for p in d.iterdir()) == ["decoder.onnx", "encoder.onnx", "sam-export.json"]
    rec = json.loads((d / "sam-export.json").read_text())
    for name in ("encoder.onnx", "decoder.onnx"):  # the hashes the segment key will hold
        assert rec["files"][name]["sha256"] == hashlib.sha256((d / name).read_bytes()).hexdigest()
        assert rec["files"][name]["size"] == (d / name).stat().st_size
    assert rec["checkpoint_sha256"] == hashlib.sha256(exported["ckpt"].read_bytes()).hexdigest()
    arch = rec["architecture"]
    assert {k: arch[k] for k in ARCH} == ARCH and arch["model"].startswith("custom")
    assert rec["check"]["sign_agreement"] >= 0.999 and rec["check"]["max_abs_logit_diff"] < 5e-4
    sam = SamOnnx(d / "encoder.onnx", d / "decoder.onnx")
    assert sam.contract == "padded"  # the official encoder contract, as the segment stage detects it
    assert f"--sam-encoder {d / 'encoder.onnx'}" in exported["stdout"]


def test_exported_pair_equals_the_torch_predictor(exported: dict[str, Any]) -> None:
    onnx = SamOnnx(exported["dir"] / "encoder.onnx", exported["dir"] / "decoder.onnx")
    ref = TorchPredictor(exported["sam"])
    rng = np.random.default_rng(1)
    image = (rng.random((48, 72, 3)) * 255).astype(np.uint8)
    image = np.asarray(Image.fromarray(image).resize((900, 600), Image.Resampling.BICUBIC))
    eo, et = onnx.embed(image), ref.embed(image)
    assert np.abs(eo.features - et.features).max() < 1e-4 * max(1.0, float(np.abs(et.features).max()))
    cases = {
        "one click (best multimask)": (np.array([[450.0, 300.0]]), np.array([1.0])),
        "three clicks": (np.array([[450.0, 300.0], [200.0, 100.0], [800.0, 550.0]]), np.array([1.0, 1.0, 0.0])),
    }
    for name, (pts, lab) in cases.items():
        a, b = onnx.predict(eo, pts, lab), ref.predict(et, pts, lab)
        sign, diff = _agreement(a, b)
        lo, hi = float(b.logits.min()), float(b.logits.max())
        print(f"{name}: sign agreement {sign:.6f}, max |logit diff| {diff:.2e} (logits {lo:.2f}..{hi:.2f})")
        assert 0.01 < b.mask.mean() < 0.99, name  # both signs present: agreement is not trivial
        assert sign >= 0.999 and diff < 5e-4, (name, sign, diff)
        r_a = onnx.predict(eo, pts, lab, mask_input=a.low_res)  # a refinement round feeds the low-res logits back
        r_b = ref.predict(et, pts, lab, mask_input=b.low_res)
        sign, diff = _agreement(r_a, r_b)
        print(f"{name}, refined: sign agreement {sign:.6f}, max |logit diff| {diff:.2e}")
        assert sign >= 0.999 and diff < 5e-4, (name, "refined", sign, diff)


def test_cutmap_with_the_exported_pair(exported: dict[str, Any], demo_pipeline: dict[str, Any]) -> None:
    """`freecloth cutmap --segmenter sam` with the exported files: the segment artifact's masks are the torch
    predictor's, prompted by the same rounds (SAM's mask always kept: min_prior_iou 0)."""
    import yaml

    from pipeline.engine.cache import Cache
    from pipeline.stages.body import load_body
    from pipeline.stages.render import canonical_frame, load_views
    from pipeline.stages.segment import GeometricParams, GeometricSegmenter, SamParams, SamSegmenter, load_masks

    d = yaml.safe_load(demo_pipeline["manifest"].read_text())
    d["id"] = "test-skirt-sam"
    d.setdefault("stages", {})["segment"] = {"sam": {"min_prior_iou": 0.0}}
    mdir = exported["tmp"] / "manifests"
    mdir.mkdir(exist_ok=True)
    (mdir / "test-skirt-sam.yaml").write_text(yaml.safe_dump(d))
    cache = Cache(demo_pipeline["cache"].root)
    env = {"FREECLOTH_CACHE": str(cache.root), "FREECLOTH_MANIFESTS": str(mdir)}
    files = [
        "--sam-encoder",
        str(exported["dir"] / "encoder.onnx"),
        "--sam-decoder",
        str(exported["dir"] / "decoder.onnx"),
    ]
    out = _cli("cutmap", "test-skirt-sam", "--segmenter", "sam", *files, env=env)
    assert out.returncode == 0, out.stderr
    assert "(sam segmenter)" in out.stdout
    refs = cache.refs()["test-skirt-sam"]
    seg = cache.get("segment", refs["segment"])
    assert (
        seg.manifest["params"]["sam_encoder_sha256"]
        == json.loads((exported["dir"] / "sam-export.json").read_text())["files"]["encoder.onnx"]["sha256"]
    )
    got = load_masks(seg)
    body = load_body(cache.get("body", refs["body"]))
    _, frame = canonical_frame(cache.get("frames", refs["frames"]))
    views = load_views(cache.get("render", refs["render"]))
    params = SamParams(min_prior_iou=0.0)
    ref = SamSegmenter(TorchPredictor(exported["sam"]), params, GeometricSegmenter(GeometricParams()))
    want = ref.segment(views, frame, body)
    assert set(got) == set(want)
    for name in want:
        hit = views[name]["face"] >= 0
        assert 0.01 < want[name][hit].mean() < 0.99, name  # SAM's own mask, both labels present on the body
        agree = float(np.mean(got[name] == want[name]))
        print(f"{name}: sign agreement {agree:.6f} over {got[name].size} px")
        assert agree >= 0.999, (name, agree)


@pytest.mark.parametrize("name", ["vit_b", "vit_l", "vit_h"])
def test_architecture_is_read_from_the_checkpoint(name: str) -> None:
    """The package's own builders (on the meta device: shapes, no memory) against what the export reads back."""
    from pipeline.stages.sam_export import architecture, segment_anything_modules

    segment_anything_modules()
    import segment_anything.build_sam as b

    expected = {
        "vit_b": (768, 12, 12, [2, 5, 8, 11]),
        "vit_l": (1024, 24, 16, [5, 11, 17, 23]),
        "vit_h": (1280, 32, 16, [7, 15, 23, 31]),
    }[name]  # build_sam.py's arguments
    with torch.device("meta"):
        sam = b.sam_model_registry[name]()
    a = architecture(sam.state_dict())
    assert (a["embed_dim"], a["depth"], a["num_heads"], a["global_attn_indexes"]) == expected
    assert a["model"] == name and a["window_size"] == 14 and a["img_size"] == 1024 and a["mlp_ratio"] == 4.0


def test_export_refuses_what_it_did_not_write(exported: dict[str, Any], tmp_path: Path) -> None:
    ckpt = exported["ckpt"]
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    out = _cli("sam", "export", str(ckpt), str(foreign), "--no-check")
    assert out.returncode == 1 and len(out.stderr.strip().splitlines()) == 1
    assert "notes.txt" in out.stderr and "did not write" in out.stderr
    assert (
        sorted(p.name for p in foreign.iterdir()) == ["notes.txt"] and (foreign / "notes.txt").read_text() == "keep me"
    )
    # a copy of our own export whose decoder was changed afterwards: no longer provably ours
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(exported["dir"], copy)
    with open(copy / "decoder.onnx", "ab") as fh:
        fh.write(b"\0")
    before = (copy / "decoder.onnx").read_bytes()
    out = _cli("sam", "export", str(ckpt), str(copy), "--no-check")
    assert out.returncode == 1 and "no unchanged freecloth export record" in out.stderr
    assert (copy / "decoder.onnx").read_bytes() == before
    # an unchanged export of ours is rewritten, byte for byte the same (reproducible)
    shutil.copyfile(exported["dir"] / "decoder.onnx", copy / "decoder.onnx")
    rec = json.loads((copy / "sam-export.json").read_text())
    out = _cli("sam", "export", str(ckpt), str(copy), "--no-check")
    assert out.returncode == 0, out.stderr
    again = json.loads((copy / "sam-export.json").read_text())
    assert again["files"] == rec["files"]
    # not a checkpoint: one line naming the file
    bad = tmp_path / "bad.pth"
    bad.write_text("not a checkpoint")
    out = _cli("sam", "export", str(bad), str(tmp_path / "new"))
    assert out.returncode == 1 and len(out.stderr.strip().splitlines()) == 1 and str(bad) in out.stderr
    assert not (tmp_path / "new").exists()
