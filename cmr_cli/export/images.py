"""Pictures and animations that cmr writes (previews, turntables, figures, an OBJ's
texture), in the format their extension names, each carrying a small marker that says
cmr wrote it.

- :func:`save_image` -- a still picture by extension: ``.png``, ``.jpg`` / ``.jpeg``
  (quality 92) or ``.webp`` (lossless); :func:`check_image_path` refuses any other
  extension before work is done.
- :func:`save_animation` -- a looping animation: ``.gif``, or animated ``.webp``;
  ``.mp4`` only where OpenCV has an H.264 encoder (:func:`animation_extensions` lists what
  this machine writes); :func:`check_animation_path` refuses the rest.
- :func:`written_by_cmr` -- whether a file carries the marker: a PNG ``tEXt`` chunk
  ``cmr``, a JPEG or GIF comment, a WebP's EXIF ``Software`` tag, all starting with
  ``cmr``. It lets a later command replace its own earlier outputs (``cmr predict
  --preview bird.png``, then ``-o bird.obj``, which writes ``bird.png``) and lets a folder
  input skip them (:func:`cmr_cli.predict.run.image_files`).
- :func:`mark_png` -- the marker added to PNG bytes from another encoder.

Everything is written atomically. Pillow is imported only when a picture is written or
read, so importing this module is cheap.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import CmrError
from ..utils import atomic_path

__all__ = ["IMAGE_FORMATS", "MARKER_KEY", "marker_text", "check_image_path", "save_image", "animation_extensions",
           "check_animation_path", "save_animation", "mark_png", "written_by_cmr"]

IMAGE_FORMATS = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG", ".webp": "WEBP"}
"""Still-picture extensions (lower case) and the Pillow format each writes."""

MARKER_KEY = "cmr"
"""The PNG ``tEXt`` keyword of the marker."""

_EXIF_SOFTWARE = 0x0131
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_MARKED_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".gif")


def marker_text(what: str = "") -> str:
    """The marker's text: ``cmr <version>`` and what the file is (e.g. ``preview``)."""
    from .. import __version__

    return f"cmr {__version__}" + (f" {what}" if what else "")


def _names(exts) -> str:
    exts = list(exts)
    return ", ".join(exts[:-1]) + f" or {exts[-1]}" if len(exts) > 1 else exts[0]


def check_image_path(path: str | os.PathLike, flag: str = "the output") -> str:
    """The Pillow format ``path``'s extension names (:data:`IMAGE_FORMATS`); a CmrError
    naming ``flag`` and the accepted extensions otherwise, or when ``path`` is a folder."""
    p = Path(path)
    if p.is_dir():
        raise CmrError(f"{flag} names a folder; give a file ({_names(IMAGE_FORMATS)})", p)
    fmt = IMAGE_FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise CmrError(f"{flag} writes a picture; {p.suffix or 'no extension'!s} is not one: use "
                       + _names(IMAGE_FORMATS), p)
    return fmt


def _rgb(image) -> "Image.Image":
    from PIL import Image

    im = image if isinstance(image, Image.Image) else Image.fromarray(np.asarray(image))
    if im.mode in ("RGBA", "LA", "P"):
        im = im.convert("RGBA")
        white = Image.new("RGBA", im.size, (255, 255, 255, 255))
        im = Image.alpha_composite(white, im)
    return im.convert("RGB") if im.mode != "RGB" else im


def _exif_marker(what: str) -> bytes:
    from PIL import Image

    ex = Image.Exif()
    ex[_EXIF_SOFTWARE] = marker_text(what)
    return ex.tobytes()


def save_image(image, path: str | os.PathLike, flag: str = "the output", what: str = "") -> Path:
    """Write ``image`` (a PIL image or an ``(H, W, 3)`` / ``(H, W)`` uint8 array) to
    ``path`` in the format its extension names (:func:`check_image_path`), atomically, with
    the cmr marker (``what`` says what it is). Returns ``path``."""
    from PIL import PngImagePlugin

    p = Path(path)
    fmt = check_image_path(p, flag)
    im = _rgb(image)
    if fmt == "PNG":
        info = PngImagePlugin.PngInfo()
        info.add_text(MARKER_KEY, marker_text(what))
        kw = {"pnginfo": info}
    elif fmt == "JPEG":
        kw = {"quality": 92, "comment": marker_text(what).encode()}
    else:
        kw = {"lossless": True, "exif": _exif_marker(what)}
    with atomic_path(p) as tmp:
        im.save(tmp, format=fmt, **kw)
    return p


