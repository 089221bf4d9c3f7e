"""Foreground masks from boxes and keypoints, for collections that come without masks.

``cmr train`` needs a mask per image; photo collections (CUB-200-2011 in the release's
layout, for one) often have only boxes and keypoints. :func:`make_mask` makes one with
OpenCV's GrabCut, seeded from the annotation:

================================== ============================================================
pixels                             GrabCut label
================================== ============================================================
beyond the box grown by ``margin`` definite background
(a fraction of the box's size)
between the box and that grown box probable background
the box's outer ``edge`` band      probable background (the only background there is when the
                                   box fills the image)
the box's corners (squares of      definite background: the object of a tight box seldom
``corner`` x its shorter side)     fills them
the rest of the box                probable foreground, except where it lies further than
                                   ``reach`` x the box's diagonal from the visible keypoints'
                                   convex hull: probable background
discs at the visible keypoints     definite foreground
(radius ``disc`` x the box's
diagonal); optionally ``lines``
between keypoint pairs
================================== ============================================================

GrabCut then runs ``iterations`` rounds on the box grown by ``context`` (clipped to the
image), shrunk so that its longer side is at most ``max_side`` pixels (a smaller working
copy is faster and, with GrabCut's smoothness term, gave better masks of synthetic birds
than full resolution). The mask is opened by ``open_px`` pixels (thin wings survive) and
closed by ``smooth`` x the box's diagonal; only the connected components that hold a
keypoint disc are kept (without visible keypoints: the one at the box centre, else the
largest); holes smaller than ``max_hole`` of the box are filled; nothing is kept beyond
the grown box; and it is scaled back to the image. When GrabCut leaves nothing, the mask
is the ellipse inscribed in the box and :attr:`MaskResult.fallback` says so. The result
depends only on the inputs and ``seed`` (``cv2.setRNGSeed`` before every GrabCut, in the
thread that runs it).

Measured on 80 synthetic birds (``cmr synth --image-size 400``), against their true
masks: mean IoU 0.88, median 0.91, 10th percentile 0.77, at about 0.15 s an image on one
CPU core (the first version of these settings, at 480 px without the corners, the band
and ``reach``: 0.84, 0.90, 0.61, three times slower).

Conventions: images are ``(H, W, 3) uint8`` RGB; boxes and keypoints given to
:func:`make_mask` are **0-indexed** pixels (:meth:`ImageAnnotation.bbox0`,
:meth:`ImageAnnotation.keypoints0`), the box ``[x1, y1, x2, y2]`` inclusive; masks are
``(H, W) uint8`` 0/1 of the whole image, as the annotation files store them.

:func:`make_masks_for_file` does a whole annotation file (records that have a mask keep it
unless asked otherwise) and :func:`contact_sheet` draws a picture of some results for a
person to look at.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from ..errors import DataError
from .annotations import ImageAnnotation, read_annotations
from .images import MissingImageError, image_size, load_image, resolve_image_path

__all__ = ["MaskSettings", "MaskResult", "BadMaskImage", "MaskFileResult", "MIN_BOX_SIDE",
           "box_problem", "make_mask", "make_masks_for_file", "draw_tile", "contact_sheet", "preview_indices"]

MIN_BOX_SIDE = 4
"""Boxes narrower or lower than this many pixels are refused: nothing to segment."""


@dataclass(frozen=True)
class MaskSettings:
    """How :func:`make_mask` seeds and runs GrabCut (see the module doc).

    Attributes:
        max_side: GrabCut runs on a copy whose longer side is at most this (pixels).
        iterations: GrabCut rounds.
        margin: the probable-background band beyond the box, as a fraction of the box's
            width (left, right) and height (top, bottom).
        context: the region GrabCut sees: the box grown by this fraction per side.
        edge: the box's inner band made probable background, as a fraction of its
            size (0: neither the band nor the corners).
        corner: the box's corners, squares of this fraction of its shorter side, are
            definite background.
        reach: box pixels further than this fraction of the box's diagonal from the
            convex hull of the visible keypoints (3 or more) start as probable
            background (0: off). On synthetic birds it costs 0.005 of mean IoU; on
            CUB photos whose box fills the image it keeps large background regions of
            the bird's colours out of the mask.
        disc: keypoint disc radius, as a fraction of the box's diagonal (at least 2 px at
            the working scale).
        lines: pairs of keypoint indices (0-based) to join with definite-foreground lines
            of the disc's thickness when both are visible; empty (the default): discs
            only. (Lines along a bird's head and torso made the masks of synthetic birds
            worse, mean IoU 0.85 against 0.88, so nothing uses them by default.)
        max_hole: holes smaller than this fraction of the box's area are filled.
        smooth: the closing's disc diameter, as a fraction of the box's diagonal (at
            least 3 px at the working scale).
        open_px: the opening's disc diameter in working pixels (0: no opening).
        seed: the OpenCV random seed set before GrabCut.
    """

    max_side: int = 256
    iterations: int = 5
    margin: float = 0.04
    context: float = 0.5
    edge: float = 0.04
    corner: float = 0.1
    disc: float = 0.02
    lines: tuple[tuple[int, int], ...] = ()
    reach: float = 0.15
    max_hole: float = 0.02
    smooth: float = 0.01
    open_px: int = 3
    seed: int = 0


class MaskResult(NamedTuple):
    """One image's mask from :func:`make_mask`.

    Attributes:
        mask: ``(H, W) uint8`` 0/1, the whole image.
        box_fraction: mask pixels / box pixels (the box clipped to the image).
        keypoints_inside: fraction of the visible keypoints in the image that the mask
            covers (NaN when there are none).
        scale: the working scale (1.0: full resolution).
        fallback: True when GrabCut left nothing and the mask is the box's inscribed ellipse.
    """

    mask: np.ndarray
    box_fraction: float
    keypoints_inside: float
    scale: float
    fallback: bool


class BadMaskImage(NamedTuple):
    """An image :func:`make_masks_for_file` could not make a mask for (``skip_bad``).

    Attributes:
        index: 0-based image index; rel_path: its ``rel_path``; message: the full one-line
        error (file, image index, rel_path, what is wrong).
    """

    index: int
    rel_path: str
    message: str


@dataclass
class MaskFileResult:
    """What :func:`make_masks_for_file` did to a file of N images.

    Attributes:
        records: the N annotations, masks filled in (a bad image keeps what it had).
        made: indices of the images given a new mask.
        kept: indices of the images that kept their own mask.
        bad: the images skipped (only with ``skip_bad``), ascending.
        box_fraction: ``(N,)`` mask area / box area of every image with a mask (NaN
            where it has none).
        fallback: indices whose new mask is the fallback ellipse.
        tiles: ``{index: (S, S, 3) uint8}`` preview tiles (:func:`draw_tile`) of the
            images asked for.
    """

    records: list[ImageAnnotation]
    made: list[int] = field(default_factory=list)
    kept: list[int] = field(default_factory=list)
    bad: list[BadMaskImage] = field(default_factory=list)
    box_fraction: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fallback: list[int] = field(default_factory=list)
    tiles: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def median_box_fraction(self) -> float:
        """The median mask area / box area over the images with a mask (NaN if none)."""
        f = self.box_fraction[np.isfinite(self.box_fraction)]
        return float(np.median(f)) if f.size else float("nan")


def box_problem(bbox0: np.ndarray, width: int, height: int, tolerance: float = 0.02) -> str | None:
    """What is wrong with a box for making a mask, or None.

    Args:
        bbox0: ``(4,)`` 0-indexed inclusive ``[x1, y1, x2, y2]``.
        width, height: the image size.
        tolerance: how far a side may reach beyond the image, as a fraction of the
            image's size (at least 2 px), as ``cmr check`` allows.

    Returns:
        a message naming the box in the file's 1-indexed convention, or None when the box
        is fine.
    """
    x1, y1, x2, y2 = (float(v) for v in np.asarray(bbox0, dtype=np.float64).ravel()[:4])
    desc = f"bbox [{x1 + 1:g}, {y1 + 1:g}, {x2 + 1:g}, {y2 + 1:g}] (1-indexed)"
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        return f"{desc} is not finite"
    tx, ty = max(2.0, tolerance * width), max(2.0, tolerance * height)
    if x2 < 0 or y2 < 0 or x1 > width - 1 or y1 > height - 1:
        return f"{desc} lies wholly outside the {width} x {height} image"
    if x1 < -tx or y1 < -ty or x2 > width - 1 + tx or y2 > height - 1 + ty:
        return (f"{desc} reaches beyond the {width} x {height} image by more than the tolerance "
                f"({tx:g} x {ty:g} px)")
    bw = min(x2, width - 1) - max(x1, 0) + 1
    bh = min(y2, height - 1) - max(y1, 0) + 1
    if bw < MIN_BOX_SIDE or bh < MIN_BOX_SIDE:
        what = "has no area" if min(x2 - x1, y2 - y1) <= 0 else f"is {bw:g} x {bh:g} pixels"
        return f"{desc} {what}: too small to make a mask from (at least {MIN_BOX_SIDE} x {MIN_BOX_SIDE})"
    return None


def _fill_small_holes(m: np.ndarray, max_area: float) -> np.ndarray:
    import cv2

    inv = (1 - m).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    if n <= 1:
        return m
    h, w = m.shape
    out = m.copy()
    for c in range(1, n):
        x, y, cw, ch, area = stats[c]
        touches = x == 0 or y == 0 or x + cw == w or y + ch == h
        if not touches and area <= max_area:
            out[lab == c] = 1
    return out


def make_mask(image: np.ndarray, bbox0: np.ndarray, keypoints0: np.ndarray | None = None,
              settings: MaskSettings = MaskSettings()) -> MaskResult:
    """A foreground mask of one image from its box and visible keypoints, by GrabCut.

    Args:
        image: ``(H, W, 3) uint8`` RGB.
        bbox0: ``(4,)`` the object's box, 0-indexed inclusive ``[x1, y1, x2, y2]``; it may
            reach a little beyond the image (it is clipped).
        keypoints0: ``(K, 3)`` 0-indexed x, y and visibility (> 0: visible), or None;
            visible keypoints outside the box or the image are not used as seeds.
        settings: the seeding and GrabCut settings.

    Returns:
        a :class:`MaskResult`.

    Raises:
        DataError when the box is unusable (:func:`box_problem`); it names no file, the
        caller adds that.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    H, W = img.shape[:2]
    problem = box_problem(bbox0, W, H)
    if problem:
        raise DataError(problem)
    s = settings
    x1, y1, x2, y2 = (float(v) for v in np.asarray(bbox0, dtype=np.float64)[:4])
    x1, y1, x2, y2 = max(x1, 0.0), max(y1, 0.0), min(x2, W - 1.0), min(y2, H - 1.0)
    bw, bh = x2 - x1 + 1, y2 - y1 + 1
    # The region GrabCut sees, in full-image pixels [cx1, cx2) x [cy1, cy2).
    cx1 = int(max(0, math.floor(x1 - s.context * bw)))
    cy1 = int(max(0, math.floor(y1 - s.context * bh)))
    cx2 = int(min(W, math.ceil(x2 + 1 + s.context * bw)))
    cy2 = int(min(H, math.ceil(y2 + 1 + s.context * bh)))
    crop = img[cy1:cy2, cx1:cx2]
    ch, cw = crop.shape[:2]
    scale = min(1.0, s.max_side / max(ch, cw))
    if scale < 1.0:
        ww, wh = max(1, round(cw * scale)), max(1, round(ch * scale))
        work = cv2.resize(crop, (ww, wh), interpolation=cv2.INTER_AREA)
    else:
        ww, wh = cw, ch
        work = crop
    sx, sy = ww / cw, wh / ch

    def to_work(x, y):  # full-image pixel centre -> working-image pixel coordinate
        return (x - cx1 + 0.5) * sx - 0.5, (y - cy1 + 0.5) * sy - 0.5

    bx1, by1 = to_work(x1, y1)
    bx2, by2 = to_work(x2, y2)
    ix1, iy1 = int(max(0, math.floor(bx1 + 0.5))), int(max(0, math.floor(by1 + 0.5)))
    ix2, iy2 = int(min(ww - 1, math.floor(bx2 + 0.5))), int(min(wh - 1, math.floor(by2 + 0.5)))
    wbw, wbh = ix2 - ix1 + 1, iy2 - iy1 + 1
    mx, my = s.margin * wbw, s.margin * wbh

    seeds = np.full((wh, ww), cv2.GC_BGD, np.uint8)
    gx1, gy1 = int(max(0, math.floor(ix1 - mx))), int(max(0, math.floor(iy1 - my)))
    gx2, gy2 = int(min(ww - 1, math.ceil(ix2 + mx))), int(min(wh - 1, math.ceil(iy2 + my)))
    seeds[gy1:gy2 + 1, gx1:gx2 + 1] = cv2.GC_PR_BGD
    seeds[iy1:iy2 + 1, ix1:ix2 + 1] = cv2.GC_PR_FGD
    inside_box = np.zeros((wh, ww), bool)
    inside_box[iy1:iy2 + 1, ix1:ix2 + 1] = True
    if s.edge > 0:
        # The box's outer band is probable background (the only background there is when
        # the box fills the image) and its corners, which the object of a tight box
        # seldom fills, definite background.
        ex, ey = max(1, round(s.edge * wbw)), max(1, round(s.edge * wbh))
        band = inside_box.copy()
        band[iy1 + ey:iy2 - ey + 1, ix1 + ex:ix2 - ex + 1] = False
        seeds[band] = cv2.GC_PR_BGD
        c = max(1, round(s.corner * min(wbw, wbh)))
        for ys in (slice(iy1, iy1 + c), slice(iy2 - c + 1, iy2 + 1)):
            for xs in (slice(ix1, ix1 + c), slice(ix2 - c + 1, ix2 + 1)):
                seeds[ys, xs] = cv2.GC_BGD

    # Definite foreground: discs at the visible keypoints inside the box, and lines.
    radius = max(2, int(round(s.disc * math.hypot(wbw, wbh))))
    pts: dict[int, tuple[int, int]] = {}
    kp = None if keypoints0 is None else np.asarray(keypoints0, dtype=np.float64).reshape(-1, 3)
    if kp is not None:
        for k, (x, y, v) in enumerate(kp):
            if v <= 0 or not (x1 - 0.5 <= x <= x2 + 0.5 and y1 - 0.5 <= y <= y2 + 0.5):
                continue
            px, py = to_work(x, y)
            pts[k] = (int(round(px)), int(round(py)))
    fg = np.zeros((wh, ww), np.uint8)
    for p in pts.values():
        cv2.circle(fg, p, radius, 1, thickness=-1)
    for a, b in s.lines:
        if a in pts and b in pts:
            cv2.line(fg, pts[a], pts[b], 1, thickness=max(1, radius))
    fg &= inside_box.astype(np.uint8)
    if s.reach > 0 and len(pts) >= 3:
        hull = np.zeros((wh, ww), np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(np.array(list(pts.values()), np.int32)), 1)
        dist = cv2.distanceTransform(1 - hull, cv2.DIST_L2, 3)
        far = (dist > s.reach * math.hypot(wbw, wbh)) & (seeds == cv2.GC_PR_FGD)
        seeds[far] = cv2.GC_PR_BGD
    seeds[fg > 0] = cv2.GC_FGD

    bgd = np.zeros((1, 65), np.float64)
    fgd = np.zeros((1, 65), np.float64)
    out = seeds.copy()
    cv2.setRNGSeed(int(s.seed))
    cv2.grabCut(np.ascontiguousarray(work[..., ::-1]), out, None, bgd, fgd, int(s.iterations),
                cv2.GC_INIT_WITH_MASK)
    m = ((out == cv2.GC_FGD) | (out == cv2.GC_PR_FGD)).astype(np.uint8)
    m[seeds == cv2.GC_BGD] = 0  # the object stays within the box and its margin

    # Tidy: a little opening and closing, the components that hold a seed, small holes.
    k = max(3, 2 * int(round(s.smooth * math.hypot(wbw, wbh))) + 1)
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    if s.open_px:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (s.open_px, s.open_px)))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, ker)
    m[fg > 0] = 1
    n, lab = cv2.connectedComponents(m, connectivity=8)
    if n > 1:
        if pts:
            keep = np.unique(lab[fg > 0])
        else:
            cx, cy = to_work((x1 + x2) / 2, (y1 + y2) / 2)
            c = lab[int(np.clip(round(cy), 0, wh - 1)), int(np.clip(round(cx), 0, ww - 1))]
            if c:
                keep = np.array([c])
            else:
                areas = np.bincount(lab.ravel(), minlength=n)
                areas[0] = 0
                keep = np.array([int(np.argmax(areas))])
        keep = keep[keep > 0]
        m = np.isin(lab, keep).astype(np.uint8)
    m = _fill_small_holes(m, s.max_hole * wbw * wbh)

    fallback = not m.any()
    full = np.zeros((H, W), np.uint8)
    if fallback:
        cv2.ellipse(full, (int(round((x1 + x2) / 2)), int(round((y1 + y2) / 2))),
                    (max(1, int(round(bw / 2))), max(1, int(round(bh / 2)))), 0, 0, 360, 1, thickness=-1)
    else:
        if scale < 1.0:
            up = cv2.resize(m.astype(np.float32), (cw, ch), interpolation=cv2.INTER_LINEAR)
            m = (up >= 0.5).astype(np.uint8)
        full[cy1:cy2, cx1:cx2] = m
    bx = slice(int(round(y1)), int(round(y2)) + 1), slice(int(round(x1)), int(round(x2)) + 1)
    box_area = max(1, (bx[0].stop - bx[0].start) * (bx[1].stop - bx[1].start))
    frac = float(full.sum()) / box_area
    inside = float("nan")
    if kp is not None:
        vis = (kp[:, 2] > 0) & (kp[:, 0] >= -0.5) & (kp[:, 1] >= -0.5) & (kp[:, 0] < W - 0.5) & (kp[:, 1] < H - 0.5)
        if vis.any():
            xs = np.clip(np.round(kp[vis, 0]).astype(int), 0, W - 1)
            ys = np.clip(np.round(kp[vis, 1]).astype(int), 0, H - 1)
            inside = float(full[ys, xs].mean())
    return MaskResult(full, frac, inside, float(scale), bool(fallback))


