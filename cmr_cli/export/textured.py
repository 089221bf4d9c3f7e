""":class:`TexturedMesh`: what the exporters write.

Frames and conventions (see :mod:`cmr_cli.export.frame`):

- ``verts`` and ``keypoints`` are in the **canonical** object frame; the writers turn
  them into the glTF frame (``+Y`` up, facing ``+Z``) unless asked not to.
- ``uv`` is per vertex, in the OBJ / trimesh convention: ``u`` to the right, ``v`` *up*
  from the bottom row of ``texture`` (texel ``(row, col)`` of an ``H x W`` image is
  centred at ``u = (col + 0.5) / W``, ``v = 1 - (row + 0.5) / H``). The glTF writer
  flips ``v`` (glTF's origin is the image's top-left corner).
- ``texture`` is ``(H, W, 3)`` uint8 RGB, top row first (sRGB, as the input photo's colours).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["TexturedMesh", "vertex_normals_np", "sample_image_bilinear"]


def vertex_normals_np(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` float64 of outward ``faces``.

    A vertex with no (or only degenerate) incident faces gets its direction from the
    centroid instead (or ``+Z``), so every normal is unit length (glTF requires it).
    """
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1)
    bad = ~(length > 1e-12)
    if np.any(bad):
        d = v[bad] - v.mean(axis=0)
        dl = np.linalg.norm(d, axis=1, keepdims=True)
        d = np.where(dl > 1e-12, d / np.maximum(dl, 1e-12), np.array([0.0, 0.0, 1.0]))
        n[bad] = d
        length[bad] = 1.0
    return n / length[:, None]


def sample_image_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup ``(N, C)`` float32 in ``image (H, W, C)`` at OBJ-convention ``uv (N, 2)``
    (see the module doc), clamped to the border."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    H, W = img.shape[:2]
    uv = np.asarray(uv, dtype=np.float64)
    x = np.clip(uv[:, 0] * W - 0.5, 0, W - 1)
    y = np.clip((1.0 - uv[:, 1]) * H - 0.5, 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2 if W > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2 if H > 1 else 0)
    fx = (x - x0)[:, None].astype(np.float32)
    fy = (y - y0)[:, None].astype(np.float32)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


