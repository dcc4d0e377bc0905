"""SAM's ONNX contracts and its pre- and post-processing, as pure functions (the runner is ``pipeline.stages.sam``).

Contracts (REFERENCE.md §4):

- Encoder, one of
  * official export: input ``x`` float32 [1, 3, 1024, 1024] (RGB resized so the longest side is 1024, normalised with
    mean (123.675, 116.28, 103.53) / std (58.395, 57.12, 57.375), zero-padded bottom/right);
    samexporter without ``--use-preprocess`` names the same input ``input_image`` and is accepted too;
  * samexporter ``--use-preprocess``: input ``input_image`` float32 [H', W', 3] in 0..255, already resized so the
    longest side is 1024; normalisation and padding happen inside the graph.
  Output ``image_embeddings`` float32 [1, 256, 64, 64].
- Decoder: the official ``SamOnnxModel``: inputs ``image_embeddings``, ``point_coords`` [1, N, 2] (x, y in the resized
  frame), ``point_labels`` [1, N] (1 fg, 0 bg, 2/3 box corners, -1 padding), ``mask_input`` [1, 1, 256, 256],
  ``has_mask_input`` [1], ``orig_im_size`` [2] (H, W); outputs ``masks``, ``iou_predictions``, ``low_res_masks``.

The decoder's ``masks`` output is ignored: the official export bakes the crop of its dummy image size into the graph, so
it is wrong for other aspect ratios. Full-resolution logits are rebuilt from ``low_res_masks`` exactly as SAM's
``postprocess_masks`` does (bilinear to 1024², crop to the resized size, bilinear to (H, W)); see `postprocess_low_res`.

Pre-processing matches SAM's ``ResizeLongestSide.apply_image`` (torchvision ``resize`` of a PIL image: PIL bilinear,
which antialiases when downscaling), so a render above 1024 px or a user's own image reaches the encoder as SAM's
predictor would give it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np
from PIL import Image

if TYPE_CHECKING:
    import onnxruntime as ort

IMAGE_SIZE = 1024
LOW_RES = 256
EMBED_SHAPE = (1, 256, 64, 64)
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
PIXEL_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)

EncoderContract = Literal["padded", "preprocess"]

ENCODER_EXPECTED = (
    "expected input 'x' float32 [1,3,1024,1024] (official export) or 'input_image' float32 [H,W,3] "
    "(samexporter --use-preprocess), output 'image_embeddings' [1,256,64,64]"
)
DECODER_INPUTS: dict[str, int] = {
    "image_embeddings": 4,
    "point_coords": 3,
    "point_labels": 2,
    "mask_input": 4,
    "has_mask_input": 1,
    "orig_im_size": 1,
}
DECODER_EXPECTED = (
    "expected SamOnnxModel inputs image_embeddings[1,256,64,64], point_coords[1,N,2], point_labels[1,N], "
    "mask_input[1,1,256,256], has_mask_input[1], orig_im_size[2] (float32) and outputs iou_predictions, "
    "low_res_masks[1,1,256,256]"
)


# ----------------------------------------------------------------------------------------------------------------------
# Pre- and post-processing (pure functions)
# ----------------------------------------------------------------------------------------------------------------------


def resize_longest_side(h: int, w: int, target: int = IMAGE_SIZE) -> tuple[int, int]:
    """Size after SAM's ResizeLongestSide: s = target / max(h, w), new = int(old * s + 0.5).

    Returns (new_h, new_w); e.g. (768, 512) -> (1024, 683), (600, 900) -> (683, 1024).
    """
    if h <= 0 or w <= 0:
        raise ValueError(f"image size must be positive, got {h}x{w}")
    s = target * 1.0 / max(h, w)
    return int(h * s + 0.5), int(w * s + 0.5)


def apply_coords(xy: np.ndarray, orig_hw: tuple[int, int], new_hw: tuple[int, int]) -> np.ndarray:
    """Map points from the original image into the resized frame as SAM's ``ResizeLongestSide.apply_coords``.

    xy: (N, 2) (x, y) in original pixels -> (N, 2) float32, x * new_w / W and y * new_h / H (not xy * s: for a
    768x512 image new_w = 683, so the x ratio is 1.33398, not 1.33333).
    """
    (h, w), (new_h, new_w) = orig_hw, new_hw
    out = np.array(xy, dtype=np.float64, copy=True).reshape(-1, 2)
    out[:, 0] *= new_w / w
    out[:, 1] *= new_h / h
    return out.astype(np.float32)


def check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"SAM expects an RGB uint8 image (H, W, 3), got {got}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"SAM expects a non-empty image, got {image.shape}")


def resize_image(image: np.ndarray, target: int = IMAGE_SIZE) -> np.ndarray:
    """Resize so the longest side is `target`, as SAM's ``ResizeLongestSide.apply_image`` does (PIL bilinear: a
    triangle filter widened by the scale when downscaling, i.e. antialiased; OpenCV's INTER_LINEAR is not and differs
    by up to 77 grey levels there). image: (H, W, 3) uint8 -> (new_h, new_w, 3) uint8."""
    check_image(image)
    h, w = image.shape[:2]
    new_h, new_w = resize_longest_side(h, w, target)
    if (new_h, new_w) == (h, w):
        return np.ascontiguousarray(image)
    pil = Image.fromarray(np.ascontiguousarray(image)).resize((new_w, new_h), Image.Resampling.BILINEAR)
    return np.asarray(pil, dtype=np.uint8)


def normalize_and_pad(resized: np.ndarray, target: int = IMAGE_SIZE) -> np.ndarray:
    """SAM's pixel normalisation and bottom/right zero padding.

    resized: (h, w, 3) uint8 or float32 0..255 with max(h, w) <= target -> (1, 3, target, target) float32.
    """
    h, w = resized.shape[:2]
    if h > target or w > target:
        raise ValueError(f"resized image {h}x{w} exceeds {target}x{target}")
    out = np.zeros((1, 3, target, target), dtype=np.float32)
    norm = (resized.astype(np.float32) - PIXEL_MEAN) / PIXEL_STD
    out[0, :, :h, :w] = norm.transpose(2, 0, 1)
    return out


def postprocess_low_res(
    low_res: np.ndarray, input_hw: tuple[int, int], orig_hw: tuple[int, int], image_size: int = IMAGE_SIZE
) -> np.ndarray:
    """SAM's ``postprocess_masks`` for one mask: low-res logits -> full-resolution logits.

    low_res: (256, 256) float32 (or (1, 1, 256, 256)); input_hw: resized (new_h, new_w); orig_hw: (H, W).
    Bilinear (half-pixel centres, as torch ``align_corners=False``) to (image_size, image_size), crop to
    [:new_h, :new_w], bilinear to (H, W). Returns (H, W) float32 logits (mask = logits > 0). OpenCV's INTER_LINEAR on
    float32 matches torch's interpolate to ~4e-5 on logits of magnitude 13.
    """
    low = np.asarray(low_res, dtype=np.float32)
    low = low.reshape(low.shape[-2:])
    (new_h, new_w), (h, w) = input_hw, orig_hw
    up = cv2.resize(low, (image_size, image_size), interpolation=cv2.INTER_LINEAR)
    crop = np.ascontiguousarray(up[:new_h, :new_w])
    if (new_h, new_w) == (h, w):
        return crop
    return cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR)


# ----------------------------------------------------------------------------------------------------------------------
# Contract detection
# ----------------------------------------------------------------------------------------------------------------------


def describe(args: list[ort.NodeArg]) -> str:
    return ", ".join(f"{a.name}{list(a.shape)} {a.type}" for a in args)


def dims_ok(shape: list[int | str | None], expected: tuple[int | None, ...]) -> bool:
    """Static dims must equal the expected ones (None = any); symbolic/unknown dims always pass."""
    return len(shape) == len(expected) and all(
        e is None or not isinstance(d, int) or d == e for d, e in zip(shape, expected, strict=True)
    )


def detect_encoder_contract(inputs: list[ort.NodeArg], outputs: list[ort.NodeArg]) -> EncoderContract | None:
    """'padded' (x / input_image [1,3,1024,1024]), 'preprocess' (input_image [H,W,3]) or None if neither matches."""
    if len(inputs) != 1 or "image_embeddings" not in [o.name for o in outputs]:
        return None
    (arg,) = inputs
    if arg.type != "tensor(float)":
        return None
    out = next(o for o in outputs if o.name == "image_embeddings")
    if not dims_ok(list(out.shape), EMBED_SHAPE):
        return None
    if arg.name in ("x", "input_image") and dims_ok(list(arg.shape), (1, 3, IMAGE_SIZE, IMAGE_SIZE)):
        return "padded"
    if arg.name == "input_image" and dims_ok(list(arg.shape), (None, None, 3)):
        return "preprocess"
    return None


def decoder_contract_ok(inputs: list[ort.NodeArg], outputs: list[ort.NodeArg]) -> bool:
    ranks = {a.name: len(a.shape) for a in inputs}
    if ranks != DECODER_INPUTS or any(a.type != "tensor(float)" for a in inputs):
        return False
    names = {o.name for o in outputs}
    return {"iou_predictions", "low_res_masks"} <= names