# --------------------------------------------------------------------------- preview

def draw_tile(image: np.ndarray, mask: np.ndarray | None, bbox0: np.ndarray | None = None,
              keypoints0: np.ndarray | None = None, size: int = 256, label: str = "") -> np.ndarray:
    """One preview picture: the image fitted into a ``size`` x ``size`` square (grey
    padding), the mask tinted red with a yellow outline, the box in green, the visible
    keypoints as cyan dots, ``label`` at the top left.

    Args:
        image: ``(H, W, 3) uint8`` RGB; mask: ``(H, W)`` 0/1 or None; bbox0 and
        keypoints0: 0-indexed, as :func:`make_mask` takes them.

    Returns:
        ``(size, size, 3) uint8`` RGB.
    """
    import cv2

    H, W = image.shape[:2]
    s = size / max(H, W)
    w, h = max(1, round(W * s)), max(1, round(H * s))
    im = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    if mask is not None:
        m = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        tint = np.array([255, 40, 40], np.float32)
        im[m > 0] = 0.6 * im[m > 0] + 0.4 * tint
        im = im.clip(0, 255).astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(im, contours, -1, (255, 230, 0), 1)
    else:
        im = im.clip(0, 255).astype(np.uint8)
    if bbox0 is not None:
        x1, y1, x2, y2 = (float(v) for v in bbox0[:4])
        cv2.rectangle(im, (int(round(x1 * s)), int(round(y1 * s))), (int(round(x2 * s)), int(round(y2 * s))),
                      (40, 220, 40), 1)
    if keypoints0 is not None:
        for x, y, v in np.asarray(keypoints0).reshape(-1, 3):
            if v > 0:
                cv2.circle(im, (int(round(x * s)), int(round(y * s))), 2, (0, 230, 255), -1)
    tile = np.full((size, size, 3), 96, np.uint8)
    oy, ox = (size - h) // 2, (size - w) // 2
    tile[oy:oy + h, ox:ox + w] = im
    if label:
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        tile[:th + base + 6, :tw + 8] = (tile[:th + base + 6, :tw + 8] * 0.35).astype(np.uint8)
        cv2.putText(tile, label, (4, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def contact_sheet(tiles: Sequence[np.ndarray], columns: int = 4, gap: int = 4) -> np.ndarray:
    """Tiles of one size in rows of ``columns``, ``gap`` white pixels apart:
    ``(rows*S + gaps, columns*S + gaps, 3) uint8``."""
    tiles = list(tiles)
    if not tiles:
        raise ValueError("no tiles")
    S = tiles[0].shape[0]
    cols = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * S + (rows + 1) * gap, cols * S + (cols + 1) * gap, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        y, x = gap + r * (S + gap), gap + c * (S + gap)
        sheet[y:y + S, x:x + S] = t
    return sheet


def preview_indices(n: int, count: int = 16) -> list[int]:
    """``count`` image indices spread evenly over ``n`` images (all of them when fewer)."""
    if n <= count:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, count)})


