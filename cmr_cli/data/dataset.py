"""The release's crop pipeline as a ``torch.utils.data.Dataset``, with a decoded-crop cache.

(Over 500 lines: the crop geometry, its cache and the sample types are one pipeline whose
steps must agree to the pixel; they stay together so the rules below read in one place.)

Per image (the release's crop pipeline, step by step), at any crop size ``S``:

1. the bbox is made 0-indexed;
2. each side grows by ``padding`` (5%) of the box size, and when training moves by a
   uniform jitter of up to ``jitter`` (+-5%) of the box size: ``x1 -= pad*bw + jit*bw*u``
   with ``u ~ U(-1, 1)`` drawn per side;
3. the box is made square around its centre: side ``L = max(w, h)``, top-left corner
   ``x0 = cx - (L - 1) / 2`` (not rounded to whole pixels: the crop is an affine warp);
4. pixels outside the image are white in the image and 0 in the mask;
5. the box is resized (bilinear) to ``S x S``: an original 0-indexed pixel ``x`` lands on
   ``x' = (x - x0) * S / L``;
6. keypoints and the SfM camera get the same scale and offset;
7. when training, with probability ``flip_prob`` (0.5) the crop is mirrored:
   ``x -> S - x - 1``, keypoints permuted by the category's ``flip_permutation()``,
   ``R -> D R D`` with ``D = diag(-1, 1, 1)``, ``tx -> S - tx - 1``;
8. when training with ``roll`` > 0 (not in the release; off by default), the crop turns
   about its centre pixel ``c = (S - 1) / 2`` by an angle ``a ~ U(-roll, roll)`` degrees:
   ``p -> Q (p - c) + c`` with ``Q = [[cos a, -sin a], [sin a, cos a]]`` (x right, y down),
   for the image, the mask and the keypoints; the SfM camera follows exactly,
   ``R -> blockdiag(Q, 1) R`` and ``t -> Q (t - c) + c``, since the weak-perspective
   projection is linear in ``R`` and ``t``. The cached region is cut wide enough for the
   turned box's corners, so they show the image, not the white fill;
9. normalisation: keypoints ``x_n = 2 x / S - 1`` (same for y); the SfM scale times
   ``1/S + 1/S``; the translation ``2 t / S - 1``;
10. when training with ``color`` > 0 (not in the release; off by default), the image's
   brightness, contrast and saturation are each scaled by a factor ``U(1 - color,
   1 + color)`` (in that order; contrast about the crop's mean grey, saturation about each
   pixel's grey ``0.299 R + 0.587 G + 0.114 B``), then clipped to [0, 1]. Masks,
   keypoints and cameras do not change;
11. when training with ``occlude`` > 0 (not in the release; off by default), with that
   probability the crop gets one occluder: an axis-aligned rectangle of one random colour
   (each channel ``U(0, 1)``), its sides ``U(0.1, 0.4) S`` each, its centre anywhere in the
   crop (so it may be cut by the border), painted over the image after step 10. The mask,
   the keypoints (visible ones stay visible) and the camera do not change: the object is
   still there behind it, and the model is asked for all of it.

**SfM convention.** An SfM file's ``trans`` and ``scale`` are in 0-indexed pixels of the
original image: ``x_pix0 = scale * (rot @ X)[:2] + trans`` where ``x_pix0 = parts[:2] - 1``.
After the pipeline, ``cmr_cli.camera.project(X, sample.camera)`` lands on
``sample.keypoints[:, :2]`` (for a flipped sample, project the mirrored and permuted 3D
keypoints ``D X[perm]``).

Note: with this normalisation a mirror is ``x_n -> -x_n - 2/S`` (the release's), while
``cmr_cli.camera.flip_camera`` negates ``tx`` exactly; the two differ by ``2/S`` (under a
pixel). The dataset mirrors in pixels, so its samples are self-consistent.

**Cache.** Decoding a JPEG costs milliseconds; a crop from memory costs tens of
microseconds. The first time an image is needed (or in :meth:`CropDataset.build_cache`,
which uses threads), the region that any jittered square box can reach is cut out (white
/ 0 fill), resized with area averaging to about the crop resolution, and kept as uint8
(about ``4 * (1.2 S)^2`` bytes per image: 110 KB at 128 px, 450 KB at 256 px). A
sample is then one ``cv2.warpAffine`` of that region (the mirror is folded into the same
warp). ``cache_bytes`` bounds the memory; images beyond it are decoded each time.
With ``DataLoader(num_workers > 0)`` call :meth:`build_cache` first, so the forked
workers share the filled cache instead of each building its own.

**Masks.** From the annotation's full-image mask (``ImageAnnotation.mask``, so read the
file with ``with_masks=True``). An image without one is an error unless
``require_masks=False``, in which case its sample has an all-zero mask and
``has_mask=False`` (losses must skip it).

**Randomness.** Jitter, flip, roll, colour and the occluder come from a generator seeded by ``(seed, epoch, index)``:
the same seed and epoch give the same samples in any order and in any worker. Call
:meth:`CropDataset.set_epoch` once per epoch to get new augmentations (as with
``DistributedSampler``). ``seed=None`` draws one from torch's generator at construction,
so ``torch.manual_seed`` fixes it.
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import cv2
import numpy as np
import torch
from torch import Tensor

from ..camera import rotmat_to_quat
from ..errors import CmrError, DataError
from .annotations import ImageAnnotation, SfmAnnotations
from .category import CategorySpec, load_category
from .images import MAX_PIXELS, load_image, resolve_image_path

__all__ = ["CropSettings", "CropSample", "CropBatch", "CropDataset", "collate_crops", "crop_geometry"]

cv2.setNumThreads(1)  # per-sample warps are small; threads only add overhead


class CropSample(NamedTuple):
    """One crop.

    Attributes:
        image: ``(3, S, S)`` float32 RGB in [0, 1] (white outside the original image).
        mask: ``(S, S)`` float32 in [0, 1] (bilinear, so soft at the edges).
        keypoints: ``(K, 3)`` float32: x, y in normalised crop coordinates [-1, 1]
            (x right, y down) and visibility 0/1; invisible rows are all zero.
        camera: ``(7,)`` float32 SfM camera ``[s, tx, ty, qw, qx, qy, qz]`` in normalised
            crop coordinates; zeros when ``has_camera`` is False.
        has_camera: whether an SfM camera was given (and valid) for this image.
        has_mask: whether the annotation had a mask.
        index: the image's 0-based index in the annotation file.
        flipped: whether the crop was mirrored.
        box: ``(3,)`` float32 ``[x0, y0, L]``: the square crop box in 0-indexed original
            pixels (top-left pixel, side), before any mirror: an unflipped crop pixel
            ``x'`` is original ``x0 + x' * L / S``.
    """

    image: Tensor
    mask: Tensor
    keypoints: Tensor
    camera: Tensor
    has_camera: bool
    has_mask: bool
    index: int
    flipped: bool
    box: Tensor


class CropBatch(NamedTuple):
    """A batch of :class:`CropSample`: tensors stacked along a new first dimension B
    (``has_camera``, ``has_mask``, ``flipped``: ``(B,)`` bool; ``index``: ``(B,)`` int64)."""

    image: Tensor
    mask: Tensor
    keypoints: Tensor
    camera: Tensor
    has_camera: Tensor
    has_mask: Tensor
    index: Tensor
    flipped: Tensor
    box: Tensor

    def to(self, device, non_blocking: bool = False) -> "CropBatch":
        """The batch with every tensor on ``device``."""
        return CropBatch(*(t.to(device, non_blocking=non_blocking) for t in self))


def collate_crops(samples: Sequence[CropSample]) -> CropBatch:
    """Stack samples into a :class:`CropBatch` (use as ``DataLoader(collate_fn=...)``)."""
    if not samples:
        raise ValueError("cannot collate an empty batch")

    def stack(ts: list[Tensor]) -> Tensor:
        # numpy copies on one thread; torch.stack's intra-op threads stall on busy cores.
        if all(t.device.type == "cpu" and not t.requires_grad for t in ts):
            return torch.from_numpy(np.stack([t.numpy() for t in ts]))
        return torch.stack(ts)

    return CropBatch(
        image=stack([s.image for s in samples]),
        mask=stack([s.mask for s in samples]),
        keypoints=stack([s.keypoints for s in samples]),
        camera=stack([s.camera for s in samples]),
        has_camera=torch.from_numpy(np.array([bool(s.has_camera) for s in samples])),
        has_mask=torch.from_numpy(np.array([bool(s.has_mask) for s in samples])),
        index=torch.from_numpy(np.array([int(s.index) for s in samples], dtype=np.int64)),
        flipped=torch.from_numpy(np.array([bool(s.flipped) for s in samples])),
        box=stack([s.box for s in samples]),
    )


def crop_geometry(bbox0: np.ndarray, padding: float, jitter: float, u: np.ndarray | None = None
                  ) -> tuple[float, float, float]:
    """The square crop box ``(x0, y0, L)`` of steps 2-3 of the pipeline.

    Args:
        bbox0: ``(4,)`` 0-indexed inclusive bbox ``[x1, y1, x2, y2]``.
        padding: growth per side as a fraction of the box size (0.05).
        jitter: largest jitter per side, as a fraction of the box size (0.05).
        u: ``(4,)`` uniforms in [-1, 1] per side ``[x1, y1, x2, y2]`` (None: no jitter).

    Returns:
        the top-left pixel ``(x0, y0)`` (0-indexed, may be fractional or negative) and
        the side ``L`` in pixels; the box spans pixels ``x0 .. x0 + L - 1``.
    """
    x1, y1, x2, y2 = (float(v) for v in bbox0)
    bw, bh = x2 - x1 + 1.0, y2 - y1 + 1.0
    if u is None:
        u = np.zeros(4)
    x1 -= padding * bw + jitter * bw * float(u[0])
    y1 -= padding * bh + jitter * bh * float(u[1])
    x2 += padding * bw + jitter * bw * float(u[2])
    y2 += padding * bh + jitter * bh * float(u[3])
    side = max(x2 - x1 + 1.0, y2 - y1 + 1.0, 1.0)
    cx, cy = (x1 + x2) / 2.0, (y1 + y2) / 2.0
    return cx - (side - 1.0) / 2.0, cy - (side - 1.0) / 2.0, side


class _Entry(NamedTuple):
    """A cached region: ``image`` (h, w, 3) uint8 and ``mask`` (h, w) uint8 0..255 (or
    None) of the original pixels ``[ox, ox + sw) x [oy, oy + sh)``; cache pixel ``u``
    shows original pixel ``ox + (u + 0.5) / fx - 0.5``."""

    image: np.ndarray
    mask: np.ndarray | None
    ox: int
    oy: int
    fx: float
    fy: float
    sw: int
    sh: int

    @property
    def nbytes(self) -> int:
        return self.image.nbytes + (0 if self.mask is None else self.mask.nbytes)


_D = np.diag([-1.0, 1.0, 1.0])


def _roll_reach(roll_deg: float) -> float:
    """Half-extent of a square turned by up to ``roll_deg`` (<= 45) over half its side."""
    a = math.radians(min(abs(roll_deg), 45.0))
    return math.cos(a) + math.sin(a)


def _color_jitter(image: np.ndarray, factors: np.ndarray) -> None:
    """Scale ``image`` ``(3, S, S)`` float32 in [0, 1] in place by the brightness,
    contrast and saturation ``factors`` ``(3,)`` (step 10 of the module doc)."""
    b, c, s = (np.float32(f) for f in factors)
    image *= b
    image -= (mean := np.float32(image.mean()))
    image *= c
    image += mean
    grey = np.tensordot(np.array([0.299, 0.587, 0.114], np.float32), image, axes=1)[None]
    image -= grey
    image *= s
    image += grey
    np.clip(image, 0.0, 1.0, out=image)


def _occluder_box(S: int, u: np.ndarray) -> tuple[int, int, int, int]:
    """Pixel bounds ``[x1, x2) x [y1, y2)`` of step 11's occluder in an ``S x S`` crop, from
    four uniforms in [0, 1): centre x, centre y, width, height (sides ``(0.1 + 0.3 u) S``),
    clipped to the crop; at least one pixel."""
    cx, cy = u[0] * S, u[1] * S
    w, h = (0.1 + 0.3 * u[2]) * S, (0.1 + 0.3 * u[3]) * S
    x1, y1 = max(0, int(round(cx - w / 2))), max(0, int(round(cy - h / 2)))
    x2, y2 = min(S, max(x1 + 1, int(round(cx + w / 2)))), min(S, max(y1 + 1, int(round(cy + h / 2))))
    return min(x1, S - 1), min(y1, S - 1), x2, y2


def _roll_quat(q: np.ndarray, a: float) -> np.ndarray:
    """The quaternion ``[w, x, y, z]`` of ``Rz(a) R(q)``: a turn by ``a`` radians about the
    camera's z axis (x right, y down, so positive ``a`` turns the image clockwise on
    screen) after ``q``."""
    h = a / 2.0
    w1, z1 = math.cos(h), math.sin(h)
    w, x, y, z = (float(v) for v in q)
    return np.array([w1 * w - z1 * z, w1 * x - z1 * y, w1 * y + z1 * x, w1 * z + z1 * w])


@dataclass(frozen=True)
class CropSettings:
    """How :class:`CropDataset` cuts its crops (steps 2, 5 and 7 of the module doc).

    Attributes:
        crop_size: the crop side S in pixels.
        train: jitter and random mirror on (the release's training mode).
        padding, jitter, flip_prob: the pipeline's parameters (0.05, 0.05, 0.5).
        seed: base seed for jitter and flip (None: drawn from torch's generator when the
            dataset is built).
        roll: largest in-plane turn of a training crop, in degrees (step 8; 0: none, the
            release's pipeline; at most 45).
        color: largest relative change of a training crop's brightness, contrast and
            saturation (step 10; 0: none, the release's pipeline; below 1).
        occlude: probability that a training crop gets one occluding rectangle (step 11;
            0: never, the release's pipeline; at most 1).
    """

    crop_size: int = 256
    train: bool = False
    padding: float = 0.05
    jitter: float = 0.05
    flip_prob: float = 0.5
    seed: int | None = None
    roll: float = 0.0
    color: float = 0.0
    occlude: float = 0.0


_CROP_FIELDS = tuple(f.name for f in fields(CropSettings))


class CropDataset(torch.utils.data.Dataset):
    """Square crops of annotated images, with keypoints and SfM cameras to match.

    Args:
        records: the image annotations in file order (entries not in ``indices`` may be
            ``None``, as :func:`~cmr_cli.data.validate.validate_file` returns them).
        images_dir: the folder ``rel_path`` is relative to.
        category: :class:`CategorySpec`, built-in name or JSON path (for K and the mirror
            permutation).
        indices: which images to serve (0-based file indices, e.g. a validation result's
            ``good``); default all. ``dataset[pos]`` serves image ``indices[pos]``.
        sfm: SfM cameras for *all* records (same length and order), or None.
        crop: the :class:`CropSettings` (default ``CropSettings()``).
        **crop_fields: instead of ``crop``, its fields as keywords (``crop_size=64,
            train=True, ...``).
        cache: keep decoded regions in memory.
        cache_bytes: memory bound of the cache (None: unbounded).
        require_masks: an image without a mask is an error (else zeros, ``has_mask=False``).
        max_pixels: decompression-bomb bound passed to :func:`load_image`.
        cache_oversample: cache resolution relative to the crop's at the nominal
            (unjittered) box, capped at the image's own (1.0: about S pixels across the box).
        annotation_path: the annotation file, named in errors found here.

    Raises:
        CmrError / DataError naming the image when an index, keypoint count, mask or
        SfM camera is unusable (here), or when an image fails to load (when first used).
    """

    def __init__(self, records: Sequence[ImageAnnotation | None], images_dir: str | os.PathLike,
                 category: CategorySpec | str | os.PathLike, *, indices: Sequence[int] | None = None,
                 sfm: SfmAnnotations | None = None, crop: CropSettings | None = None, cache: bool = True,
                 cache_bytes: int | None = 4 << 30, require_masks: bool = True, max_pixels: int = MAX_PIXELS,
                 cache_oversample: float = 1.0, annotation_path: str | os.PathLike | None = None, **crop_fields):
        if crop_fields:
            unknown = [k for k in crop_fields if k not in _CROP_FIELDS]
            if unknown:
                raise TypeError(f"CropDataset() got an unexpected keyword argument {unknown[0]!r}")
            if crop is not None:
                raise TypeError("CropDataset() takes crop or its fields as keywords, not both")
            crop = CropSettings(**crop_fields)
        self.crop = crop = crop or CropSettings()
        crop_size, train, padding, jitter, flip_prob, seed, roll, color, occlude = (getattr(crop, k)
                                                                                   for k in _CROP_FIELDS)
        self.records = records
        src = annotation_path
        self.images_dir = Path(images_dir)
        self.spec = load_category(category)
        self.crop_size = int(crop_size)
        if self.crop_size < 2:
            raise CmrError(f"crop size must be at least 2 pixels, got {crop_size}")
        self.train = bool(train)
        self.padding, self.jitter, self.flip_prob = float(padding), float(jitter), float(flip_prob)
        self.roll, self.color, self.occlude = float(roll), float(color), float(occlude)
        if not (0 <= self.jitter < 0.5 and self.padding > -0.25 and 0 <= self.flip_prob <= 1
                and 0 <= self.roll <= 45 and 0 <= self.color < 1 and 0 <= self.occlude <= 1):
            raise CmrError(f"bad crop parameters: padding {padding}, jitter {jitter}, flip_prob {flip_prob}, "
                           f"roll {roll} (0 to 45 degrees), color {color} (0 to below 1), occlude {occlude} (0 to 1)")
        self.seed = int(torch.randint(0, 2**31 - 1, (1,)).item()) if seed is None else int(seed)
        self.epoch = 0
        self.use_cache = bool(cache)
        self.cache_bytes = cache_bytes
        self.cache_oversample = float(cache_oversample)
        self.require_masks = bool(require_masks)
        self.max_pixels = max_pixels
        n = len(records)
        self.indices = np.arange(n, dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64).ravel()
        if self.indices.size and (self.indices.min() < 0 or self.indices.max() >= n):
            bad = int(self.indices[(self.indices < 0) | (self.indices >= n)][0])
            raise CmrError(f"image index {bad} is out of range for {n} annotations")
        K = self.spec.num_keypoints
        self._perm = self.spec.flip_permutation()
        self._bbox0 = np.zeros((n, 4))
        self._kp0: dict[int, np.ndarray] = {}
        for i in self.indices.tolist():
            rec = records[i]
            if rec is None:
                raise DataError("is not a usable annotation (malformed); leave it out of indices", src, i)
            if rec.num_keypoints != K:
                raise DataError(f"has {rec.num_keypoints} keypoints but the category {self.spec.name!r} has {K}",
                                src, i, rec.rel_path)
            if rec.mask is None and self.require_masks:
                raise DataError("has no mask: make masks from the boxes and keypoints with `cmr masks "
                                "ANNOTATIONS.mat --images DIR -o WITH_MASKS.mat`, or train without them "
                                "(`cmr train --allow-missing-masks`)", src, i, rec.rel_path)
            self._bbox0[i] = rec.bbox0()
            self._kp0[i] = rec.keypoints0()

        # SfM cameras, as quaternions of R and of D R D.
        self.sfm = sfm
        self._has_cam = np.zeros(n, dtype=bool)
        if sfm is not None:
            if len(sfm) != n:
                raise CmrError(f"the SfM file has {len(sfm)} cameras but there are {n} annotations")
            rot = np.asarray(sfm.rot, dtype=np.float64)
            valid = np.ones(n, dtype=bool) if sfm.valid is None else np.asarray(sfm.valid, dtype=bool)
            for i in self.indices.tolist():
                if not valid[i]:
                    continue
                R = rot[i]
                if (not np.all(np.isfinite(R)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-3
                        or np.linalg.det(R) < 0):
                    raise DataError("SfM 'rot' is not a rotation matrix", src, i, records[i].rel_path)
                if not (np.isfinite(sfm.scale[i]) and sfm.scale[i] > 0 and np.all(np.isfinite(sfm.trans[i]))):
                    raise DataError("SfM 'scale' must be positive and 'trans' finite", src, i,
                                    records[i].rel_path)
            self._has_cam = valid.copy()
            rt = torch.from_numpy(rot)
            self._quat = rotmat_to_quat(rt).numpy()
            self._quat_flip = rotmat_to_quat(torch.from_numpy(_D @ rot @ _D)).numpy()
            self._sfm_scale = np.asarray(sfm.scale, dtype=np.float64)
            self._sfm_trans = np.asarray(sfm.trans, dtype=np.float64).reshape(n, 2)

        self._cache: dict[int, _Entry] = {}
        self._cache_used = 0
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ bookkeeping

    def __len__(self) -> int:
        return int(self.indices.size)

    def set_epoch(self, epoch: int) -> None:
        """Select the jitter and flip draws of ``epoch`` (call once per training epoch)."""
        self.epoch = int(epoch)

    def cache_info(self) -> tuple[int, int]:
        """``(entries, bytes)`` currently in the cache."""
        return len(self._cache), self._cache_used

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()
            self._cache_used = 0

    def build_cache(self, num_threads: int | None = None, progress: Callable[[int], None] | None = None) -> None:
        """Decode and cache every image (threads; call before forking DataLoader workers).

        Args:
            num_threads: decoding threads (default ``min(8, cpu_count)``).
            progress: called with 1 after each image.
        """
        if not self.use_cache:
            return
        todo = [i for i in dict.fromkeys(self.indices.tolist()) if i not in self._cache]
        threads = num_threads or min(8, os.cpu_count() or 1)

        def one(i):
            self._entry(i)
            if progress:
                progress(1)

        if threads <= 1:
            for i in todo:
                one(i)
            return
        with ThreadPoolExecutor(max_workers=threads) as pool:
            for _ in pool.map(one, todo):
                pass

    # ------------------------------------------------------------------ decoding

    def _region(self, i: int) -> tuple[int, int, int, int, float]:
        """Integer region ``[ox, ox + w) x [oy, oy + h)`` any jittered box can reach, and the
        cache scale ``c`` (<= 1)."""
        x1, y1, x2, y2 = self._bbox0[i]
        bw, bh = x2 - x1 + 1.0, y2 - y1 + 1.0
        S = self.crop_size
        jit = self.jitter if self.train else 0.0
        m = self.padding + jit
        side_max = max(bw * (1 + 2 * m), bh * (1 + 2 * m), 1.0)
        side_nom = max(bw * (1 + 2 * self.padding), bh * (1 + 2 * self.padding), 1.0)
        c = min(1.0, self.cache_oversample * S / side_nom)
        margin = 2.0 + 2.0 / c
        cx, cy = (x1 + x2) / 2.0, (y1 + y2) / 2.0
        half = side_max / 2.0 * _roll_reach(self.roll if self.train else 0.0)
        rx = half + jit * bw + margin
        ry = half + jit * bh + margin
        ox, oy = math.floor(cx - rx), math.floor(cy - ry)
        w, h = math.ceil(cx + rx) + 1 - ox, math.ceil(cy + ry) + 1 - oy
        return ox, oy, w, h, c

    def _decode(self, i: int, region: tuple[int, int, int, int, float] | None = None) -> _Entry:
        rec = self.records[i]
        rel = rec.rel_path
        path = resolve_image_path(self.images_dir, rel, i)
        img = load_image(path, i, rel, self.max_pixels)
        H, W = img.shape[:2]
        mask = rec.mask
        if mask is not None and mask.shape != (H, W):
            raise DataError(f"mask is {mask.shape[1]} x {mask.shape[0]} (W x H) but the image is {W} x {H}",
                            path, i, rel)
        ox, oy, w, h, c = self._region(i) if region is None else region
        out = np.full((h, w, 3), 255, dtype=np.uint8)
        mout = np.zeros((h, w), dtype=np.uint8) if mask is not None else None
        sx0, sy0 = max(ox, 0), max(oy, 0)
        sx1, sy1 = min(ox + w, W), min(oy + h, H)
        if sx1 > sx0 and sy1 > sy0:
            out[sy0 - oy:sy1 - oy, sx0 - ox:sx1 - ox] = img[sy0:sy1, sx0:sx1]
            if mout is not None:
                mout[sy0 - oy:sy1 - oy, sx0 - ox:sx1 - ox] = np.where(mask[sy0:sy1, sx0:sx1] > 0, np.uint8(255), np.uint8(0))
        fx = fy = 1.0
        if c < 1.0:
            nw, nh = max(1, round(w * c)), max(1, round(h * c))
            fx, fy = nw / w, nh / h
            out = cv2.resize(out, (nw, nh), interpolation=cv2.INTER_AREA)
            if mout is not None:
                mout = cv2.resize(mout, (nw, nh), interpolation=cv2.INTER_AREA)
        elif mout is not None:
            mout = mout.copy()
        return _Entry(out, mout, ox, oy, fx, fy, w, h)

    def _entry(self, i: int) -> _Entry:
        e = self._cache.get(i)
        if e is not None:
            return e
        e = self._decode(i)
        if self.use_cache:
            with self._lock:
                if i not in self._cache and (self.cache_bytes is None
                                             or self._cache_used + e.nbytes <= self.cache_bytes):
                    self._cache[i] = e
                    self._cache_used += e.nbytes
        return e

    @staticmethod
    def _covers(e: _Entry, x0: float, y0: float, side: float, reach: float = 1.0) -> bool:
        """Whether the cached region holds every source pixel the crop box samples
        (``reach``: the box's half-extent over half its side, > 1 when turned)."""
        pad = 1.0 + 1.0 / min(e.fx, e.fy)
        grow = side * (reach - 1.0) / 2.0 + pad
        return (x0 - grow >= e.ox and y0 - grow >= e.oy and x0 + side + grow <= e.ox + e.sw
                and y0 + side + grow <= e.oy + e.sh)

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_lock", None)  # for spawned DataLoader workers
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ samples

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng([self.seed & 0xFFFFFFFF, self.epoch & 0xFFFFFFFF, i])

    def __getitem__(self, pos: int) -> CropSample:
        pos = int(pos)
        if pos < 0:
            pos += len(self)
        if not 0 <= pos < len(self):
            raise IndexError(f"position {pos} out of range for {len(self)} crops")
        return self.sample(int(self.indices[pos]))

    def sample(self, index: int, *, flip: bool | None = None, jitter: np.ndarray | None = None,
               roll: float | None = None) -> CropSample:
        """The crop of image ``index`` (a file index, not a position).

        Args:
            flip: force the mirror on or off (None: random when training, off otherwise).
            jitter: ``(4,)`` uniforms in [-1, 1] for the sides ``[x1, y1, x2, y2]``, times
                the dataset's ``jitter`` (None: random when training, zero otherwise).
            roll: the in-plane turn in degrees (step 8; None: ``U(-roll, roll)`` of the
                settings when training, 0 otherwise).

        The colour jitter and the occluder (steps 10 and 11) are drawn only when one of the
        three is left random: a sample with all three given is fully determined by them.
        """
        i = int(index)
        S = self.crop_size
        col = occ = None
        if flip is None or jitter is None or roll is None:
            rng = self._rng(i)
            u = rng.uniform(-1.0, 1.0, size=4)
            f = bool(rng.random() < self.flip_prob)
            r = float(rng.uniform(-1.0, 1.0)) * self.roll  # drawn after: the earlier draws are unchanged
            col = rng.uniform(1.0 - self.color, 1.0 + self.color, size=3) if (self.train and self.color > 0) else None
            if self.train and self.occlude > 0:  # drawn last: the draws above are those without it
                d = rng.random(8)
                occ = _occluder_box(S, d[1:5]) + (d[5:8],) if d[0] < self.occlude else None
            if jitter is None:
                jitter = u if self.train else None
            if flip is None:
                flip = f if self.train else False
            if roll is None:
                roll = r if self.train else 0.0
        roll = float(roll)
        if abs(roll) > 45:
            raise CmrError(f"roll must be within 45 degrees, got {roll}")
        x0, y0, side = crop_geometry(self._bbox0[i], self.padding, self.jitter, jitter)
        scale = S / side
        reach = _roll_reach(roll)
        e = self._entry(i)
        if not self._covers(e, x0, y0, side, reach):
            # An explicit jitter or turn beyond what the cache was cut for: decode this box alone.
            c = min(1.0, max(e.fx, e.fy))
            m = 2.0 + 2.0 / c + side * (reach - 1.0) / 2.0
            ox, oy = math.floor(x0 - m), math.floor(y0 - m)
            e = self._decode(i, (ox, oy, math.ceil(x0 + side + m) + 1 - ox, math.ceil(y0 + side + m) + 1 - oy, c))

        # Affine from cache pixels to crop pixels (mirror and turn folded in).
        ax, ay = scale / e.fx, scale / e.fy
        bx = scale * (e.ox + 0.5 / e.fx - 0.5 - x0)
        by = scale * (e.oy + 0.5 / e.fy - 0.5 - y0)
        if flip:
            M = np.array([[-ax, 0.0, S - 1.0 - bx], [0.0, ay, by]])
        else:
            M = np.array([[ax, 0.0, bx], [0.0, ay, by]])
        turn = None  # crop pixels (..., 2) -> turned about the centre pixel (step 8)
        if roll != 0.0:
            a = math.radians(roll)
            Q = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            ctr = (S - 1.0) / 2.0
            turn = lambda p: (p - ctr) @ Q.T + ctr  # noqa: E731
            M = np.concatenate([Q @ M[:, :2], turn(M[:, 2])[:, None]], axis=1)
        img = cv2.warpAffine(e.image, M, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=(255, 255, 255))
        # uint8 -> float32 in numpy: single-threaded and predictable (torch's intra-op
        # threads cost more than they save on tensors this small, worse on busy cores).
        image = np.empty((3, S, S), np.float32)
        np.divide(img.transpose(2, 0, 1), np.float32(255.0), out=image)
        if col is not None:
            _color_jitter(image, col)
        if occ is not None:
            x1, y1, x2, y2, rgb = occ
            image[:, y1:y2, x1:x2] = rgb.astype(np.float32)[:, None, None]
        mask = np.zeros((S, S), np.float32)
        if e.mask is not None:
            m = cv2.warpAffine(e.mask, M, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0)
            np.divide(m, np.float32(255.0), out=mask)

        # Keypoints: crop, scale, mirror, normalise.
        kp = self._kp0[i].copy()
        vis = kp[:, 2] > 0
        kp[:, 0] = (kp[:, 0] - x0) * scale
        kp[:, 1] = (kp[:, 1] - y0) * scale
        if flip:
            kp[:, 0] = S - kp[:, 0] - 1.0
            kp = kp[self._perm]
            vis = vis[self._perm]
        if turn is not None:
            kp[:, :2] = turn(kp[:, :2])
        kp[:, :2] = 2.0 * kp[:, :2] / S - 1.0
        kp[~vis] = 0.0
        kp[vis, 2] = 1.0

        # SfM camera: the same scale and offset, mirror, normalise.
        cam = np.zeros(7)
        has_cam = bool(self._has_cam[i])
        if has_cam:
            s = self._sfm_scale[i] * scale
            tx = (self._sfm_trans[i, 0] - x0) * scale
            ty = (self._sfm_trans[i, 1] - y0) * scale
            q = self._quat[i]
            if flip:
                tx = S - tx - 1.0
                q = self._quat_flip[i]
            if turn is not None:
                tx, ty = turn(np.array([tx, ty]))
                q = _roll_quat(q, math.radians(roll))
            cam[0] = s * (1.0 / S + 1.0 / S)
            cam[1] = 2.0 * tx / S - 1.0
            cam[2] = 2.0 * ty / S - 1.0
            cam[3:] = q
        return CropSample(torch.from_numpy(image), torch.from_numpy(mask), torch.from_numpy(kp.astype(np.float32)),
                          torch.from_numpy(cam.astype(np.float32)), has_cam, e.mask is not None, i, bool(flip),
                          torch.from_numpy(np.array([x0, y0, side], dtype=np.float32)))
