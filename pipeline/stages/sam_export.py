"""``freecloth sam export CHECKPOINT DIR``: a Segment Anything checkpoint (Meta's ``sam_vit_b_01ec64.pth`` and the like)
-> the encoder and decoder ONNX files in the contracts the segment stage reads (``pipeline.stages.sam_contract``).

The model code is the ``segment-anything`` package from PyPI (the ``sam`` extra; it ships no weights). Its top-level
``__init__`` imports ``SamPredictor``, whose resize transform needs torchvision (not installable beside this torch), so
only its ``modeling`` and ``utils.onnx`` modules are loaded, under a bare package module (`segment_anything_modules`).

- ``encoder.onnx``: ``sam.image_encoder`` with input ``x`` float32 [1, 3, 1024, 1024] (normalised, zero-padded; the
  official contract, ``SamOnnx`` detects it) -> ``image_embeddings`` [1, 256, 64, 64].
- ``decoder.onnx``: the package's own ``SamOnnxModel(return_single_mask=True)`` exported as Meta's
  ``scripts/export_onnx_model.py`` does (opset 17, ``num_points`` dynamic) -> ``masks``, ``iou_predictions``,
  ``low_res_masks``.
- ``sam-export.json``: the checkpoint's sha256, the architecture read from it, each file's size and sha256 (what the
  segment key is made of), and the export's own check: the pair against the package's torch modules on one image.

The architecture is read from the checkpoint's tensors (width, depth, heads, windowed vs global blocks), so vit_b,
vit_l and reduced test models export alike. The encoder must fit one ONNX file (protobuf's 2 GB): vit_h does not.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import re
import sys
import tempfile
import types
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FreeclothError
from pipeline.io import read_json, sha256_file, write_json

ENCODER_FILE = "encoder.onnx"
DECODER_FILE = "decoder.onnx"
RECORD_FILE = "sam-export.json"
OUR_FILES = (ENCODER_FILE, DECODER_FILE, RECORD_FILE)
OPSET = 17
ONNX_LIMIT = 2_000_000_000  # protobuf's single-message limit, less headroom for the graph
KNOWN = {768: ("vit_b", 12), 1024: ("vit_l", 24), 1280: ("vit_h", 32)}  # embed dim -> (name, depth)


def segment_anything_modules() -> types.SimpleNamespace:
    """The package's ``modeling`` and ``utils.onnx`` modules without running its ``__init__`` (which needs
    torchvision). FreeclothError when the package is not installed."""
    spec = importlib.util.find_spec("segment_anything")
    if spec is None or not spec.submodule_search_locations:
        raise FreeclothError(
            "segment-anything: not installed (pip install 'freecloth[sam]', or pip install segment-anything==1.0)"
        )
    if "segment_anything" not in sys.modules or not hasattr(sys.modules["segment_anything"], "__path__"):
        pkg = types.ModuleType("segment_anything")
        pkg.__path__ = list(spec.submodule_search_locations)
        pkg.__spec__ = spec
        sys.modules["segment_anything"] = pkg
    import segment_anything.modeling as modeling
    import segment_anything.utils.onnx as onnx_utils

    return types.SimpleNamespace(modeling=modeling, onnx=onnx_utils)


# --------------------------------------------------------------------------------------------------------------------
# The checkpoint


def architecture(state: dict[str, Any]) -> dict[str, Any]:
    """The image encoder's hyper-parameters from a SAM state dict (the prompt encoder and mask decoder are the same for
    every SAM size). Raises FreeclothError when the tensors are not a SAM image encoder's."""
    try:
        dim = int(state["image_encoder.patch_embed.proj.weight"].shape[0])
        patch = int(state["image_encoder.patch_embed.proj.weight"].shape[-1])
        grid = int(state["image_encoder.pos_embed"].shape[1])
        blocks = sorted({int(m.group(1)) for k in state if (m := re.match(r"image_encoder\.blocks\.(\d+)\.", k))})
        rel = [state[f"image_encoder.blocks.{i}.attn.rel_pos_h"].shape for i in blocks]
        hidden = int(state["image_encoder.blocks.0.mlp.lin1.weight"].shape[0])
        out_chans = int(state["image_encoder.neck.0.weight"].shape[0])
    except (KeyError, IndexError, AttributeError, TypeError) as e:
        raise FreeclothError(f"not a Segment Anything checkpoint (no image encoder tensor {e})") from None
    if blocks != list(range(len(blocks))) or not blocks:
        raise FreeclothError("not a Segment Anything checkpoint (image_encoder.blocks are not 0..depth-1)")
    head_dim = int(rel[0][1])
    global_blocks = [i for i, s in zip(blocks, rel, strict=True) if int(s[0]) == 2 * grid - 1]
    windowed = {int(s[0]) for s in rel if int(s[0]) != 2 * grid - 1}
    window = (windowed.pop() + 1) // 2 if windowed else 14
    name, depth = KNOWN.get(dim, (None, None))
    return {
        "model": name if depth == len(blocks) else f"custom (width {dim}, depth {len(blocks)})",
        "embed_dim": dim,
        "depth": len(blocks),
        "num_heads": dim // head_dim,
        "global_attn_indexes": global_blocks,
        "window_size": window,
        "patch_size": patch,
        "img_size": grid * patch,
        "mlp_ratio": hidden / dim,
        "out_chans": out_chans,
    }


