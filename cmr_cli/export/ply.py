"""Binary little-endian ``.ply`` writer with per-vertex colours.

PLY has no standard texture, so the colours are baked from the texture: each vertex gets
the texture at its UV (averaged over the copies of a vertex split by the atlas), see
:meth:`TexturedMesh.baked_vertex_colors`. The welded mesh is written (watertight), with
``x y z`` and ``nx ny nz`` floats and ``red green blue`` uchars; keypoints become
``comment keypoint NAME x y z`` header lines.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .frame import to_frame
from .obj import _safe_name
from .textured import TexturedMesh

__all__ = ["ply_bytes", "write_ply"]


def ply_bytes(mesh: TexturedMesh, *, frame: str = "gltf") -> bytes:
    """The binary ``.ply`` file of ``mesh`` (welded, vertex colours when available)."""
    vw, fw, idx = mesh.welded()
    nrm = np.zeros_like(vw)
    nrm[idx] = mesh.vertex_normals()
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    colors = mesh.baked_vertex_colors()
    pos = to_frame(vw, frame)
    nrm = to_frame(nrm, frame)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.zeros(len(vw), dtype=fields)
    vert["x"], vert["y"], vert["z"] = pos.T
    vert["nx"], vert["ny"], vert["nz"] = nrm.T
    if colors is not None:
        cw = np.zeros((len(vw), 3), np.uint8)
        cw[idx] = colors
        vert["red"], vert["green"], vert["blue"] = cw.T
    face = np.zeros(len(fw), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = fw
    head = ["ply", "format binary_little_endian 1.0", f"comment cmr mesh {_safe_name(mesh.name)}, frame {frame}"]
    if mesh.keypoints is not None:
        for name, p in zip(mesh.keypoint_names, to_frame(mesh.keypoints, frame)):
            head.append(f"comment keypoint {_safe_name(name)} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}")
    head.append(f"element vertex {len(vw)}")
    head += [f"property float {n}" for n in ("x", "y", "z", "nx", "ny", "nz")]
    if colors is not None:
        head += [f"property uchar {n}" for n in ("red", "green", "blue")]
    head += [f"element face {len(fw)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(head) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def write_ply(mesh: TexturedMesh, path: str | os.PathLike, *, frame: str = "gltf") -> list[Path]:
    """Write ``mesh`` to ``path`` (``.ply``) atomically. Returns ``[Path(path)]``."""
    from ..utils import atomic_write_bytes

    atomic_write_bytes(path, ply_bytes(mesh, frame=frame))
    return [Path(path)]
