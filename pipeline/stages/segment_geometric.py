"""The geometric backend of the ``segment`` stage: loose-garment masks from the scan-to-body distance in each pixel.

Per pixel the distance from the rendered scan point to the posed body (`pipeline.body.sdf`). Skin sits at ~0 mm, a
near-body top at ~5-10 mm, a loose garment farther out (but it touches the body at the waist). Pixels farther than
`seed_distance` are certainly loose (seeds). Then one of two rules:

- the scan is made of separate surfaces (garment layers as separate meshes, as the demo's exact scans): the mask keeps
  the loose surfaces (mostly seeds, no skin), so the hugging waistband of a skirt is included (but only within
  `surface_band` of the surface's far part);
- one welded surface (a fused capture, a real scan: a component with the loose garment also carries skin): the mask
  grows from the seeds over the pixels beyond `grow_distance`, then over the cloth pixels (beyond `skin_distance`)
  connected to them that lie below the seeds' top (`contact`: cloth draped on the hips or buttocks touches the body
  as closely as a near-body top does; a loose garment hangs from its top edge, where it leaves the body), and is
  closed and hole-filled with OpenCV morphology. Before the contact growth the garment's rim, where the weld
  blurs its step over the near-body layer into a ramp, is placed at half the step height (`half_step`); after the
  hole filling, the holes without an occlusion edge (spots where the garment rests on the body closer than skin
  distance, not a hand in front of it) stay in the mask (`continuous_holes`).

Seed and growth thresholds rise above a detected near-body layer (`GeometricSegmenter.thresholds`). Never reads
ground-truth labels.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from pipeline.errors import FreeclothError
from pipeline.params import GeometricParams

LAYER_BAND = 0.0015  # m: the scan-to-body distances of a near-body layer lie within this of its mode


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


def ellipse_kernel(frac: float, size: int) -> np.ndarray | None:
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


def half_step(region: np.ndarray, hit: np.ndarray, d: np.ndarray, base: float, window: int) -> np.ndarray:
    """Place a welded garment's rim at half the height of its step over the layer under it.

    Where a loose garment ends on a near-body layer (or skin) at distance `base` from the body, screened Poisson turns
    the step between the two into a ramp about one cell wide, and growing over every pixel beyond the growth bound
    keeps most of that ramp (the weld's fillet, half of it near-body cloth). As a blurred step edge is located, the
    edge is put at half the step: region pixels within `window` pixels of the layer (hit pixels outside the region
    within LAYER_BAND of `base`) are dropped where their distance lies below the midpoint between `base` and the
    largest distance of the region within `window`. region, hit: (H, W) bool; d: (H, W) float32 scan-to-body
    distance (m). Returns (H, W) bool, a subset of `region`.
    """
    if window < 1 or not region.any():
        return region
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * window + 1, 2 * window + 1))
    layer = hit & ~region & (np.abs(d - base) <= LAYER_BAND)
    near = cv2.dilate(layer.astype(np.uint8), k).astype(bool) & region
    if not near.any():
        return region
    top = cv2.dilate(np.where(region, np.minimum(d, 1.0), 0.0).astype(np.float32), k)
    return region & ~(near & (d < 0.5 * (base + top)))


def continuous_holes(holes: np.ndarray, region: np.ndarray, depth: np.ndarray, step: float) -> np.ndarray:
    """The holes of a mask that are the same surface as the mask around them: no depth step along their border.

    A garment resting on the body leaves spots closer to it than skin_distance inside the mask; a hand or an arm in
    front of the garment is a hole too, but bounded by an occlusion edge. holes, region: (H, W) bool; depth: (H, W)
    float32 (+inf empty); step: the depth jump (m) between 4-neighbours that makes an occlusion edge. A hole component
    is kept when fewer than half of its border pixels (hole pixels with a region 4-neighbour) sit on such a jump.
    Returns (H, W) bool, a subset of `holes`.
    """
    if not holes.any():
        return holes
    dz = np.where(np.isfinite(depth), depth, 1e3).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    jump = (cv2.dilate(dz, k) - cv2.erode(dz, k)) > step
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    border = holes & cv2.dilate(region.astype(np.uint8), cross).astype(bool)
    n, cc = cv2.connectedComponents(holes.astype(np.uint8), connectivity=8)
    n_border = np.bincount(cc[border], minlength=n)
    n_jump = np.bincount(cc[border & jump], minlength=n)
    keep = (n_border > 0) & (n_jump < 0.5 * n_border)
    keep[0] = False
    return keep[cc]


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
        self.last_layers = False  # whether the last call used the scan's separate layers

    def thresholds(
        self, distances: Mapping[str, np.ndarray], views: Mapping[str, Mapping[str, Any]]
    ) -> tuple[float, float, float]:
        """(seed, grow, near_layer) distances in metres. A near-body garment is a surface at a nearly constant
        offset from the skin: when at least `layer_share` of the cloth pixels closer than 5 cm lie within 1.5 mm
        (LAYER_BAND) of the histogram's mode m, seeds start at max(seed_distance, m + layer_margin) and the growth
        bound is max(grow_distance, m + 2 mm); near_layer is m (NaN when no layer is found)."""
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
        share = float(np.mean(np.abs(vals - m) <= LAYER_BAND))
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
        ev = {name: self._view_evidence(view, dist[name], comp, seed_d) for name, view in views.items()}
        loose_surface = self._loose_surfaces(ev, comp) if comp is not None else None
        self.last_layers = loose_surface is not None
        z_top = self._seed_top(views, ev)
        self.last_thresholds["contact_top_z"] = z_top
        out: dict[str, ViewEvidence] = {}
        for name, e in ev.items():
            pixel_size = float(views[name]["camera"].pixel_size)
            point = np.asarray(views[name]["point"], dtype=np.float32)
            depth = np.where(e["hit"], point[..., 1], np.inf)  # the cameras look along y: depth up to sign and offset
            region = self._view_mask(e, loose_surface, grow_d, pixel_size, point[..., 2], z_top, layer, depth)
            out[name] = ViewEvidence(e["distance"], e["hit"], e["skin"], e["cloth"], e["seeds"], e["surface"], region)
        return out

    def _view_evidence(
        self, view: Mapping[str, Any], d: np.ndarray, comp: np.ndarray | None, seed_d: float
    ) -> dict[str, np.ndarray]:
        """One view's hit / skin / cloth / seed pixels and scan component per pixel ((H, W) each)."""
        p = self.params
        hit = np.asarray(view["hit"], dtype=bool)
        h, w = hit.shape
        skin = hit & (d <= p.skin_distance)
        cloth = hit & (d > p.skin_distance)
        seeds = hit & (d >= seed_d)
        k = ellipse_kernel(p.open_frac, max(h, w))
        if k is not None:
            seeds = cv2.morphologyEx(seeds.astype(np.uint8), cv2.MORPH_OPEN, k).astype(bool)
        seeds = _drop_small(seeds, int(np.ceil(p.min_seed_frac * h * w)))
        surface = np.full(hit.shape, -1, dtype=np.int32)
        if comp is not None:
            surface[hit] = comp[np.asarray(view["face"])[hit]]
        return {"distance": d, "hit": hit, "skin": skin, "cloth": cloth, "seeds": seeds, "surface": surface}

    def _loose_surfaces(self, ev: Mapping[str, Mapping[str, np.ndarray]], comp: np.ndarray) -> np.ndarray | None:
        """(n_components,) bool: the scan components that are loose garment layers (mostly seeds, little skin), or
        None when the scan is not made of separate layers: no loose component, or one carries more skin than
        `welded_skin_frac` of its pixels (the garment welded to the body, as in a fused or real scan)."""
        p = self.params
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
        loose = (n_seed >= np.maximum(p.surface_seed_frac * n_hit, p.min_seed_frac * total)) & (
            n_skin <= p.surface_skin_frac * n_hit
        )
        if not loose.any() or np.any(n_skin[loose] > p.welded_skin_frac * n_hit[loose]):
            return None
        return loose

    def _seed_top(self, views: Mapping[str, Mapping[str, Any]], ev: Mapping[str, Mapping[str, np.ndarray]]) -> float:
        """Height (world z, m) up to which the contact growth may add cloth: the `contact_quantile` of the seed
        pixels' z over all views plus `contact_margin` (NaN without seeds or with contact growth off). A loose garment
        hangs from its top edge, where it leaves the body; cloth above that is a near-body layer."""
        p = self.params
        zs = [np.asarray(views[n]["point"], np.float32)[..., 2][e["seeds"]] for n, e in ev.items()]
        z = np.concatenate(zs) if zs else np.zeros(0, np.float32)
        if not p.contact or len(z) == 0:
            return float("nan")
        return float(np.quantile(z, p.contact_quantile)) + p.contact_margin

    def _view_mask(
        self,
        e: Mapping[str, np.ndarray],
        loose_surface: np.ndarray | None,
        grow_d: float,
        pixel_size: float,
        z: np.ndarray,
        z_top: float,
        layer: float,
        depth: np.ndarray,
    ) -> np.ndarray:
        """One view's loose mask: the loose layers (with their near-body part within `surface_band` of their far
        part), else the pixels beyond `grow_d` connected to the seeds, their welded rim placed at half its step
        (`half_step`, above the near-body `layer`, NaN: above skin), grown over the cloth touching the body below
        `z_top` (contact), closed and hole-filled, keeping the holes without an occlusion edge (`continuous_holes`).
        z, depth: (H, W) world height and depth along the view ray of each pixel's scan point (+inf empty)."""
        p = self.params
        hit, seeds, cloth, d = e["hit"], e["seeds"], e["cloth"], e["distance"]
        h, w = hit.shape
        k = ellipse_kernel(p.close_frac, max(h, w))
        if loose_surface is not None:
            on_loose = hit & (e["surface"] >= 0) & loose_surface[np.maximum(e["surface"], 0)] & cloth
            # near-body parts of a loose surface (a waistband; a bodice, were a dress one mesh) only in a band
            # around its far parts
            far = on_loose & (d >= grow_d)
            gap = cv2.distanceTransform((~far).astype(np.uint8), cv2.DIST_L2, 5)
            region = on_loose & (far | (gap <= p.surface_band / pixel_size))
            region = _components_touching(region, seeds & region)
            if k is not None:
                region = cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
            region &= on_loose  # never across an occluder (an arm in front of the skirt)
        else:
            region = _components_touching(cloth & (d >= grow_d), seeds)
            if p.step_edge:
                base = layer if np.isfinite(layer) else 0.0
                region = half_step(region, hit, d, base, round(p.step_window / pixel_size))
            if np.isfinite(z_top):  # the cloth lying on the body (hips, buttocks) is connected to the far parts
                region = _components_touching(cloth & (z <= z_top), region) | region
            if k is not None:
                region = cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
            filled = _fill_holes(region) & hit
            region = filled & cloth
            if p.contact_holes:
                region |= continuous_holes(filled & ~region, region, depth, p.hole_step)
        return _drop_small(region, int(np.ceil(p.min_seed_frac * h * w)))

    def segment(
        self,
        views: Mapping[str, Mapping[str, Any]],
        frame: Mapping[str, np.ndarray],
        body: Mapping[str, np.ndarray],
    ) -> dict[str, np.ndarray]:
        """{view: (H, W) bool loose mask} (see `Segmenter.segment`)."""
        return {name: e.mask for name, e in self.evidence(views, frame, body).items()}
