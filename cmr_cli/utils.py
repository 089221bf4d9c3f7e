"""Small shared helpers: device selection and atomic file writes."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import CmrError


def resolve_device(name: str = "auto"):
    """Return the ``torch.device`` for ``auto`` | ``cpu`` | ``cuda`` (or ``cuda:N``).

    ``auto`` picks CUDA when it is available and the CPU otherwise. Asking for CUDA on a
    machine without it raises :class:`CmrError`.
    """
    import torch

    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise CmrError("--device cuda was asked for, but no CUDA device is available (use --device cpu or auto)")
        return torch.device(name)
    raise CmrError(f"unknown device {name!r}: use auto, cpu or cuda")


def make_folder(folder: str | os.PathLike) -> Path:
    """Create ``folder`` and its parents (nothing if it is there).

    Raises:
        CmrError: one line; when a file stands where a folder must be, it names that file.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        blocker = next((a for a in (folder, *folder.parents) if a.exists() and not a.is_dir()), None)
        if blocker is not None:
            raise CmrError(f"is a file, in the way of the output folder {folder}", blocker) from e
        raise CmrError(f"cannot create output folder: {e.strerror or e}", folder) from e
    return folder


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    On any error the temporary file is removed and ``path`` (if it existed) is left
    untouched. The temporary name keeps the suffix of ``path`` so writers that pick a
    format by extension still work.

    Example::

        with atomic_path("out.mat") as tmp:
            scipy.io.savemat(tmp, data)
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    make_folder(parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=parent)
    except OSError as e:
        raise CmrError(f"cannot write output: {e.strerror or e}", path) from e
    tmp = Path(tmp)
    try:
        os.close(fd)
        # mkstemp makes the file 0600; give it the mode a plain open() would (0666 & ~umask).
        umask = os.umask(0)
        os.umask(umask)
        with contextlib.suppress(OSError):
            os.chmod(tmp, 0o666 & ~umask)
    except BaseException:  # e.g. Ctrl-C right after mkstemp: leave no temp file behind
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise CmrError(f"cannot write output (previous file left intact): {e.strerror or e}", path) from e
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