def build_sam(arch: dict[str, Any]) -> Any:
    """The package's ``Sam`` with this image encoder and the standard prompt encoder / mask decoder (as its
    ``build_sam._build_sam``), eval mode, untrained."""
    import torch

    m = segment_anything_modules().modeling
    emb = arch["img_size"] // arch["patch_size"]
    sam = m.Sam(
        image_encoder=m.ImageEncoderViT(
            depth=arch["depth"],
            embed_dim=arch["embed_dim"],
            img_size=arch["img_size"],
            mlp_ratio=arch["mlp_ratio"],
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            num_heads=arch["num_heads"],
            patch_size=arch["patch_size"],
            qkv_bias=True,
            use_rel_pos=True,
            global_attn_indexes=arch["global_attn_indexes"],
            window_size=arch["window_size"],
            out_chans=arch["out_chans"],
        ),
        prompt_encoder=m.PromptEncoder(
            embed_dim=256,
            image_embedding_size=(emb, emb),
            input_image_size=(arch["img_size"], arch["img_size"]),
            mask_in_chans=16,
        ),
        mask_decoder=m.MaskDecoder(
            num_multimask_outputs=3,
            transformer=m.TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8),
            transformer_dim=256,
            iou_head_depth=3,
            iou_head_hidden_dim=256,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )
    return sam.eval()


