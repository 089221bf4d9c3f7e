"""A small line plot in PIL (no plotting library needed): the IoU-threshold curve."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ..utils import atomic_path

__all__ = ["plot_curves"]

_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def plot_curves(path: str | os.PathLike, x: Sequence[float], curves: dict[str, Sequence[float]],
                title: str = "", xlabel: str = "IoU threshold", ylabel: str = "fraction of instances",
                size: tuple[int, int] = (640, 480)) -> None:
    """Write a PNG with one line per entry of ``curves`` (``{label: y}``, y in [0, 1]) over
    ``x`` in [0, 1], with axes, ticks, a legend and a title (atomically)."""
    from PIL import Image, ImageDraw

    W, H = size
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    left, right, top, bottom = 60, 20, 40, 50
    pw, ph = W - left - right, H - top - bottom

    def px(xv, yv):
        return left + xv * pw, top + (1 - yv) * ph

    d.rectangle([left, top, left + pw, top + ph], outline="black")
    for t in np.linspace(0, 1, 6):
        X, Y = px(t, 0)
        d.line([X, top + ph, X, top + ph + 5], fill="black")
        d.text((X - 10, top + ph + 8), f"{t:.1f}", fill="black")
        X, Y = px(0, t)
        d.line([left - 5, Y, left, Y], fill="black")
        d.text((left - 35, Y - 6), f"{t:.1f}", fill="black")
        d.line([left + 1, Y, left + pw - 1, Y], fill=(230, 230, 230))
    d.text((left + pw / 2 - 40, H - 20), xlabel, fill="black")
    d.text((5, top - 30), ylabel, fill="black")
    d.text((left + pw / 2 - 4 * len(title), 8), title, fill="black")
    xs = np.asarray(x, dtype=float)
    for k, (label, ys) in enumerate(curves.items()):
        c = _COLOURS[k % len(_COLOURS)]
        pts = [px(float(a), float(b)) for a, b in zip(xs, np.asarray(ys, dtype=float))]
        d.line(pts, fill=c, width=2)
        ly = top + 10 + 16 * k
        d.line([left + pw - 170, ly + 6, left + pw - 150, ly + 6], fill=c, width=3)
        d.text((left + pw - 145, ly), label, fill="black")
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
