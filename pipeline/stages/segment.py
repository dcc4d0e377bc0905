"""The ``segment`` stage: loose-garment (skirt / dress) masks in the front/back renders of the near-canonical frame.

One interface, `Segmenter.segment(views, frame, body) -> {view: (H, W) bool}`, two backends:

- `GeometricSegmenter`: per pixel the distance from the rendered scan point to the posed body (`pipeline.body.sdf`).
  Skin sits at ~0 mm, a near-body top at ~5-10 mm, a loose garment farther out (but it touches the body at the
  waist). Pixels farther than `seed_distance` are certainly loose; the mask grows from them over the garment pixels
  (farther than `skin_distance`) that are connected to them on the scan surface and in the image, and is cleaned with
  OpenCV morphology. When the scan consists of several surfaces (garment layers as separate meshes) the mask keeps
  the loose surfaces (those mostly made of seeds), so the hugging waistband of a skirt is included (but only within
  `surface_band` of the surface's far part); otherwise the growth is bounded by `grow_distance`. Seed and growth
  thresholds rise above a detected near-body layer (`GeometricSegmenter.thresholds`). Never reads ground-truth
  labels.
- `SamSegmenter`: SAM through ONNX (`pipeline.stages.sam`), prompted automatically from the geometric mask (positives)
and
  skin / near-body / background pixels (negatives), falling back to the geometric mask where SAM disagrees with it
  grossly. Chosen when ONNX files are configured.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.engine.cache import Artifact, StageContext
from pipeline.engine.io import load_npz, save_npz, save_png
from pipeline.errors import FreeclothError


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


class GeometricParams(BaseModel):
    """Thresholds of `GeometricSegmenter` (metres; image sizes as fractions of the image side)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    skin_distance: float = Field(0.003, ge=0.0, le=0.05, description="scan-to-body distance of skin")
    seed_distance: float = Field(0.02, gt=0.0, le=0.5, description="distance beyond which a pixel is surely loose")
    grow_distance: float = Field(0.009, ge=0.0, le=0.5, description="growth bound when the scan is one surface")
    min_seed_frac: float = Field(2e-4, ge=0.0, le=0.1, description="smallest seed blob, fraction of image pixels")
    use_surfaces: bool = Field(True, description="use the scan's separate surfaces (connected components)")
    surface_seed_frac: float = Field(0.2, ge=0.0, le=1.0, description="seed share that makes a surface loose")
    surface_skin_frac: float = Field(0.2, ge=0.0, le=1.0, description="largest skin share of a loose surface")
    surface_band: float = Field(0.08, ge=0.0, le=1.0, description="near-body part of a loose surface kept (m)")
    open_frac: float = Field(0.002, ge=0.0, le=0.05, description="opening kernel of the seeds")
    close_frac: float = Field(0.004, ge=0.0, le=0.05, description="closing kernel of the final mask")
    adaptive: bool = Field(True, description="raise seed/grow thresholds above a detected near-body layer")
    layer_share: float = Field(0.3, gt=0.0, le=1.0, description="share of cloth pixels that makes a layer")
    layer_margin: float = Field(0.01, ge=0.0, le=0.1, description="seeds lie this far beyond a near-body layer")
    distance_mode: str = Field(
        "auto", pattern="^(auto|pixel|vertex)$", description="per pixel (exact), per scan vertex, or the cheaper"
    )


@dataclass(frozen=True)
class ViewEvidence:
    """Per-view evidence of the geometric segmenter (all (H, W)): distance float32 (scan point to posed body, signed,
    +inf on empty pixels), hit, skin, cloth, seeds, mask bool; surface int32 (scan component per pixel, -1 empty)."""

    distance: np.ndarray
    hit: np.ndarray
    skin: np.ndarray
    cloth: np.ndarray
    seeds: np.ndarray
    surface: np.ndarray
    mask: np.ndarray