@dataclass
class TexturedMesh:
    """A triangle mesh with an optional texture, ready to export.

    Attributes:
        verts: ``(V, 3)`` float64 positions, canonical frame. With a texture these are
            the *split* vertices (one UV each); ``source_index`` welds them back.
        faces: ``(F, 3)`` int64, 0-based, wound counter-clockwise seen from outside.
        uv: ``(V, 2)`` float64 texture coordinates in [0, 1], OBJ convention (``v`` up),
            or ``None`` for an untextured mesh.
        texture: ``(H, W, 3)`` uint8 RGB image, or ``None`` (then ``uv`` must be ``None``).
        source_index: ``(V,)`` int64 index of each vertex in the welded (original) mesh,
            e.g. xatlas's ``vmapping``; ``None`` means the vertices are the welded ones.
            OBJ and PLY write the welded mesh (watertight), GLB the split one.
        normals: ``(V, 3)`` unit normals, or ``None`` to compute area-weighted ones on the
            welded mesh (smooth across UV seams).
        vertex_colors: ``(V, 3)`` uint8 RGB per vertex (float in [0, 1] is converted), or
            ``None``. Written by PLY (which otherwise bakes colours from the texture), by
            OBJ (``v x y z r g b``) and, for untextured meshes only, by GLB (``COLOR_0``).
        keypoints: ``(K, 3)`` float64 named 3D points (canonical frame), or ``None``.
        keypoint_names: ``K`` names (defaults ``kp0``, ``kp1``, ...).
        name: the mesh / material name written into the files.
    """

    verts: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    source_index: np.ndarray | None = None
    normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    keypoints: np.ndarray | None = None
    keypoint_names: list[str] | None = None
    name: str = "cmr_mesh"
    _welded: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.verts = np.asarray(self.verts, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        V = len(self.verts)
        if self.verts.ndim != 2 or self.verts.shape[1] != 3 or V == 0:
            raise ValueError(f"verts must be (V, 3) with V > 0, got {self.verts.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"faces must be (F, 3) with F > 0, got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= V:
            raise ValueError(f"faces index vertices outside 0..{V - 1}")
        if not np.all(np.isfinite(self.verts)):
            raise ValueError("verts contain NaN or infinite values")
        if (self.uv is None) != (self.texture is None):
            raise ValueError("uv and texture go together: give both or neither")
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float64)
            if self.uv.shape != (V, 2):
                raise ValueError(f"uv must be ({V}, 2), got {self.uv.shape}")
            if not np.all(np.isfinite(self.uv)):
                raise ValueError("uv contain NaN or infinite values")
            tex = np.asarray(self.texture)
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8 or min(tex.shape[:2]) < 1:
                raise ValueError(f"texture must be (H, W, 3) uint8, got {tex.shape} {tex.dtype}")
            self.texture = np.ascontiguousarray(tex)
        if self.source_index is not None:
            self.source_index = np.asarray(self.source_index, dtype=np.int64)
            if self.source_index.shape != (V,) or self.source_index.min() < 0:
                raise ValueError(f"source_index must be ({V},) non-negative, got {self.source_index.shape}")
        if self.normals is not None:
            n = np.asarray(self.normals, dtype=np.float64)
            if n.shape != (V, 3):
                raise ValueError(f"normals must be ({V}, 3), got {n.shape}")
            ln = np.linalg.norm(n, axis=1, keepdims=True)
            if not np.all(ln > 1e-12):
                raise ValueError("normals contain zero vectors")
            self.normals = n / ln
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            if c.shape != (V, 3):
                raise ValueError(f"vertex_colors must be ({V}, 3), got {c.shape}")
            if c.dtype != np.uint8:
                c = np.clip(np.round(np.asarray(c, dtype=np.float64) * (255.0 if c.dtype.kind == "f" else 1.0)),
                            0, 255).astype(np.uint8)
            self.vertex_colors = c
        if self.keypoints is not None:
            kp = np.asarray(self.keypoints, dtype=np.float64)
            if kp.ndim != 2 or kp.shape[1] != 3:
                raise ValueError(f"keypoints must be (K, 3), got {kp.shape}")
            if not np.all(np.isfinite(kp)):
                raise ValueError("keypoints contain NaN or infinite values")
            self.keypoints = kp
            names = self.keypoint_names
            if names is None:
                names = [f"kp{i}" for i in range(len(kp))]
            names = [str(n) for n in names]
            if len(names) != len(kp):
                raise ValueError(f"{len(names)} keypoint names for {len(kp)} keypoints")
            self.keypoint_names = names
        elif self.keypoint_names is not None:
            raise ValueError("keypoint_names given without keypoints")

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_corner_uvs(cls, verts: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray,
                        texture: np.ndarray, **kw) -> "TexturedMesh":
        """Build from per-corner UVs ``(F, 3, 2)`` (OBJ convention) by splitting each vertex
        once per distinct UV it carries (``source_index`` records the welding)."""
        verts = np.asarray(verts, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        cuv = np.asarray(corner_uvs, dtype=np.float64)
        if cuv.shape != faces.shape + (2,):
            raise ValueError(f"corner_uvs must be {faces.shape + (2,)}, got {cuv.shape}")
        key = np.concatenate([faces.reshape(-1, 1).astype(np.float64), cuv.reshape(-1, 2)], axis=1)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        src = uniq[:, 0].astype(np.int64)
        return cls(verts[src], inv.reshape(faces.shape), uv=uniq[:, 1:], texture=texture, source_index=src, **kw)

    # ------------------------------------------------------------------ derived data

    @property
    def num_verts(self) -> int:
        return int(len(self.verts))

    @property
    def num_faces(self) -> int:
        return int(len(self.faces))

    @property
    def has_texture(self) -> bool:
        return self.texture is not None

    def welded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(verts_w (Vw, 3), faces_w (F, 3), index (V,))``: the mesh with split vertices
        merged back by :attr:`source_index` (``verts_w[index] == verts``); the identity when
        ``source_index`` is ``None``. Unreferenced welded slots are dropped."""
        if self._welded is None:
            if self.source_index is None:
                idx = np.arange(self.num_verts)
                self._welded = (self.verts, self.faces, idx)
            else:
                used, idx = np.unique(self.source_index, return_inverse=True)
                vw = np.zeros((len(used), 3))
                vw[idx] = self.verts
                self._welded = (vw, idx[self.faces], idx)
        return self._welded

    def vertex_normals(self) -> np.ndarray:
        """``(V, 3)`` unit normals: :attr:`normals`, or area-weighted ones of the welded
        mesh (so the split copies of a vertex share one normal)."""
        if self.normals is not None:
            return self.normals
        vw, fw, idx = self.welded()
        return vertex_normals_np(vw, fw)[idx]

    def baked_vertex_colors(self) -> np.ndarray | None:
        """``(V, 3)`` uint8: :attr:`vertex_colors`, else the texture sampled at each vertex's
        UV and averaged over the split copies of each welded vertex; ``None`` without either."""
        if self.vertex_colors is not None:
            return self.vertex_colors
        if self.texture is None:
            return None
        c = sample_image_bilinear(self.texture, self.uv).astype(np.float64)
        _, _, idx = self.welded()
        n = np.bincount(idx, minlength=idx.max() + 1).astype(np.float64)
        acc = np.zeros((len(n), 3))
        np.add.at(acc, idx, c)
        acc /= n[:, None]
        return np.clip(np.round(acc[idx]), 0, 255).astype(np.uint8)
