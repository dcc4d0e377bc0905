"""Cameras and views of the normal-map renderers (`model.eval.render`): the object → canonical frame, the view
rotations, and the pinhole / orthographic projections.

Frames and conventions
----------------------
* **Object frame**: the coordinates the points/vertices come in. Two conventions are supported through the camera's
  `up_axis`:

  - `up_axis="y"` (ReSynth / SMPL-X / POP data): Y up, the body faces +Z, its left is +X.
  - `up_axis="z"` (anny, our default data): Z up, the body faces -Y, its left is +X.

  The object frame is first mapped to the **canonical frame** (Y up, facing +Z) by a proper rotation `A`
  (identity for "y"; (x, y, z) -> (x, z, -y) for "z").
* **Views** are true rotations of the *object* about the vertical (canonical Y) axis through the camera's `pivot`
  (canonical coordinates; default the origin, about which the official code rotates), with a fixed camera:

  - `front` (yaw 0°): the side the body faces is seen (+Z for "y" data, -Y for "z" data); image right = body's +X.
  - `back` (yaw 180°): the opposite side; image right = body's -X.
  - `left` (yaw -90°): as if the camera stood at the body's left: its +X side (anatomical left) is seen, its front
    points to the image left. Same naming as `pipeline.stages.render` (whose `left` looks along -X).
  - `right` (yaw +90°): the body's -X side is seen, its front points to the image right.
  - a number: yaw in degrees, the object turned counter-clockwise seen from above (+90 = `right`).

  det(view rotation) = +1 always, and `back` of a cloud equals `front` of the cloud rotated 180° about the vertical.
  The official FreeCloth `left`/`right` matrices are reflections (det -1): the official `left` image shows the -X side
  mirrored (= our `right`, flipped left-right), the official `right` shows the +X side mirrored (= our `left` flipped).
* **Camera frame** (extrinsics `rotation`, `translation`): OpenCV, x right, y down, z forward (depth > 0 in front).
  A canonical point X_c maps to X_cam = R (Y_view (X_c - pivot) + pivot) + t; pixel centres sit at integer (u, v),
  u = column, v = row, so the ReSynth principal point 511.5 is the centre of a 1024² image.
* **Normals in the map** (`normal_frame="view"`, default): the normal rotated into the *view frame* = OpenGL
  camera frame, x right, y up, z towards the viewer (n_view = diag(1, -1, -1) · R · Y_view · A · n). A surface
  facing the camera is (0, 0, 1) -> colour (128, 128, 255). With the ReSynth camera (R = diag(1, -1, -1)) the view
  frame *is* the canonical frame after the view rotation, so `front` renders match the official colours exactly.
  (The official renders colour every view by the *un-rotated* world normals, baked into the PLY before the camera is
  rotated; `normal_frame="object"` reproduces that for Y-up data, and `normal_frame="world"` for any data: the normal
  in the canonical frame, A · n, un-rotated by the view — the official colours for SMPL-X and anny alike.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch

__all__ = [
    "VIEWS",
    "Camera",
    "NormalFrame",
    "OrthographicCamera",
    "PinholeCamera",
    "UpAxis",
    "View",
    "canonical_rotation",
    "view_rotation",
    "yaw_rotation",
]

UpAxis = Literal["y", "z"]
View = str | float
NormalFrame = Literal["view", "object", "world"]

VIEWS: tuple[str, ...] = ("front", "back", "left", "right")
_VIEW_YAW_DEG: dict[str, float] = {"front": 0.0, "back": 180.0, "left": -90.0, "right": 90.0}

# Maps the camera frame (OpenCV: x right, y down, z forward) to the view frame (OpenGL: x right, y up, z to viewer).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


# ----------------------------------------------------------------------------------------------------------- frames


def canonical_rotation(up_axis: UpAxis) -> np.ndarray:
    """Rotation A (3, 3) float64 mapping object coordinates to the canonical frame (Y up, facing +Z).

    "y": identity (ReSynth/SMPL-X: Y up, faces +Z). "z": (x, y, z) -> (x, z, -y) (anny: Z up, faces -Y); det = +1.
    """
    if up_axis == "y":
        return np.eye(3)
    if up_axis == "z":
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")


def yaw_rotation(degrees: float) -> np.ndarray:
    """Rotation (3, 3) float64 about the canonical +Y axis by `degrees` (counter-clockwise seen from +Y).

    Exact for multiples of 90° (no 1e-17 residues), so `back` of a cloud is bit-comparable to `front` of the
    rotated cloud.
    """
    d = float(degrees) % 360.0
    exact = {0.0: (1.0, 0.0), 90.0: (0.0, 1.0), 180.0: (-1.0, 0.0), 270.0: (0.0, -1.0)}
    c, s = exact.get(d, (math.cos(math.radians(d)), math.sin(math.radians(d))))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def view_rotation(view: View, up_axis: UpAxis = "y") -> np.ndarray:
    """Object -> rotated canonical frame, (3, 3) float64: Y_view · A. A proper rotation (det = +1) for every view.

    view: "front" | "back" | "left" | "right" or a yaw in degrees (see the module docstring for what each shows).
    """
    if isinstance(view, str):
        if view not in _VIEW_YAW_DEG:
            raise ValueError(f"view must be one of {VIEWS} or a yaw in degrees, got {view!r}")
        yaw = _VIEW_YAW_DEG[view]
    else:
        yaw = float(view)
    return yaw_rotation(yaw) @ canonical_rotation(up_axis)


# ----------------------------------------------------------------------------------------------------------- cameras


def _as_matrix(rows: Sequence[Sequence[float]]) -> np.ndarray:
    m = np.asarray(rows, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"rotation must be 3x3, got shape {m.shape}")
    return m


@dataclass(frozen=True)
class _CameraBase:
    """Shared extrinsics/view logic. Subclasses define the projection."""

    width: int
    height: int
    rotation: tuple[tuple[float, float, float], ...]
    translation: tuple[float, float, float]
    up_axis: UpAxis
    pivot: tuple[float, float, float]

    def world_to_camera(self, view: View = "front") -> tuple[np.ndarray, np.ndarray]:
        """(M (3, 3), b (3,)) float64 with X_cam = M · X_object + b for this view (OpenCV camera frame)."""
        r = _as_matrix(self.rotation)
        t = np.asarray(self.translation, dtype=np.float64)
        p = np.asarray(self.pivot, dtype=np.float64)
        yaw = view_rotation(view, "y")  # rotation about the canonical vertical
        a = canonical_rotation(self.up_axis)
        m = r @ yaw @ a
        b = r @ (p - yaw @ p) + t
        return m, b

    def normal_rotation(self, view: View = "front", frame: NormalFrame = "view") -> np.ndarray:
        """(3, 3) float64 rotating object-frame normals into the map's normal frame (see module docstring)."""
        if frame == "object":
            return np.eye(3)
        if frame == "world":
            return canonical_rotation(self.up_axis)
        if frame != "view":
            raise ValueError(f"normal_frame must be 'view', 'object' or 'world', got {frame!r}")
        m, _ = self.world_to_camera(view)
        return _CV_TO_GL @ m

    def project(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    def pixels_per_metre(self, depth: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class PinholeCamera(_CameraBase):
    """Pinhole camera (OpenCV intrinsics). Defaults are the ReSynth/FreeCloth evaluation camera (REFERENCE §3).

    width, height: image size in pixels; fx, fy: focal lengths in pixels; cx, cy: principal point (pixel centres at
    integers); rotation (3x3), translation (3,): world(canonical, view-rotated) -> camera extrinsics;
    up_axis: object convention ("y" ReSynth, "z" anny); pivot: canonical point the views rotate about; near: metres.
    """

    width: int = 1024
    height: int = 1024
    rotation: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
    translation: tuple[float, float, float] = (-0.029, 0.056, 2.739)
    up_axis: UpAxis = "y"
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fx: float = 1200.0
    fy: float = 1200.0
    cx: float = 511.5
    cy: float = 511.5
    near: float = 1e-3

    @classmethod
    def resynth(cls, resolution: int = 1024, up_axis: UpAxis = "y") -> PinholeCamera:
        """The official evaluation camera: focal 1200 px at 1024² (scaled as 1200·res/1024, as the official code does),
        principal point res/2 - 0.5, R = diag(1, -1, -1), t = (-0.029, 0.056, 2.739)."""
        f = 1200.0 * resolution / 1024.0
        c = resolution / 2.0 - 0.5
        return cls(width=resolution, height=resolution, fx=f, fy=f, cx=c, cy=c, up_axis=up_axis)

    def with_resolution(self, width: int, height: int | None = None) -> PinholeCamera:
        """Same field of view at another image size (intrinsics scaled about the image centre)."""
        height = width if height is None else height
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def project(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points_cam (N, 3) -> (uv (N, 2) continuous pixel coords, valid (N,) bool: in front of `near`)."""
        z = points_cam[:, 2]
        valid = z > self.near
        zs = torch.where(valid, z, torch.ones_like(z))
        u = self.fx * points_cam[:, 0] / zs + self.cx
        v = self.fy * points_cam[:, 1] / zs + self.cy
        return torch.stack([u, v], dim=1), valid

    def pixels_per_metre(self, depth: torch.Tensor) -> torch.Tensor:
        """(N,) pixels per metre of a fronto-parallel length at camera depth `depth` (N,)."""
        return math.sqrt(self.fx * self.fy) / depth.clamp_min(self.near)

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and directions in the camera frame, each (H*W, 3) float64, row-major pixel order."""
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, dtype=np.float64)], -1)
        d = d.reshape(-1, 3)
        return np.zeros_like(d), d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass(frozen=True)
