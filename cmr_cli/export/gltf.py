"""Binary glTF 2.0 (``.glb``) writer, built with ``struct`` and ``json``.

One mesh node with one triangle primitive (``POSITION``, ``NORMAL``, ``TEXCOORD_0`` when
textured, else ``COLOR_0`` when the mesh has vertex colours -- glTF would multiply the
texture by them -- and ``uint16``/``uint32`` indices),
one embedded PNG texture and a plain non-metallic PBR material: ``baseColorFactor``
``[1, 1, 1, 1]``, ``metallicFactor`` 0, ``roughnessFactor`` 1, ``doubleSided`` false
(faces are wound outward). Keypoints become named empty nodes (children of a node named
``keypoints``) placed by ``translation``, optionally with a small octahedron marker mesh.
Positions, normals and keypoints are written in the glTF frame (:mod:`.frame`) unless
``frame="canonical"``. Every file passes the Khronos glTF validator with no errors or
warnings (``tests/test_export_gltf.py``).
"""

from __future__ import annotations

import json
import os
import struct

import numpy as np

from .frame import to_frame
from .textured import TexturedMesh

__all__ = ["glb_bytes", "write_glb", "encode_png"]

_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT = 5126
_UNSIGNED_BYTE = 5121
_UNSIGNED_SHORT = 5123
_UNSIGNED_INT = 5125
_LINEAR = 9729
_LINEAR_MIPMAP_LINEAR = 9987
_REPEAT = 10497
_CLAMP_TO_EDGE = 33071


def encode_png(image: np.ndarray, compression: int = 3) -> bytes:
    """PNG bytes of an ``(H, W, 3)`` uint8 RGB image (OpenCV's encoder; ``compression``
    0-9 trades speed for size, 3 is fast and within ~10% of the smallest)."""
    import cv2

    img = np.ascontiguousarray(np.asarray(image, dtype=np.uint8)[..., ::-1])
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


class _Builder:
    """Accumulates the BIN chunk and the bufferView / accessor JSON."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.length) % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.length += pad
        v = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.chunks.append(data)
        self.length += len(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, comp: int, typ: str, target: int | None,
                 minmax: bool = False, normalized: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        a = {"bufferView": self.view(arr.tobytes(), target), "componentType": comp,
             "count": int(arr.shape[0]), "type": typ}
        if normalized:
            a["normalized"] = True
        if minmax:
            a["min"] = [float(x) for x in arr.reshape(len(arr), -1).min(axis=0)]
            a["max"] = [float(x) for x in arr.reshape(len(arr), -1).max(axis=0)]
        self.accessors.append(a)
        return len(self.accessors) - 1

    def bin(self) -> bytes:
        data = b"".join(self.chunks)
        return data + b"\0" * ((-len(data)) % 4)


def _primitive(b: _Builder, pos: np.ndarray, nrm: np.ndarray, faces: np.ndarray, material: int,
               uv: np.ndarray | None = None, colors: np.ndarray | None = None) -> dict:
    attrs = {"POSITION": b.accessor(pos.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
             "NORMAL": b.accessor(nrm.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)}
    if uv is not None:
        attrs["TEXCOORD_0"] = b.accessor(uv.astype(np.float32), _FLOAT, "VEC2", _ARRAY_BUFFER)
    if colors is not None:
        rgba = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1)
        attrs["COLOR_0"] = b.accessor(rgba, _UNSIGNED_BYTE, "VEC4", _ARRAY_BUFFER, normalized=True)
    if len(pos) < 65535:
        idx, comp = faces.astype(np.uint16).reshape(-1), _UNSIGNED_SHORT
    else:
        idx, comp = faces.astype(np.uint32).reshape(-1), _UNSIGNED_INT
    return {"attributes": attrs, "indices": b.accessor(idx, comp, "SCALAR", _ELEMENT_ARRAY_BUFFER),
            "material": material, "mode": 4}


def _octahedron(radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat-shaded octahedron: ``(24, 3)`` positions and normals, ``(8, 3)`` faces."""
    a = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    tris = []
    for sx in (0, 1):
        for sy in (2, 3):
            for sz in (4, 5):
                t = [sx, sy, sz]
                n = a[sx] + a[sy] + a[sz]
                if np.dot(np.cross(a[t[1]] - a[t[0]], a[t[2]] - a[t[0]]), n) < 0:
                    t = [t[0], t[2], t[1]]
                tris.append(t)
    tris = np.array(tris)
    pos = a[tris.reshape(-1)] * radius
    fn = np.cross(pos[1::3] - pos[0::3], pos[2::3] - pos[0::3])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    return pos, np.repeat(fn, 3, axis=0), np.arange(24).reshape(8, 3)


