"""The paper's mean-shape initialisation: a symmetric icosphere pushed onto the keypoint hull.

:func:`init_meanshape` moves every vertex of the unit icosphere (subdivision 3: 642
vertices, 1280 faces) along its ray from the origin to the *furthest* intersection with the
convex hull of the SfM keypoint shape ``S``; a vertex whose ray misses the hull keeps its
place (the release's rule). The ray/hull intersection is exact and analytic: with the hull
written as half-spaces ``n_j . x + b_j <= 0``, the ray ``t d`` (``t >= 0``) is inside for
``t`` in ``[max(0, max_{n.d<0} -b/n.d), min_{n.d>0} -b/n.d]``; the upper end is the furthest
intersection, and an empty interval is a miss. When the origin is inside the hull (our SfM
shapes are centred) every ray exits exactly once. The result is made exactly symmetric:
mirrored pairs are averaged (``x -> -x``) and on-plane vertices get x = 0, so it is exact in
the free-vertex parameterisation (:func:`cmr_cli.mesh.expand_free` rebuilds it).

File (``.npz``, written by :func:`save_meanshape`, read by :func:`load_meanshape`):

====================  =========================  ===========================================
key                   shape / dtype              meaning
====================  =========================  ===========================================
``verts``             ``(V, 3)`` float64         mesh vertices, canonical frame, symmetric
``faces``             ``(F, 3)`` int64           0-based, outward winding
``num_indep``         int                        vertices on x = 0 (listed first)
``num_sym``           int                        mirror pairs (left, then right)
``face_uvs``          ``(F, 3, 2)`` float64      per-corner sphere UVs in [-1, 1] (u past 1 at
                                                 the seam; see :mod:`cmr_cli.mesh`)
``mirror``            ``(V,)`` int64             index of each vertex's mirror
``kp_shape``          ``(K, 3)`` float64         the keypoint shape ``S.T``
``subdivisions``      int                        icosphere level
``conv_tri``          ``(T, 3)`` int64           0-based faces from the SfM file (Delaunay
                                                 faces of ``kp_shape``; may be empty)
``num_self_faces``    int                        faces that are their own mirror (first)
``num_sym_faces``     int                        mirror face pairs (left, then right)
``face_mirror``       ``(F,)`` int64             index of each face's mirror twin
``hull_faces``        ``(H, 3)`` int64           0-based convex hull of ``kp_shape``
``hit``               ``(V,)`` bool              the vertex's ray met the hull
====================  =========================  ===========================================
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CmrError
from ..mesh import SymmetricMesh, symmetric_icosphere
from ..utils import atomic_path

__all__ = ["MeanShape", "convex_hull", "ray_hull_exit", "init_meanshape", "save_meanshape",
           "load_meanshape", "MAX_SUBDIVISIONS"]

MAX_SUBDIVISIONS = 6
_REQUIRED = ("verts", "faces", "num_indep", "num_sym", "face_uvs", "mirror", "kp_shape", "subdivisions")


@dataclass
class MeanShape:
    """An initial (or learned) symmetric mean mesh and the keypoint shape it came from.

    The mesh types relate in one direction: a ``MeanShape`` holds a
    :class:`~cmr_cli.mesh.SymmetricMesh`, and the model's
    :class:`~cmr_cli.model.MeshTopology` is built from that mesh with
    ``MeshTopology.from_symmetric_mesh(ms.mesh, ms.subdivisions)``.

    Attributes:
        mesh: the :class:`~cmr_cli.mesh.SymmetricMesh` (vertices moved onto the hull).
        kp_shape: ``(K, 3)`` keypoint shape (canonical frame).
        subdivisions: icosphere level.
        conv_tri: ``(T, 3)`` 0-based Delaunay faces of ``kp_shape`` (possibly empty).
        hull_faces: ``(H, 3)`` 0-based convex-hull triangles of ``kp_shape``.
        hit: ``(V,)`` bool, the vertex's ray met the hull.
    """

    mesh: SymmetricMesh
    kp_shape: np.ndarray
    subdivisions: int
    conv_tri: np.ndarray
    hull_faces: np.ndarray
    hit: np.ndarray

    @property
    def verts(self) -> np.ndarray:
        return self.mesh.verts

    @property
    def faces(self) -> np.ndarray:
        return self.mesh.faces


def convex_hull(S: np.ndarray):
    """``scipy.spatial.ConvexHull`` of ``S (K, 3)``, with a clear error on flat shapes."""
    from scipy.spatial import ConvexHull, QhullError

    S = np.asarray(S, dtype=np.float64)
    if S.ndim != 2 or S.shape[1] != 3 or S.shape[0] < 4:
        raise CmrError(f"the keypoint shape needs at least 4 points in 3D, got shape {S.shape}")
    if not np.all(np.isfinite(S)):
        raise CmrError("the keypoint shape has NaN or infinite values")
    try:
        return ConvexHull(S)
    except QhullError as e:
        raise CmrError("the keypoint shape is flat (all keypoints on a plane or a line): it has no "
                       "convex hull to initialise the mesh on") from e


def ray_hull_exit(dirs: np.ndarray, equations: np.ndarray, eps: float = 1e-12):
    """Furthest intersection of rays ``t * d`` (``t >= 0``) with a convex polytope.

    Args:
        dirs: ``(V, 3)`` ray directions from the origin.
        equations: ``(H, 4)`` half-spaces ``[n, b]`` with ``n . x + b <= 0`` inside
            (``ConvexHull.equations``).

    Returns:
        ``(t (V,), hit (V,) bool)``: the exit parameter (points are ``t * d``) and whether
        the ray meets the polytope at all.
    """
    n, b = equations[:, :3], equations[:, 3]
    nd = dirs @ n.T  # (V, H)
    with np.errstate(divide="ignore", invalid="ignore"):
        tj = -b[None, :] / nd
    t_exit = np.where(nd > eps, tj, np.inf).min(axis=1)
    t_enter = np.maximum(np.where(nd < -eps, tj, -np.inf).max(axis=1), 0.0)
    parallel_out = ((np.abs(nd) <= eps) & (b[None, :] > eps)).any(axis=1)
    hit = np.isfinite(t_exit) & (t_exit >= t_enter) & (t_exit > 0) & ~parallel_out
    return np.where(hit, t_exit, np.nan), hit


def init_meanshape(kp_shape: np.ndarray, subdivisions: int = 3, conv_tri: np.ndarray | None = None) -> MeanShape:
    """The icosphere at ``subdivisions`` moved onto the convex hull of ``kp_shape (K, 3)``.

    See the module doc for the rule; the result is exactly symmetric about x = 0.
    """
    if not (0 <= int(subdivisions) <= MAX_SUBDIVISIONS):
        raise CmrError(f"--subdivisions must be in 0..{MAX_SUBDIVISIONS}, got {subdivisions}")
    S = np.asarray(kp_shape, dtype=np.float64)
    hull = convex_hull(S)
    sphere = symmetric_icosphere(int(subdivisions))
    d = sphere.verts
    t, hit = ray_hull_exit(d, hull.equations)
    v = np.where(hit[:, None], d * t[:, None], d)
    # Exact symmetry: average each vertex with its mirror's reflection.
    F = np.array([-1.0, 1.0, 1.0])
    v = 0.5 * (v + v[sphere.mirror] * F)
    v[: sphere.num_indep, 0] = 0.0
    ni, ns = sphere.num_indep, sphere.num_sym
    v[ni + ns:] = v[ni:ni + ns] * F
    hit_sym = hit & hit[sphere.mirror]
    ct = np.zeros((0, 3), np.int64) if conv_tri is None else np.asarray(conv_tri, dtype=np.int64).reshape(-1, 3)
    return MeanShape(sphere.with_verts(v), S.copy(), int(subdivisions), ct,
                     np.asarray(hull.simplices, dtype=np.int64), hit_sym)


def save_meanshape(path: str | os.PathLike, ms: MeanShape) -> None:
    """Write ``ms`` as the ``.npz`` described in the module doc (atomically)."""
    m = ms.mesh
    arrays = dict(
        verts=np.asarray(m.verts, np.float64), faces=np.asarray(m.faces, np.int64),
        num_indep=np.int64(m.num_indep), num_sym=np.int64(m.num_sym),
        face_uvs=np.asarray(m.face_uvs, np.float64), mirror=np.asarray(m.mirror, np.int64),
        kp_shape=np.asarray(ms.kp_shape, np.float64), subdivisions=np.int64(ms.subdivisions),
        conv_tri=np.asarray(ms.conv_tri, np.int64).reshape(-1, 3),
        num_self_faces=np.int64(m.num_self_faces), num_sym_faces=np.int64(m.num_sym_faces),
        face_mirror=np.asarray(m.face_mirror, np.int64),
        hull_faces=np.asarray(ms.hull_faces, np.int64).reshape(-1, 3), hit=np.asarray(ms.hit, bool),
    )
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(buf.getvalue())


def _int(z, key, path) -> int:
    a = np.asarray(z[key])
    if a.size != 1 or not np.issubdtype(a.dtype, np.integer):
        raise CmrError(f"'{key}' must be one integer, got {a.dtype} of shape {a.shape}", path)
    return int(a.ravel()[0])


def load_meanshape(path: str | os.PathLike) -> MeanShape:
    """Read a mean-shape ``.npz``; every inconsistency is a :class:`CmrError` naming the file."""
    p = Path(path)
    if not p.is_file():
        raise CmrError("no such mean-shape file", p)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise CmrError(f"cannot read the mean-shape file: corrupt or not an .npz ({type(e).__name__}: {e})", p) from e
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise CmrError(f"not a mean-shape file: missing {', '.join(missing)} "
                       "(write one with `cmr init-meanshape`)", p)
    verts = np.asarray(data["verts"])
    faces = np.asarray(data["faces"])
    if verts.ndim != 2 or verts.shape[1] != 3 or not np.issubdtype(verts.dtype, np.floating):
        raise CmrError(f"'verts' must be V x 3 floats, got {verts.dtype} {verts.shape}", p)
    if not np.all(np.isfinite(verts)):
        raise CmrError("'verts' has NaN or infinite values", p)
    V = verts.shape[0]
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise CmrError(f"'faces' must be F x 3 integers, got {faces.dtype} {faces.shape}", p)
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        raise CmrError("'faces' index vertices outside 'verts'", p)
    ni, ns, sub = _int(data, "num_indep", p), _int(data, "num_sym", p), _int(data, "subdivisions", p)
    if ni < 0 or ns < 0 or ni + 2 * ns != V:
        raise CmrError(f"num_indep + 2 * num_sym = {ni + 2 * ns} does not match the {V} vertices", p)
    mirror = np.asarray(data["mirror"])
    if mirror.shape != (V,) or not np.issubdtype(mirror.dtype, np.integer) or \
            (V and (mirror.min() < 0 or mirror.max() >= V)):
        raise CmrError("'mirror' must be V vertex indices", p)
    uvs = np.asarray(data["face_uvs"])
    if uvs.shape != (faces.shape[0], 3, 2):
        raise CmrError(f"'face_uvs' must be {faces.shape[0]} x 3 x 2, got {uvs.shape}", p)
    kp = np.asarray(data["kp_shape"], dtype=np.float64)
    if kp.ndim != 2 or kp.shape[1] != 3:
        raise CmrError(f"'kp_shape' must be K x 3, got {kp.shape}", p)
    scale = max(float(np.abs(verts).max()) if V else 1.0, 1e-12)
    if np.abs(verts[mirror] * np.array([-1.0, 1.0, 1.0]) - verts).max(initial=0.0) > 1e-6 * scale:
        raise CmrError("the mesh is not symmetric about x = 0 under its 'mirror' indices", p)
    ct = np.asarray(data.get("conv_tri", np.zeros((0, 3), np.int64))).astype(np.int64).reshape(-1, 3)
    if "face_mirror" in data and "num_self_faces" in data and "num_sym_faces" in data:
        fm = np.asarray(data["face_mirror"]).astype(np.int64)
        nsf, nsym = _int(data, "num_self_faces", p), _int(data, "num_sym_faces", p)
        if fm.shape != (faces.shape[0],) or nsf + 2 * nsym != faces.shape[0]:
            raise CmrError("'face_mirror' / face counts do not match 'faces'", p)
    else:  # an older or foreign file: take the face bookkeeping from the icosphere
        if not (0 <= sub <= MAX_SUBDIVISIONS):
            raise CmrError(f"'subdivisions' {sub} is outside 0..{MAX_SUBDIVISIONS}", p)
        ref = symmetric_icosphere(sub)
        if ref.faces.shape != faces.shape or not np.array_equal(ref.faces, faces):
            raise CmrError("the file lacks 'face_mirror' and its faces are not the icosphere's", p)
        fm, nsf, nsym = ref.face_mirror, ref.num_self_faces, ref.num_sym_faces
    mesh = SymmetricMesh(verts.astype(np.float64), faces.astype(np.int64), ni, ns, nsf, nsym,
                         mirror.astype(np.int64), fm, uvs.astype(np.float64))
    hull = np.asarray(data.get("hull_faces", np.zeros((0, 3), np.int64))).astype(np.int64).reshape(-1, 3)
    hit = np.asarray(data.get("hit", np.ones(V, bool))).astype(bool)
    return MeanShape(mesh, kp, sub, ct, hull, hit)
