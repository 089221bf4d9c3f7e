"""Small batched geometry for SfM: rotations, Stiefel projection, symmetric shapes, axes.

Frames and units: a shape ``S`` is ``(K, 3)`` in the object frame (rows are keypoints;
files store its transpose ``3 x K``). A camera is a proper rotation ``R (3, 3)``, a scale
``s`` and a translation ``t (2,)`` with ``x = s * (R X)[:2] + t``; depth is ``(R X)_z``
(the camera looks along +z, smaller is nearer). Everything is numpy float64, batched over
a leading image axis where it says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CmrError

__all__ = ["skew", "rodrigues", "stiefel_project", "complete_rotation", "project_to_so3",
           "ShapeParam", "symmetrize", "symmetry_normal", "canonical_rotation", "max_pairwise",
           "delaunay_faces", "similarity_align", "D_Z"]

D_Z = np.diag([1.0, 1.0, -1.0])


def skew(v: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` cross-product matrices ``[v]_x`` of ``(..., 3)`` vectors."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], -1).reshape(v.shape[:-1] + (3, 3))


def rodrigues(w: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotations ``exp([w]_x)`` of axis-angle vectors ``(..., 3)`` (radians)."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    th_s = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(th_s) / th_s)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(th_s)) / th_s ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def stiefel_project(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest scaled-orthographic motions ``c * U V^T`` to affine motions ``M (N, 2, 3)``.

    Closed form: ``U V^T = (M M^T)^(-1/2) M`` with the 2x2 square root
    ``sqrt(A) = (A + sqrt(det A) I) / sqrt(tr A + 2 sqrt(det A))``; the singular values
    sum to ``sqrt(tr A + 2 sqrt(det A))``.

    Returns:
        ``(rows (N, 2, 3), c (N,))``: orthonormal row pairs and the scales (mean of the two
        singular values).
    """
    A = M @ M.transpose(0, 2, 1)  # (N, 2, 2)
    det = np.maximum(A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0], 0.0)
    sd = np.sqrt(det)
    tr = A[:, 0, 0] + A[:, 1, 1]
    ssum = np.sqrt(np.maximum(tr + 2 * sd, 1e-300))
    # sqrt(A) = (A + sd I) / ssum ; its inverse for a 2x2 [[a, b], [b, d]]
    a = (A[:, 0, 0] + sd) / ssum
    b = A[:, 0, 1] / ssum
    d = (A[:, 1, 1] + sd) / ssum
    dt = np.maximum(a * d - b * b, 1e-300)
    inv = np.stack([d, -b, -b, a], -1).reshape(-1, 2, 2) / dt[:, None, None]
    rows = inv @ M
    bad = ~(np.isfinite(rows).all(axis=(1, 2))) | (det <= 1e-24 * np.maximum(tr, 1e-300) ** 2)
    if np.any(bad):
        U, _, Vt = np.linalg.svd(M[bad], full_matrices=False)
        rows[bad] = U @ Vt
    return rows, 0.5 * ssum


