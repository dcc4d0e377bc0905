"""Learning-curve PNGs for the benchmarks (PIL only: no plotting library is a dependency).

`curve_png(path, title, panels)` draws one panel per metric: for each variant its mean over seeds against training
steps (a line with dots) and the mean ± sample std as a band, the axes labelled with their ranges.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pipeline.io import save_png

# (step, mean, std or None) per curve point
Curve = Sequence[tuple[int, float, float | None]]
COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14)]
PANEL_W, PANEL_H, PAD_L, PAD_R, PAD_T, PAD_B = 460, 300, 70, 16, 34, 42


def _ascii(text: str) -> str:
    """PIL's built-in bitmap font has ASCII only."""
    return text.replace("²", "^2").replace("±", "+/-").replace("—", "-").replace("−", "-")


def _ticks(lo: float, hi: float) -> list[float]:
    """Five evenly spaced tick values from lo to hi."""
    return [lo + (hi - lo) * i / 4 for i in range(5)]


def _panel(draw: ImageDraw.ImageDraw, ox: int, oy: int, name: str, curves: Mapping[str, Curve]) -> None:
    font = ImageFont.load_default()
    pts = [(s, m, sd or 0.0) for c in curves.values() for s, m, sd in c]
    x0, y0, w, h = ox + PAD_L, oy + PAD_T, PANEL_W - PAD_L - PAD_R, PANEL_H - PAD_T - PAD_B
    draw.rectangle([x0, y0, x0 + w, y0 + h], outline=(0, 0, 0))
    draw.text((ox + PAD_L, oy + 8), _ascii(name), fill=(0, 0, 0), font=font)
    if not pts:
        return
    smin, smax = 0, max(s for s, _, _ in pts)
    vmin = min(m - sd for _, m, sd in pts)
    vmax = max(m + sd for _, m, sd in pts)
    if vmax - vmin < 1e-12:
        vmin, vmax = vmin - 1, vmax + 1
    pad = 0.05 * (vmax - vmin)
    vmin, vmax = vmin - pad, vmax + pad

    def xy(s: float, v: float) -> tuple[float, float]:
        return x0 + w * (s - smin) / max(smax - smin, 1), y0 + h * (1 - (v - vmin) / (vmax - vmin))

    for t in _ticks(vmin, vmax):
        _, ty = xy(0, t)
        draw.line([x0 - 4, ty, x0, ty], fill=(0, 0, 0))
        draw.text((ox + 4, ty - 6), f"{t:.3g}", fill=(0, 0, 0), font=font)
    for t in _ticks(smin, smax):
        tx, _ = xy(t, vmin)
        draw.line([tx, y0 + h, tx, y0 + h + 4], fill=(0, 0, 0))
        draw.text((tx - 10, y0 + h + 6), f"{t:.0f}", fill=(0, 0, 0), font=font)
    draw.text((x0 + w // 2 - 30, y0 + h + 22), "training steps", fill=(0, 0, 0), font=font)
    for i, (variant, curve) in enumerate(curves.items()):
        col = COLOURS[i % len(COLOURS)]
        band = [xy(s, m + (sd or 0)) for s, m, sd in curve] + [xy(s, m - (sd or 0)) for s, m, sd in reversed(curve)]
        if len(curve) > 1:
            draw.polygon(band, fill=(*col, 50))
            draw.line([xy(s, m) for s, m, _ in curve], fill=(*col, 255), width=2)
        for s, m, _ in curve:
            cx, cy = xy(s, m)
            draw.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=(*col, 255))
        draw.text((x0 + w - 110, y0 + 6 + 14 * i), f"- {variant}", fill=(*col, 255), font=font)


def curve_png(path: Path | str, title: str, panels: Mapping[str, Mapping[str, Curve]], columns: int = 2) -> Path:
    """Write the panels {metric: {variant: curve}} as one PNG (atomically, deterministic bytes) and return its path."""
    n = max(len(panels), 1)
    rows = (n + columns - 1) // columns
    img = Image.new("RGBA", (columns * PANEL_W, rows * PANEL_H + 30), (255, 255, 255, 255))
    over = Image.new("RGBA", img.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(over)
    draw.text((10, 8), _ascii(title), fill=(0, 0, 0), font=ImageFont.load_default())
    for i, (name, curves) in enumerate(panels.items()):
        _panel(draw, (i % columns) * PANEL_W, 30 + (i // columns) * PANEL_H, name, curves)
    save_png(Path(path), np.asarray(Image.alpha_composite(img, over).convert("RGB")))
    return Path(path)