def _kernel(frac: float, size: int) -> np.ndarray | None:
    k = round(frac * size)
    if k < 1:
        return None
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))


def _drop_small(mask: np.ndarray, min_area: int) -> np.ndarray:
    """Keep the 8-connected components of `mask` ((H, W) bool) with at least `min_area` pixels."""
    if min_area <= 1 or not mask.any():
        return mask
    n, cc, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    return keep[cc]


def _components_touching(region: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The 8-connected components of `region` that contain a `seeds` pixel. (H, W) bool each -> (H, W) bool."""
    if not seeds.any():
        return np.zeros_like(region)
    n, cc = cv2.connectedComponents((region | seeds).astype(np.uint8), connectivity=8)
    hit = np.zeros(n, dtype=bool)
    hit[np.unique(cc[seeds])] = True
    hit[0] = False
    return hit[cc] & region


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the holes (background regions not connected to the image border) of an (H, W) bool mask."""
    h, w = mask.shape
    pad = np.zeros((h + 2, w + 2), dtype=np.uint8)
    pad[1:-1, 1:-1] = mask
    flood = pad.copy()
    ff = np.zeros((h + 4, w + 4), dtype=np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 1)
    return mask | (flood[1:-1, 1:-1] == 0)


def surface_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Connected components of a triangle mesh (faces sharing a vertex). faces: (F, 3) -> (F,) int32 labels."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    nf = len(f)
    n = nf + int(n_vertices)
    rows = np.repeat(np.arange(nf), 3)
    graph = coo_matrix((np.ones(3 * nf, dtype=np.int8), (rows, nf + f.reshape(-1))), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    _, compact = np.unique(labels[:nf], return_inverse=True)
    return compact.astype(np.int32)


def pixel_distances(
    views: Mapping[str, Mapping[str, Any]],
    posed_vertices: np.ndarray,
    body_faces: np.ndarray,
    scan_vertices: np.ndarray | None = None,
    scan_faces: np.ndarray | None = None,
    mode: str = "pixel",
) -> dict[str, np.ndarray]:
    """Signed distance (negative inside) from each rendered scan point to the posed body.

    views: render output (hit, point; face and bary for mode 'vertex'); posed_vertices: (V, 3); body_faces: (F, 3).
    mode 'pixel' queries every hit pixel (exact); 'vertex' queries the scan vertices once and interpolates with the
    hit barycentrics (needs scan_vertices/scan_faces; exact on skin, within a fraction of a millimetre on smooth
    garments); 'auto' picks 'vertex' when the scan has fewer vertices than there are hit pixels.
    Returns {view: (H, W) float32, +inf on empty pixels}.
    """
    from pipeline.body.sdf import signed_distance

    out: dict[str, np.ndarray] = {}
    if mode == "auto":
        n_hit = sum(int(np.count_nonzero(v["hit"])) for v in views.values())
        mode = (
            "vertex" if scan_vertices is not None and scan_faces is not None and len(scan_vertices) < n_hit else "pixel"
        )
    if mode == "vertex":
        if scan_vertices is None or scan_faces is None:
            raise FreeclothError("segment: distance_mode 'vertex' needs the frame's scan_vertices and scan_faces")
        dv, _ = signed_distance(np.asarray(scan_vertices, np.float32), posed_vertices, body_faces)
        sf = np.asarray(scan_faces, dtype=np.int64)
        for name, view in views.items():
            hit = np.asarray(view["hit"], dtype=bool)
            d = np.full(hit.shape, np.inf, dtype=np.float32)
            face = np.asarray(view["face"])[hit]
            bary = np.asarray(view["bary"], dtype=np.float64)[hit]
            d[hit] = np.einsum("kj,kj->k", dv[sf[face]].astype(np.float64), bary)
            out[name] = d
        return out
    names = list(views)
    hits = [np.asarray(views[n]["hit"], dtype=bool) for n in names]
    pts = np.concatenate([np.asarray(views[n]["point"], dtype=np.float32)[h] for n, h in zip(names, hits, strict=True)])
    sdf, _ = signed_distance(pts, posed_vertices, body_faces)
    start = 0
    for n, h in zip(names, hits, strict=True):
        d = np.full(h.shape, np.inf, dtype=np.float32)
        k = int(h.sum())
        d[h] = sdf[start : start + k]
        start += k
        out[n] = d
    return out


class GeometricSegmenter:
    """Loose-garment masks from the scan-to-body distance seen in each pixel (see the module docstring)."""

    name = "geometric"

    def __init__(self, params: GeometricParams | None = None) -> None:
        self.params = params or GeometricParams()
        self.last_thresholds: dict[str, float] = {}

    def thresholds(
        self, distances: Mapping[str, np.ndarray], views: Mapping[str, Mapping[str, Any]]
    ) -> tuple[float, float, float]:
        """(seed, grow, near_layer) distances in metres. A near-body garment is a surface at a nearly constant
        offset from the skin: when at least `layer_share` of the cloth pixels closer than 5 cm lie within 1.5 mm of
        the histogram's mode m, seeds start at max(seed_distance, m + layer_margin) and the growth bound is
        max(grow_distance, m + 2 mm); near_layer is m (NaN when no layer is found)."""
        p = self.params
        if not p.adaptive:
            return p.seed_distance, p.grow_distance, float("nan")
        vals = np.concatenate(
            [d[np.asarray(views[n]["hit"], bool) & (d > p.skin_distance) & (d < 0.05)] for n, d in distances.items()]
        )
        if len(vals) < 100:
            return p.seed_distance, p.grow_distance, float("nan")
        hist, edges = np.histogram(vals, bins=np.arange(p.skin_distance, 0.05 + 5e-4, 5e-4))
        m = float(0.5 * (edges[np.argmax(hist)] + edges[np.argmax(hist) + 1]))
        share = float(np.mean(np.abs(vals - m) <= 0.0015))
        if share < p.layer_share:
            return p.seed_distance, p.grow_distance, float("nan")
        return max(p.seed_distance, m + p.layer_margin), max(p.grow_distance, m + 0.002), m

    def evidence(
        self,
        views: Mapping[str, Mapping[str, Any]],
        frame: Mapping[str, np.ndarray],
        body: Mapping[str, np.ndarray],
    ) -> dict[str, ViewEvidence]:
        """The per-view evidence and masks (see `ViewEvidence`)."""
        p = self.params
        for key in ("posed_vertices", "scan_vertices", "scan_faces"):
            if key not in frame:
                raise FreeclothError(f"segment: frame: missing array '{key}'")
        if "faces" not in body:
            raise FreeclothError("segment: body: missing array 'faces'")
        scan_faces = np.asarray(frame["scan_faces"])
        dist = pixel_distances(
            views,
            np.asarray(frame["posed_vertices"], np.float32),
            np.asarray(body["faces"]),
            frame["scan_vertices"],
            scan_faces,
            mode=p.distance_mode,
        )
        comp = None
        if p.use_surfaces:
            comp = surface_components(scan_faces, len(frame["scan_vertices"]))
            if comp.max(initial=0) == 0:
                comp = None  # one surface: no layer information

        seed_d, grow_d, layer = self.thresholds(dist, views)
        self.last_thresholds = {"seed_distance": seed_d, "grow_distance": grow_d, "near_layer": layer}
        ev: dict[str, dict[str, np.ndarray]] = {}
        for name, view in views.items():
            hit = np.asarray(view["hit"], dtype=bool)
            h, w = hit.shape
            d = dist[name]
            skin = hit & (d <= p.skin_distance)
            cloth = hit & (d > p.skin_distance)
            seeds = hit & (d >= seed_d)
            k = _kernel(p.open_frac, max(h, w))
            if k is not None:
                seeds = cv2.morphologyEx(seeds.astype(np.uint8), cv2.MORPH_OPEN, k).astype(bool)
            seeds = _drop_small(seeds, int(np.ceil(p.min_seed_frac * h * w)))
            surface = np.full(hit.shape, -1, dtype=np.int32)
            if comp is not None:
                surface[hit] = comp[np.asarray(view["face"])[hit]]
            ev[name] = {"distance": d, "hit": hit, "skin": skin, "cloth": cloth, "seeds": seeds, "surface": surface}

        loose_surface = None
        if comp is not None:
            n_comp = int(comp.max()) + 1
            n_hit = np.zeros(n_comp, dtype=np.int64)
            n_seed = np.zeros(n_comp, dtype=np.int64)
            n_skin = np.zeros(n_comp, dtype=np.int64)
            for e in ev.values():
                s = e["surface"]
                n_hit += np.bincount(s[e["hit"]], minlength=n_comp)
                n_seed += np.bincount(s[e["seeds"]], minlength=n_comp)
                n_skin += np.bincount(s[e["skin"]], minlength=n_comp)
            total = sum(int(e["hit"].size) for e in ev.values())
            loose_surface = (n_seed >= np.maximum(p.surface_seed_frac * n_hit, p.min_seed_frac * total)) & (
                n_skin <= p.surface_skin_frac * n_hit
            )

        out: dict[str, ViewEvidence] = {}
        for name, e in ev.items():
            hit, seeds, cloth, d = e["hit"], e["seeds"], e["cloth"], e["distance"]
            h, w = hit.shape
            k = _kernel(p.close_frac, max(h, w))
            if loose_surface is not None and loose_surface.any():
                on_loose = hit & (e["surface"] >= 0) & loose_surface[np.maximum(e["surface"], 0)] & cloth
                # near-body parts of a loose surface (a waistband; a bodice, were a dress one mesh) only in a band
                # around its far parts
                far = on_loose & (d >= grow_d)
                band_px = p.surface_band / float(views[name]["camera"].pixel_size)
                gap = cv2.distanceTransform((~far).astype(np.uint8), cv2.DIST_L2, 5)
                region = on_loose & (far | (gap <= band_px))
                region = _components_touching(region, seeds & region)
                if k is not None:
                    region = cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
                region &= on_loose  # never across an occluder (an arm in front of the skirt)
            else:
                region = _components_touching(cloth & (d >= grow_d), seeds)
                if k is not None:
                    region = cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
                region = _fill_holes(region) & cloth
            region = _drop_small(region, int(np.ceil(p.min_seed_frac * h * w)))
            out[name] = ViewEvidence(d, hit, e["skin"], cloth, seeds, e["surface"], region)
        return out

    def segment(
        self,
        views: Mapping[str, Mapping[str, Any]],
        frame: Mapping[str, np.ndarray],
        body: Mapping[str, np.ndarray],
    ) -> dict[str, np.ndarray]:
        """{view: (H, W) bool loose mask} (see `Segmenter.segment`)."""
        return {name: e.mask for name, e in self.evidence(views, frame, body).items()}


class SamParams(BaseModel):
    """Prompting of `SamSegmenter`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rounds: int = Field(2, ge=1, le=8)
    n_pos: int = Field(3, ge=1, le=32)
    n_neg: int = Field(4, ge=0, le=32)
    seed: int = 0
    negative_erode_frac: float = Field(0.006, ge=0.0, le=0.1, description="erosion of the negative regions")
    min_prior_iou: float = Field(0.5, ge=0.0, le=1.0, description="below this IoU with the prior keep the prior")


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
        k = _kernel(p.negative_erode_frac, max(h, w))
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
    """{view: mask} -> {'{view}_mask': (H, W) bool} for `pipeline.engine.io.save_npz`."""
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
        GeometricParams,
        SamParams,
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
        GeometricParams.model_validate(p.geometric),
        SamParams.model_validate(p.sam) if p.sam is not None else None,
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
