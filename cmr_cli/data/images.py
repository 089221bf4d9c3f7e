"""Image and mask files: robust decoding, cheap checks and safe paths.

Every image comes out as ``(H, W, 3) uint8`` RGB, whatever its file mode:

- grayscale (``L``, ``1``) is repeated to three channels;
- anything with transparency (``RGBA``, ``LA``, ``PA``, ``P`` with a transparent index,
  premultiplied ``RGBa`` / ``La``) is composited **on white** (the crop pipeline's
  background colour);
- palette images are expanded;
- 16-bit (``I;16*``) and 32-bit integer (``I``) images are taken as 16-bit and scaled
  to 8 bits by ``v / 257`` (so 65535 -> 255); float (``F``) images are taken as [0, 1]
  when their maximum is <= 1 and as [0, 255] otherwise;
- ``CMYK``, ``YCbCr``, ``LAB``, ``HSV`` are converted to RGB by Pillow.

**Orientation.** The EXIF orientation tag is applied (``ImageOps.exif_transpose``), so an
image comes out as a viewer displays it. Annotations (bbox, keypoints, mask) are taken to
be in that *displayed* orientation; :func:`image_size` reports the displayed size too.

**Safety.** An image of more than ``max_pixels`` (default 100 megapixels) is refused
before it is decoded (a decompression bomb or a mistake); a path that is absolute or
escapes the images folder (``..``, or a symlink resolving outside it) is refused by
:func:`resolve_image_path`. Every failure is a :class:`~cmr_cli.errors.DataError` naming
the file (and the image index and ``rel_path`` when the caller passes them).
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from ..errors import DataError

__all__ = ["MAX_PIXELS", "MissingImageError", "ImageDecodeError", "ImageTooLargeError", "ImageInfo", "load_image", "load_mask", "image_size", "check_image",
           "resolve_image_path", "to_rgb_array"]

MAX_PIXELS = 100_000_000
"""Default bound on width * height; larger images are refused before decoding."""



class MissingImageError(DataError):
    """The image file does not exist (or is a folder, or is not readable)."""


class ImageDecodeError(DataError):
    """The image file exists but is not a decodable image (corrupt, truncated, unknown)."""


class ImageTooLargeError(DataError):
    """The image has more pixels than the decompression-bomb bound."""


_EXIF_ORIENTATION = 0x0112
_SWAPS_AXES = {5, 6, 7, 8}  # EXIF orientations that transpose the image


class ImageInfo(NamedTuple):
    """What :func:`check_image` learnt about an image file.

    Attributes:
        width, height: displayed size in pixels (after the EXIF orientation).
        orientation: the EXIF orientation tag (1 when absent).
        mode: the file's Pillow mode (``RGB``, ``L``, ``I;16``, ...).
        format: the file format (``JPEG``, ``PNG``, ...).
    """

    width: int
    height: int
    orientation: int
    mode: str
    format: str


def _open(path, index, name, max_pixels: int) -> Image.Image:
    """Open lazily (header only) with clear errors and the pixel bound."""
    p = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(p)
    except FileNotFoundError as e:
        raise MissingImageError("no such image file", p, index, name) from e
    except IsADirectoryError as e:
        raise MissingImageError("image path is a folder, not a file", p, index, name) from e
    except PermissionError as e:
        raise MissingImageError("image file is not readable (permission denied)", p, index, name) from e
    except Image.DecompressionBombError as e:
        raise ImageTooLargeError(f"image is too large to decode safely ({e})", p, index, name) from e
    except UnidentifiedImageError as e:
        raise ImageDecodeError("cannot decode image: not an image file or an unsupported format",
                               p, index, name) from e
    except (OSError, ValueError, SyntaxError) as e:
        raise ImageDecodeError(f"cannot decode image: {e}", p, index, name) from e
    w, h = im.size
    if w <= 0 or h <= 0:
        im.close()
        raise ImageDecodeError(f"image has an empty size {w} x {h}", p, index, name)
    if max_pixels and w * h > max_pixels:
        im.close()
        raise ImageTooLargeError(f"image is {w} x {h} = {w * h / 1e6:.0f} megapixels, more than the "
                        f"{max_pixels / 1e6:.0f} megapixel limit", p, index, name)
    return im


def _orientation(im: Image.Image) -> int:
    try:
        o = int(im.getexif().get(_EXIF_ORIENTATION, 1))
    except Exception:  # a corrupt EXIF block must not make the image unreadable
        return 1
    return o if 1 <= o <= 8 else 1


def to_rgb_array(im: Image.Image) -> np.ndarray:
    """``(H, W, 3) uint8`` RGB of a loaded Pillow image of any mode (see the module doc)."""
    mode = im.mode
    if mode == "RGB":
        return np.asarray(im, dtype=np.uint8).copy()
    if mode in ("I", "F") or mode.startswith("I;16"):
        a = np.asarray(im)
        if a.dtype.byteorder == ">" or mode == "I;16B":
            a = a.astype(a.dtype.newbyteorder("="))
        a = a.astype(np.float64)
        if mode == "F":
            finite = a[np.isfinite(a)]
            if finite.size and finite.max() <= 1.0:
                a = a * 255.0
        else:
            a = a / 257.0
        g = np.clip(np.nan_to_num(a, nan=0.0), 0, 255).round().astype(np.uint8)
        if g.ndim == 3:
            g = g[..., 0]
        return np.repeat(g[..., None], 3, axis=2)
    if mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
        mode = im.mode
    elif mode in ("PA", "LA", "La", "RGBa"):
        im = im.convert("RGBA")
        mode = im.mode
    if mode == "RGBA":
        # Blend onto white in bands of rows, so a large image needs little float memory.
        src = np.asarray(im, dtype=np.uint8)
        out = np.empty(src.shape[:2] + (3,), np.uint8)
        step = max(1, (1 << 20) // max(1, src.shape[1]))
        for r in range(0, src.shape[0], step):
            a = src[r:r + step].astype(np.float32)
            alpha = a[..., 3:4] / 255.0
            rgb = a[..., :3] * alpha + 255.0 * (1.0 - alpha)
            out[r:r + step] = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        return out
    if mode in ("L", "1"):
        g = np.asarray(im.convert("L"), dtype=np.uint8)
        return np.repeat(g[..., None], 3, axis=2)
    if mode == "RGB":
        return np.asarray(im, dtype=np.uint8).copy()
    return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()  # CMYK, YCbCr, LAB, HSV


def load_image(path: str | os.PathLike, index: int | None = None, name: str | None = None,
               max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Decode an image file to ``(H, W, 3) uint8`` RGB in its displayed orientation.

    Args:
        path: the image file.
        index, name: the image index and ``rel_path``, used only in error messages.
        max_pixels: refuse images with more pixels than this (0: no bound).

    Raises:
        DataError naming the file when it is missing, too large, or fails to decode
        (corrupt, truncated, not an image).
    """
    im = _open(path, index, name, max_pixels)
    try:
        with im:
            im.load()
            im2 = ImageOps.exif_transpose(im)
            return to_rgb_array(im2)
    except DataError:
        raise
    except MemoryError as e:
        raise ImageTooLargeError("image is too large to decode (out of memory)", path, index, name) from e
    except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError, struct.error ...
        raise ImageDecodeError(f"cannot decode image: corrupt or truncated file ({e})", path, index, name) from e


