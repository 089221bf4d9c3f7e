"""Fuzz harnesses of the toolkit's file readers (used by ``tests/fuzz/run.py`` and by
``tests/test_hardening_fuzz.py``).

Each reader has:

- ``seeds() -> list[bytes]``: tiny valid files, generated here (the seed corpus);
- ``target(path)``: read the file at ``path`` the way the toolkit does. Returning or
  raising :class:`cmr_cli.errors.CmrError` (or a subclass) is correct behaviour; any other
  exception is a bug.

:func:`one_input` writes the bytes to a scratch file with the right suffix and calls the
target; it re-raises only what is *not* a ``CmrError``.
"""

from __future__ import annotations

import io
import json
import tempfile
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from cmr_cli.errors import CmrError

# Images: a smaller pixel bound than the default (100 MP) keeps every execution fast; the
# code path is the same (the bound itself is tested in tests/test_hardening_limits.py).
FUZZ_MAX_PIXELS = 1 << 22


class Reader(NamedTuple):
    """One fuzzed reader: the scratch file's suffix, the seed generator, the target."""

    suffix: str
    seeds: Callable[[], list[bytes]]
    target: Callable[[Path], object]


# --------------------------------------------------------------------------- .mat readers

def _records(n: int = 2, K: int = 3, masks: bool = True):
    from cmr_cli.data.annotations import ImageAnnotation

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        W, H = 6 + i, 5
        parts = np.zeros((3, K))
        parts[0, :-1] = rng.uniform(1, W, K - 1).round(1)
        parts[1, :-1] = rng.uniform(1, H, K - 1).round(1)
        parts[2, :-1] = 1
        mask = (rng.random((H, W)) > 0.5).astype(np.uint8) if masks else None
        out.append(ImageAnnotation(f"a/im{i}.jpg", np.array([1.0, 1.0, W - 1.0, H - 1.0]), parts, mask,
                                   width=W, height=H, id=i + 1, class_id=1))
    return out


def _mat_bytes(write: Callable[[Path], None]) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.mat"
        write(p)
        return p.read_bytes()


def _savemat_bytes(obj: dict, **kw) -> bytes:
    import scipy.io

    buf = io.BytesIO()
    scipy.io.savemat(buf, obj, **kw)
    return buf.getvalue()


def mat_seeds() -> list[bytes]:
    import scipy.io  # noqa: F401

    from cmr_cli.data.annotations import _struct_array, write_annotations

    seeds = [_mat_bytes(lambda p: write_annotations(p, _records(2))),
             _mat_bytes(lambda p: write_annotations(p, _records(1, K=2, masks=False)))]
    # Uncompressed variants (mutations then reach the element headers directly).
    rows = [{"rel_path": "a/b.jpg", "bbox": {"x1": 1.0, "y1": 1.0, "x2": 4.0, "y2": 3.0},
             "parts": np.array([[2.0, 0.0], [2.0, 0.0], [1.0, 0.0]]), "mask": np.eye(3, 4, dtype=np.uint8),
             "width": 4.0, "height": 3.0}]
    arr = _struct_array(rows, list(rows[0]))
    seeds.append(_savemat_bytes({"images": arr}, do_compression=False))
    seeds.append(_savemat_bytes({"images": arr}, do_compression=True))
    return seeds


def mat_target(path: Path):
    from cmr_cli.data.annotations import read_annotations

    return read_annotations(path)


def sfm_seeds() -> list[bytes]:
    from cmr_cli.data.annotations import SfmAnnotations, write_sfm

    n = 2
    rot = np.stack([np.eye(3)] * n)
    S = np.array([[0.0, 1.0, -1.0, 0.0], [0.0, 0.0, 0.0, 1.0], [1.0, -1.0, -1.0, 0.0]])
    full = SfmAnnotations(rot, np.array([10.0, 12.0]), np.array([[1.0, 2.0], [3.0, 4.0]]), S=S,
                          conv_tri=np.array([[0, 1, 2], [0, 2, 3]]), error=np.array([0.01, 0.02]),
                          valid=np.array([True, False]))
    bare = SfmAnnotations(rot[:1], np.array([5.0]), np.array([[0.5, 0.5]]))
    seeds = [_mat_bytes(lambda p: write_sfm(p, full)), _mat_bytes(lambda p: write_sfm(p, bare))]
    from cmr_cli.data.annotations import _struct_array

    rows = [{"rot": np.eye(3), "scale": 2.0, "trans": np.zeros((2, 1)), "error": 0.1, "valid": 1.0}]
    seeds.append(_savemat_bytes({"sfm_anno": _struct_array(rows, list(rows[0])), "S": S,
                                 "conv_tri": np.array([[1.0, 2.0, 3.0]])}, do_compression=False))
    return seeds


def sfm_target(path: Path):
    from cmr_cli.data.annotations import read_sfm

    return read_sfm(path)


