"""The ``segment`` stage: loose-garment (skirt / dress) masks in the front/back renders of the near-canonical frame.

One interface, `Segmenter.segment(views, frame, body) -> {view: (H, W) bool}`, two backends:

- `GeometricSegmenter` (``pipeline.stages.segment_geometric``, re-exported here): thresholds the scan-to-body
  distance seen in each pixel, using the scan's separate surfaces when it has them, else the rules for one welded
  surface. Never reads ground-truth labels.
- `SamSegmenter`: SAM through ONNX (`pipeline.stages.sam`), prompted automatically from the geometric mask (positives)
  and skin / near-body / background pixels (negatives), falling back to the geometric mask where SAM disagrees with it
  grossly. Chosen when ONNX files are configured.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from pipeline.engine.cache import Artifact, StageContext
from pipeline.errors import FreeclothError
from pipeline.io import load_npz, save_npz, save_png
from pipeline.params import GeometricParams, SamParams
from pipeline.stages.segment_geometric import (
    GeometricSegmenter,
    ViewEvidence,
    ellipse_kernel,
    pixel_distances,
    surface_components,
)

__all__ = [
    "GeometricParams",
    "GeometricSegmenter",
    "SamParams",
    "SamSegmenter",
    "Segmenter",
    "ViewEvidence",
    "gt_loose_masks",
    "load_masks",
    "make_segmenter",
    "mask_iou",
    "masks_from_arrays",
    "masks_to_arrays",
    "pixel_distances",
    "run_segment",
    "surface_components",
]


@runtime_checkable
class Segmenter(Protocol):
    """Loose-garment segmentation of rendered views."""

    name: str

    def segment(
        self,
        views: Mapping[str, Mapping[str, Any]],
        frame: Mapping[str, np.ndarray],
        body: Mapping[str, np.ndarray],
    ) -> dict[str, np.ndarray]:
        """views: `pipeline.stages.render.render_views` output; frame: posed_vertices (V, 3), scan_vertices, scan_faces;
        body: the body artifact (faces). Returns {view: (H, W) bool loose-garment mask}."""
        ...


class SamSegmenter:
    """SAM (ONNX) prompted from the geometric segmenter: positives inside its mask, negatives on skin, near-body
    cloth and background (eroded, so no click lands on a boundary). `sam` is a `pipeline.stages.sam.SamOnnx` (or
    anything with its `embed` / `predict`). `last_info` holds, per view, SAM's IoU with the prior and whether it was
    kept."""

    name = "sam"

    def __init__(self, sam: Any, params: SamParams | None = None, prior: GeometricSegmenter | None = None) -> None:
        self.sam = sam
        self.params = params or SamParams()
        self.prior = prior or GeometricSegmenter()
        self.last_info: dict[str, dict[str, float | bool]] = {}

    @classmethod
    def from_files(cls, encoder: str, decoder: str, params: SamParams | None = None, threads: int = 2) -> SamSegmenter:
        """Open the ONNX encoder/decoder (FreeclothError naming the file on any problem)."""
        from pipeline.stages.sam import SamOnnx

        return cls(SamOnnx(encoder, decoder, threads=threads), params)

    def negative_mask(self, ev: ViewEvidence) -> np.ndarray:
        """(H, W) bool: skin, near-body cloth and background, minus a band around the prior mask."""
        p = self.params
        h, w = ev.hit.shape
        neg = ~ev.mask & (ev.skin | ev.cloth | ~ev.hit)
        k = ellipse_kernel(p.negative_erode_frac, max(h, w))
        if k is not None:
            grown = cv2.dilate(ev.mask.astype(np.uint8), k).astype(bool)
            neg &= ~grown
            neg = cv2.erode(neg.astype(np.uint8), k).astype(bool)
        return neg

    def segment(
        self,
        views: Mapping[str, Mapping[str, Any]],
        frame: Mapping[str, np.ndarray],
        body: Mapping[str, np.ndarray],
    ) -> dict[str, np.ndarray]:
        """{view: (H, W) bool loose mask} (see `Segmenter.segment`)."""
        from pipeline.stages.render import view_image
        from pipeline.stages.sam import segment_with_prompts

        p = self.params
        evidence = self.prior.evidence(views, frame, body)
        out: dict[str, np.ndarray] = {}
        self.last_info = {}
        for name, view in views.items():
            ev = evidence[name]
            if not ev.mask.any():
                out[name] = ev.mask
                self.last_info[name] = {"iou_with_prior": 1.0, "used_sam": False}
                continue
            image = view_image(view)
            mask = segment_with_prompts(
                self.sam,
                image,
                ev.mask,
                self.negative_mask(ev),
                rounds=p.rounds,
                n_pos=p.n_pos,
                n_neg=p.n_neg,
                seed=p.seed,
            )
            mask = np.asarray(mask, dtype=bool) & ev.hit
            inter = float(np.sum(mask & ev.mask))
            union = float(np.sum(mask | ev.mask))
            iou = inter / union if union else 1.0
            use = iou >= p.min_prior_iou
            out[name] = mask if use else ev.mask
            self.last_info[name] = {"iou_with_prior": iou, "used_sam": bool(use)}
        return out


def make_segmenter(
    backend: str = "geometric",
    sam_encoder: str | None = None,
    sam_decoder: str | None = None,
    geometric: GeometricParams | None = None,
    sam: SamParams | None = None,
) -> Segmenter:
    """The segmenter of a backend: 'geometric', 'sam' (needs both ONNX files) or 'auto' (sam when both are given)."""
    if backend == "auto":
        backend = "sam" if sam_encoder and sam_decoder else "geometric"
    if backend == "geometric":
        return GeometricSegmenter(geometric)
    if backend == "sam":
        if not sam_encoder or not sam_decoder:
            raise FreeclothError("segment: backend 'sam' needs sam_encoder and sam_decoder ONNX files")
        from pipeline.stages.sam import SamOnnx

        return SamSegmenter(SamOnnx(sam_encoder, sam_decoder), sam, GeometricSegmenter(geometric))
    raise FreeclothError(f"segment: backend: '{backend}' is not one of auto, geometric, sam")


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """IoU of two (H, W) bool masks (1.0 when both are empty)."""
    a, b = np.asarray(pred, dtype=bool), np.asarray(gt, dtype=bool)
    union = np.sum(a | b)
    return float(np.sum(a & b) / union) if union else 1.0


def gt_loose_masks(views: Mapping[str, Mapping[str, Any]], scan_face_label: np.ndarray) -> dict[str, np.ndarray]:
    """Evaluation only: {view: (H, W) bool} pixels whose hit scan face is labelled loose (2) in the frame's GT."""
    lab = np.asarray(scan_face_label)
    out = {}
    for name, view in views.items():
        face = np.asarray(view["face"])
        out[name] = (face >= 0) & (lab[np.maximum(face, 0)] == 2)
    return out


