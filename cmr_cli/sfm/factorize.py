"""Rigid factorisation with missing data, and the metric upgrade to scaled-orthographic cameras.

The measurement model (normalised keypoints, see :mod:`.refine`): view ``i`` sees keypoint
``k`` at ``w_ik = M_i S_k + t_i`` with ``M_i (2, 3)`` and ``t_i (2,)``, observed only where
visible. Steps (Marques & Costeira style, vectorised over views):

1. **Affine factorisation.** EM low-rank imputation (fill the missing entries from the
   current rank-3-plus-translation fit, re-centre, truncated SVD via the ``K x K`` Gram
   matrix), then alternating least squares on the observed entries only: per-view affine
   ``[M_i | t_i]`` (a 4x4 solve each), then per-keypoint ``S_k`` (a 3x3 solve each).
2. **Metric upgrade.** The affine solution is ``M Q``, ``Q^-1 S`` for an unknown ``Q``.
   ``L = Q Q^T`` (6 unknowns) satisfies, for every view with rows ``a, b``:
   ``a L a^T = b L b^T`` and ``a L b^T = 0`` (scaled orthonormal rows). The least-squares
   null vector gives ``L``; its nearest positive definite matrix gives ``Q``.
3. **Scaled-orthographic alternation.** Per view: affine fit, project ``M_i`` onto the
   nearest ``c_i U V^T``, re-solve ``t_i``; then per-keypoint shape; with Cauchy IRLS
   weights so a few bad keypoints do not steer it.

The result is defined up to a rotation *and a reflection* of the shape (with the cameras
compensating); :mod:`.pipeline` fixes both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CmrError
from .geometry import complete_rotation, stiefel_project
from .refine import Cams, cauchy_weight, robust_scale

__all__ = ["Factorisation", "factorize"]


@dataclass
class Factorisation:
    """Output of :func:`factorize`.

    Attributes:
        S: ``(K, 3)`` shape (arbitrary rotation / reflection, roughly unit scale).
        cams: ``(M,)`` scaled-orthographic cameras, one per input view (proper rotations).
        rms: RMS reprojection error of the observed entries (normalised units).
    """

    S: np.ndarray
    cams: Cams
    rms: float


def _affine_cams(W, w, S):
    """Weighted affine ``[M | t]`` per view: returns ``M (N, 2, 3)``, ``t (N, 2)``."""
    K = S.shape[0]
    Z = np.concatenate([S, np.ones((K, 1))], axis=1)  # (K, 4)
    A = (w @ (Z[:, :, None] * Z[:, None, :]).reshape(K, 16)).reshape(-1, 4, 4)
    tr = A[:, 0, 0] + A[:, 1, 1] + A[:, 2, 2] + A[:, 3, 3]
    A = A + (1e-9 * tr + 1e-12)[:, None, None] * np.eye(4)
    B = (W * w[..., None]).transpose(0, 2, 1) @ Z  # (N, 2, 4)
    MT = np.linalg.solve(A, B.transpose(0, 2, 1))
    M = MT.transpose(0, 2, 1)
    return M[:, :, :3], M[:, :, 3]


def _shape_from_cams(W, w, M, t):
    """Weighted least-squares keypoints ``(K, 3)`` for fixed affine cameras."""
    N, K, _ = W.shape
    R = (W - t[:, None, :]) * w[..., None]  # (N, K, 2)
    MtM = (M.transpose(0, 2, 1) @ M).reshape(N, 9)  # (N, 9)
    A = (w.T @ MtM).reshape(K, 3, 3)
    b = R.transpose(1, 0, 2).reshape(K, 2 * N) @ M.reshape(2 * N, 3)  # (K, 3)
    tr = A[:, 0, 0] + A[:, 1, 1] + A[:, 2, 2]
    A = A + (1e-9 * tr + 1e-12)[:, None, None] * np.eye(3)
    return np.linalg.solve(A, b[..., None])[..., 0]


def _impute(W, vis, iters):
    """EM rank-3 + translation imputation; returns ``(M (N,2,3), t (N,2), S (K,3))``."""
    N, K, _ = W.shape
    X = np.where(vis[..., None], W, 0.0)
    nv = np.maximum(vis.sum(1), 1)
    mean = X.sum(1) / nv[:, None]
    X = np.where(vis[..., None], W, mean[:, None, :])
    for it in range(iters):
        mu = X.mean(axis=1)  # (N, 2)
        Xc = (X - mu[:, None]).transpose(0, 2, 1).reshape(2 * N, K)
        C = Xc.T @ Xc
        _, V = np.linalg.eigh(C)
        V3 = V[:, -3:]
        L = (Xc @ V3) @ V3.T
        est = L.reshape(N, 2, K).transpose(0, 2, 1) + mu[:, None]
        X = np.where(vis[..., None], W, est)
    mu = X.mean(axis=1)
    Xc = (X - mu[:, None]).transpose(0, 2, 1).reshape(2 * N, K)
    _, V = np.linalg.eigh(Xc.T @ Xc)
    V3 = V[:, -3:]
    M = (Xc @ V3).reshape(N, 2, 3)
    return M, mu, V3.copy()


def _metric_upgrade(M):
    """``Q (3, 3)`` making the affine motions ``M (N, 2, 3)`` scaled orthographic."""
    a, b = M[:, 0], M[:, 1]

    def coeffs(u, v):
        return np.stack([u[:, 0] * v[:, 0], u[:, 0] * v[:, 1] + u[:, 1] * v[:, 0],
                         u[:, 0] * v[:, 2] + u[:, 2] * v[:, 0], u[:, 1] * v[:, 1],
                         u[:, 1] * v[:, 2] + u[:, 2] * v[:, 1], u[:, 2] * v[:, 2]], -1)

    nrm = np.maximum((a ** 2).sum(1) + (b ** 2).sum(1), 1e-300)[:, None]
    A = np.concatenate([(coeffs(a, a) - coeffs(b, b)) / nrm, coeffs(a, b) / nrm])
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    l = Vt[-1]
    L = np.array([[l[0], l[1], l[2]], [l[1], l[3], l[4]], [l[2], l[4], l[5]]])
    if np.einsum("ni,ij,nj->n", a, L, a).sum() < 0:
        L = -L
    w, V = np.linalg.eigh(L)
    if w.max() <= 0:
        raise CmrError("the metric upgrade failed: the keypoints do not look like views of one rigid shape")
    w = np.maximum(w, 1e-3 * w.max())
    return V * np.sqrt(w)


def factorize(W: np.ndarray, vis: np.ndarray, impute_iters: int = 15, affine_iters: int = 10,
              metric_iters: int = 20) -> Factorisation:
    """Rigid scaled-orthographic factorisation of normalised keypoints with missing data.

    Args:
        W: ``(N, K, 2)`` normalised observations (views; include mirrored copies to use
            symmetry). Entries where ``vis`` is False are ignored.
        vis: ``(N, K)`` bool; every view should have 4+ visible keypoints and every keypoint
            should be visible in some view.
    """
    N, K, _ = W.shape
    if N < 2:
        raise CmrError("SfM needs at least 2 views with 4 or more visible keypoints")
    w = vis.astype(np.float64)
    M, t, S = _impute(W, vis, impute_iters)
    wt = w
    ca = None
    for it in range(affine_iters):
        S = _shape_from_cams(W, wt, M, t)
        M, t = _affine_cams(W, wt, S)
        if it >= 1:  # IRLS: a few grossly wrong keypoints must not bend the affine fit
            e = np.sqrt((((M @ S.T).transpose(0, 2, 1) + t[:, None] - W) ** 2).sum(-1))
            ca = robust_scale(e, vis) if ca is None else ca
            wt = w * cauchy_weight(e, ca)
    Q = _metric_upgrade(M)
    M = M @ Q
    S = S @ np.linalg.inv(Q).T
    # Normalise the overall scale (shape diameter about 2).
    d = np.linalg.norm(S[:, None] - S[None], axis=-1).max()
    S = S * (2.0 / max(d, 1e-12))
    M = M * (d / 2.0)
    rows, sc = stiefel_project(M)
    c = None
    for it in range(metric_iters):
        # shape step for scaled orthographic motions
        S = _shape_from_cams(W, wt, rows * sc[:, None, None], t)
        Ma, t = _affine_cams(W, wt, S)
        rows, sc = stiefel_project(Ma)
        P = (rows @ S.T).transpose(0, 2, 1) * sc[:, None, None]
        t = ((W - P) * wt[..., None]).sum(1) / np.maximum(wt.sum(1), 1e-12)[:, None]
        r = P + t[:, None] - W
        e = np.sqrt((r ** 2).sum(-1))
        if c is None:
            c = robust_scale(e, vis)
        wt = w * cauchy_weight(e, c)
    P = (rows @ S.T).transpose(0, 2, 1) * sc[:, None, None] + t[:, None]
    e = np.sqrt(((P - W) ** 2).sum(-1))
    rms = float(np.sqrt((e[vis] ** 2).mean()))
    return Factorisation(S, Cams(complete_rotation(rows), sc, t), rms)
