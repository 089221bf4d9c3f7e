"""The parts of ``cmr predict`` / ``cmr texture-transfer`` between the CLI and the
library: input lists, output names, the refusal to overwrite an input, and writing a
prediction in the format its path names.

Nothing here imports torch at import time.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

from ..errors import CmrError
from .result import Prediction, prediction_mesh, save_prediction

__all__ = ["IMAGE_EXTENSIONS", "OUTPUT_FORMATS", "ImageList", "collect_images", "image_files", "is_folder_target",
           "single_output", "output_files_for",
           "check_not_inputs", "unique_stems", "write_prediction", "check_sizes", "report_messages"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff", ".gif")
"""What a folder given as input contributes (case-insensitive)."""

OUTPUT_FORMATS = (".glb", ".obj", ".ply", ".npz")
"""``-o`` extensions: a mesh (:data:`cmr_cli.export.EXPORT_FORMATS`) or the prediction itself
(``.npz``, :func:`cmr_cli.predict.save_prediction`, convertible later with ``cmr export``)."""


def check_sizes(atlas_size: int, preview_size: int) -> None:
    """The ``--atlas-size`` (0: automatic, else 16..8192) and ``--preview-size`` (32..2048)
    of ``cmr predict`` and ``cmr texture-transfer``; a CmrError otherwise."""
    from ..export.atlas import check_atlas_size

    check_atlas_size(atlas_size)
    if not 32 <= preview_size <= 2048:
        raise CmrError(f"--preview-size must be between 32 and 2048, got {preview_size}")


class ImageList(NamedTuple):
    """The images of a command line (:func:`collect_images`).

    Attributes:
        files: the images, in order.
        skipped: files of the folders given that cmr wrote (previews, figures, an OBJ's
            texture: :func:`cmr_cli.export.images.written_by_cmr`), left out.
    """

    files: list[Path]
    skipped: list[Path]


def collect_images(inputs: Sequence[os.PathLike | str]) -> ImageList:
    """Expand the command line's inputs: files as given, folders to their image files
    (sorted, not recursive) less those cmr wrote (a ``--preview`` or an OBJ texture saved
    beside the photos is no photo). A missing path is kept (it fails, and is reported,
    later)."""
    from ..export.images import written_by_cmr

    out: list[Path] = []
    skipped: list[Path] = []
    for a in inputs:
        p = Path(a)
        if p.is_dir():
            kids = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS)
            mine = [q for q in kids if written_by_cmr(q)]
            if mine:
                ours = set(mine)
                kids = [q for q in kids if q not in ours]
            skipped += mine
            if not kids:
                raise CmrError("folder holds no images (" + ", ".join(IMAGE_EXTENSIONS) + ")"
                               + (f"; it holds {len(mine)} picture(s) cmr wrote, which are not inputs" if mine else ""),
                               p)
            out.extend(kids)
        else:
            out.append(p)
    return ImageList(out, skipped)


def image_files(inputs: Sequence[os.PathLike | str]) -> list[Path]:
    """:func:`collect_images`' files."""
    return collect_images(inputs).files


def is_folder_target(out: Path) -> bool:
    """Whether ``-o`` names a folder: an existing folder or a trailing ``/`` (a name
    without an extension is neither a folder nor a file: see :func:`single_output`)."""
    return out.is_dir() or str(out).endswith(("/", os.sep))


def single_output(out: Path, stem: str, ext: str, folder: bool = False) -> Path:
    """The output file of ``cmr predict`` with one image: ``out`` itself (a known
    extension, :data:`OUTPUT_FORMATS`), or ``out/<stem><ext>`` when ``out`` is a folder
    (:func:`is_folder_target`, or ``folder``: the user typed a trailing ``/``). A name with
    no or an unknown extension is refused (a CmrError saying what to give), never made
    into a folder."""
    if folder or is_folder_target(out):
        return out / f"{stem}{ext}"
    if out.suffix.lower() in OUTPUT_FORMATS:
        return out
    if not out.suffix:
        raise CmrError("-o has no extension: name the file (" + ", ".join(OUTPUT_FORMATS) + "), or end it with / "
                       "to write into a folder", out)
    raise CmrError(f"unknown output format {out.suffix!r}: use " + ", ".join(OUTPUT_FORMATS), out)


def output_files_for(out: Path, textured: bool = True) -> list[Path]:
    """Every file writing ``out`` creates (an OBJ also writes ``<stem>.mtl`` / ``.png``)."""
    if out.suffix.lower() == ".npz":
        return [out]
    from ..export.writers import output_files

    return output_files(out, textured)


def check_not_inputs(outputs: Iterable[Path], inputs: Iterable[Path]) -> None:
    """Refuse (CmrError) any output that is one of the inputs: the same file (also
    through a link) or the same path (:func:`cmr_cli.export.writers.overwritten_input`,
    which indexes the inputs once: linear in the number of images)."""
    from ..export.writers import overwritten_input

    hit = overwritten_input(outputs, inputs)
    if hit is not None:
        raise CmrError("output would overwrite an input; choose another output name", hit.output)


def unique_stems(paths: Sequence[Path]) -> list[str]:
    """One output stem per input: the file's stem, with ``-2``, ``-3``... for repeats
    (``a/x.jpg`` and ``b/x.png`` give ``x`` and ``x-2``)."""
    seen: dict[str, int] = {}
    out = []
    for p in paths:
        s = p.stem or "image"
        n = seen.get(s.lower(), 0) + 1
        seen[s.lower()] = n
        out.append(s if n == 1 else f"{s}-{n}")
    return out


def write_prediction(pred: Prediction, out: Path, atlas_size: int = 1024, atlas=None, markers: bool = False
                     ) -> list[Path]:
    """Write ``pred`` to ``out`` by its extension, atomically: ``.npz`` the prediction,
    ``.glb`` / ``.obj`` / ``.ply`` the mesh with its baked atlas texture
    (:func:`cmr_cli.predict.prediction_mesh`; ``atlas`` reuses a precomputed atlas of the
    topology). ``markers`` adds visible keypoint markers to a GLB. Returns the files."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in OUTPUT_FORMATS:
        raise CmrError(f"unknown output format {out.suffix or '(no extension)'!r}: use " + ", ".join(OUTPUT_FORMATS),
                       out)
    if suffix == ".npz":
        return [save_prediction(pred, out)]
    from ..export import export_mesh

    mesh = prediction_mesh(pred, atlas_size, atlas=atlas)
    kw = {"markers": True} if markers and suffix == ".glb" else {}
    return export_mesh(mesh, out, **kw)


def report_messages(messages: Iterable[tuple]) -> None:
    """Print each ``(image, kind, text)`` note or warning of a run (``kind`` ``note`` or
    ``warning``) as one line on stderr: ``warning: IMAGE: text``."""
    from .. import ui

    for path, kind, text in messages:
        ui.err_console.print(ui.styled((f"{kind}:", "bold yellow" if kind == "warning" else "bold"),
                                       f" {path}: {text}"), soft_wrap=True, highlight=False)
