"""Check an annotated image collection before anything trains on it.

Per image, in this order (the first problem found is the image's reason):

============== ==========================================================================
reason         what is wrong
============== ==========================================================================
malformed      the ``.mat`` element itself (a missing or non-numeric field ...); only
               from :func:`validate_file`
keypoints      the number of keypoints differs from the category's K
few_visible    fewer than ``min_visible`` visible keypoints
bad_path       ``rel_path`` is absolute or escapes the images folder (``..``, symlinks)
missing        the image file does not exist
undecodable    the image file does not decode (corrupt, truncated, not an image)
too_large      the image is above the decompression-bomb bound (100 megapixels)
bbox           the bbox lies outside the image (wholly, or past the border tolerance)
kp_outside     a visible keypoint lies outside the image (past the same tolerance)
mask_size      the annotation's mask is not the size of the (displayed) image
============== ==========================================================================

**Bbox tolerance.** The bbox is 1-indexed and inclusive, so a box touching the borders of a
W x H image is ``[1, 1, W, H]``; truncated objects do touch the border and annotators
overshoot a little. A side may therefore lie up to ``max(2 px, bbox_tolerance * size)``
(default 2%) beyond the image; a side further out, or a box wholly outside, is bad: it
usually means the annotation belongs to a differently sized image.

**Visible keypoints.** The release dropped CUB images with 6 or fewer visible keypoints
(``min_visible=7``, :data:`RELEASE_MIN_VISIBLE`). Our default, :data:`DEFAULT_MIN_VISIBLE`
= 4, is the least that lets SfM fit a weak-perspective camera (6 unknowns) with
redundancy, and works for categories with few keypoints (aeroplane has 8).

**Speed.** Images are not fully decoded: a JPEG is decoded at 1/8 scale, which still
reads every entropy-coded block and so catches truncated and corrupt files, and other
formats are decoded fully (``decode="fast"``, see
:func:`cmr_cli.data.images.check_image`); files are checked on a few threads. The sizes
come from the headers with the EXIF orientation applied.

With ``skip_bad=False`` the first bad image (lowest index) raises
:class:`~cmr_cli.errors.DataError` naming the file, the image index and its ``rel_path``;
with ``skip_bad=True`` every image is checked and the bad ones are listed in the result.
"""

from __future__ import annotations

import os
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from ..errors import CmrError, DataError
from .annotations import ImageAnnotation, parse_image, read_images_array
from .category import CategorySpec, category_for_keypoints, load_category
from .images import (MAX_PIXELS, ImageDecodeError, ImageTooLargeError, MissingImageError, check_image,
                     resolve_image_path)

__all__ = ["REASONS", "DEFAULT_MIN_VISIBLE", "RELEASE_MIN_VISIBLE", "BadImage", "ValidationResult",
           "validate_annotations", "validate_file"]

DEFAULT_MIN_VISIBLE = 4
RELEASE_MIN_VISIBLE = 7
DEFAULT_BBOX_TOLERANCE = 0.02

REASONS: dict[str, str] = {
    "malformed": "malformed annotation",
    "keypoints": "wrong number of keypoints",
    "few_visible": "too few visible keypoints",
    "bad_path": "rel_path escapes the images folder",
    "missing": "image file missing",
    "undecodable": "image fails to decode",
    "too_large": "image too large",
    "bbox": "bbox outside the image",
    "kp_outside": "visible keypoint outside the image",
    "mask_size": "mask size differs from the image",
}
"""Reason codes of :class:`BadImage`, in checking order, with their table labels."""


class BadImage(NamedTuple):
    """One image that failed a check.

    Attributes:
        index: 0-based image index in the annotation file.
        rel_path: its ``rel_path`` ('' if the element had none).
        reason: a key of :data:`REASONS`.
        message: the full one-line error (file, image index, rel_path, what is wrong).
    """

    index: int
    rel_path: str
    reason: str
    message: str


