"""Decoding an input image and cutting the network's square crop, as the release does.

The crop follows the release's training crop (:mod:`cmr_cli.data.dataset`: the box made
0-indexed, each side grown by 5%, made square around its centre, white outside the image,
resized to the network's input) without its jitter or mirror:

- ``--bbox x1,y1,x2,y2``: **0-indexed, inclusive** pixel coordinates in the displayed
  (EXIF-rotated) image; each side grows by 5% of the box size (``padding``) and the box
  is made square around its centre;
- ``--mask MASK.png``: the tight box of the mask's foreground (a mask the size of the
  image; alpha, else gray > 127, as :func:`cmr_cli.data.images.load_mask` reads it),
  then as ``--bbox``; the mask only picks the box (the background is kept, as in
  training);
- an image with transparency (RGBA, LA, a PNG palette with a transparent index) and
  neither flag: its alpha is a mask the user already gave, used as ``--mask`` would be
  (:attr:`InputCrop.notes` says so); a fully opaque alpha is no mask;
- neither: the whole image is the box, with no growth (the release's demo): the
  square around it is the image padded with white on its short sides.

Framing: an image or box smaller than :data:`MIN_SIDE` pixels on a side is refused; a
crop far from what the model trained on (:func:`framing_warning`: a box much longer than
wide, covering little of the square crop, or much smaller than the network's input) is
cut anyway, with a one-line warning in :attr:`InputCrop.warnings`.

Pixels outside the image are white. The box is ``(x0, y0, L)`` (top-left pixel and side,
0-indexed, fractional); an original pixel ``x`` lands on crop pixel ``x' = (x - x0) S / L``.
A large image is area-averaged down to about the crop's resolution before the bilinear
warp (as the dataset cache does), so a 24-megapixel photo gives the same crop as its
downscaled copy, without aliasing.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..data.images import MAX_PIXELS, load_image, load_mask
from ..errors import CmrError, DataError

__all__ = ["PADDING", "MIN_SIDE", "MAX_ASPECT", "MIN_FILL", "CropBox", "InputCrop", "parse_bbox", "bbox_from_mask",
           "object_box", "choose_box", "square_box", "framing_warning", "crop_square", "prepare_image"]

PADDING = 0.05
"""Growth of a given bbox per side, as a fraction of its size (the release's)."""

MIN_SIDE = 16
"""The smallest image, and the smallest object box, cmr predicts from: this many pixels
on each side (a box is counted inclusive: ``--bbox 5,5,6,6`` is 2 x 2 pixels)."""

MAX_ASPECT = 2.5
"""Box aspect ratio (long side / short side) past which the crop is far from the
training crops (a bird's box, grown 5% per side and made square, fills 83% of the crop
when square, 33% at this ratio)."""

MIN_FILL = 1.0 / ((1.0 + 2.0 * PADDING) ** 2 * MAX_ASPECT)
"""Fraction of the square crop's area the object's box should cover: a training box of
:data:`MAX_ASPECT` covers this much (``1 / (1.21 aspect)``; 0.83 when square). The crop
is always the square around the box, so this is the aspect ratio seen from the crop: a
whole image (no 5% growth) of 3:1 covers 33%."""


class CropBox(NamedTuple):
    """The square crop box: top-left pixel ``(x0, y0)`` and side ``size`` in 0-indexed
    original pixels; ``source`` is ``bbox``, ``mask`` or ``image``."""

    x0: float
    y0: float
    size: float
    source: str

    def as_array(self) -> np.ndarray:
        return np.array([self.x0, self.y0, self.size], np.float64)


class InputCrop(NamedTuple):
    """A decoded input ready for the network.

    Attributes:
        image: ``(S, S, 3)`` uint8 RGB crop (white outside the original image).
        box: the :class:`CropBox`.
        image_size: ``(W, H)`` of the original (displayed) image.
        view: ``(P, P, 3)`` uint8 crop at the preview size, or None.
        detail: ``(T, T, 3)`` uint8 crop at a larger size for the ``sampled`` texture
            (the paper's baseline paints from the full-resolution input), or None.
        notes: one-line notes for the user (e.g. that the alpha channel gave the box).
        warnings: one-line warnings: the crop is far from what the model trained on
            (:func:`framing_warning`).
        object_box: ``(4,)`` float64 the object's box before any growth, 0-indexed
            inclusive ``[x1, y1, x2, y2]`` original pixels (the bbox, the mask's tight box
            or the whole image), or None.
    """

    image: np.ndarray
    box: CropBox
    image_size: tuple[int, int]
    view: np.ndarray | None = None
    detail: np.ndarray | None = None
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    object_box: np.ndarray | None = None


def parse_bbox(text: str) -> np.ndarray:
    """``"x1,y1,x2,y2"`` -> ``(4,)`` float64 (0-indexed, inclusive). Raises CmrError."""
    parts = [p.strip() for p in str(text).replace(";", ",").split(",")]
    try:
        vals = np.array([float(p) for p in parts], np.float64)
    except ValueError:
        vals = np.zeros(0)
    if vals.shape != (4,) or not np.all(np.isfinite(vals)):
        raise CmrError(f"--bbox must be four numbers x1,y1,x2,y2 (0-indexed pixels), got {text!r}")
    if vals[2] <= vals[0] or vals[3] <= vals[1]:
        raise CmrError(f"--bbox {text}: x2 must be greater than x1 and y2 greater than y1")
    w, h = vals[2] - vals[0] + 1.0, vals[3] - vals[1] + 1.0
    if min(w, h) < MIN_SIDE:
        raise CmrError(f"--bbox {text} is {w:g} x {h:g} pixels (inclusive); cmr needs a box of at least "
                       f"{MIN_SIDE} x {MIN_SIDE} pixels")
    return vals


def check_bbox(bbox0: np.ndarray, width: int, height: int, path=None) -> np.ndarray:
    """The box clipped to the ``width x height`` image (one pixel of slack for boxes
    written with exclusive ends): a box wholly outside is refused, one partly outside is
    clipped, with a one-line warning that says so."""
    x1, y1, x2, y2 = (float(v) for v in bbox0)
    where = (f"the image, which is {width} x {height} pixels (0-indexed: x in 0..{width - 1}, "
             f"y in 0..{height - 1})")
    if x2 < 0 or y2 < 0 or x1 > width - 1 or y1 > height - 1:
        raise CmrError(f"--bbox {x1:g},{y1:g},{x2:g},{y2:g} is wholly outside {where}", path)
    if x1 < -0.5 or y1 < -0.5 or x2 > width or y2 > height:
        c = np.clip(np.array([x1, y1, x2, y2]), 0.0, [width - 1.0, height - 1.0, width - 1.0, height - 1.0])
        from ..ui import err_console, styled

        err_console.print(styled(("warning:", "bold yellow"), f" {'' if path is None else str(path) + ': '}--bbox "
                                 f"{x1:g},{y1:g},{x2:g},{y2:g} reaches outside {where}; clipped to "
                                 f"{c[0]:g},{c[1]:g},{c[2]:g},{c[3]:g}"), soft_wrap=True)
        return c
    return np.array([x1, y1, x2, y2], np.float64)


def bbox_from_mask(mask: np.ndarray, path=None) -> np.ndarray:
    """Tight 0-indexed inclusive box ``(4,)`` of the nonzero pixels of ``mask (H, W)``."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        raise CmrError("mask is empty: no foreground pixel", path)
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()], np.float64)


def object_box(width: int, height: int, bbox0: np.ndarray | None = None, mask: np.ndarray | None = None,
               image_path=None, mask_path=None) -> tuple[np.ndarray, str]:
    """The object's 0-indexed inclusive box ``(4,)`` (the mask's tight box, the bbox, or the
    whole image) and its source (``mask``, ``bbox``, ``image``), before any growth."""
    if mask is not None:
        if mask.shape != (height, width):
            raise CmrError(f"mask is {mask.shape[1]} x {mask.shape[0]} pixels but the image "
                           f"{'' if image_path is None else Path(image_path).name + ' '}is {width} x {height}",
                           mask_path)
        return bbox_from_mask(mask, mask_path), "mask"
    if bbox0 is not None:
        return check_bbox(bbox0, width, height, image_path), "bbox"  # clipped (and said so) when partly outside
    return np.array([0.0, 0.0, width - 1.0, height - 1.0]), "image"


def choose_box(width: int, height: int, bbox0: np.ndarray | None = None, mask: np.ndarray | None = None,
               padding: float = PADDING, image_path=None, mask_path=None) -> CropBox:
    """The square crop box for a ``width x height`` image (see the module doc)."""
    return square_box(*object_box(width, height, bbox0, mask, image_path, mask_path), padding)


def square_box(b: np.ndarray, src: str, padding: float = PADDING) -> CropBox:
    """The square crop box around the object's box ``b`` (``(4,)`` 0-indexed inclusive,
    from :func:`object_box` with its source ``src``): each side grown by ``padding`` of the
    box size (none for the whole image), made square around its centre."""
    if src == "image":
        padding = 0.0
    x1, y1, x2, y2 = b
    bw, bh = x2 - x1 + 1.0, y2 - y1 + 1.0
    x1, x2 = x1 - padding * bw, x2 + padding * bw
    y1, y2 = y1 - padding * bh, y2 + padding * bh
    side = max(x2 - x1 + 1.0, y2 - y1 + 1.0, 1.0)
    cx, cy = (x1 + x2) / 2.0, (y1 + y2) / 2.0
    return CropBox(cx - (side - 1.0) / 2.0, cy - (side - 1.0) / 2.0, side, src)


_SOURCE_WORDS = {"image": "the whole image", "bbox": "--bbox", "mask": "the mask's box", "alpha": "the alpha's box"}


def check_min_size(bw: float, bh: float, source: str, path=None) -> None:
    """Refuse (CmrError) an object box (``source`` as :class:`CropBox`, or ``alpha``) of
    ``bw x bh`` pixels smaller than :data:`MIN_SIDE` on a side."""
    if min(bw, bh) < MIN_SIDE:
        what = "the image" if source == "image" else f"the object's box ({_SOURCE_WORDS.get(source, source)})"
        raise CmrError(f"{what} is {bw:g} x {bh:g} pixels; cmr needs at least {MIN_SIDE} x {MIN_SIDE} pixels",
                       path)


def framing_warning(bw: float, bh: float, box: CropBox, crop_size: int, source: str | None = None
                    ) -> str | None:
    """One line when the crop is far from the training crops, else None: the object's box
    (``bw x bh`` pixels, inclusive) is more than :data:`MAX_ASPECT` times longer than wide,
    covers less than :data:`MIN_FILL` of the square ``box``, or its long side is under half
    the network's input ``crop_size`` (upsampled more than 2x)."""
    src = source or box.source
    fill = bw * bh / (box.size * box.size)
    aspect = max(bw, bh) / min(bw, bh)
    why = []
    if aspect > MAX_ASPECT or fill < MIN_FILL:
        why.append(f"is {aspect:.1f}:1 and fills {100 * fill:.0f}% of the square crop (about "
                   f"{100 / (1 + 2 * PADDING) ** 2:.0f}% in training, for a square box)")
    if max(bw, bh) < crop_size / 2:
        why.append(f"is {max(bw, bh):g} pixels across, enlarged {crop_size / max(bw, bh):.1f}x to the "
                   f"network's {crop_size}")
    if not why:
        return None
    hint = "; pass --bbox or --mask" if src == "image" else ""
    return (f"the crop is far from what the model was trained on (the result may be poor): the object's box "
            f"({_SOURCE_WORDS.get(src, src)}, {bw:g} x {bh:g} pixels) " + " and ".join(why) + hint)


