"""The release's annotation files: CUB-layout image annotations and SfM cameras.

Image annotations (``train_cub_cleaned.mat`` ...): a MATLAB struct array ``images`` whose
elements have ``rel_path``, ``bbox.x1 .y1 .x2 .y2`` (1-indexed, inclusive), ``parts``
(3 x K: x, y, visibility; 1-indexed pixels, invisible keypoints at x = y = 0), ``mask``
(H x W 0/1, full image), ``id``, ``class_id``, ``width``, ``height``, ``train``, ``test``.

SfM annotations (``anno_train.mat`` ...): a struct array ``sfm_anno`` with ``rot`` (3 x 3),
``scale`` (pixels) and ``trans`` (2, pixels, original-image coordinates), one element per
image in the same order, plus ``S`` (3 x K mean shape) and ``conv_tri`` (1-indexed
triangles) in the train / testval files. Ours add ``error`` (reprojection error as a
fraction of the bbox size) and ``valid`` per element; the release's reader ignores them.

Both are read the way the release reads them, ``loadmat(p, struct_as_record=False,
squeeze_me=True)``, and written so that that call reads ours. In memory, everything
is kept in the file's own convention (1-indexed pixels); :class:`ImageAnnotation` offers
0-based views.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CmrError, DataError
from ..utils import atomic_path
from .matcheck import MAX_MAT_BYTES, check_mat_structure

__all__ = ["ImageAnnotation", "SfmAnnotations", "read_annotations", "write_annotations",
           "read_sfm", "write_sfm", "load_mat", "check_mat_structure", "read_images_array", "parse_image"]


@dataclass
class ImageAnnotation:
    """One element of the ``images`` struct array, in the file's conventions.

    Attributes:
        rel_path: image path relative to the images folder (``/`` separated).
        bbox: ``(4,)`` float64 ``[x1, y1, x2, y2]``, 1-indexed, inclusive.
        parts: ``(3, K)`` float64 rows x, y, visibility; 1-indexed; invisible = (0, 0, 0).
        mask: ``(H, W)`` uint8 0/1 full-image mask, or ``None`` when the file has none.
        width, height: image size in pixels (0 when unknown).
        id, class_id, train, test: the release's bookkeeping fields.
        mask_shape: ``(H, W)`` of the file's mask even when it was read without masks
            (``with_masks=False``); ``None`` when the file has no mask. Not written.
    """

    rel_path: str
    bbox: np.ndarray
    parts: np.ndarray
    mask: np.ndarray | None = None
    width: int = 0
    height: int = 0
    id: int = 0
    class_id: int = 0
    train: int = 1
    test: int = 0
    mask_shape: tuple[int, int] | None = None

    def __post_init__(self):
        if self.mask_shape is None and self.mask is not None:
            self.mask_shape = (int(self.mask.shape[0]), int(self.mask.shape[1]))

    @property
    def num_keypoints(self) -> int:
        return int(self.parts.shape[1])

    @property
    def visible(self) -> np.ndarray:
        """``(K,)`` bool visibility."""
        return self.parts[2] > 0

    def keypoints0(self) -> np.ndarray:
        """``(K, 3)`` keypoints with 0-indexed pixel x, y and visibility (invisible: 0,0,0)."""
        kp = self.parts.T.astype(np.float64).copy()
        vis = kp[:, 2] > 0
        kp[vis, :2] -= 1.0
        kp[~vis] = 0.0
        return kp

    def bbox0(self) -> np.ndarray:
        """``(4,)`` 0-indexed bbox ``[x1, y1, x2, y2]`` (still inclusive)."""
        return self.bbox.astype(np.float64) - 1.0


@dataclass
class SfmAnnotations:
    """SfM cameras for N images and (optionally) the mean keypoint shape.

    Attributes:
        rot: ``(N, 3, 3)`` rotations (canonical frame -> camera).
        scale: ``(N,)`` scales in original-image pixels.
        trans: ``(N, 2)`` translations in original-image pixels (the release's convention).
        S: ``(3, K)`` mean keypoint shape, or ``None``.
        conv_tri: ``(T, 3)`` **0-based** triangles of the hull of ``S`` (stored 1-based).
        error: ``(N,)`` reprojection error as a fraction of the bbox size (NaN if unknown).
        valid: ``(N,)`` bool; False for images whose camera could not be fixed.
    """

    rot: np.ndarray
    scale: np.ndarray
    trans: np.ndarray
    S: np.ndarray | None = None
    conv_tri: np.ndarray | None = None
    error: np.ndarray | None = None
    valid: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rot.shape[0])


def load_mat(path: str | os.PathLike, what: str = "MATLAB file") -> dict:
    """``loadmat(path, struct_as_record=False, squeeze_me=True)`` with clear errors.

    The file is checked first (:func:`~cmr_cli.data.matcheck.check_mat_structure`): only
    MATLAB v5/v7 files whose every element is well formed reach scipy's reader, whose
    compiled part crashes the process on some malformed files (found by fuzzing), and a
    file that would expand to more than :data:`MAX_MAT_BYTES` is refused before it is
    decompressed into memory.
    """
    p = Path(path)
    if p.is_dir():
        raise CmrError(f"is a folder, not {'an' if what[:1] in 'aeiou' else 'a'} {what}", p)
    if not p.is_file():
        raise CmrError(f"no such {what}", p)
    size = p.stat().st_size
    if size > MAX_MAT_BYTES:
        raise CmrError(f"{what} is {size / 2**30:.1f} GiB, larger than the {MAX_MAT_BYTES >> 30} GiB limit", p)
    check_mat_structure(p, what, MAX_MAT_BYTES)
    import scipy.io  # here, not at the top: 0.3 s of a `cmr predict` that reads no .mat file

    try:
        with warnings.catch_warnings():  # scipy warns about odd headers; the errors below say what is wrong
            warnings.simplefilter("ignore")
            return scipy.io.loadmat(str(p), struct_as_record=False, squeeze_me=True)
    except MemoryError as e:
        raise CmrError(f"{what} is too large to load", p) from e
    except Exception as e:  # scipy raises many types on corrupt files
        raise CmrError(f"cannot read {what}: corrupt or not a MATLAB .mat file ({type(e).__name__}: {e})", p) from e


def _as_list(x) -> list:
    if isinstance(x, np.ndarray):
        return list(x.ravel())
    return [x]


def _get(el, name: str, path, i: int, rel: str | None = None, prefix: str = ""):
    if not hasattr(el, name):
        raise DataError(f"missing field '{prefix}{name}'", path, i, rel)
    return getattr(el, name)


def _num(x, name: str, path, i: int, rel: str | None) -> float:
    try:
        a = np.asarray(x, dtype=np.float64).ravel()
    except (TypeError, ValueError) as e:
        raise DataError(f"field '{name}' is not a number", path, i, rel) from e
    if a.size != 1 or not np.isfinite(a[0]):
        raise DataError(f"field '{name}' must be one finite number", path, i, rel)
    return float(a[0])


def _opt_num(x, name: str, path, i: int) -> float:
    """An optional per-camera number (``error``, ``valid``): one number, NaN allowed."""
    try:
        a = np.asarray(x, dtype=np.float64).ravel()
    except (TypeError, ValueError) as e:
        raise DataError(f"field '{name}' is not a number", path, i) from e
    if a.size != 1:
        raise DataError(f"field '{name}' must be one number", path, i)
    return float(a[0])


def read_annotations(path: str | os.PathLike, num_keypoints: int | None = None,
                     with_masks: bool = True) -> list[ImageAnnotation]:
    """Read a CUB-layout ``images`` struct array.

    Args:
        path: the ``.mat`` file.
        num_keypoints: when given, every image must have exactly this many keypoints.
        with_masks: keep the full-image masks (they dominate memory for large files).

    Raises:
        CmrError / DataError naming the file and the image index on any malformed entry.
    """
    els = read_images_array(path)
    return [parse_image(el, path, i, num_keypoints, with_masks) for i, el in enumerate(els)]


def read_images_array(path: str | os.PathLike) -> list:
    """The raw elements of a file's ``images`` struct array (``mat_struct`` objects), as the
    release's reader sees them; parse each with :func:`parse_image`."""
    data = load_mat(path, "annotation file")
    if "images" not in data:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise CmrError(f"no 'images' struct array in the file (it has: {', '.join(keys) or 'nothing'})", path)
    els = _as_list(data["images"])
    if not els:
        raise CmrError("the 'images' array is empty", path)
    return els


def parse_image(el, path, i: int, num_keypoints: int | None = None,
                with_masks: bool = True) -> ImageAnnotation:
    """One element of the ``images`` array as an :class:`ImageAnnotation`.

    Raises:
        DataError naming ``path``, the index ``i`` and (once known) the ``rel_path``.
    """
    if not hasattr(el, "_fieldnames"):
        raise DataError("is not a struct", path, i)
    rel = _get(el, "rel_path", path, i)
    if not isinstance(rel, str) or not rel:
        raise DataError("field 'rel_path' must be a non-empty string", path, i)
    rel = rel.replace("\\", "/")
    bb = _get(el, "bbox", path, i, rel)
    bbox = np.array([_num(_get(bb, k, path, i, rel, "bbox."), f"bbox.{k}", path, i, rel)
                     for k in ("x1", "y1", "x2", "y2")])
    if bbox[2] < bbox[0] or bbox[3] < bbox[1]:
        raise DataError(f"bbox {bbox.tolist()} has x2 < x1 or y2 < y1", path, i, rel)
    try:
        parts = np.asarray(_get(el, "parts", path, i, rel), dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DataError("field 'parts' is not numeric", path, i, rel) from e
    if parts.ndim == 1 and parts.size == 3:
        parts = parts.reshape(3, 1)
    if parts.ndim != 2 or parts.shape[0] != 3:
        raise DataError(f"field 'parts' must be 3 x K, got shape {parts.shape}", path, i, rel)
    if not np.all(np.isfinite(parts)):
        raise DataError("field 'parts' has NaN or infinite values", path, i, rel)
    if num_keypoints is not None and parts.shape[1] != num_keypoints:
        raise DataError(f"has {parts.shape[1]} keypoints but the category has {num_keypoints}", path, i, rel)
    mask = None
    mask_shape = None
    if hasattr(el, "mask"):
        m = np.asarray(el.mask)
        if m.size:
            if m.ndim != 2:
                raise DataError(f"field 'mask' must be H x W, got shape {m.shape}", path, i, rel)
            if m.dtype.kind not in "biuf":
                raise DataError(f"field 'mask' must be numeric, got {m.dtype.kind!r} values", path, i, rel)
            mask_shape = (int(m.shape[0]), int(m.shape[1]))
            if with_masks:
                mask = (m > 0).astype(np.uint8)
    rec = ImageAnnotation(rel_path=rel, bbox=bbox, parts=parts, mask=mask, mask_shape=mask_shape)
    for k in ("width", "height", "id", "class_id", "train", "test"):
        if hasattr(el, k):
            v = np.asarray(getattr(el, k)).ravel()
            if v.size == 1:
                try:
                    setattr(rec, k, int(v[0]))
                except (TypeError, ValueError, OverflowError):
                    raise DataError(f"field '{k}' is not a number", path, i, rel) from None
    return rec


def _struct_array(rows: list[dict], fields: list[str]) -> np.ndarray:
    arr = np.empty((1, len(rows)), dtype=[(f, object) for f in fields])
    for i, r in enumerate(rows):
        for f in fields:
            arr[0, i][f] = r[f]
    return arr


def write_annotations(path: str | os.PathLike, records: list[ImageAnnotation]) -> None:
    """Write ``records`` as the release's ``images`` struct array (atomically)."""
    fields = ["rel_path", "bbox", "parts", "mask", "id", "class_id", "width", "height", "train", "test"]
    rows = []
    for r in records:
        bbox = {k: float(v) for k, v in zip(("x1", "y1", "x2", "y2"), np.asarray(r.bbox, dtype=np.float64))}
        rows.append({
            "rel_path": str(r.rel_path),
            "bbox": bbox,
            "parts": np.asarray(r.parts, dtype=np.float64).reshape(3, -1),
            "mask": np.zeros((0, 0), np.uint8) if r.mask is None else np.asarray(r.mask, dtype=np.uint8),
            "id": float(r.id), "class_id": float(r.class_id),
            "width": float(r.width), "height": float(r.height),
            "train": float(r.train), "test": float(r.test),
        })
    import scipy.io

    with atomic_path(path) as tmp:
        scipy.io.savemat(str(tmp), {"images": _struct_array(rows, fields)}, do_compression=True,
                         oned_as="column")


def read_sfm(path: str | os.PathLike, num_images: int | None = None) -> SfmAnnotations:
    """Read an SfM ``.mat`` (``sfm_anno`` and optional ``S``, ``conv_tri``).

    Args:
        num_images: when given, the file must hold exactly this many cameras.
    """
    data = load_mat(path, "SfM file")
    if "sfm_anno" not in data:
        raise CmrError("no 'sfm_anno' struct array in the file", path)
    els = _as_list(data["sfm_anno"])
    n = len(els)
    if num_images is not None and n != num_images:
        raise CmrError(f"has {n} cameras but the annotation file has {num_images} images", path)
    rot = np.zeros((n, 3, 3))
    scale = np.zeros(n)
    trans = np.zeros((n, 2))
    error = np.full(n, np.nan)
    valid = np.ones(n, dtype=bool)
    for i, el in enumerate(els):
        try:
            r = np.asarray(_get(el, "rot", path, i), dtype=np.float64)
            t = np.asarray(_get(el, "trans", path, i), dtype=np.float64).ravel()
            s = _num(_get(el, "scale", path, i), "scale", path, i, None)
        except (TypeError, ValueError) as e:
            raise DataError("camera fields are not numeric", path, i) from e
        if r.shape != (3, 3) or t.size != 2:
            raise DataError(f"camera must have rot 3 x 3 and trans of 2 values, got {r.shape} and {t.size}", path, i)
        rot[i], scale[i], trans[i] = r, s, t
        if hasattr(el, "error"):
            error[i] = _opt_num(el.error, "error", path, i)
        if hasattr(el, "valid"):
            valid[i] = bool(_opt_num(el.valid, "valid", path, i))
    S = conv = None
    if "S" in data:
        try:
            S = np.asarray(data["S"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise CmrError("'S' is not numeric", path) from e
        if S.ndim != 2 or S.shape[0] != 3:
            raise CmrError(f"'S' must be 3 x K, got shape {S.shape}", path)
    if "conv_tri" in data:
        try:
            c = np.asarray(data["conv_tri"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise CmrError("'conv_tri' is not numeric", path) from e
        if c.size:
            if c.size % 3 or not np.all(np.isfinite(c)) or np.any(c != np.round(c)):
                raise CmrError("'conv_tri' must be T x 3 whole 1-based keypoint indices", path)
            conv = c.reshape(-1, 3).astype(np.int64) - 1
            if S is not None and (conv.min() < 0 or conv.max() >= S.shape[1]):
                raise CmrError("'conv_tri' indexes keypoints outside S", path)
    return SfmAnnotations(rot, scale, trans, S, conv, error, valid)


def write_sfm(path: str | os.PathLike, sfm: SfmAnnotations) -> None:
    """Write ``sfm`` in the release's layout (atomically); ``conv_tri`` is stored 1-based."""
    n = len(sfm)
    err = sfm.error if sfm.error is not None else np.full(n, np.nan)
    val = sfm.valid if sfm.valid is not None else np.ones(n, dtype=bool)
    rows = [{"rot": np.asarray(sfm.rot[i], dtype=np.float64), "scale": float(sfm.scale[i]),
             "trans": np.asarray(sfm.trans[i], dtype=np.float64).reshape(2, 1),
             "error": float(err[i]), "valid": float(bool(val[i]))} for i in range(n)]
    out = {"sfm_anno": _struct_array(rows, ["rot", "scale", "trans", "error", "valid"])}
    if sfm.S is not None:
        out["S"] = np.asarray(sfm.S, dtype=np.float64)
    if sfm.conv_tri is not None:
        out["conv_tri"] = np.asarray(sfm.conv_tri, dtype=np.float64) + 1
    out.update(sfm.extra)
    import scipy.io

    with atomic_path(path) as tmp:
        scipy.io.savemat(str(tmp), out, do_compression=True, oned_as="column")