def complete_rotation(rows: np.ndarray) -> np.ndarray:
    """Proper rotations ``(N, 3, 3)`` from orthonormal row pairs ``(N, 2, 3)`` (r3 = r1 x r2)."""
    r3 = np.cross(rows[:, 0], rows[:, 1])
    return np.concatenate([rows, r3[:, None]], axis=1)


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest proper rotations to ``(..., 3, 3)`` matrices (SVD, det fixed to +1)."""
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def max_pairwise(S: np.ndarray) -> float:
    """Largest distance between two keypoints of ``S (K, 3)``."""
    return float(np.linalg.norm(S[:, None] - S[None], axis=-1).max())


def symmetrize(S: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """Exactly mirror-symmetric version of ``S (K, 3)`` about x = 0.

    ``S'_k = (S_k + F S_perm[k]) / 2`` with ``F = diag(-1, 1, 1)``: flip pairs become exact
    mirrors and unpaired keypoints (``perm[k] == k``) get x = 0 exactly.
    """
    F = np.array([-1.0, 1.0, 1.0])
    out = 0.5 * (S + S[perm] * F)
    out[perm == np.arange(len(perm)), 0] = 0.0
    return out


@dataclass(frozen=True)
class ShapeParam:
    """A linear parameterisation ``S = (G @ theta)`` of a (symmetric) keypoint shape.

    With flip pairs, unpaired keypoints have parameters (y, z) and each pair (a, b) has
    (x, y, z) for ``a``, with ``b = (-x, y, z)``; without pairs every coordinate is free.

    Attributes:
        G: ``(K, 3, P)`` constant Jacobian of each keypoint w.r.t. the parameters.
    """

    G: np.ndarray

    @staticmethod
    def for_perm(perm: np.ndarray | None, K: int) -> "ShapeParam":
        if perm is None or np.all(perm == np.arange(K)):
            G = np.zeros((K, 3, 3 * K))
            for k in range(K):
                G[k, :, 3 * k:3 * k + 3] = np.eye(3)
            return ShapeParam(G)
        blocks = []
        done = set()
        for k in range(K):
            if k in done:
                continue
            j = int(perm[k])
            if j == k:
                g = np.zeros((K, 3, 2))
                g[k, 1, 0] = 1.0
                g[k, 2, 1] = 1.0
                done.add(k)
            else:
                g = np.zeros((K, 3, 3))
                g[k] = np.eye(3)
                g[j] = np.diag([-1.0, 1.0, 1.0])
                done |= {k, j}
            blocks.append(g)
        return ShapeParam(np.concatenate(blocks, axis=2))

    @property
    def num_params(self) -> int:
        return int(self.G.shape[2])

    def to_shape(self, theta: np.ndarray) -> np.ndarray:
        """``(K, 3)`` shape of parameters ``theta (P,)``."""
        return np.einsum("kip,p->ki", self.G, theta)

    def from_shape(self, S: np.ndarray) -> np.ndarray:
        """Least-squares parameters ``(P,)`` of ``S (K, 3)`` (exact for a symmetric S)."""
        A = self.G.reshape(-1, self.num_params)
        return np.linalg.lstsq(A, S.reshape(-1), rcond=None)[0]


def symmetry_normal(S: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """Unit normal ``(3,)`` of the best symmetry plane of a centred ``S (K, 3)``.

    Finds the reflection ``A`` (orthogonal, det -1) minimising ``||S A^T - S[perm]||``
    (orthogonal Procrustes) and returns the eigenvector of its -1 eigenvalue.
    """
    H = S[perm].T @ S  # maps S -> S[perm]
    U, _, Vt = np.linalg.svd(H)
    d = np.linalg.det(U @ Vt)
    D = np.diag([1.0, 1.0, -1.0 if d > 0 else 1.0])
    A = U @ D @ Vt
    A = 0.5 * (A + A.T)
    w, V = np.linalg.eigh(A)
    return V[:, 0]


def canonical_rotation(S: np.ndarray, perm: np.ndarray, x_pairs: np.ndarray, y_pairs: np.ndarray) -> np.ndarray:
    """The rotation ``Q (3, 3)`` taking a centred ``S (K, 3)`` to the canonical frame.

    +X is the symmetry-plane normal (when the category has flip pairs) oriented so that the
    ``x_pairs`` ``a -> b`` point along it (without ``x_pairs``, the first of each flip pair is
    on the +X side), or the mean ``x_pairs`` direction when there are no flip pairs; +Y is
    the mean ``y_pairs`` direction orthogonalised against X; ``Z = X x Y``. ``S @ Q.T`` is the
    aligned shape.
    """
    K = S.shape[0]
    has_pairs = perm is not None and np.any(perm != np.arange(K))
    if has_pairs:
        x = symmetry_normal(S, perm)
        if len(x_pairs):
            ref = (S[x_pairs[:, 1]] - S[x_pairs[:, 0]]).sum(0)
        else:
            a = np.flatnonzero(perm > np.arange(K))
            ref = (S[a] - S[perm[a]]).sum(0)
        if ref @ x < 0:
            x = -x
    else:
        x = (S[x_pairs[:, 1]] - S[x_pairs[:, 0]]).sum(0)
    nx = np.linalg.norm(x)
    if not np.isfinite(nx) or nx < 1e-12:
        raise CmrError("cannot fix the X axis: the x_axis keypoints coincide in the reconstruction")
    x = x / nx
    y = (S[y_pairs[:, 1]] - S[y_pairs[:, 0]]).sum(0)
    y = y - (y @ x) * x
    ny = np.linalg.norm(y)
    if ny < 1e-9 * max(max_pairwise(S), 1e-12):
        raise CmrError("cannot fix the Y axis: the y_axis pairs are parallel to the X axis in the reconstruction")
    y = y / ny
    z = np.cross(x, y)
    return np.stack([x, y, z])


def delaunay_faces(S: np.ndarray) -> np.ndarray:
    """``(4T, 3)`` 0-based faces of the Delaunay tetrahedralisation of ``S (K, 3)``.

    The release's ``conv_tri``: each tetrahedron ``(a, b, c, d)`` contributes
    ``(a, b, c), (a, b, d), (a, c, d), (b, c, d)`` (all first faces, then all second, ...);
    interior faces are kept, as in the release, so ray casting against it must take the
    furthest hit. Coplanar keypoints are joggled (qhull ``QJ``); fewer than 4 keypoints give
    an empty array.
    """
    from scipy.spatial import Delaunay
    from scipy.spatial import QhullError

    if S.shape[0] < 4:
        return np.zeros((0, 3), dtype=np.int64)
    try:
        tet = Delaunay(S).simplices
    except QhullError:
        try:
            tet = Delaunay(S, qhull_options="QJ").simplices
        except QhullError:
            return np.zeros((0, 3), dtype=np.int64)
    tet = np.asarray(tet, dtype=np.int64)
    return np.concatenate([tet[:, [0, 1, 2]], tet[:, [0, 1, 3]], tet[:, [0, 2, 3]], tet[:, [1, 2, 3]]])


def similarity_align(A: np.ndarray, B: np.ndarray, allow_reflection: bool = False):
    """Best similarity ``B ~ c * A @ Q.T + d`` (Umeyama) of point sets ``(K, 3)``.

    Returns:
        ``(Q (3, 3), c, d (3,), rms)``: ``Q`` a proper rotation (or any orthogonal matrix
        when ``allow_reflection``) and the RMS residual distance.
    """
    ma, mb = A.mean(0), B.mean(0)
    A0, B0 = A - ma, B - mb
    U, sv, Vt = np.linalg.svd(B0.T @ A0)
    D = np.eye(3)
    if not allow_reflection and np.linalg.det(U @ Vt) < 0:
        D[2, 2] = -1.0
    Q = U @ D @ Vt
    c = float(np.trace(np.diag(sv) @ D) / max((A0 ** 2).sum(), 1e-300))
    d = mb - c * Q @ ma
    res = B - (c * A @ Q.T + d)
    return Q, c, d, float(np.sqrt((res ** 2).sum(1).mean()))