@dataclass
class ValidationResult:
    """The outcome of checking a collection of N images.

    Attributes:
        num_images: N.
        good: 0-based indices of the images that passed, ascending.
        bad: the images that failed, ascending by index.
        sizes: ``(N, 2)`` int displayed image ``(width, height)``; 0 where unknown.
        num_visible: ``(N,)`` visible keypoints per image (-1 where unknown).
        category: the spec checked against.
        min_visible: the threshold used.
    """

    num_images: int
    good: list[int]
    bad: list[BadImage]
    sizes: np.ndarray
    num_visible: np.ndarray
    category: CategorySpec
    min_visible: int
    visible_per_keypoint: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """``(K,)`` over the good images, how many show each keypoint."""

    @property
    def num_good(self) -> int:
        return len(self.good)

    @property
    def num_bad(self) -> int:
        return len(self.bad)

    def counts(self) -> dict[str, int]:
        """Bad images per reason code, in :data:`REASONS` order (reasons with 0 left out)."""
        c = Counter(b.reason for b in self.bad)
        return {r: c[r] for r in REASONS if c[r]}

    def summary(self) -> str:
        """One line, e.g. ``98 of 100 images good; 2 bad: 1 image file missing, 1 bbox ...``."""
        s = f"{self.num_good} of {self.num_images} images good"
        if self.bad:
            s += f"; {self.num_bad} bad: " + ", ".join(f"{n} {REASONS[r]}" for r, n in self.counts().items())
        return s

    def good_mask(self) -> np.ndarray:
        """``(N,)`` bool, True for good images."""
        m = np.zeros(self.num_images, dtype=bool)
        m[self.good] = True
        return m


def _bbox_problem(bbox: np.ndarray, w: int, h: int, tol_frac: float) -> str | None:
    x1, y1, x2, y2 = (float(v) for v in bbox)
    tx, ty = max(2.0, tol_frac * w), max(2.0, tol_frac * h)
    desc = f"bbox [{x1:g}, {y1:g}, {x2:g}, {y2:g}] (1-indexed)"
    if x2 < 1 or y2 < 1 or x1 > w or y1 > h:
        return f"{desc} lies wholly outside the {w} x {h} image"
    if x1 < 1 - tx or y1 < 1 - ty or x2 > w + tx or y2 > h + ty:
        return (f"{desc} reaches beyond the {w} x {h} image by more than the tolerance "
                f"({tx:g} x {ty:g} px)")
    return None


def _keypoint_problem(parts: np.ndarray, w: int, h: int, tol_frac: float, names) -> str | None:
    """A message if a visible keypoint (1-indexed pixels) lies outside the image by more than
    the bbox tolerance."""
    tx, ty = max(2.0, tol_frac * w), max(2.0, tol_frac * h)
    x, y, vis = parts
    out = (vis > 0) & ((x < 1 - tx) | (y < 1 - ty) | (x > w + tx) | (y > h + ty))
    if not out.any():
        return None
    k = int(np.flatnonzero(out)[0])
    name = names[k] if names is not None and k < len(names) else f"#{k + 1}"
    return (f"visible keypoint {name} at ({x[k]:g}, {y[k]:g}) (1-indexed) lies outside the "
            f"{w} x {h} image" + (f" ({int(out.sum())} keypoints in all)" if out.sum() > 1 else ""))


