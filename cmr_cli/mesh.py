"""Mesh core: the symmetric icosphere, the cotangent Laplacian and the spherical UV map.

Frame: the canonical object frame of the release. The mesh is bilaterally symmetric about
the plane x = 0 (+X points from the object's right to its left).

Vertex order of :class:`SymmetricMesh` (``V = num_indep + 2 * num_sym``)::

    [ independent (x == 0) | left (x > 0) | right = mirror of left, same order ]

so the *free-vertex parameterisation* is the first ``num_free = num_indep + num_sym``
vertices and :func:`expand_free` rebuilds the rest by ``x -> -x``. At subdivision 3:
642 vertices = 32 independent + 2 * 305 mirrored, 337 free; 1280 faces.

Face order: ``[self-symmetric | left | right]`` where right face ``i`` is the mirror
twin of left face ``i``. ``faces`` are wound consistently outward (counter-clockwise seen
from outside), which is what renderers, normals and exporters need; the release's
convention, in which a mirrored face lists the mirrors of its twin's vertices in the same
order (winding reversed), is :attr:`SymmetricMesh.faces_twin_order`.

UV map (release formula): a point maps by its direction from the centre, ``theta =
arccos(z/r)``, ``phi = atan2(y, x)``, ``u = (phi + pi) / (2 pi) * 2 - 1``, ``v = theta / pi *
2 - 1``, both in [-1, 1] (``grid_sample`` order: u indexes width, v height). The UV
texture is ``(C, 128, 256)`` by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import sys

import numpy as np

__all__ = [
    "icosphere", "SymmetricMesh", "symmetric_icosphere", "symmetric_mesh", "expand_free",
    "to_free", "cotangent_entries", "cotangent_weights", "cotangent_laplacian", "Laplacian", "smoothness_energy",
    "sphere_uv", "face_uvs_from_sphere", "sample_uv_texture", "face_normals", "vertex_normals",
]


def icosphere(level: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere at subdivision ``level``.

    Returns:
        verts ``(V, 3)`` float64 on the unit sphere and faces ``(F, 3)`` int64 (0-based,
        outward winding), with ``V = 10 * 4**level + 2`` and ``F = 20 * 4**level``.
    """
    import trimesh

    if level < 0 or level > 7:
        raise ValueError(f"icosphere level must be in 0..7, got {level}")
    m = trimesh.creation.icosphere(subdivisions=int(level), radius=1.0)
    v = np.asarray(m.vertices, dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v, np.asarray(m.faces, dtype=np.int64)


@dataclass(frozen=True)
class SymmetricMesh:
    """A mesh symmetric about x = 0, in the free-vertex order described in the module doc.

    Attributes:
        verts: ``(V, 3)`` float64 vertices (independent ones have x exactly 0).
        faces: ``(F, 3)`` int64 faces, 0-based, outward winding, order
            ``[self-symmetric | left | right]``.
        num_indep: number of vertices on the plane x = 0.
        num_sym: number of mirror pairs.
        num_self_faces: number of faces that are their own mirror image.
        num_sym_faces: number of mirror face pairs.
        mirror: ``(V,)`` index of each vertex's mirror (independent ones map to
            themselves).
        face_mirror: ``(F,)`` index of each face's mirror twin.
        face_uvs: ``(F, 3, 2)`` float64 per-corner UVs from the spherical map of the
            template; faces crossing the seam have ``u`` continued past 1 (use
            :func:`sample_uv_texture`, which wraps), and a pole corner takes the mean
            ``u`` of the face's other corners.
    """

    verts: np.ndarray
    faces: np.ndarray
    num_indep: int
    num_sym: int
    num_self_faces: int
    num_sym_faces: int
    mirror: np.ndarray
    face_mirror: np.ndarray
    face_uvs: np.ndarray

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_free(self) -> int:
        """Vertices of the free parameterisation: ``num_indep + num_sym``."""
        return self.num_indep + self.num_sym

    @property
    def faces_twin_order(self) -> np.ndarray:
        """``(F, 3)`` faces in the release's convention: right face ``i`` lists the mirrors of
        left face ``i``'s vertices in the same order (so its winding is reversed)."""
        f = self.faces.copy()
        s = self.num_self_faces
        n = self.num_sym_faces
        f[s + n:] = self.mirror[f[s:s + n]]
        return f

    def free_verts(self) -> np.ndarray:
        """``(num_free, 3)`` the free part of :attr:`verts`."""
        return self.verts[: self.num_free].copy()

    def laplacian(self) -> "Laplacian":
        """The cotangent :class:`Laplacian` of this mesh's current vertices."""
        from ._mesh_torch import Laplacian

        return Laplacian(self.verts, self.faces)

    def with_verts(self, verts: np.ndarray) -> "SymmetricMesh":
        """The same topology, symmetry and UVs with other (symmetric) vertices ``(V, 3)``."""
        verts = np.asarray(verts, dtype=np.float64)
        if verts.shape != self.verts.shape:
            raise ValueError(f"verts must be {self.verts.shape}, got {verts.shape}")
        return SymmetricMesh(verts, self.faces, self.num_indep, self.num_sym, self.num_self_faces,
                             self.num_sym_faces, self.mirror, self.face_mirror, self.face_uvs)

    def to_trimesh(self, verts: np.ndarray | None = None):
        """A ``trimesh.Trimesh`` (outward faces, no processing) of these or given verts."""
        import trimesh

        return trimesh.Trimesh(self.verts if verts is None else np.asarray(verts),
                               self.faces, process=False)


def _mirror_index(verts: np.ndarray, tol: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    tree = cKDTree(verts)
    d, idx = tree.query(verts * np.array([-1.0, 1.0, 1.0]))
    if np.max(d) > tol:
        raise ValueError(f"mesh is not symmetric about x = 0 (worst mirror distance {np.max(d):.3g})")
    return idx


def symmetric_mesh(verts: np.ndarray, faces: np.ndarray, tol: float = 1e-6) -> SymmetricMesh:
    """Reorder a mesh symmetric about x = 0 into :class:`SymmetricMesh` order.

    Args:
        verts: ``(V, 3)`` vertices; every vertex must have a mirror ``(-x, y, z)`` within
            ``tol`` (vertices with ``|x| <= tol`` are independent and snapped to x = 0).
        faces: ``(F, 3)`` 0-based faces, consistently wound.
    """
    verts = np.asarray(verts, dtype=np.float64).copy()
    faces = np.asarray(faces, dtype=np.int64)
    on_plane = np.abs(verts[:, 0]) <= tol
    verts[on_plane, 0] = 0.0
    mirror = _mirror_index(verts, tol * 10)
    indep = np.flatnonzero(on_plane)
    left = np.flatnonzero(verts[:, 0] > tol)
    right = mirror[left]
    if len(np.unique(right)) != len(left) or np.any(verts[right, 0] >= -tol):
        raise ValueError("mesh mirror pairs are not one to one")
    order = np.concatenate([indep, left, right])
    if len(order) != len(verts):
        raise ValueError("mesh vertices do not split into independent and mirrored ones")
    new_of_old = np.empty(len(order), dtype=np.int64)
    new_of_old[order] = np.arange(len(order))
    v = verts[order]
    # Make the mirror exact.
    ni, ns = len(indep), len(left)
    v[ni + ns:] = v[ni:ni + ns] * np.array([-1.0, 1.0, 1.0])
    f = new_of_old[faces]
    new_mirror = np.concatenate([np.arange(ni), np.arange(ni + ns, ni + 2 * ns), np.arange(ni, ni + ns)])

    # Classify faces.
    key = {tuple(sorted(t)): i for i, t in enumerate(f.tolist())}
    twin = np.array([key.get(tuple(sorted(new_mirror[t])), -1) for t in f.tolist()])
    if np.any(twin < 0):
        raise ValueError("mesh faces are not symmetric about x = 0")
    self_sym = np.flatnonzero(twin == np.arange(len(f)))
    cx = v[f].mean(axis=1)[:, 0]
    left_f = np.flatnonzero((twin != np.arange(len(f))) & (cx > 0))
    right_f = np.empty_like(left_f)
    # Right twin of left face (a, b, c), wound outward, is (m(a), m(c), m(b)).
    lf = f[left_f]
    right_faces = new_mirror[lf][:, [0, 2, 1]]
    right_f[:] = twin[left_f]
    faces_new = np.concatenate([f[self_sym], lf, right_faces])
    ns_f = len(left_f)
    nss = len(self_sym)
    if nss + 2 * ns_f != len(f):
        raise ValueError("mesh faces do not split into self-symmetric and mirrored pairs")
    face_mirror = np.concatenate([np.arange(nss), np.arange(nss + ns_f, nss + 2 * ns_f),
                                  np.arange(nss, nss + ns_f)])
    uvs = face_uvs_from_sphere(v, faces_new)
    return SymmetricMesh(v, faces_new, ni, ns, nss, ns_f, new_mirror, face_mirror, uvs)


@lru_cache(maxsize=8)
def _symmetric_icosphere_cached(level: int) -> SymmetricMesh:
    return symmetric_mesh(*icosphere(level))


def symmetric_icosphere(level: int = 3) -> SymmetricMesh:
    """The unit icosphere at ``level`` as a :class:`SymmetricMesh` (cached; arrays shared,
    treat them as read-only)."""
    return _symmetric_icosphere_cached(int(level))


# --------------------------------------------------------------------------- Laplacian

def cotangent_entries(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cotangent weights as ``(rows, cols, vals)`` triplets, one pair per face corner
    (an edge's two faces give it two entries each way, to be summed): ``vals`` are
    ``cot / 2`` of the angle opposite the edge. NumPy only, so a caller that does not need a
    SciPy matrix (:class:`Laplacian`) does not pay SciPy's import."""
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
        a = v[i] - v[o]
        b = v[j] - v[o]
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        cot = np.einsum("ij,ij->i", a, b) / np.maximum(cross, 1e-12)
        rows += [i, j]
        cols += [j, i]
        vals += [cot / 2, cot / 2]
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)


def cotangent_weights(verts: np.ndarray, faces: np.ndarray) -> "sp.csr_matrix":
    """Symmetric ``(V, V)`` matrix of cotangent weights ``w_ij = (cot a + cot b) / 2``."""
    import scipy.sparse as sp

    rows, cols, vals = cotangent_entries(verts, faces)
    n = len(verts)
    return sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()


def cotangent_laplacian(verts: np.ndarray, faces: np.ndarray) -> "sp.csr_matrix":
    """Row-normalised cotangent Laplacian ``L = I - D^-1 W`` as a ``(V, V)`` CSR matrix.

    ``(L V)_i = v_i - sum_j w_ij v_j / sum_j w_ij``: zero on a flat patch, the mean
    curvature normal direction on a curved one. Rows sum to zero.
    """
    import scipy.sparse as sp

    W = cotangent_weights(verts, faces)
    d = np.asarray(W.sum(axis=1)).ravel()
    d = np.where(np.abs(d) < 1e-12, 1.0, d)
    return (sp.identity(W.shape[0], format="csr") - sp.diags(1.0 / d) @ W).tocsr()


# --------------------------------------------------------------------------- UV map

def sphere_uv(points):
    """Spherical UV ``(..., 2)`` in [-1, 1] of points ``(..., 3)`` by their direction.

    ``u = (atan2(y, x) + pi) / pi - 1``, ``v = 2 arccos(z / r) / pi - 1`` (the release's map).
    Works on numpy arrays and torch tensors.
    """
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(points, torch.Tensor):
        r = points.norm(dim=-1).clamp_min(1e-12)
        theta = torch.arccos((points[..., 2] / r).clamp(-1, 1))
        phi = torch.atan2(points[..., 1], points[..., 0])
        return torch.stack([(phi + torch.pi) / torch.pi - 1, theta / torch.pi * 2 - 1], dim=-1)
    p = np.asarray(points, dtype=np.float64)
    r = np.maximum(np.linalg.norm(p, axis=-1), 1e-12)
    theta = np.arccos(np.clip(p[..., 2] / r, -1, 1))
    phi = np.arctan2(p[..., 1], p[..., 0])
    return np.stack([(phi + np.pi) / np.pi - 1, theta / np.pi * 2 - 1], axis=-1)


def face_uvs_from_sphere(verts: np.ndarray, faces: np.ndarray, pole_eps: float = 1e-9) -> np.ndarray:
    """Per-corner UVs ``(F, 3, 2)`` with the seam and poles handled.

    A face whose corners' ``u`` span more than 1 (half the texture width) crosses the
    seam at ``u = +-1``: its negative ``u`` are moved up by 2, so the face interpolates
    across the seam instead of across the whole texture. A corner at a pole (where ``u``
    is undefined) takes the mean ``u`` of the other corners.
    """
    v = np.asarray(verts, dtype=np.float64)
    uv = sphere_uv(v)[np.asarray(faces)]  # (F, 3, 2)
    xy = np.linalg.norm(v[:, :2], axis=1) / np.maximum(np.linalg.norm(v, axis=1), 1e-12)
    pole = (xy < pole_eps)[np.asarray(faces)]  # (F, 3)
    u = uv[..., 0].copy()
    u_np = np.where(pole, np.nan, u)
    span = np.nanmax(u_np, axis=1) - np.nanmin(u_np, axis=1)
    cross = span > 1.0
    u = np.where(cross[:, None] & (u < 0), u + 2.0, u)
    u_np = np.where(pole, np.nan, u)
    mean_u = np.nanmean(u_np, axis=1)
    u = np.where(pole, mean_u[:, None], u)
    uv[..., 0] = u
    return uv


# The torch half of the API lives in :mod:`cmr_cli._mesh_torch` and is imported on first
# use, so numpy-only work (SfM, init-meanshape, export) does not pay for importing torch.
_TORCH_API = ("expand_free", "to_free", "Laplacian", "smoothness_energy", "face_normals",
              "vertex_normals", "sample_uv_texture")


def __getattr__(name: str):
    if name in _TORCH_API:
        from . import _mesh_torch

        return getattr(_mesh_torch, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