def _h264_available() -> bool:
    """Whether OpenCV here can write H.264 MP4 (most pip wheels cannot; their ``mp4v`` is
    MPEG-4 Part 2, which browsers and many players do not show)."""
    global _H264
    if _H264 is None:
        import sys
        import tempfile

        import cv2

        sys.stderr.flush()
        saved = os.dup(2)  # FFmpeg reports each encoder it fails to open on the C stderr: noise here
        try:
            with open(os.devnull, "w") as null, tempfile.TemporaryDirectory() as d:
                os.dup2(null.fileno(), 2)
                w = cv2.VideoWriter(os.path.join(d, "probe.mp4"), cv2.VideoWriter_fourcc(*"avc1"), 12, (16, 16))
                _H264 = bool(w.isOpened())
                w.release()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
    return _H264


_H264: bool | None = None


def animation_extensions(probe_mp4: bool = True) -> tuple[str, ...]:
    """The animation extensions this machine writes: ``.gif``, ``.webp`` and, where
    OpenCV has an H.264 encoder, ``.mp4``."""
    return (".gif", ".webp") + ((".mp4",) if probe_mp4 and _h264_available() else ())


def check_animation_path(path: str | os.PathLike, flag: str = "--turntable") -> str:
    """``path``'s animation extension (``.gif``, ``.webp``, ``.mp4``: see
    :func:`animation_extensions`); a CmrError naming ``flag`` and the accepted extensions
    otherwise, or when ``path`` is a folder."""
    p = Path(path)
    if p.is_dir():
        raise CmrError(f"{flag} names a folder; give a file (.gif or .webp)", p)
    ext = p.suffix.lower()
    if ext == ".mp4":
        if not _h264_available():
            raise CmrError(f"{flag}: this machine has no H.264 encoder for .mp4 (OpenCV without it); use .gif "
                           "or .webp", p)
    elif ext not in (".gif", ".webp"):
        raise CmrError(f"{flag} writes an animation; {p.suffix or 'no extension'!s} is not one: use "
                       + _names(animation_extensions(probe_mp4=False)) + " (.mp4 where an H.264 encoder is "
                       "installed)", p)
    return ext


def save_animation(frames: Sequence[np.ndarray], path: str | os.PathLike, duration_ms: int = 80,
                   flag: str = "--turntable", what: str = "turntable") -> Path:
    """Write the ``(H, W, 3)`` uint8 ``frames`` as a looping animation in the format
    ``path``'s extension names (:func:`check_animation_path`), atomically, with the cmr
    marker (GIF comment, WebP EXIF; an MP4 carries none). Returns ``path``."""
    from PIL import Image

    p = Path(path)
    ext = check_animation_path(p, flag)
    if ext == ".mp4":
        import cv2

        H, W = frames[0].shape[:2]
        with atomic_path(p) as tmp:
            w = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"avc1"), 1000.0 / duration_ms, (W, H))
            if not w.isOpened():
                raise CmrError(f"{flag}: cannot open the H.264 encoder", p)
            for f in frames:
                w.write(np.ascontiguousarray(np.asarray(f, np.uint8)[..., ::-1]))
            w.release()
        return p
    if ext == ".gif":
        ims = [Image.fromarray(f).quantize(colors=255, method=Image.Quantize.MEDIANCUT) for f in frames]
        kw = {"disposal": 2, "comment": marker_text(what).encode()}
        fmt = "GIF"
    else:
        ims = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
        kw = {"lossless": False, "quality": 90, "exif": _exif_marker(what)}
        fmt = "WEBP"
    with atomic_path(p) as tmp:
        ims[0].save(tmp, format=fmt, save_all=True, append_images=ims[1:], duration=int(duration_ms), loop=0,
                    **kw)
    return p


def mark_png(data: bytes, what: str = "") -> bytes:
    """PNG bytes ``data`` with the cmr marker (a ``tEXt`` chunk right after ``IHDR``), as
    :func:`save_image` writes it; other bytes are returned unchanged."""
    if not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return data
    end = 8 + 12 + struct.unpack(">I", data[8:12])[0]  # signature, then IHDR: length, type, data, crc
    body = b"tEXt" + MARKER_KEY.encode("latin-1") + b"\0" + marker_text(what).encode("latin-1", "replace")
    chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    return data[:end] + chunk + data[end:]


def _is_marker(value) -> bool:
    if isinstance(value, bytes):
        value = value.decode("latin-1", "replace")
    return isinstance(value, str) and (value == "cmr" or value.startswith("cmr "))


def written_by_cmr(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a picture cmr wrote (it carries the marker of
    :func:`save_image` / :func:`save_animation` / :func:`mark_png`). Reads the header
    only; False for anything else, unreadable files included."""
    p = Path(path)
    if p.suffix.lower() not in _MARKED_SUFFIXES or not p.is_file():
        return False
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(p) as im:
                if im.format == "PNG":
                    return _is_marker(im.info.get(MARKER_KEY))
                if im.format in ("JPEG", "GIF"):
                    return _is_marker(im.info.get("comment"))
                if im.format == "WEBP":
                    return _is_marker(im.getexif().get(_EXIF_SOFTWARE))
    except Exception:  # not a picture, truncated, ...: not ours
        return False
    return False