def _alpha_mask(path, max_pixels: int) -> np.ndarray | None:
    """The ``(H, W)`` 0/1 mask of an image's alpha channel (:func:`load_mask`), or None when
    it has none or it is fully opaque. Refuses a fully transparent one."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            alpha = im.mode in ("RGBA", "LA", "PA", "RGBa", "La") or (im.mode == "P" and "transparency" in im.info)
    except Exception:  # the header was read before: decoding errors come later, named
        return None
    if not alpha:
        return None
    m = load_mask(path, max_pixels=max_pixels)
    if m.all():
        return None
    if not m.any():
        raise CmrError("its alpha channel is fully transparent: there is no object to box (give --bbox)", path)
    return m


def crop_square(image: np.ndarray, box: CropBox | tuple, size: int) -> np.ndarray:
    """The ``(size, size, 3)`` uint8 crop of ``image (H, W, 3)`` for ``box = (x0, y0, L)``:
    crop pixel ``x'`` shows original pixel ``x0 + x' L / size`` (bilinear; white where that
    lies outside the image, i.e. below -0.5 or past ``W - 0.5``);
    a box much larger than ``size`` is area-averaged first."""
    import cv2

    x0, y0, L = float(box[0]), float(box[1]), float(box[2])
    S = int(size)
    H, W = image.shape[:2]
    scale = S / L
    c = min(1.0, scale)  # area-average to the crop's resolution first
    margin = 2.0 + 2.0 / c
    ox, oy = math.floor(x0 - margin), math.floor(y0 - margin)
    w, h = math.ceil(x0 + L + margin) + 1 - ox, math.ceil(y0 + L + margin) + 1 - oy
    # Only the part of the region inside the image is resampled (edge pixels replicated),
    # then the crop is white where its source lies outside the image: no white bleeds
    # into the image's edge pixels.
    sx0, sy0 = max(ox, 0), max(oy, 0)
    sx1, sy1 = min(ox + w, W), min(oy + h, H)
    if sx1 <= sx0 or sy1 <= sy0:
        return np.full((S, S, 3), 255, np.uint8)
    region = np.ascontiguousarray(image[sy0:sy1, sx0:sx1])
    ox, oy, w, h = sx0, sy0, sx1 - sx0, sy1 - sy0
    fx = fy = 1.0
    if c < 1.0:
        nw, nh = max(1, round(w * c)), max(1, round(h * c))
        fx, fy = nw / w, nh / h
        region = cv2.resize(region, (nw, nh), interpolation=cv2.INTER_AREA)
    # Region pixel u shows original pixel ox + (u + 0.5) / fx - 0.5.
    ax, ay = scale / fx, scale / fy
    bx = scale * (ox + 0.5 / fx - 0.5 - x0)
    by = scale * (oy + 0.5 / fy - 0.5 - y0)
    M = np.array([[ax, 0.0, bx], [0.0, ay, by]])
    out = cv2.warpAffine(region, M, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # White exactly where the crop pixel's source lies outside the image.
    xs = x0 + np.arange(S) * (L / S)
    ys = y0 + np.arange(S) * (L / S)
    out[:, (xs < -0.5) | (xs > W - 0.5)] = 255
    out[(ys < -0.5) | (ys > H - 0.5)] = 255
    return out


def _decode_reduced(path, W: int, H: int, k: int, max_pixels: int) -> np.ndarray:
    """Decode a JPEG at ``1/k`` scale (libjpeg's DCT scaling; ``k`` in 2, 4, 8) in its
    displayed orientation -> ``(h, w, 3)`` uint8; errors as :func:`load_image`."""
    import warnings

    from PIL import Image, ImageOps

    from ..data.images import ImageDecodeError, to_rgb_array

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                sw, sh = im.size
                im.draft("RGB" if im.mode not in ("L", "CMYK") else im.mode, (-(-sw // k), -(-sh // k)))
                im.load()
                return to_rgb_array(ImageOps.exif_transpose(im))
    except MemoryError as e:
        raise ImageDecodeError("image is too large to decode (out of memory)", path) from e
    except Exception as e:
        raise ImageDecodeError(f"cannot decode image: corrupt or truncated file ({e})", path) from e


def _draft_factor(path, box_side: float, crop: int) -> int:
    """The JPEG DCT scale ``k`` (1, 2, 4 or 8) that keeps at least twice the pixels the
    largest crop needs (1 for other formats)."""
    if Path(path).suffix.lower() not in (".jpg", ".jpeg", ".jpe", ".jfif"):
        return 1
    k = 1
    while k < 8 and box_side / (2 * k) >= 2 * crop:
        k *= 2
    return k


def prepare_image(path: str | os.PathLike, crop_size: int, *, bbox: np.ndarray | None = None,
                  mask: str | os.PathLike | np.ndarray | None = None, view_size: int | None = None,
                  detail_size: int | None = None, max_pixels: int = MAX_PIXELS, use_alpha: bool = True) -> InputCrop:
    """Decode ``path`` (any mode, EXIF orientation applied, bomb limit) and crop it.

    A JPEG much larger than the crop is decoded at 1/2, 1/4 or 1/8 scale (libjpeg's DCT
    scaling, which decodes fewer pixels), keeping at least twice the resolution the crop (and
    the view) needs; the box is mapped onto the reduced pixels (pixel centres: ``x_s =
    (x + 0.5) w / W - 0.5``), so the crop is the same up to resampling.

    Args:
        crop_size: the network's input side ``S``.
        bbox: ``(4,)`` 0-indexed inclusive box, or None.
        mask: a mask file or ``(H, W)`` array the size of the image, or None.
        view_size: also cut the same box at this size (for previews).
        detail_size: also cut it at this size (for the ``sampled`` texture).
        use_alpha: without ``bbox`` and ``mask``, box the object by the image's alpha
            channel when it has a transparent part (see the module doc).

    Raises:
        DataError / CmrError naming the file: unreadable, truncated or too large image, a
        box outside the image, a mask of the wrong size or empty, an image or a box
        smaller than :data:`MIN_SIDE`, a fully transparent alpha.
    """
    from ..data.images import image_size

    W, H = image_size(path, max_pixels=max_pixels)  # header only: missing, unreadable, bomb
    check_min_size(W, H, "image", path)
    m = None
    mask_path = None
    source = None
    notes: list[str] = []
    if mask is not None:
        if isinstance(mask, np.ndarray):
            m = mask
        else:
            mask_path = Path(mask)
            m = load_mask(mask_path, max_pixels=max_pixels)
    elif bbox is None and use_alpha:
        m = _alpha_mask(path, max_pixels)
        if m is not None:
            source = "alpha"
            notes.append("its alpha channel is the object's mask: the crop is cut around its box, as --mask "
                         "would (give --bbox to choose another box)")
    b, src = object_box(W, H, bbox, m, image_path=path, mask_path=mask_path)
    bw, bh = b[2] - b[0] + 1.0, b[3] - b[1] + 1.0
    check_min_size(bw, bh, source or src, mask_path if src == "mask" and mask_path else path)
    box = square_box(b, src)
    warning = framing_warning(bw, bh, box, crop_size, source)
    k = _draft_factor(path, box.size, max(crop_size, view_size or 0, detail_size or 0))
    img = None
    if k > 1:
        img = _decode_reduced(path, W, H, k, max_pixels)
        h, w = img.shape[:2]
        if (w, h) == (W, H):
            k = 1  # the decoder did not scale (not a baseline JPEG after all)
    if img is None:
        img = load_image(path, max_pixels=max_pixels)
        h, w = H, W
    if img.shape[:2] != (H, W) and k == 1:
        raise DataError(f"image decodes to {img.shape[1]} x {img.shape[0]} but its header says {W} x {H}", path)
    if k > 1:
        fx, fy = w / W, h / H
        rbox = CropBox((box.x0 + 0.5) * fx - 0.5, (box.y0 + 0.5) * fy - 0.5, box.size * fx, box.source)
    else:
        rbox = box
    crop = crop_square(img, rbox, crop_size)
    view = crop_square(img, rbox, view_size) if view_size else None
    detail = crop_square(img, rbox, detail_size) if detail_size else None
    return InputCrop(crop, box, (W, H), view, detail, tuple(notes), (warning,) if warning else (),
                     np.asarray(b, np.float64).copy())