def _check_file(images_dir: Path, rec: ImageAnnotation, i: int, ann_path, decode: str, max_pixels: int,
                tol_frac: float, names=None):
    """The file checks for one image. Returns (BadImage | None, (w, h))."""
    rel = rec.rel_path
    try:
        p = resolve_image_path(images_dir, rel, i, ann_path)
    except DataError as e:
        return BadImage(i, rel, "bad_path", str(e)), (0, 0)
    try:
        info = check_image(p, i, rel, decode=decode, max_pixels=max_pixels)
    except MissingImageError as e:
        return BadImage(i, rel, "missing", str(e)), (0, 0)
    except ImageTooLargeError as e:
        return BadImage(i, rel, "too_large", str(e)), (0, 0)
    except (ImageDecodeError, DataError) as e:
        return BadImage(i, rel, "undecodable", str(e)), (0, 0)
    w, h = info.width, info.height
    where = ann_path if ann_path is not None else p
    msg = _bbox_problem(rec.bbox, w, h, tol_frac)
    if msg:
        return BadImage(i, rel, "bbox", str(DataError(msg, where, i, rel))), (w, h)
    msg = _keypoint_problem(rec.parts, w, h, tol_frac, names)
    if msg:
        return BadImage(i, rel, "kp_outside", str(DataError(msg, where, i, rel))), (w, h)
    ms = rec.mask_shape if rec.mask is None else tuple(rec.mask.shape)
    if ms is not None and tuple(ms) != (h, w):
        msg = f"mask is {ms[1]} x {ms[0]} (W x H) but the image is {w} x {h}"
        if info.orientation in (5, 6, 7, 8) and tuple(ms) == (w, h):
            msg += (f" as displayed (EXIF orientation {info.orientation} rotates it); annotations "
                    "must be in the displayed orientation")
        return BadImage(i, rel, "mask_size", str(DataError(msg, where, i, rel))), (w, h)
    return None, (w, h)


def validate_annotations(
    records: Sequence[ImageAnnotation | None],
    images_dir: str | os.PathLike,
    category: CategorySpec | str | os.PathLike,
    *,
    min_visible: int = DEFAULT_MIN_VISIBLE,
    skip_bad: bool = False,
    decode: str = "fast",
    bbox_tolerance: float = DEFAULT_BBOX_TOLERANCE,
    max_pixels: int = MAX_PIXELS,
    annotation_path: str | os.PathLike | None = None,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
    _pre_bad: dict[int, BadImage] | None = None,
) -> ValidationResult:
    """Check every image of a collection against its files and a category.

    Args:
        records: the annotations, in file order (``None`` entries are malformed elements
            already reported in ``_pre_bad``).
        images_dir: the folder ``rel_path`` is relative to.
        category: a :class:`CategorySpec`, a built-in name or a JSON spec path.
        min_visible: least number of visible keypoints (see the module doc).
        skip_bad: False: raise on the first bad image; True: report them all.
        decode: ``"fast"`` (default), ``"full"`` or ``"header"``: how far to decode each
            image (see :func:`cmr_cli.data.images.check_image`).
        bbox_tolerance: how far a bbox side may overshoot the image, as a fraction of its
            size (at least 2 px).
        annotation_path: the annotation file, named in errors about annotations.
        num_threads: threads for the file checks (default ``min(8, cpu_count)``).
        progress: called with the number of images just checked, as the check goes.

    Returns:
        a :class:`ValidationResult`.

    Raises:
        DataError (``skip_bad=False``) naming the file, image index and ``rel_path`` of
        the first bad image. CmrError when the images folder does not exist.
    """
    spec = load_category(category)
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise CmrError("no such images folder", images_dir)
    n = len(records)
    K = spec.num_keypoints
    pre_bad = dict(_pre_bad or {})
    sizes = np.zeros((n, 2), dtype=np.int64)
    num_vis = np.full(n, -1, dtype=np.int64)
    bad: dict[int, BadImage] = {}
    where = annotation_path

    def fail_first(candidates: dict[int, BadImage]):
        if candidates and not skip_bad:
            first = candidates[min(candidates)]
            raise _as_error(first, annotation_path, images_dir)

    # Cheap checks on the annotations, in the main thread.
    todo: list[int] = []
    for i, rec in enumerate(records):
        if i in pre_bad or rec is None:
            bad[i] = pre_bad.get(i) or BadImage(i, "", "malformed", str(DataError("malformed element", where, i)))
            continue
        rel = rec.rel_path
        if rec.num_keypoints != K:
            bad[i] = BadImage(i, rel, "keypoints", str(DataError(
                f"has {rec.num_keypoints} keypoints but the category {spec.name!r} has {K}", where, i, rel)))
            continue
        nv = int(np.count_nonzero(rec.visible))
        num_vis[i] = nv
        if nv < min_visible:
            bad[i] = BadImage(i, rel, "few_visible", str(DataError(
                f"has {nv} visible keypoints, fewer than the {min_visible} needed (--min-visible)", where, i, rel)))
            continue
        todo.append(i)
    if not skip_bad and bad:
        # Only the images before the first annotation problem need their files checked.
        first = min(bad)
        todo = [i for i in todo if i < first]

    threads = num_threads or min(8, os.cpu_count() or 1)
    chunk = max(16, 32 * threads)
    done = n - len(todo)
    if progress and done:
        progress(done)
    with ThreadPoolExecutor(max_workers=threads) as pool:
        for start in range(0, len(todo), chunk):
            idx = todo[start:start + chunk]
            results = pool.map(lambda i: _check_file(images_dir, records[i], i, annotation_path, decode,
                                                     max_pixels, bbox_tolerance, spec.keypoints), idx)
            found: dict[int, BadImage] = {}
            for i, (b, wh) in zip(idx, results):
                sizes[i] = wh
                if b is not None:
                    found[i] = b
            bad.update(found)
            if progress:
                progress(len(idx))
            fail_first({k: v for k, v in bad.items() if k <= max(idx)})
    fail_first(bad)

    good = [i for i in range(n) if i not in bad]
    vis_kp = np.zeros(K, dtype=np.int64)
    for i in good:
        vis_kp += records[i].visible.astype(np.int64)
    return ValidationResult(n, good, [bad[i] for i in sorted(bad)], sizes, num_vis, spec, int(min_visible),
                            vis_kp)