# --------------------------------------------------------------------------- category JSON

def category_seeds() -> list[bytes]:
    from cmr_cli.data.category import load_category

    cub = json.dumps(load_category("cub").to_json()).encode()
    small = json.dumps({"name": "thing", "keypoints": ["a", "b", "c"], "flip_pairs": [["a", "b"]],
                        "y_axis": [["c", "a"]]}).encode()
    axes = json.dumps({"keypoints": ["L", "R", "T"], "x_axis": [["R", "L"]], "y_axis": [["L", "T"]]}, indent=1).encode()
    return [cub, small, axes]


def category_target(path: Path):
    from cmr_cli.data.category import load_category

    return load_category(path)


# --------------------------------------------------------------------------- images and masks

def _img(arr, mode=None, fmt="PNG", **kw) -> bytes:
    from PIL import Image

    im = Image.fromarray(arr, mode) if mode else Image.fromarray(arr)
    buf = io.BytesIO()
    im.save(buf, format=fmt, **kw)
    return buf.getvalue()


def image_seeds() -> list[bytes]:
    from PIL import Image

    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    rgba = rng.integers(0, 256, (5, 7, 4), dtype=np.uint8)
    gray = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    seeds = [_img(rgb), _img(rgba), _img(gray), _img(rgb, fmt="JPEG", quality=80),
             _img(rgb, fmt="BMP"), _img(rgb, fmt="GIF"), _img(rgb, fmt="TIFF")]
    im16 = Image.fromarray(rng.integers(0, 65535, (5, 7)).astype(np.uint16))
    buf = io.BytesIO()
    im16.save(buf, format="PNG")
    seeds.append(buf.getvalue())
    pal = Image.fromarray(rgb).convert("P")
    buf = io.BytesIO()
    pal.save(buf, format="PNG", transparency=0)
    seeds.append(buf.getvalue())
    ex = Image.fromarray(rgb)
    exif = ex.getexif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    ex.save(buf, format="JPEG", exif=exif.tobytes())
    seeds.append(buf.getvalue())
    try:
        seeds.append(_img(rgb, fmt="WEBP"))
    except (KeyError, OSError):
        pass
    return seeds


def image_target(path: Path):
    from cmr_cli.data.images import check_image, image_size, load_image

    try:
        image_size(path, 0, "x", max_pixels=FUZZ_MAX_PIXELS)
        check_image(path, 0, "x", decode="fast", max_pixels=FUZZ_MAX_PIXELS)
    except CmrError:
        pass
    a = load_image(path, 0, "x", max_pixels=FUZZ_MAX_PIXELS)
    assert a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3, (a.dtype, a.shape)
    return a


def mask_seeds() -> list[bytes]:
    from PIL import Image

    m = np.zeros((6, 8), np.uint8)
    m[1:4, 2:6] = 1
    a = np.zeros((6, 8, 4), np.uint8)
    a[..., 3] = m * 255
    seeds = [_img(m), _img(m * 255), _img(a, "RGBA"), _img(m * 255, fmt="JPEG")]
    buf = io.BytesIO()
    Image.fromarray(m.astype(bool)).save(buf, format="PNG")
    seeds.append(buf.getvalue())
    buf = io.BytesIO()
    Image.fromarray(m.astype(np.uint16) * 65535).save(buf, format="PNG")
    seeds.append(buf.getvalue())
    return seeds


def mask_target(path: Path):
    """A mask as ``cmr predict --mask`` reads it (:func:`cmr_cli.data.images.load_mask`)."""
    from cmr_cli.data.images import load_mask

    m = load_mask(path, max_pixels=FUZZ_MAX_PIXELS)
    assert m.dtype == np.uint8 and m.ndim == 2 and m.max(initial=0) <= 1, (m.dtype, m.shape)
    return m


READERS: dict[str, Reader] = {
    "mat": Reader(".mat", mat_seeds, mat_target),
    "sfm": Reader(".mat", sfm_seeds, sfm_target),
    "category": Reader(".json", category_seeds, category_target),
    "image": Reader(".png", image_seeds, image_target),
    "mask": Reader(".png", mask_seeds, mask_target),
}


_scratch: dict[str, Path] = {}


def scratch_file(reader: str) -> Path:
    """This process's scratch file for ``reader`` (reused across executions)."""
    if reader not in _scratch:
        d = Path(tempfile.mkdtemp(prefix=f"cmr-fuzz-{reader}-"))
        _scratch[reader] = d / f"input{READERS[reader].suffix}"
    return _scratch[reader]


def one_input(reader: str, data: bytes) -> None:
    """Feed ``data`` to ``reader``; a ``CmrError`` is fine, anything else propagates."""
    p = scratch_file(reader)
    with open(p, "wb") as f:
        f.write(data)
    try:
        READERS[reader].target(p)
    except CmrError:
        pass