def image_size(path: str | os.PathLike, index: int | None = None, name: str | None = None,
               max_pixels: int = MAX_PIXELS) -> tuple[int, int]:
    """Displayed ``(width, height)`` from the file header only (no pixel decoding)."""
    im = _open(path, index, name, max_pixels)
    with im:
        w, h = im.size
        if _orientation(im) in _SWAPS_AXES:
            w, h = h, w
    return int(w), int(h)


def check_image(path: str | os.PathLike, index: int | None = None, name: str | None = None,
                decode: str = "fast", max_pixels: int = MAX_PIXELS) -> ImageInfo:
    """Check that an image file opens and decodes, cheaply; return its :class:`ImageInfo`.

    Args:
        decode: ``"header"`` reads the header only (size, mode: no corruption check);
            ``"fast"`` decodes a JPEG at 1/8 scale (libjpeg still reads every entropy-coded
            block, so a truncated or corrupt file is caught, at a fraction of the cost of
            a full decode) and fully decodes other formats; ``"full"`` decodes everything
            at full size exactly as :func:`load_image` does.

    Raises:
        DataError naming the file, as :func:`load_image`.
    """
    if decode not in ("header", "fast", "full"):
        raise ValueError(f"decode must be header, fast or full, got {decode!r}")
    if decode == "full":
        a = load_image(path, index, name, max_pixels)
        with _open(path, index, name, max_pixels) as im:
            return ImageInfo(a.shape[1], a.shape[0], _orientation(im), im.mode, im.format or "")
    im = _open(path, index, name, max_pixels)
    try:
        with im:
            w, h = im.size
            orient = _orientation(im)
            mode, fmt = im.mode, im.format or ""
            if decode == "fast":
                if fmt == "JPEG":
                    im.draft(im.mode if im.mode in ("L", "RGB", "CMYK") else "RGB", (max(1, w // 8), max(1, h // 8)))
                im.load()
    except DataError:
        raise
    except MemoryError as e:
        raise ImageTooLargeError("image is too large to decode (out of memory)", path, index, name) from e
    except Exception as e:
        raise ImageDecodeError(f"cannot decode image: corrupt or truncated file ({e})", path, index, name) from e
    if orient in _SWAPS_AXES:
        w, h = h, w
    return ImageInfo(int(w), int(h), orient, mode, fmt)


def load_mask(path: str | os.PathLike, index: int | None = None, name: str | None = None,
              max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Decode a mask image to ``(H, W) uint8`` 0/1 in its displayed orientation.

    A mask with an alpha channel uses the alpha; otherwise the gray level. A file whose
    values are all 0 or 1 is taken as is; anything else is thresholded at > 127.
    """
    im = _open(path, index, name, max_pixels)
    try:
        with im:
            im.load()
            im = ImageOps.exif_transpose(im)
            if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
                a = np.asarray(im.convert("RGBA"))[..., 3]
            elif im.mode in ("I", "F") or im.mode.startswith("I;16"):
                a = to_rgb_array(im)[..., 0]
            else:
                a = np.asarray(im.convert("L"))
    except DataError:
        raise
    except Exception as e:
        raise ImageDecodeError(f"cannot decode mask: corrupt or truncated file ({e})", path, index, name) from e
    if a.size and a.max() <= 1:
        return (a > 0).astype(np.uint8)
    return (a > 127).astype(np.uint8)


_DRIVE = re.compile(r"^[A-Za-z]:")


def resolve_image_path(images_dir: str | os.PathLike, rel_path: str, index: int | None = None,
                       path_for_errors: str | os.PathLike | None = None) -> Path:
    """The file ``images_dir / rel_path``, refusing any path that leaves ``images_dir``.

    ``rel_path`` uses ``/`` (a ``\\`` is read as ``/``). Refused, with a
    :class:`DataError` naming the image: an empty path, an absolute path (``/x``, ``C:x``,
    ``\\\\server``), a NUL byte, and any path that resolves outside ``images_dir``, whether
    through ``..`` or through a symlink. The file need not exist (that is checked when it
    is opened).

    Args:
        index: the image index, for error messages.
        path_for_errors: the file to name in errors (default: ``images_dir``); for
            example the annotation file the ``rel_path`` came from.
    """
    where = images_dir if path_for_errors is None else path_for_errors
    rel = str(rel_path).replace("\\", "/")
    if not rel or not rel.strip():
        raise DataError("empty rel_path", where, index, rel or None)
    if "\x00" in rel:
        raise DataError("rel_path contains a NUL byte", where, index, rel.replace("\x00", "\\0"))
    if rel.startswith("/") or _DRIVE.match(rel):
        raise DataError("rel_path is absolute; it must be relative to the images folder", where, index, rel)
    root = Path(images_dir)
    try:
        root_real = root.resolve()
        full = (root / rel).resolve()
    except (OSError, RuntimeError) as e:  # symlink loops
        raise DataError(f"cannot resolve rel_path ({e})", where, index, rel) from e
    if full != root_real and root_real not in full.parents:
        how = "through '..'" if ".." in rel.split("/") else "through a symlink"
        raise DataError(f"rel_path escapes the images folder {how}", where, index, rel)
    return root / rel
