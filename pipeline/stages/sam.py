"""Segment Anything (SAM) through ONNX Runtime, with automatic prompting from geometric priors.

The ONNX contracts (REFERENCE.md §4) and the pre- and post-processing live in ``pipeline.stages.sam_contract``.

Coordinates: points are (x, y) = (column, row) in pixels of the original image, as SAM's predictor takes them.
"""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import onnxruntime as ort

from pipeline.errors import FreeclothError
from pipeline.stages.sam_contract import (
    DECODER_EXPECTED,
    EMBED_SHAPE,
    ENCODER_EXPECTED,
    LOW_RES,
    EncoderContract,
    apply_coords,
    decoder_contract_ok,
    describe,
    detect_encoder_contract,
    normalize_and_pad,
    postprocess_low_res,
    resize_image,
)

# ----------------------------------------------------------------------------------------------------------------------
# ONNX runner
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ImageEmbedding:
    """One image's encoder output plus the sizes the decoder prompts need.

    features: (1, 256, 64, 64) float32; orig_hw: (H, W) of the original image; input_hw: (new_h, new_w) resized size.
    """

    features: np.ndarray = field(repr=False)
    orig_hw: tuple[int, int]
    input_hw: tuple[int, int]


class SamPrediction(NamedTuple):
    """mask: (H, W) bool; logits: (H, W) float32; iou: predicted IoU; low_res: (256, 256) float32 logits
    (feed back as ``mask_input`` for iterative refinement)."""

    mask: np.ndarray
    logits: np.ndarray
    iou: float
    low_res: np.ndarray


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] + ("..." if len(text) > 300 else "")


