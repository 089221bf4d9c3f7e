"""``export_mesh``: write a :class:`TexturedMesh` in the format its path's extension names;
and the checks before a write: which files it writes, whether one of them is an input
(:func:`overwritten_input`, :func:`check_outputs`) or a file no earlier export wrote
(:func:`foreign_companions`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

from ..errors import CmrError
from .frame import FRAMES
from .images import written_by_cmr
from .textured import TexturedMesh

__all__ = ["EXPORT_FORMATS", "export_mesh", "output_files", "foreign_companions", "Overwrite", "overwritten_input",
           "check_outputs"]

#: Supported extensions and what each writes.
EXPORT_FORMATS = {
    ".glb": "binary glTF 2.0 with the texture embedded",
    ".obj": "Wavefront OBJ with <stem>.mtl and <stem>.png beside it",
    ".ply": "binary PLY with vertex colours baked from the texture",
}


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in EXPORT_FORMATS:
        raise CmrError(f"unknown mesh format {path.suffix or '(no extension)'!r}: use "
                       + ", ".join(EXPORT_FORMATS), path)
    return s


def output_files(path: str | os.PathLike, textured: bool = True) -> list[Path]:
    """The files :func:`export_mesh` writes for ``path`` (e.g. to refuse overwriting an
    input): ``[path]``, or for ``.obj`` also ``<stem>.mtl`` and (textured) ``<stem>.png``."""
    path = Path(path)
    if _suffix(path) == ".obj":
        out = [path, path.with_name(path.stem + ".mtl")]
        if textured:
            out.append(path.with_name(path.stem + ".png"))
        return out
    return [path]


def _head(path: Path, limit: int = 65536) -> list[str]:
    """The first ``limit`` bytes of a text file as lines ([] if unreadable or not text)."""
    try:
        with open(path, "rb") as f:
            data = f.read(limit)
        return data.decode("utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return []


def foreign_companions(path: str | os.PathLike, textured: bool = True) -> list[Path]:
    """The files besides ``path`` itself that writing ``path`` would replace and that are
    not from an earlier export of the same name: for ``bird.obj``, an existing
    ``bird.mtl`` that cmr did not write (its first line is not ``# cmr``), and an existing
    ``bird.png`` (textured) unless such a cmr ``bird.mtl`` names it (``map_Kd bird.png``)
    or cmr wrote it (:func:`cmr_cli.export.images.written_by_cmr`: e.g. ``cmr predict
    --preview bird.png``).
    ``[]`` for ``.glb`` / ``.ply`` (one file) and when nothing would be replaced.

    The user names only ``path``; these are implied by it, so a caller should refuse to
    replace them (e.g. the photo ``bird.png`` a prediction ``bird.npz`` came from).
    """
    files = output_files(path, textured)
    if len(files) == 1:
        return []
    mtl = files[1]
    png = files[2] if len(files) > 2 else None
    out = []
    lines = _head(mtl) if mtl.is_file() else []
    ours = bool(lines) and lines[0].strip() == "# cmr"
    if mtl.exists() and not ours:
        out.append(mtl)
    if png is not None and png.exists():
        named = ours and any([t.strip() for t in ln.split(None, 1)] == ["map_Kd", png.name] for ln in lines)
        if not ((named and png.is_file()) or written_by_cmr(png)):
            out.append(png)
    return out


def _file_id(p: Path):
    """``(device, inode)`` of an existing file, else None."""
    try:
        st = p.stat()
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def _resolved(p: Path):
    try:
        return p.resolve()
    except (OSError, RuntimeError, ValueError):
        return None


class Overwrite(NamedTuple):
    """An output that is one of the inputs: the output's path and the input's index."""

    output: Path
    input_index: int


def overwritten_input(outputs: Iterable[str | os.PathLike], inputs: Iterable[str | os.PathLike | None]
                      ) -> Overwrite | None:
    """The first of ``outputs`` that is one of ``inputs`` (the same path, or the same file
    through a link), with the index of the first input it is; None when there is none.
    ``None`` inputs are skipped.

    The inputs are indexed once (their inodes and resolved paths), so checking the outputs
    of a folder of N images against its N inputs costs O(N) file lookups, not O(N^2)."""
    ids: dict = {}
    paths: dict = {}
    for k, i in enumerate(inputs):
        if i is None:
            continue
        fid, rp = _file_id(Path(i)), _resolved(Path(i))
        if fid is not None:
            ids.setdefault(fid, k)
        if rp is not None:
            paths.setdefault(rp, k)
    for o in outputs:
        o = Path(o)
        hits = [k for k in (ids.get(_file_id(o)), paths.get(_resolved(o))) if k is not None]
        if hits:
            return Overwrite(o, min(hits))
    return None


def check_outputs(output: str | os.PathLike, inputs: Sequence[tuple], textured: bool, force: bool = False
                  ) -> list[Path]:
    """The files writing ``output`` creates (:func:`output_files`), after refusing
    (CmrError) any that is one of ``inputs`` (``(path, what)`` pairs: the input file, a
    prediction's source image; ``path`` may be None), even with ``force``; and, unless
    ``force``, any file besides ``output`` (an OBJ's ``.mtl`` / ``.png``) that exists and is
    not from an earlier export of the same name (:func:`foreign_companions`): the user
    named only ``output``."""
    output = Path(output)
    files = output_files(output, textured)  # raises on an unknown extension
    hit = overwritten_input(files, [path for path, _ in inputs])
    if hit is not None:
        p, what = hit.output, inputs[hit.input_index][1]
        extra = "" if p == files[0] else f" (writing {output.name} also writes {p.name})"
        raise CmrError(f"the output would overwrite {what}{extra}; choose another -o name", p)
    if not force:
        for p in foreign_companions(output, textured):
            raise CmrError(f"writing {output.name} would also replace this existing file, which no earlier export of "
                           f"{output.name} wrote: choose another -o name (or --force to replace it)", p)
    return files


def export_mesh(mesh: TexturedMesh, path: str | os.PathLike, *, frame: str = "gltf", **kw) -> list[Path]:
    """Write ``mesh`` to ``path`` by its extension (``.glb``, ``.obj``, ``.ply``), atomically.

    Args:
        mesh: the mesh, canonical frame.
        path: output file; its folder is created if missing.
        frame: ``"gltf"`` (default, every format): positions, normals and keypoints go
            through :func:`canonical_to_gltf` (+Y up, facing +Z), which is also what OBJ
            and PLY viewers expect; ``"canonical"`` writes them untransformed.
        kw: format options: ``.glb`` -- ``markers``, ``marker_radius``, ``png``,
            ``png_compression`` (:func:`glb_bytes`); ``.obj`` -- ``png``,
            ``png_compression``.

    Returns:
        the paths written (:func:`output_files`).

    Raises:
        CmrError: unknown extension, ``path`` is a folder, or the write failed (any
            previous file is then left intact).
    """
    from .gltf import write_glb
    from .obj import write_obj
    from .ply import write_ply

    path = Path(path)
    suffix = _suffix(path)
    if frame not in FRAMES:
        raise CmrError(f"unknown frame {frame!r}: use gltf or canonical")
    for p in output_files(path, mesh.has_texture):
        if p.is_dir():
            raise CmrError("is a folder, not a file name", p)
    if suffix == ".glb":
        return write_glb(mesh, path, frame=frame, **kw)
    if suffix == ".obj":
        return write_obj(mesh, path, frame=frame, **kw)
    if kw:
        raise TypeError(f"unexpected options for .ply: {sorted(kw)}")
    return write_ply(mesh, path, frame=frame)