def masks_to_arrays(masks: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """{view: mask} -> {'{view}_mask': (H, W) bool} for `pipeline.io.save_npz`."""
    return {f"{name}_mask": np.asarray(m, dtype=bool) for name, m in masks.items()}


def masks_from_arrays(arrays: Mapping[str, np.ndarray], source: str = "masks.npz") -> dict[str, np.ndarray]:
    """Inverse of `masks_to_arrays` (FreeclothError naming `source` when no mask is present)."""
    out = {k[: -len("_mask")]: np.asarray(v, dtype=bool) for k, v in arrays.items() if k.endswith("_mask")}
    if not out:
        raise FreeclothError(f"{source}: no '<view>_mask' array")
    return out


# ---------------------------------------------------------------------------------------------------------- segment


def run_segment(ctx: StageContext) -> dict[str, Any]:
    from pipeline.stages.body import load_body
    from pipeline.stages.render import canonical_frame, load_views
    from pipeline.stages.segment import (
        gt_loose_masks,
        make_segmenter,
        mask_iou,
        masks_to_arrays,
    )

    p = ctx.params
    body = load_body(ctx.inputs["body"])
    fid, frame = canonical_frame(ctx.inputs["frames"])
    views = load_views(ctx.inputs["render"])
    seg = make_segmenter(
        p.backend,
        p.sam_encoder,
        p.sam_decoder,
        p.geometric,
        p.sam,
    )
    masks = seg.segment(views, frame, body)
    save_npz(ctx.out_dir / "masks.npz", **masks_to_arrays(masks))
    save_png(ctx.out_dir / "masks.png", np.concatenate([_mask_overlay(views[n], masks[n]) for n in masks], axis=1))
    stats: dict[str, Any] = {
        "backend": seg.name,
        "frame": fid,
        "loose_pixels": {n: int(m.sum()) for n, m in masks.items()},
    }
    if np.all(frame["scan_face_label"] != 255):  # demo ground truth exists: score the masks (never used to make them)
        gt = gt_loose_masks(views, frame["scan_face_label"])
        stats["mask_iou"] = {n: round(mask_iou(masks[n], gt[n]), 4) for n in masks}
    return stats


def _mask_overlay(view: dict[str, Any], mask: np.ndarray) -> np.ndarray:
    from pipeline.stages.render import view_image

    img = view_image(view).astype(np.float32)
    tint = np.array([70, 180, 80], np.float32)
    img[mask] = 0.45 * img[mask] + 0.55 * tint
    return img.astype(np.uint8)


def load_masks(art: Artifact) -> dict[str, np.ndarray]:
    from pipeline.stages.segment import masks_from_arrays

    path = art.file("masks.npz")
    return masks_from_arrays(load_npz(path), source=str(path))
