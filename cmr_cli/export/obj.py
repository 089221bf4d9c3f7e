"""Wavefront ``.obj`` writer: the OBJ, its ``.mtl`` and the texture PNG, all named after
the OBJ's stem (``bird.obj`` -> ``bird.mtl``, ``bird.png``), so exports in one folder
never overwrite each other's files.

The OBJ holds the welded mesh (``v``/``vn`` per original vertex, so it is watertight)
with ``vt`` per atlas vertex and ``f v/vt/vn`` faces; the material is white (``Kd 1 1
1``), non-specular (``Ks 0 0 0``, ``illum 1``, PBR ``Pr 1``/``Pm 0``) with ``map_Kd``
the texture. Keypoints are listed as ``# keypoint NAME x y z`` comments. The three files
are written to temporary names first and only then renamed into place (the OBJ last), so
a failed export leaves any previous files untouched.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path

import numpy as np

from .frame import to_frame
from .gltf import encode_png
from .textured import TexturedMesh

__all__ = ["obj_text", "mtl_text", "write_obj"]


def _safe_name(s: str) -> str:
    return "".join(c if (c.isalnum() or c in "-_.") else "_" for c in s) or "material"


def _rows(fmt: str, arr: np.ndarray) -> str:
    buf = io.StringIO()
    np.savetxt(buf, arr, fmt=fmt)
    return buf.getvalue()


def mtl_text(material: str, texture_file: str | None) -> str:
    """The ``.mtl`` text: one white, non-metallic, non-specular material."""
    lines = ["# cmr", f"newmtl {material}", "Ka 1.000000 1.000000 1.000000",
             "Kd 1.000000 1.000000 1.000000", "Ks 0.000000 0.000000 0.000000", "Ns 1.000000",
             "d 1.000000", "illum 1", "Pr 1.000000", "Pm 0.000000"]
    if texture_file is not None:
        lines.append(f"map_Kd {texture_file}")
    return "\n".join(lines) + "\n"


def obj_text(mesh: TexturedMesh, mtl_file: str | None, material: str, frame: str = "gltf") -> str:
    """The ``.obj`` text of ``mesh`` (see the module doc)."""
    vw, fw, idx = mesh.welded()
    nrm_split = mesh.vertex_normals()
    nw = np.zeros_like(vw)
    nw[idx] = nrm_split  # copies of a welded vertex share the normal (computed on the welded mesh)
    nw /= np.maximum(np.linalg.norm(nw, axis=1, keepdims=True), 1e-12)
    pos = to_frame(vw, frame)
    nw = to_frame(nw, frame)
    out = [f"# cmr: {len(vw)} vertices, {len(fw)} faces, frame {frame}\n"]
    if mesh.keypoints is not None:
        for name, p in zip(mesh.keypoint_names, to_frame(mesh.keypoints, frame)):
            out.append(f"# keypoint {_safe_name(name)} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}\n")
    if mtl_file is not None:
        out.append(f"mtllib {mtl_file}\n")
    out.append(f"o {_safe_name(mesh.name)}\n")
    colors = None
    if mesh.vertex_colors is not None:
        colors = np.zeros((len(vw), 3))
        colors[idx] = mesh.vertex_colors / 255.0
    if colors is None:
        out.append(_rows("v %.6f %.6f %.6f", pos))
    else:
        out.append(_rows("v %.6f %.6f %.6f %.4f %.4f %.4f", np.concatenate([pos, colors], axis=1)))
    out.append(_rows("vn %.6f %.6f %.6f", nw))
    if mesh.has_texture:
        out.append(_rows("vt %.6f %.6f", mesh.uv))
    if mtl_file is not None:
        out.append(f"usemtl {material}\n")
    out.append("s 1\n")
    fv = fw + 1
    if mesh.has_texture:
        ft = mesh.faces + 1
        cols = np.stack([fv[:, 0], ft[:, 0], fv[:, 0], fv[:, 1], ft[:, 1], fv[:, 1],
                         fv[:, 2], ft[:, 2], fv[:, 2]], axis=1)
        out.append(_rows("f %d/%d/%d %d/%d/%d %d/%d/%d", cols))
    else:
        cols = np.stack([fv[:, 0], fv[:, 0], fv[:, 1], fv[:, 1], fv[:, 2], fv[:, 2]], axis=1)
        out.append(_rows("f %d//%d %d//%d %d//%d", cols))
    return "".join(out)


def write_obj(mesh: TexturedMesh, path: str | os.PathLike, *, frame: str = "gltf",
              png_compression: int = 3, png: bytes | None = None) -> list[Path]:
    """Write ``path`` (``.obj``), ``<stem>.mtl`` and, when textured, ``<stem>.png`` beside it.

    Returns the written paths ``[obj, mtl, png?]``. Untextured meshes still get a ``.mtl``
    with the white material.
    """
    from ..utils import atomic_path

    path = Path(path)
    stem = path.stem
    mtl_path = path.with_name(stem + ".mtl")
    png_path = path.with_name(stem + ".png") if mesh.has_texture else None
    material = _safe_name(stem)
    text = obj_text(mesh, mtl_path.name, material, frame)
    mtl = mtl_text(material, png_path.name if png_path else None)
    png_data = None
    if png_path is not None:
        from .images import mark_png

        # Marked as cmr's, so a later export of this name may replace it.
        png_data = mark_png(png if png is not None else encode_png(mesh.texture, png_compression), "OBJ texture")
    with contextlib.ExitStack() as stack:
        # Entered first, exited (renamed into place) last: the OBJ never points at
        # files that are not there yet.
        targets = [(path, text.encode("utf-8")), (mtl_path, mtl.encode("utf-8"))]
        if png_path is not None:
            targets.append((png_path, png_data))
        tmps = [stack.enter_context(atomic_path(p)) for p, _ in targets]
        for tmp, (_, data) in zip(tmps, targets):
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
    return [p for p, _ in targets]