def load_checkpoint(path: Path) -> tuple[Any, dict[str, Any]]:
    """(the package's Sam with the checkpoint's weights, its architecture). The file is read with
    ``torch.load(weights_only=True)``: tensors only, no code. Errors are one line naming the file."""
    import torch

    if not path.is_file():
        raise FreeclothError(f"{path}: SAM checkpoint: file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a damaged or foreign file fails in many ways: all of them the file's fault
        why = f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"
        raise FreeclothError(f"{path}: not a PyTorch checkpoint ({why})") from None
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise FreeclothError(f"{path}: expected a state dict of SAM tensors, got {type(state).__name__}")
    try:
        arch = architecture(state)
    except FreeclothError as e:
        raise FreeclothError(f"{path}: {e}") from None
    sam = build_sam(arch)
    try:
        sam.load_state_dict(state, strict=True)
    except RuntimeError as e:
        why = " ".join(str(e).split())[:300]
        raise FreeclothError(f"{path}: not a Segment Anything checkpoint of the package's layout ({why})") from None
    return sam, arch


# --------------------------------------------------------------------------------------------------------------------
# Export


def _export(module: Any, args: tuple, path: Path, inputs: list[str], outputs: list[str], dynamic: dict) -> None:
    import torch

    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")  # tracer warnings about the shape arithmetic SamOnnxModel is written for
        torch.onnx.export(
            module,
            args,
            os.fspath(path),
            export_params=True,
            opset_version=OPSET,
            do_constant_folding=True,
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=dynamic,
            dynamo=False,
        )


def export_encoder(sam: Any, path: Path) -> None:
    """``sam.image_encoder`` as ONNX: input ``x`` [1, 3, S, S] -> ``image_embeddings`` (S = the encoder's img_size).
    The normalisation and padding stay outside (the official contract: `normalize_and_pad`)."""
    import torch

    s = sam.image_encoder.img_size
    with torch.no_grad():
        _export(sam.image_encoder.eval(), (torch.zeros(1, 3, s, s),), path, ["x"], ["image_embeddings"], {})


def export_decoder(sam: Any, path: Path) -> None:
    """The package's ``SamOnnxModel(return_single_mask=True)`` as ONNX, with Meta's export script's dummy inputs,
    names and dynamic axes."""
    import torch

    model = segment_anything_modules().onnx.SamOnnxModel(sam, return_single_mask=True)
    emb = sam.prompt_encoder.image_embedding_size
    g = torch.Generator().manual_seed(0)  # the dummies only trace the graph; seeded so the file is reproducible
    dummy = {
        "image_embeddings": torch.randn(1, sam.prompt_encoder.embed_dim, *emb, generator=g),
        "point_coords": torch.randint(0, 1024, (1, 5, 2), generator=g).float(),
        "point_labels": torch.randint(0, 4, (1, 5), generator=g).float(),
        "mask_input": torch.randn(1, 1, 4 * emb[0], 4 * emb[1], generator=g),
        "has_mask_input": torch.tensor([1.0]),
        "orig_im_size": torch.tensor([1500.0, 2250.0]),
    }
    dynamic = {"point_coords": {1: "num_points"}, "point_labels": {1: "num_points"}}
    outputs = ["masks", "iou_predictions", "low_res_masks"]
    _export(model.eval(), tuple(dummy.values()), path, list(dummy), outputs, dynamic)


def _check_target(out_dir: Path) -> None:
    """DIR may be new, empty, or a previous export of ours whose files are unchanged (the record's hashes prove we
    wrote them): anything else is refused, never overwritten."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FreeclothError(f"{out_dir}: not a folder")
    if not out_dir.exists():
        return
    present = sorted(p.name for p in out_dir.iterdir())
    if not present:
        return
    foreign = [n for n in present if n not in OUR_FILES]
    if foreign:
        raise FreeclothError(
            f"{out_dir}: holds files freecloth did not write ({', '.join(foreign[:5])}): choose an empty or new folder"
        )
    try:
        record = read_json(out_dir / RECORD_FILE)
        files = record["files"]
        for n in present:
            if n != RECORD_FILE and sha256_file(out_dir / n) != files[n]["sha256"]:
                raise KeyError(n)
    except (FreeclothError, KeyError, TypeError):
        raise FreeclothError(
            f"{out_dir}: holds {', '.join(present)} that no unchanged freecloth export record accounts for: "
            "choose an empty or new folder"
        ) from None


def _self_check(sam: Any, encoder: Path, decoder: Path) -> dict[str, Any]:
    """The exported pair through ``SamOnnx`` (the segment stage's runner) against the package's torch modules on one
    fixed 600x900 image with two clicks: sign agreement and max |logit| difference of the full-resolution masks."""
    import torch

    from pipeline.stages.sam import SamOnnx
    from pipeline.stages.sam_contract import apply_coords, normalize_and_pad, resize_image

    yy, xx = np.mgrid[0:600, 0:900]
    image = np.stack([(xx * 255 // 899), (yy * 255 // 599), ((xx + yy) % 256)], axis=-1).astype(np.uint8)
    points = np.array([[450.0, 300.0], [100.0, 500.0]], dtype=np.float32)
    labels = np.array([1.0, 0.0], dtype=np.float32)
    onnx = SamOnnx(encoder, decoder, threads=max(1, min(4, os.cpu_count() or 1)))
    got = onnx.predict(onnx.embed(image), points, labels)
    resized = resize_image(image)
    hw = resized.shape[:2]
    with torch.no_grad():
        feats = sam.image_encoder(torch.from_numpy(normalize_and_pad(resized)))
        coords = torch.from_numpy(apply_coords(points, (600, 900), hw))[None]
        sparse, dense = sam.prompt_encoder(points=(coords, torch.from_numpy(labels)[None]), boxes=None, masks=None)
        low, _ = sam.mask_decoder(feats, sam.prompt_encoder.get_dense_pe(), sparse, dense, multimask_output=False)
        ref = sam.postprocess_masks(low, hw, (600, 900))[0, 0].numpy()
    return {
        "image": "600x900 synthetic, clicks (450, 300) fg, (100, 500) bg",
        "sign_agreement": float(np.mean((got.logits > 0) == (ref > 0))),
        "max_abs_logit_diff": float(np.abs(got.logits - ref).max()),
        "logit_range": [float(ref.min()), float(ref.max())],
    }


def export_sam(checkpoint: Path, out_dir: Path, check: bool = True) -> dict[str, Any]:
    """Export CHECKPOINT's SAM into OUT_DIR (module docstring); returns the record written to sam-export.json. The
    files are written in a temporary folder inside OUT_DIR and renamed into place, the record last."""
    from importlib.metadata import version

    import onnx

    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    _check_target(out_dir)
    sam, arch = load_checkpoint(checkpoint)
    n_bytes = 4 * sum(p.numel() for p in sam.image_encoder.parameters())
    if n_bytes > ONNX_LIMIT:
        raise FreeclothError(
            f"{checkpoint}: the {arch['model']} image encoder ({n_bytes / 1e9:.1f} GB of float32 weights) exceeds "
            "ONNX's 2 GB single-file limit: export vit_b or vit_l"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".freecloth-export-") as tmp:
        enc, dec = Path(tmp) / ENCODER_FILE, Path(tmp) / DECODER_FILE
        export_encoder(sam, enc)
        export_decoder(sam, dec)
        for f in (enc, dec):
            onnx.checker.check_model(os.fspath(f))
        record: dict[str, Any] = {
            "checkpoint": str(checkpoint),
            "checkpoint_sha256": sha256_file(checkpoint),
            "architecture": arch,
            "files": {f.name: {"size": f.stat().st_size, "sha256": sha256_file(f)} for f in (enc, dec)},
            "contract": {
                ENCODER_FILE: "x float32 [1,3,1024,1024] (RGB resized to 1024 on the longest side, normalised, "
                "zero-padded) -> image_embeddings [1,256,64,64]",
                DECODER_FILE: "SamOnnxModel(return_single_mask=True), opset 17: image_embeddings, point_coords "
                "[1,N,2], point_labels [1,N], mask_input, has_mask_input, orig_im_size -> masks, iou_predictions, "
                "low_res_masks",
            },
            "versions": {p: version(p) for p in ("segment-anything", "torch", "onnx")},
        }
        if check:
            record["check"] = _self_check(sam, enc, dec)
        for f in (enc, dec):
            os.replace(f, out_dir / f.name)
    write_json(out_dir / RECORD_FILE, record)
    return record