class OrthographicCamera(_CameraBase):
    """Orthographic camera looking at `center` along the canonical -Z axis (so `front` sees the body's front).

    center: (3,) object-frame point at the image centre (also the pivot of the views); extent: metres covered by
    the larger image side; width, height: pixels; distance: metres from the image plane to `center` (geometry
    nearer than that to the camera is clipped). up_axis: object convention ("z" anny default, "y" ReSynth).
    """

    width: int = 512
    height: int = 512
    rotation: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
    translation: tuple[float, float, float] = (0.0, 0.0, 10.0)
    up_axis: UpAxis = "z"
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    extent: float = 2.0
    distance: float = 10.0

    def __post_init__(self) -> None:
        if self.extent <= 0 or self.distance <= 0:
            raise ValueError("OrthographicCamera: extent and distance must be > 0")
        c = canonical_rotation(self.up_axis) @ np.asarray(self.center, dtype=np.float64)
        r = _as_matrix(self.rotation)
        # Place the camera so that the canonical centre maps to (0, 0, distance) in the camera frame.
        t = np.array([0.0, 0.0, self.distance]) - r @ c
        object.__setattr__(self, "translation", tuple(float(x) for x in t))
        object.__setattr__(self, "pivot", tuple(float(x) for x in c))

    @classmethod
    def create(
        cls,
        center: Sequence[float] = (0.0, 0.0, 0.0),
        extent: float = 2.0,
        resolution: int | tuple[int, int] = 512,
        up_axis: UpAxis = "z",
        distance: float = 10.0,
    ) -> OrthographicCamera:
        """Convenience constructor; resolution is an int (square) or (height, width)."""
        h, w = (resolution, resolution) if isinstance(resolution, int) else resolution
        return cls(
            width=int(w),
            height=int(h),
            center=tuple(float(x) for x in center),  # type: ignore[arg-type]
            extent=float(extent),
            up_axis=up_axis,
            distance=float(distance),
        )

    @property
    def pixel_size(self) -> float:
        """Metres per pixel."""
        return self.extent / max(self.width, self.height)

    def project(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points_cam (N, 3) -> (uv (N, 2) continuous pixel coords, valid (N,) bool: in front of the image plane)."""
        s = self.pixel_size
        u = points_cam[:, 0] / s + (self.width - 1) / 2.0
        v = points_cam[:, 1] / s + (self.height - 1) / 2.0
        return torch.stack([u, v], dim=1), points_cam[:, 2] > 0

    def pixels_per_metre(self, depth: torch.Tensor) -> torch.Tensor:
        """(N,) constant 1 / pixel_size."""
        return torch.full_like(depth, 1.0 / self.pixel_size)

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins (on the image plane z = 0) and directions (+z), each (H*W, 3) float64, row-major."""
        s = self.pixel_size
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        o = np.stack([(u - (self.width - 1) / 2.0) * s, (v - (self.height - 1) / 2.0) * s, np.zeros(u.shape)], -1)
        o = o.reshape(-1, 3).astype(np.float64)
        d = np.zeros_like(o)
        d[:, 2] = 1.0
        return o, d


Camera = PinholeCamera | OrthographicCamera
