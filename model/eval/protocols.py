"""The two evaluation protocols `freecloth eval --protocol official,paper` computes side by side.

* **official** — what the released FreeCloth test code computes and renders (lib/freecloth_model.py `test_step`,
  lib/model/losses.py `compute_cd_nml`, lib/utils/render_o3d.py; REFERENCE §3): CD = point-to-plane model→scan (the
  squared distance along the nearest GT point's normal) + squared scan→model, NML = L1 / 3 to the nearest GT normal
  (pred → GT), on the FPS-reduced prediction against the full scan; normal maps rendered at 1024² with its pinhole
  camera (focal 1200 px at 1024², principal point 511.5, R = diag(1, −1, −1), t = (−0.029, 0.056, 2.739)),
  world-frame normals (colour = n · 127.5 + 128 of the un-rotated normal), fixed 5 px points (Open3D `point_size 5`:
  squares), white background, prediction and GT both as points. The official code has no MSE / FID: they are the
  paper's metrics computed on these renders. Its left / right view matrices are reflections; ours are rotations
  (`model.eval.cameras`).
* **paper** — the equations as written: CD = the squared nearest distance both ways (Eq. L_cd), NML = the per-point
  L1 norm ‖·‖₁ (Eq. L_n, 3× the official mean), MSE of the multi-view normal maps as ICON / ECON compute it, FID;
  renders with this project's framing (`model.eval.plan`: an orthographic camera fitted to the GT for Z-up anny data,
  the official pinhole for Y-up data), view-frame normals (+z to the viewer), disks of an automatic radius (k = 8
  neighbours), 512².

Resolution and splat settings are options (`with_render`: the CLI's ``--resolution``, ``--splat``, ``--splat-shape``
and the fidelity YAML's ``eval`` section); the CD / NML forms are what names a protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

from pipeline.errors import FreeclothError

__all__ = ["OFFICIAL", "PAPER", "PROTOCOLS", "Protocol", "parse_protocols"]


@dataclass(frozen=True)
class Protocol:
    """How one protocol scores and renders.

    chamfer_m2s: "plane" (official) | "point" (paper); nml_reduction: "mean" (L1 / 3) | "sum" (‖·‖₁);
    resolution: render size (square, pixels); camera: "official" (the official pinhole at any data orientation) |
    "fit" (our framing); splat: radius in pixels or "auto"; splat_shape: "square" | "disk"; normal_frame: "world" |
    "view".
    """

    name: str
    chamfer_m2s: Literal["plane", "point"]
    nml_reduction: Literal["mean", "sum"]
    resolution: int
    camera: Literal["official", "fit"]
    splat: float | Literal["auto"]
    splat_shape: Literal["disk", "square"]
    normal_frame: Literal["world", "view"]

    def with_render(
        self, resolution: int | None = None, splat: float | str | None = None, splat_shape: str | None = None
    ) -> Protocol:
        """A copy with the render settings given (None keeps the protocol's); bad values raise `FreeclothError`."""
        out = self
        if resolution is not None:
            if int(resolution) < 16:
                raise FreeclothError(f"--resolution: {resolution} is too small (>= 16)")
            out = replace(out, resolution=int(resolution))
        if splat is not None:
            if splat != "auto":
                try:
                    value = float(splat)
                except ValueError:
                    raise FreeclothError(f"--splat: expected a radius in pixels or 'auto', got {splat!r}") from None
                if not 0 < value <= 32:
                    raise FreeclothError(f"--splat: radius {value} px out of (0, 32]")
                out = replace(out, splat=value)
            else:
                out = replace(out, splat="auto")
        if splat_shape is not None:
            if splat_shape not in ("disk", "square"):
                raise FreeclothError(f"--splat-shape: expected disk or square, got {splat_shape!r}")
            out = replace(out, splat_shape=splat_shape)  # type: ignore[arg-type]
        return out

    def describe(self) -> str:
        """One line: CD / NML forms and the render settings."""
        splat = f"{self.splat:g} px" if self.splat != "auto" else "auto radius"
        cd = "point-to-plane m2s + s2m" if self.chamfer_m2s == "plane" else "squared m2s + s2m"
        nml = "L1/3" if self.nml_reduction == "mean" else "‖·‖₁"
        return (
            f"{self.name}: CD {cd}, NML {nml}; renders {self.resolution}² {self.camera} camera, {splat} "
            f"{self.splat_shape}s, {self.normal_frame}-frame normals"
        )


OFFICIAL = Protocol("official", "plane", "mean", 1024, "official", 2.5, "square", "world")
PAPER = Protocol("paper", "point", "sum", 512, "fit", "auto", "disk", "view")
PROTOCOLS: dict[str, Protocol] = {"official": OFFICIAL, "paper": PAPER}


def parse_protocols(spec: str | Sequence[str]) -> list[Protocol]:
    """ "official,paper" / ["official"] / "both" → the protocols in that order; unknown names raise `FreeclothError`."""
    names = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec) if s.strip()]
    if names == ["both"]:
        names = ["official", "paper"]
    if not names:
        raise FreeclothError("--protocol: no protocol given (official, paper or both)")
    bad = [n for n in names if n not in PROTOCOLS]
    if bad or len(set(names)) != len(names):
        raise FreeclothError(f"--protocol: {', '.join(bad) or 'repeated names'} (known: official, paper, both)")
    return [PROTOCOLS[n] for n in names]