# --------------------------------------------------------------------------- whole files

def make_masks_for_file(
    annotation_path: str | os.PathLike,
    images_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    skip_bad: bool = False,
    settings: MaskSettings = MaskSettings(),
    tile_indices: Sequence[int] = (),
    tile_size: int = 256,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> MaskFileResult:
    """Masks for every image of a CUB-layout annotation file that lacks one.

    Every image is checked first from its file header (the path, that the file exists and
    opens, the box against its size: :func:`box_problem`), then decoded and segmented
    (:func:`make_mask`) on a few threads.

    Args:
        annotation_path: the ``.mat`` file (``images`` struct array).
        images_dir: the folder ``rel_path`` is relative to.
        overwrite: also replace the masks the file already has.
        skip_bad: False: the first bad image (lowest index) raises; True: bad images keep
            what they had and are listed in :attr:`MaskFileResult.bad`.
        settings: passed to :func:`make_mask`.
        tile_indices: images to draw preview tiles of (:func:`draw_tile`, ``tile_size``).
        num_threads: threads (default ``min(4, cpu_count)``).
        progress: called with the number of images just done, as the work goes.

    Returns:
        a :class:`MaskFileResult`; the file itself is not written (``write_annotations``).

    Raises:
        CmrError for an unreadable annotation file or a missing images folder; DataError
        naming the file, the image index and its ``rel_path`` for a bad image (without
        ``skip_bad``).
    """
    from ..errors import CmrError

    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise CmrError("no such images folder", images_dir)
    records = read_annotations(annotation_path)
    n = len(records)
    want_tiles = {int(i) for i in tile_indices if 0 <= int(i) < n}
    todo = {i for i in range(n) if overwrite or records[i].mask is None}
    result = MaskFileResult(records=[replace(r) for r in records], box_fraction=np.full(n, np.nan))
    bad: dict[int, BadMaskImage] = {}

    def fail(i: int, e: DataError):
        rel = records[i].rel_path
        msg = e.message
        if isinstance(e, MissingImageError) and e.path:
            msg += f" ({e.path})"
        err = DataError(msg, annotation_path, i, rel)
        if not skip_bad:
            raise err from e
        bad[i] = BadMaskImage(i, rel, str(err))

    # The cheap pass: paths, headers and boxes, so a bad image stops the run before the work.
    paths: dict[int, Path] = {}
    for i in sorted(todo | want_tiles):
        rec = records[i]
        try:
            p = resolve_image_path(images_dir, rec.rel_path, i, annotation_path)
            w, h = image_size(p, i, rec.rel_path)
            if i in todo:
                problem = box_problem(rec.bbox0(), w, h)
                if problem:
                    raise DataError(problem)
        except DataError as e:
            fail(i, e)
            if progress and i in todo:
                progress(1)
            continue
        paths[i] = p
    if progress and n - len(todo):
        progress(n - len(todo))

    def work(i: int):
        rec = records[i]
        img = load_image(paths[i], i, rec.rel_path)
        res = None
        if i in todo:
            res = make_mask(img, rec.bbox0(), rec.keypoints0(), settings)
        tile = None
        if i in want_tiles:
            m = res.mask if res is not None else rec.mask
            frac = res.box_fraction if res is not None else float("nan")
            label = f"{i}" + (f"  {frac:.2f}" if math.isfinite(frac) else "  own mask" if m is not None else "")
            tile = draw_tile(img, m, rec.bbox0(), rec.keypoints0(), tile_size, label)
        return res, tile

    jobs = [i for i in range(n) if i in paths]
    threads = max(1, num_threads or min(4, os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=threads) as pool:
        futures = [(i, pool.submit(work, i)) for i in jobs]
        try:
            for i, fut in futures:
                try:
                    res, tile = fut.result()
                except DataError as e:
                    fail(i, e)
                    res, tile = None, None
                if res is not None:
                    result.records[i].mask = res.mask
                    result.records[i].mask_shape = tuple(res.mask.shape)
                    result.made.append(i)
                    result.box_fraction[i] = res.box_fraction
                    if res.fallback:
                        result.fallback.append(i)
                if tile is not None:
                    result.tiles[i] = tile
                if progress and i in todo:
                    progress(1)
        except BaseException:
            for _, f in futures:
                f.cancel()
            raise
    for i in range(n):
        rec = result.records[i]
        if i not in result.made and rec.mask is not None and i not in bad:
            result.kept.append(i)
            bb = rec.bbox0()
            area = max(1.0, (bb[2] - bb[0] + 1) * (bb[3] - bb[1] + 1))
            result.box_fraction[i] = float(rec.mask.sum()) / area
    result.bad = [bad[i] for i in sorted(bad)]
    return result
