"""A small line plot in PIL (no plotting library needed): the IoU-threshold curve.

Curves that lie on top of each other stay distinguishable: each has its own colour, dash
pattern and marker (drawn in that order, later ones thinner, so an earlier curve shows
around a later one), and the legend sits below the axes, where it covers no curve.
"""

from __future__ import annotations

import math
import os
from typing import Sequence

import numpy as np

from ..utils import atomic_path

__all__ = ["plot_curves", "STYLES"]

_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
STYLES = [((), "circle", 4), ((10, 6), "square", 3), ((3, 4), "triangle", 3), ((12, 4, 3, 4), "diamond", 2)]
"""Per curve, cycling: dash pattern (on, off, ... pixels; () solid), marker, line width."""


def _dashed(d, pts, colour, pattern, width) -> None:
    """The polyline ``pts`` with the dash ``pattern`` (lengths in pixels, on first)."""
    if not pattern:
        d.line(pts, fill=colour, width=width)
        return
    k, left, on = 0, pattern[0], True
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:]):
        seg = math.hypot(x1 - x0, y1 - y0)
        pos = 0.0
        while pos < seg:
            step = min(left, seg - pos)
            if on and seg > 0:
                a, b = pos / seg, (pos + step) / seg
                d.line([(x0 + a * (x1 - x0), y0 + a * (y1 - y0)), (x0 + b * (x1 - x0), y0 + b * (y1 - y0))],
                       fill=colour, width=width)
            pos += step
            left -= step
            if left <= 1e-9:
                k = (k + 1) % len(pattern)
                left, on = pattern[k], not on


def _marker(d, x, y, kind, colour, r=4) -> None:
    if kind == "circle":
        d.ellipse([x - r, y - r, x + r, y + r], outline=colour, width=2)
    elif kind == "square":
        d.rectangle([x - r, y - r, x + r, y + r], outline=colour, width=2)
    elif kind == "triangle":
        d.polygon([(x, y - r - 1), (x - r - 1, y + r), (x + r + 1, y + r)], outline=colour)
    else:
        d.polygon([(x, y - r - 1), (x + r + 1, y), (x, y + r + 1), (x - r - 1, y)], outline=colour)


def plot_curves(path: str | os.PathLike, x: Sequence[float], curves: dict[str, Sequence[float]],
                title: str = "", xlabel: str = "IoU threshold", ylabel: str = "fraction of instances",
                size: tuple[int, int] = (640, 480)) -> None:
    """Write a PNG with one line per entry of ``curves`` (``{label: y}``, y in [0, 1]) over
    ``x`` in [0, 1], with axes, ticks, a title and, below the axes, a legend (atomically).
    ``size`` is that of the axes' area; the legend adds a row per two curves."""
    from PIL import Image, ImageDraw

    W, H0 = size
    rows = (len(curves) + 1) // 2
    H = H0 + 20 * rows + 10
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    left, right, top, bottom = 60, 20, 40, 50
    pw, ph = W - left - right, H0 - top - bottom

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
    d.text((left + pw / 2 - 40, H0 - 24), xlabel, fill="black")
    d.text((5, top - 30), ylabel, fill="black")
    d.text((left + pw / 2 - 4 * len(title), 8), title, fill="black")
    xs = np.asarray(x, dtype=float)
    every = max(1, len(xs) // 10)
    for k, (label, ys) in enumerate(curves.items()):
        c = _COLOURS[k % len(_COLOURS)]
        pattern, marker, width = STYLES[k % len(STYLES)]
        pts = [px(float(a), float(b)) for a, b in zip(xs, np.asarray(ys, dtype=float))]
        _dashed(d, pts, c, pattern, width)
        for j in range(k % every, len(pts), every):  # markers staggered between curves
            _marker(d, *pts[j], marker, c)
        lx = left + (k % 2) * (pw // 2)
        ly = H0 + 20 * (k // 2)
        _dashed(d, [(lx, ly + 6), (lx + 40, ly + 6)], c, pattern, width)
        _marker(d, lx + 20, ly + 6, marker, c)
        d.text((lx + 48, ly), label, fill="black")
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