def _open_session(path: Path, what: str, expected: str, threads: int) -> ort.InferenceSession:
    if not path.exists():
        raise FreeclothError(f"{path}: SAM {what}: file not found; {expected}")
    if not path.is_file():
        raise FreeclothError(f"{path}: SAM {what}: not a file; {expected}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    try:
        # onnxruntime prints 'EP Error ... Falling back' banners to stdout before re-raising: keep them off the CLI
        with contextlib.redirect_stdout(io.StringIO()):
            sess = ort.InferenceSession(os.fspath(path), sess_options=opts, providers=["CPUExecutionProvider"])
        for a in (*sess.get_inputs(), *sess.get_outputs()):  # a damaged file's names may not even be UTF-8
            (a.name, a.type, a.shape)  # noqa: B018
        return sess
    except Exception as exc:
        raise FreeclothError(f"{path}: SAM {what}: not a loadable ONNX model ({_one_line(exc)}); {expected}") from None


class SamOnnx:
    """SAM over an ONNX encoder and decoder (onnxruntime, CPUExecutionProvider).

    Encode once with `embed`, then prompt as often as needed with `predict` (decoder only, ~36 ms for vit_b).
    Raises FreeclothError (one line naming the file and the expected inputs) for a missing file, a non-ONNX file or an
    export whose inputs/outputs match neither contract.
    """

    def __init__(self, encoder_path: str | os.PathLike[str], decoder_path: str | os.PathLike[str], threads: int = 2):
        self.encoder_path = Path(encoder_path)
        self.decoder_path = Path(decoder_path)
        self._enc = _open_session(self.encoder_path, "encoder", ENCODER_EXPECTED, threads)
        contract = detect_encoder_contract(self._enc.get_inputs(), self._enc.get_outputs())
        if contract is None:
            raise FreeclothError(
                f"{self.encoder_path}: SAM encoder inputs: got {describe(self._enc.get_inputs())} -> "
                f"{describe(self._enc.get_outputs())}; {ENCODER_EXPECTED}"
            )
        self.contract: EncoderContract = contract
        self._enc_input = self._enc.get_inputs()[0].name
        self._dec = _open_session(self.decoder_path, "decoder", DECODER_EXPECTED, threads)
        if not decoder_contract_ok(self._dec.get_inputs(), self._dec.get_outputs()):
            raise FreeclothError(
                f"{self.decoder_path}: SAM decoder inputs: got {describe(self._dec.get_inputs())} -> "
                f"{describe(self._dec.get_outputs())}; {DECODER_EXPECTED}"
            )

    def encoder_input(self, image: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """The encoder's input for `image` under the detected contract.

        image: (H, W, 3) uint8 RGB -> ((1, 3, 1024, 1024) float32 normalised+padded, or (new_h, new_w, 3) float32
        0..255 for 'preprocess'), (new_h, new_w).
        """
        resized = resize_image(image)
        hw = (int(resized.shape[0]), int(resized.shape[1]))
        if self.contract == "padded":
            return normalize_and_pad(resized), hw
        return resized.astype(np.float32), hw

    def embed(self, image: np.ndarray) -> ImageEmbedding:
        """Run the encoder once. image: (H, W, 3) uint8 RGB -> ImageEmbedding (features (1, 256, 64, 64) float32)."""
        x, input_hw = self.encoder_input(image)
        try:
            (feats,) = self._enc.run(["image_embeddings"], {self._enc_input: x})
        except Exception as exc:
            raise FreeclothError(f"{self.encoder_path}: SAM encoder run failed: {_one_line(exc)}") from None
        if feats.shape != EMBED_SHAPE:
            raise FreeclothError(
                f"{self.encoder_path}: SAM encoder output image_embeddings: got {list(feats.shape)}, "
                f"expected {list(EMBED_SHAPE)}"
            )
        h, w = image.shape[:2]
        return ImageEmbedding(np.ascontiguousarray(feats, dtype=np.float32), (int(h), int(w)), input_hw)

    def predict(
        self,
        embedding: ImageEmbedding,
        points_xy: np.ndarray,
        labels: np.ndarray,
        mask_input: np.ndarray | None = None,
        box_xyxy: np.ndarray | None = None,
    ) -> SamPrediction:
        """Decode one mask from point (and optional box) prompts.

        points_xy: (N, 2) (x, y) in ORIGINAL pixel coordinates; labels: (N,) 1 fg / 0 bg; mask_input: optional
        (256, 256) float32 logits (the previous round's `low_res`), sent with has_mask_input = 1; box_xyxy: optional
        (4,) (x0, y0, x1, y1) in original pixels, sent as corner points labelled 2/3 (otherwise a (0, 0)/-1 padding
        point is appended, as SAM's predictor does). Returns SamPrediction (mask (H, W) bool, logits (H, W) float32,
        iou float, low_res (256, 256) float32). With a multimask decoder export the highest-IoU mask is returned.
        """
        pts = np.asarray(points_xy, dtype=np.float32).reshape(-1, 2)
        lbl = np.asarray(labels, dtype=np.float32).reshape(-1)
        if len(pts) != len(lbl):
            raise ValueError(f"points_xy (N, 2) and labels (N,) disagree: {len(pts)} vs {len(lbl)}")
        if box_xyxy is not None:
            box = np.asarray(box_xyxy, dtype=np.float32).reshape(2, 2)
            pts = np.concatenate([pts, box])
            lbl = np.concatenate([lbl, np.array([2.0, 3.0], dtype=np.float32)])
        else:
            pts = np.concatenate([pts, np.zeros((1, 2), dtype=np.float32)])
            lbl = np.concatenate([lbl, np.array([-1.0], dtype=np.float32)])
        if not np.any(lbl >= 0):
            raise ValueError("SAM needs at least one point or a box")
        coords = apply_coords(pts, embedding.orig_hw, embedding.input_hw)
        if mask_input is None:
            mask_arr = np.zeros((1, 1, LOW_RES, LOW_RES), dtype=np.float32)
            has_mask = np.zeros(1, dtype=np.float32)
        else:
            mask_arr = np.ascontiguousarray(mask_input, dtype=np.float32).reshape(1, 1, LOW_RES, LOW_RES)
            has_mask = np.ones(1, dtype=np.float32)
        feed = {
            "image_embeddings": embedding.features,
            "point_coords": coords[None],
            "point_labels": lbl[None],
            "mask_input": mask_arr,
            "has_mask_input": has_mask,
            "orig_im_size": np.array(embedding.orig_hw, dtype=np.float32),
        }
        try:
            iou, low = self._dec.run(["iou_predictions", "low_res_masks"], feed)
        except Exception as exc:
            raise FreeclothError(f"{self.decoder_path}: SAM decoder run failed: {_one_line(exc)}") from None
        if low.ndim != 4 or low.shape[0] != 1 or low.shape[2:] != (LOW_RES, LOW_RES):
            raise FreeclothError(
                f"{self.decoder_path}: SAM decoder output low_res_masks: got {list(low.shape)}, "
                f"expected [1,1,{LOW_RES},{LOW_RES}]"
            )
        iou = np.asarray(iou, dtype=np.float32).reshape(-1)
        best = int(np.argmax(iou)) if iou.size == low.shape[1] else 0
        low_res = np.ascontiguousarray(low[0, best], dtype=np.float32)
        logits = postprocess_low_res(low_res, embedding.input_hw, embedding.orig_hw)
        return SamPrediction(logits > 0.0, logits, float(iou[best]) if iou.size else float("nan"), low_res)


# ----------------------------------------------------------------------------------------------------------------------
# Automatic prompting from a geometric prior
# ----------------------------------------------------------------------------------------------------------------------


def depth_map(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (px) from each mask pixel to the nearest pixel outside the mask or beyond the image border.

    mask: (H, W) bool -> (H, W) float32 (0 outside the mask).
    """
    padded = np.pad(np.asarray(mask, dtype=np.uint8), 1)
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def _component_maxima(
    depth: np.ndarray, cc: np.ndarray, stats: np.ndarray, comps: list[int]
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Per component: max of depth ((H, W) float32) and its first (row, col) in raster order.

    cc: (H, W) int32 labels and stats: (n_cc, 5) from cv2.connectedComponentsWithStats; comps: labels to measure.
    Returns ((len(comps),) float32 maxima, [(row, col)] positions).
    """
    vals = np.zeros(len(comps), dtype=np.float32)
    pos: list[tuple[int, int]] = []
    for k, c in enumerate(comps):
        x, y, w, h = (int(v) for v in stats[c, :4])
        d = np.where(cc[y : y + h, x : x + w] == c, depth[y : y + h, x : x + w], -1.0)
        i = int(np.argmax(d))
        vals[k] = d.flat[i]
        pos.append((y + i // w, x + i % w))
    return vals, pos


def sample_interior_points(
    mask: np.ndarray,
    n: int,
    seed: int = 0,
    depth_frac: float = 0.5,
    min_area: int = 64,
    max_candidates: int = 20000,
) -> np.ndarray:
    """Up to `n` well-spread points deep inside `mask`.

    mask: (H, W) bool -> (k, 2) float32 (x, y) pixel coordinates, k <= n (fewer when the mask is empty or small).
    Connected components (8-connected) smaller than `min_area` px are ignored. Candidates are pixels whose distance
    to the mask boundary is >= `depth_frac` x their component's maximum (so thin parts such as legs keep candidates).
    The first picks are the deepest pixel of each component, largest component first; the rest are chosen by
    farthest-point picking over the candidates. `seed` only drives the subsampling of candidates beyond
    `max_candidates`; the result is deterministic for a seed.
    """
    mask = np.asarray(mask, dtype=bool)
    if n <= 0 or not mask.any():
        return np.zeros((0, 2), dtype=np.float32)
    depth = depth_map(mask)
    n_cc, cc, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    comps = [c for c in range(1, n_cc) if stats[c, cv2.CC_STAT_AREA] >= min_area]
    if not comps:
        return np.zeros((0, 2), dtype=np.float32)
    comps.sort(key=lambda c: (-int(stats[c, cv2.CC_STAT_AREA]), c))
    cmax = np.zeros(n_cc, dtype=np.float32)
    cmax[comps], deepest = _component_maxima(depth, cc, stats, comps)

    picks: list[tuple[float, float]] = [(float(c), float(r)) for r, c in deepest[:n]]
    if len(picks) < n:
        cand = (depth >= depth_frac * cmax[cc]) & (cmax[cc] > 0)
        rows, cols = np.nonzero(cand)
        xy = np.stack([cols, rows], axis=1).astype(np.float32)
        if len(xy) > max_candidates:
            rng = np.random.default_rng(seed)
            xy = xy[np.sort(rng.choice(len(xy), max_candidates, replace=False))]
        chosen = np.asarray(picks, dtype=np.float32)
        min_d = np.min(np.linalg.norm(xy[:, None, :] - chosen[None, :, :], axis=2), axis=1)
        while len(picks) < n:
            i = int(np.argmax(min_d))
            if min_d[i] <= 0.0:
                break
            picks.append((float(xy[i, 0]), float(xy[i, 1])))
            min_d = np.minimum(min_d, np.linalg.norm(xy - xy[i], axis=1))
    return np.asarray(picks, dtype=np.float32).reshape(-1, 2)


def choose_prompts(
    prior_mask: np.ndarray, negative_mask: np.ndarray, n_pos: int = 3, n_neg: int = 4, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Initial SAM clicks: positives inside the garment prior, negatives on `negative_mask` (legs/torso/background).

    prior_mask, negative_mask: (H, W) bool. Pixels in both are contradictory and used for neither. Returns
    (points (P + Q, 2) float32 (x, y), labels (P + Q,) float32: 1 for the P positives, then 0 for the Q negatives),
    P <= n_pos, Q <= n_neg; deterministic for a seed.
    """
    prior = np.asarray(prior_mask, dtype=bool)
    neg = np.asarray(negative_mask, dtype=bool)
    if prior.shape != neg.shape:
        raise ValueError(f"prior_mask {prior.shape} and negative_mask {neg.shape} differ in shape")
    pos_xy = sample_interior_points(prior & ~neg, n_pos, seed=seed)
    neg_xy = sample_interior_points(neg & ~prior, n_neg, seed=seed + 1)
    points = np.concatenate([pos_xy, neg_xy]).astype(np.float32)
    labels = np.concatenate([np.ones(len(pos_xy), np.float32), np.zeros(len(neg_xy), np.float32)])
    return points, labels


def _largest_region_point(region: np.ndarray, min_area: float, min_depth: float) -> np.ndarray | None:
    """Deepest pixel of the largest 8-connected component of `region` ((H, W) bool) with area >= min_area and
    inscribed depth >= min_depth px; (2,) float32 (x, y) or None."""
    if not region.any():
        return None
    n_cc, cc, stats, _ = cv2.connectedComponentsWithStats(region.astype(np.uint8), connectivity=8)
    comps = [c for c in range(1, n_cc) if stats[c, cv2.CC_STAT_AREA] >= min_area]
    if not comps:
        return None
    cmax, deepest = _component_maxima(depth_map(region), cc, stats, comps)
    ok = [k for k in range(len(comps)) if cmax[k] >= min_depth]
    if not ok:
        return None
    best = max(ok, key=lambda k: (int(stats[comps[k], cv2.CC_STAT_AREA]), -k))
    r, c = deepest[best]
    return np.array([c, r], dtype=np.float32)


def correction_prompts(
    mask: np.ndarray,
    prior_mask: np.ndarray,
    negative_mask: np.ndarray,
    min_area_frac: float = 0.02,
    min_depth_px: float = 4.0,
    fp_only_in_negative: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Refinement clicks from the disagreement between a SAM mask and the prior.

    mask, prior_mask, negative_mask: (H, W) bool. A positive at the deepest pixel of the largest false-negative region
    (prior, minus negative_mask, not in mask) and a negative at the deepest pixel of the largest false-positive region
    (mask outside the prior; with `fp_only_in_negative` only where it also lies on negative_mask), each only when the
    region has area >= min_area_frac x prior area and an inscribed depth >= min_depth_px (thin boundary slivers are
    ignored). Returns (points (K, 2) float32 (x, y), labels (K,) float32), K in 0..2.
    """
    mask = np.asarray(mask, dtype=bool)
    prior = np.asarray(prior_mask, dtype=bool)
    neg = np.asarray(negative_mask, dtype=bool)
    min_area = max(1.0, min_area_frac * float(prior.sum()))
    pts: list[np.ndarray] = []
    lbl: list[float] = []
    fn = prior & ~neg & ~mask
    fp = mask & ~prior
    if fp_only_in_negative:
        fp &= neg
    p = _largest_region_point(fn, min_area, min_depth_px)
    if p is not None:
        pts.append(p)
        lbl.append(1.0)
    q = _largest_region_point(fp, min_area, min_depth_px)
    if q is not None:
        pts.append(q)
        lbl.append(0.0)
    return np.asarray(pts, dtype=np.float32).reshape(-1, 2), np.asarray(lbl, dtype=np.float32)


@dataclass(frozen=True, eq=False)
class PromptRounds:
    """Result of `run_prompt_rounds`: mask (H, W) bool; points (N, 2) float32 (x, y) and labels (N,) float32 of the
    last round; ious: predicted IoU per round run; low_res: (256, 256) float32 logits of the last round."""

    mask: np.ndarray
    points: np.ndarray
    labels: np.ndarray
    ious: tuple[float, ...]
    low_res: np.ndarray | None


def run_prompt_rounds(
    sam: SamOnnx,
    image: np.ndarray,
    prior_mask: np.ndarray,
    negative_mask: np.ndarray,
    rounds: int = 2,
    n_pos: int = 3,
    n_neg: int = 4,
    seed: int = 0,
    embedding: ImageEmbedding | None = None,
    min_area_frac: float = 0.02,
    min_depth_px: float = 4.0,
    fp_only_in_negative: bool = False,
) -> PromptRounds:
    """`segment_with_prompts` with its prompts and per-round IoUs (see there). image: (H, W, 3) uint8."""
    h, w = image.shape[:2]
    prior = np.asarray(prior_mask, dtype=bool)
    neg = np.asarray(negative_mask, dtype=bool)
    if prior.shape != (h, w) or neg.shape != (h, w):
        raise ValueError(f"prior {prior.shape} / negative {neg.shape} masks must match the image size {(h, w)}")
    points, labels = choose_prompts(prior, neg, n_pos=n_pos, n_neg=n_neg, seed=seed)
    if not np.any(labels == 1):
        return PromptRounds(np.zeros((h, w), dtype=bool), points, labels, (), None)
    emb = embedding if embedding is not None else sam.embed(image)
    if emb.orig_hw != (h, w):
        raise ValueError(f"embedding is for an image of size {emb.orig_hw}, not {(h, w)}")
    pred = sam.predict(emb, points, labels)
    ious = [pred.iou]
    for _ in range(1, rounds):
        add_pts, add_lbl = correction_prompts(
            pred.mask, prior, neg, min_area_frac, min_depth_px, fp_only_in_negative=fp_only_in_negative
        )
        keep = [
            i
            for i in range(len(add_pts))
            if not np.any((labels == add_lbl[i]) & (np.abs(points - add_pts[i]).max(axis=1) <= 1.0))
        ]
        if not keep:
            break
        points = np.concatenate([points, add_pts[keep]])
        labels = np.concatenate([labels, add_lbl[keep]])
        pred = sam.predict(emb, points, labels, mask_input=pred.low_res)
        ious.append(pred.iou)
    return PromptRounds(pred.mask, points, labels, tuple(ious), pred.low_res)


def segment_with_prompts(
    sam: SamOnnx,
    image: np.ndarray,
    prior_mask: np.ndarray,
    negative_mask: np.ndarray,
    rounds: int = 2,
    n_pos: int = 3,
    n_neg: int = 4,
    seed: int = 0,
    embedding: ImageEmbedding | None = None,
) -> np.ndarray:
    """Segment the loose garment with SAM, prompted automatically from a geometric prior.

    image: (H, W, 3) uint8 RGB; prior_mask: (H, W) bool, the garment's geometric prior; negative_mask: (H, W) bool,
    regions that are not the garment (legs, torso, background). Round 1: `choose_prompts` (n_pos deep, spread-out
    positives in the prior, n_neg negatives on negative_mask). Each further round (up to `rounds`) adds a positive at
    the largest false-negative and a negative at the largest false-positive region relative to the prior (only when
    those are large, see `correction_prompts`) and re-decodes with the previous low-res logits as mask_input; it stops
    early when nothing is added. `embedding` re-uses an earlier `sam.embed(image)`. Returns (H, W) bool (all False if
    the prior has no usable pixels). Deterministic for a seed.
    """
    return run_prompt_rounds(
        sam, image, prior_mask, negative_mask, rounds=rounds, n_pos=n_pos, n_neg=n_neg, seed=seed, embedding=embedding
    ).mask