def _as_error(b: BadImage, annotation_path, images_dir) -> DataError:
    """A DataError whose text is exactly the BadImage's message; ``.bad`` holds ``b``."""
    e = DataError(b.message)
    e.bad = b
    return e


def validate_file(
    annotation_path: str | os.PathLike,
    images_dir: str | os.PathLike,
    category: CategorySpec | str | os.PathLike | None = None,
    *,
    with_masks: bool = True,
    skip_bad: bool = False,
    **kwargs,
) -> tuple[list[ImageAnnotation | None], ValidationResult]:
    """Read a CUB-layout annotation file and check it (see :func:`validate_annotations`).

    Elements that fail to parse (a missing field, a bad bbox ...) are reason ``malformed``
    (raised at once without ``skip_bad``). With ``category=None`` the category is ``cub``
    when the first well-formed element has 15 keypoints, and otherwise a CmrError asks for
    one (:func:`~cmr_cli.data.category.category_for_keypoints`).

    Args:
        with_masks: keep the full-image masks in the returned records (the check itself
            needs only their sizes).
        kwargs: passed to :func:`validate_annotations`.

    Returns:
        ``(records, result)``: ``records[i]`` is the parsed annotation of image i, or
        ``None`` where it was malformed; use ``result.good`` to pick usable ones.
    """
    els = read_images_array(annotation_path)
    records: list[ImageAnnotation | None] = []
    pre_bad: dict[int, BadImage] = {}
    for i, el in enumerate(els):
        try:
            records.append(parse_image(el, annotation_path, i, None, with_masks))
        except DataError as e:
            if not skip_bad:
                raise
            rel = getattr(el, "rel_path", "")
            pre_bad[i] = BadImage(i, rel if isinstance(rel, str) else "", "malformed", str(e))
            records.append(None)
    if category is None:
        first = next((r for r in records if r is not None), None)
        if first is None:
            raise CmrError(f"none of the {len(records)} images is well formed; "
                           f"e.g. {pre_bad[0].message}", annotation_path)
        spec = category_for_keypoints(first.num_keypoints, str(annotation_path))
    else:
        spec = load_category(category)
    result = validate_annotations(records, images_dir, spec, skip_bad=skip_bad, annotation_path=annotation_path,
                                  _pre_bad=pre_bad, **kwargs)
    return records, result