def glb_bytes(mesh: TexturedMesh, *, frame: str = "gltf", markers: bool = False,
              marker_radius: float | None = None, png: bytes | None = None,
              png_compression: int = 3, generator: str = "cmr") -> bytes:
    """The ``.glb`` file of ``mesh`` as bytes.

    Args:
        mesh: the mesh (canonical frame).
        frame: ``"gltf"`` (default) writes ``canonical_to_gltf`` of positions, normals and
            keypoints (upright, facing +Z); ``"canonical"`` writes them as they are.
        markers: also give each keypoint node a small octahedron mesh (red material).
        marker_radius: marker size; default 1.5% of the mesh's bounding-box diagonal.
        png: pre-encoded PNG of ``mesh.texture`` (skips encoding).
        png_compression: PNG compression level 0-9.
    """
    b = _Builder()
    pos = to_frame(mesh.verts, frame)
    nrm = to_frame(mesh.vertex_normals(), frame)
    materials = []
    doc: dict = {"asset": {"version": "2.0", "generator": generator}}
    mat: dict = {"name": mesh.name,
                 "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                                          "metallicFactor": 0.0, "roughnessFactor": 1.0},
                 "doubleSided": False}
    uv = None
    if mesh.has_texture:
        uv = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], axis=1)  # glTF: v down
        mat["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0, "texCoord": 0}
    materials.append(mat)
    meshes = [{"name": mesh.name,
               "primitives": [_primitive(b, pos, nrm, mesh.faces, 0, uv,
                                         None if mesh.has_texture else mesh.vertex_colors)]}]
    if mesh.has_texture:
        data = png if png is not None else encode_png(mesh.texture, png_compression)
        doc["images"] = [{"name": mesh.name, "bufferView": b.view(data), "mimeType": "image/png"}]
        doc["samplers"] = [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR,
                            "wrapS": _REPEAT, "wrapT": _CLAMP_TO_EDGE}]
        doc["textures"] = [{"sampler": 0, "source": 0}]

    nodes: list[dict] = [{"name": mesh.name, "mesh": 0}]
    scene_nodes = [0]
    if mesh.keypoints is not None and len(mesh.keypoints):
        kp = to_frame(mesh.keypoints, frame)
        marker_mesh = None
        if markers:
            if marker_radius is None:
                marker_radius = 0.015 * float(np.linalg.norm(np.ptp(pos, axis=0))) or 0.01
            mp, mn, mf = _octahedron(float(marker_radius))
            materials.append({"name": "keypoint_marker",
                              "pbrMetallicRoughness": {"baseColorFactor": [1.0, 0.05, 0.05, 1.0],
                                                       "metallicFactor": 0.0, "roughnessFactor": 1.0},
                              "doubleSided": False})
            meshes.append({"name": "keypoint_marker",
                           "primitives": [_primitive(b, mp, mn, mf, len(materials) - 1)]})
            marker_mesh = len(meshes) - 1
        children = []
        for name, p in zip(mesh.keypoint_names, kp):
            node = {"name": name, "translation": [float(x) for x in p]}
            if marker_mesh is not None:
                node["mesh"] = marker_mesh
            nodes.append(node)
            children.append(len(nodes) - 1)
        nodes.append({"name": "keypoints", "children": children})
        scene_nodes.append(len(nodes) - 1)

    binary = b.bin()
    doc.update({"scene": 0, "scenes": [{"name": "scene", "nodes": scene_nodes}], "nodes": nodes,
                "meshes": meshes, "materials": materials, "accessors": b.accessors,
                "bufferViews": b.views, "buffers": [{"byteLength": len(binary)}]})
    js = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total),
                     struct.pack("<I4s", len(js), b"JSON"), js,
                     struct.pack("<I4s", len(binary), b"BIN\0"), binary])


def write_glb(mesh: TexturedMesh, path: str | os.PathLike, **kw) -> list:
    """Write ``mesh`` to ``path`` (``.glb``) atomically; ``kw`` as :func:`glb_bytes`.
    Returns ``[Path(path)]``."""
    from pathlib import Path

    from ..utils import atomic_write_bytes

    data = glb_bytes(mesh, **kw)
    atomic_write_bytes(path, data)
    return [Path(path)]
