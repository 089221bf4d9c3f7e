"""Robust Levenberg-Marquardt for scaled-orthographic cameras and a shared keypoint shape.

All keypoints here are *normalised*: pixel coordinates minus a per-image centre, divided
by the image's bbox size ``max(w, h)``; so residuals are fractions of the bbox. A camera
``(R (3,3), s, t (2,))`` maps an object point ``X`` to ``s * (R X)[:2] + t``.

Loss: the Cauchy (Lorentzian) robust loss on each keypoint's 2D residual norm ``e``,
``rho(e) = c^2 / 2 * log(1 + (e / c)^2)``, minimised by iteratively reweighted
Gauss-Newton with Levenberg-Marquardt damping. Cauchy is re-descending: a grossly wrong
keypoint (``e >> c``) ends with almost no weight, unlike Huber / soft-L1 whose pull stays
linear. Rotations are updated on the left, ``R <- exp([w]_x) R``.

- :func:`refine_cameras` optimises every camera independently (shape fixed), each with its
  own damping, vectorised over images.
- :func:`bundle_adjust` optimises the shape parameters and every camera jointly; the
  camera blocks are eliminated with the Schur complement, so one step costs a batched
  6x6 inverse per image and one ``P x P`` solve (``P`` shape parameters).
- :func:`init_cameras` gives starting cameras for a known shape with no prior camera: a
  grid over viewing directions with the in-plane rotation, scale and translation solved in
  closed form, plus the affine fit projected onto a scaled rotation, plus the "Necker"
  (depth-flipped) variant of each; the best after refinement wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import complete_rotation, project_to_so3, rodrigues, stiefel_project

__all__ = ["Cams", "cauchy_weight", "cauchy_cost", "residuals", "refine_cameras", "bundle_adjust",
           "init_cameras", "affine_cameras", "necker", "robust_scale"]


@dataclass
class Cams:
    """A batch of N scaled-orthographic cameras (normalised units).

    Attributes:
        R: ``(N, 3, 3)`` proper rotations, object -> camera.
        s: ``(N,)`` scales.
        t: ``(N, 2)`` translations.
    """

    R: np.ndarray
    s: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return int(self.s.shape[0])

    def copy(self) -> "Cams":
        return Cams(self.R.copy(), self.s.copy(), self.t.copy())

    def take(self, idx) -> "Cams":
        return Cams(self.R[idx], self.s[idx], self.t[idx])

    def put(self, idx, other: "Cams") -> None:
        self.R[idx], self.s[idx], self.t[idx] = other.R, other.s, other.t

    @staticmethod
    def concat(cs: list["Cams"]) -> "Cams":
        return Cams(np.concatenate([c.R for c in cs]), np.concatenate([c.s for c in cs]),
                    np.concatenate([c.t for c in cs]))

    def fix_sign(self) -> "Cams":
        """Make every scale positive (``-s, R`` is ``s, Rz(pi) R``)."""
        neg = self.s < 0
        if np.any(neg):
            self.R[neg] = np.diag([-1.0, -1.0, 1.0]) @ self.R[neg]
            self.s[neg] = -self.s[neg]
        return self


def cauchy_weight(e: np.ndarray, c: float) -> np.ndarray:
    """IRLS weight ``1 / (1 + (e / c)^2)`` of residual norms ``e``."""
    return 1.0 / (1.0 + (e / c) ** 2)


def cauchy_cost(e: np.ndarray, c: float) -> np.ndarray:
    """Cauchy loss ``c^2 / 2 * log(1 + (e / c)^2)`` of residual norms ``e``."""
    return 0.5 * c * c * np.log1p((e / c) ** 2)


def residuals(W: np.ndarray, X: np.ndarray, cams: Cams) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``(N, K, 2)`` (projection minus observation) and the camera-frame points.

    Args:
        W: ``(N, K, 2)`` normalised observations.
        X: ``(K, 3)`` shared shape, or ``(N, K, 3)`` one per camera.

    Returns:
        ``(r (N, K, 2), Y (N, K, 3))`` with ``Y = R X`` (unscaled camera-frame points).
    """
    if X.ndim == 2:
        Y = (cams.R @ X.T).transpose(0, 2, 1)
    else:
        Y = X @ cams.R.transpose(0, 2, 1)
    r = cams.s[:, None, None] * Y[..., :2] + cams.t[:, None, :] - W
    return r, Y


def robust_scale(e: np.ndarray, vis: np.ndarray, lo: float = 0.01, hi: float = 0.05) -> float:
    """A Cauchy scale from current residual norms: twice their median, clipped to [lo, hi].

    Residuals are fractions of the bbox. The cap keeps articulated parts (spread wings, a
    turned head) from steering a camera: beyond 5% of the box a keypoint counts less and
    less.
    """
    v = e[vis]
    if v.size == 0:
        return hi
    return float(np.clip(2.0 * np.median(v), lo, hi))


def _camera_jacobian(Y: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``(N, K, 2, 6)`` Jacobian of the residual w.r.t. ``[s, tx, ty, wx, wy, wz]``."""
    N, K, _ = Y.shape
    J = np.zeros((N, K, 2, 6))
    J[..., 0] = Y[..., :2]
    J[:, :, 0, 1] = 1.0
    J[:, :, 1, 2] = 1.0
    ss = s[:, None]
    # d(R X)/dw = -[Y]_x ; rows x and y, times s.
    J[:, :, 0, 4] = ss * Y[..., 2]
    J[:, :, 0, 5] = -ss * Y[..., 1]
    J[:, :, 1, 3] = -ss * Y[..., 2]
    J[:, :, 1, 5] = ss * Y[..., 0]
    return J


def _apply(cams: Cams, d: np.ndarray) -> Cams:
    return Cams(rodrigues(d[:, 3:6]) @ cams.R, cams.s + d[:, 0], cams.t + d[:, 1:3])


def _cost_per_image(W, vis, X, cams, c):
    """``(N,)`` robust cost of each image."""
    r, _ = residuals(W, X, cams)
    e = np.sqrt((r ** 2).sum(-1))
    return (cauchy_cost(e, c) * vis).sum(1)


def refine_cameras(W: np.ndarray, vis: np.ndarray, X: np.ndarray, cams: Cams, c: float,
                   iters: int = 30, tol: float = 1e-10) -> tuple[Cams, np.ndarray]:
    """Refine each camera against a fixed shape (per-image LM, vectorised).

    Args:
        W: ``(N, K, 2)`` normalised observations; vis ``(N, K)`` bool.
        X: ``(K, 3)`` shape (or ``(N, K, 3)``).
        cams: starting cameras (not modified).
        c: Cauchy scale (normalised units).

    Returns:
        ``(cams, cost (N,))`` the refined cameras and their robust costs.
    """
    cams = cams.copy()
    visf = vis.astype(np.float64)
    N = len(cams)
    lam = np.full(N, 1e-3)
    cost = _cost_per_image(W, visf, X, cams, c)
    active = np.ones(N, dtype=bool)
    for _ in range(iters):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        sub = cams.take(idx)
        Wi, vi = W[idx], visf[idx]
        Xi = X if X.ndim == 2 else X[idx]
        r, Y = residuals(Wi, Xi, sub)
        e = np.sqrt((r ** 2).sum(-1))
        w = cauchy_weight(e, c) * vi
        n = len(idx)
        K = Y.shape[1]
        J = _camera_jacobian(Y, sub.s).reshape(n, 2 * K, 6)
        Jw = J * np.repeat(w, 2, axis=1)[..., None]
        JwT = Jw.transpose(0, 2, 1)
        H = JwT @ J
        g = (JwT @ r.reshape(n, 2 * K, 1))[..., 0]
        diag = np.diagonal(H, axis1=1, axis2=2)
        eps = 1e-12 + 1e-9 * diag.mean(1)
        Hl = H + (lam[idx, None] * diag + eps[:, None])[:, :, None] * np.eye(6)
        d = -np.linalg.solve(Hl, g[..., None])[..., 0]
        new = _apply(sub, d)
        new_cost = _cost_per_image(Wi, vi, Xi, new, c)
        ok = new_cost < cost[idx]
        good = idx[ok]
        cams.put(good, new.take(ok))
        rel = (cost[good] - new_cost[ok]) / np.maximum(cost[good], 1e-300)
        cost[good] = new_cost[ok]
        lam[good] = np.maximum(lam[good] * 0.3, 1e-9)
        lam[idx[~ok]] *= 10.0
        done = np.zeros(N, dtype=bool)
        done[good[rel < tol]] = True
        done[idx[~ok][lam[idx[~ok]] > 1e8]] = True
        active &= ~done
    cams.R = project_to_so3(cams.R)
    cams.fix_sign()
    return cams, cost


def bundle_adjust(W: np.ndarray, vis: np.ndarray, G: np.ndarray, theta: np.ndarray, cams: Cams,
                  c: float, iters: int = 30, tol: float = 1e-5,
                  stats: dict | None = None) -> tuple[np.ndarray, Cams, float]:
    """Jointly refine the shape ``S = G @ theta`` and every camera (LM + Schur complement).

    Args:
        W: ``(N, K, 2)`` normalised observations; vis ``(N, K)`` bool.
        G: ``(K, 3, P)`` shape parameterisation (see :class:`~.geometry.ShapeParam`).
        theta: ``(P,)`` starting shape parameters.
        cams: starting cameras.
        c: Cauchy scale.
        stats: if given, receives ``steps`` (accepted) and ``tries`` (solves).

    Returns:
        ``(theta, cams, cost)``. The gauge (global rotation, shape scale vs camera scale,
        shape translation vs camera translation) is left to the damping; fix it afterwards.
    """
    cams = cams.copy()
    theta = theta.copy()
    visf = vis.astype(np.float64)
    N, K = vis.shape
    P = G.shape[2]
    lam = 1e-4
    Gf = G.reshape(K * 3, P)

    def total(th, cm):
        X = G @ th
        return float(_cost_per_image(W, visf, X, cm, c).sum())

    cost = total(theta, cams)
    steps = tries = 0
    for _ in range(iters):
        X = G @ theta
        r, Y = residuals(W, X, cams)
        e = np.sqrt((r ** 2).sum(-1))
        w = cauchy_weight(e, c) * visf
        # Camera blocks (weighted normal equations per image).
        Jc = _camera_jacobian(Y, cams.s)  # (N, K, 2, 6)
        JcW = Jc * w[..., None, None]
        JcT = JcW.reshape(N, 2 * K, 6).transpose(0, 2, 1)  # (N, 6, 2K)
        Hcc = JcT @ Jc.reshape(N, 2 * K, 6)
        gc = (JcT @ r.reshape(N, 2 * K, 1))[..., 0]
        # Shape blocks: d r_nk / d theta = s_n R_n[:2] G_k, assembled without the
        # (N, K, 2, P) Jacobian.
        R2s = cams.R[:, :2, :] * cams.s[:, None, None]  # (N, 2, 3)
        C = JcW.transpose(0, 1, 3, 2) @ R2s[:, None]  # (N, K, 6, 3)
        Hcs = C.transpose(0, 2, 1, 3).reshape(N, 6, K * 3) @ Gf  # (N, 6, P)
        RtR = (R2s.transpose(0, 2, 1) @ R2s).reshape(N, 9)
        B = (w.T @ RtR).reshape(K, 3, 3)
        Hss = np.einsum("kip,kij,kjq->pq", G, B, G, optimize=True)
        u = (w[..., None] * r) @ R2s  # (N, K, 3): sum over the 2 rows
        gs = Gf.T @ u.sum(0).reshape(-1)
        dc_ = np.diagonal(Hcc, axis1=1, axis2=2)
        ds_ = np.diag(Hss)
        eps_c = 1e-12 + 1e-9 * dc_.mean(1)
        eps_s = 1e-12 + 1e-9 * ds_.mean()
        improved = False
        while lam < 1e8:
            Hl = Hcc + (lam * dc_ + eps_c[:, None])[:, :, None] * np.eye(6)
            Ainv = np.linalg.inv(Hl)
            T = Ainv @ Hcs  # (N, 6, P)
            Sred = Hss + np.diag(lam * ds_ + eps_s) - Hcs.reshape(N * 6, P).T @ T.reshape(N * 6, P)
            bred = gs - T.reshape(N * 6, P).T @ gc.reshape(-1)
            dth = -np.linalg.solve(Sred, bred)
            dcam = -(Ainv @ (gc + Hcs @ dth)[..., None])[..., 0]
            th_new = theta + dth
            cm_new = _apply(cams, dcam)
            new_cost = total(th_new, cm_new)
            tries += 1
            if new_cost < cost:
                steps += 1
                rel = (cost - new_cost) / max(cost, 1e-300)
                theta, cams, cost = th_new, cm_new, new_cost
                lam = max(lam * 0.3, 1e-9)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < tol:
            break
    if stats is not None:
        stats["steps"] = stats.get("steps", 0) + steps
        stats["tries"] = stats.get("tries", 0) + tries
    cams.R = project_to_so3(cams.R)
    cams.fix_sign()
    return theta, cams, cost


# --------------------------------------------------------------------------- initialisation

def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z ** 2)
    phi = np.pi * (3 - np.sqrt(5)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _view_bases(n: int) -> np.ndarray:
    """``(n, 3, 3)`` rotations whose third rows (camera z axes) cover the sphere."""
    d = _fibonacci_sphere(n)
    a = np.where(np.abs(d[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(a, d)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    return np.stack([e1, e2, d], axis=1)


def _grid_candidates(W, vis, X, n_dirs: int, top: int, chunk: int = 512) -> list[Cams]:
    """The ``top`` best grid cameras per image (closed-form roll, scale, translation)."""
    B = _view_bases(n_dirs)  # (G, 3, 3)
    P2 = np.einsum("gij,kj->gki", B[:, :2], X)  # (G, K, 2)
    zp = P2[..., 0] + 1j * P2[..., 1]  # (G, K)
    N = W.shape[0]
    out_R = np.zeros((top, N, 3, 3))
    out_s = np.zeros((top, N))
    out_t = np.zeros((top, N, 2))
    for a in range(0, N, chunk):
        b = min(N, a + chunk)
        v = vis[a:b].astype(np.float64)  # (n, K)
        nv = np.maximum(v.sum(1), 1.0)
        zw = W[a:b, :, 0] + 1j * W[a:b, :, 1]
        mw = (zw * v).sum(1) / nv  # (n,)
        zw0 = (zw - mw[:, None]) * v
        mp = (v @ zp.T) / nv[:, None]  # (n, G)
        # sum_k v (zp_k - mp) conj * zw0_k ;  sum_k v |zp_k - mp|^2
        cross = zw0 @ np.conj(zp).T - np.conj(mp) * zw0.sum(1)[:, None]
        pp = v @ (np.abs(zp) ** 2).T - nv[:, None] * np.abs(mp) ** 2
        pp = np.maximum(pp, 1e-12)
        ww = (np.abs(zw0) ** 2).sum(1)
        res = ww[:, None] - np.abs(cross) ** 2 / pp  # (n, G)
        best = np.argsort(res, axis=1)[:, :top]  # (n, top)
        acoef = cross / pp  # complex similarity: zw0 ~ a * (zp - mp)
        for j in range(top):
            g = best[:, j]
            aj = acoef[np.arange(b - a), g]
            phi = np.angle(aj)
            cph, sph = np.cos(phi), np.sin(phi)
            Rz = np.zeros((b - a, 3, 3))
            Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cph, -sph, sph, cph, 1.0
            R = Rz @ B[g]
            s = np.abs(aj)
            zt = mw - aj * mp[np.arange(b - a), g]
            out_R[j, a:b], out_s[j, a:b] = R, s
            out_t[j, a:b] = np.stack([zt.real, zt.imag], -1)
    return [Cams(out_R[j], out_s[j], out_t[j]) for j in range(top)]


def affine_cameras(W, vis, X) -> Cams:
    """Affine least-squares camera per image, projected to a scaled rotation (needs 4+
    visible keypoints); translations re-fitted for the projected motion."""
    v = vis.astype(np.float64)
    K = X.shape[0]
    Z = np.concatenate([X, np.ones((K, 1))], axis=1)  # (K, 4)
    A = (v @ (Z[:, :, None] * Z[:, None, :]).reshape(K, 16)).reshape(-1, 4, 4) + 1e-9 * np.eye(4)
    Bm = (W * v[..., None]).transpose(0, 2, 1) @ Z  # (N, 2, 4)
    MT = np.linalg.solve(A, Bm.transpose(0, 2, 1))  # (N, 4, 2)
    M = MT.transpose(0, 2, 1)
    rows, sc = stiefel_project(M[:, :, :3])
    R = complete_rotation(rows)
    Y = (R @ X.T).transpose(0, 2, 1)[..., :2] * sc[:, None, None]
    t = ((W - Y) * v[..., None]).sum(1) / np.maximum(v.sum(1), 1.0)[:, None]
    return Cams(R, sc, t)


def necker(cams: Cams, W: np.ndarray, vis: np.ndarray, X: np.ndarray) -> Cams:
    """The depth-reversed ("Necker") alternative of each camera for a fixed shape.

    For the best-fit plane of the image's visible keypoints (unit normal ``n``), the
    rotation ``D_z R H_n`` (``H_n = I - 2 n n^T``) projects every point of that plane exactly
    like ``R``; when the visible keypoints are nearly planar the two are competing minima.
    """
    v = vis.astype(np.float64)
    nv = np.maximum(v.sum(1), 1.0)
    m = (v @ X) / nv[:, None]
    Xc = X[None] - m[:, None]
    C = (Xc * v[..., None]).transpose(0, 2, 1) @ Xc
    _, V = np.linalg.eigh(C)
    n = V[:, :, 0]
    H = np.eye(3) - 2 * n[:, :, None] * n[:, None, :]
    R = np.diag([1.0, 1.0, -1.0]) @ cams.R @ H
    # keep the plane's centroid projection: t' = t + s P (R m - R' m)
    dm = ((cams.R - R) @ m[..., None])[..., 0]
    return Cams(R, cams.s.copy(), cams.t + cams.s[:, None] * dm[:, :2])


def init_cameras(W: np.ndarray, vis: np.ndarray, X: np.ndarray, c: float, n_dirs: int = 96,
                 top: int = 2, iters: int = 25, extra: list[Cams] | None = None) -> tuple[Cams, np.ndarray]:
    """Best cameras for a known shape from several starts (see the module doc).

    Args:
        W: ``(N, K, 2)`` normalised observations; vis ``(N, K)`` bool (3+ visible per image
            for a meaningful camera).
        X: ``(K, 3)`` shape.
        c: Cauchy scale.
        extra: further starting cameras (for example a previous estimate).

    Returns:
        ``(cams, cost (N,))``.
    """
    starts = _grid_candidates(W, vis, X, n_dirs, top)
    starts.append(affine_cameras(W, vis, X))
    if extra:
        starts.extend(extra)
    starts = starts + [necker(s, W, vis, X) for s in starts]
    C = len(starts)
    N = W.shape[0]
    allc = Cams.concat(starts)
    # A few steps from every start, then the best start of each image to convergence.
    ref, cost = refine_cameras(np.tile(W, (C, 1, 1)), np.tile(vis, (C, 1)), X, allc, c, iters=min(5, iters))
    cost = cost.reshape(C, N)
    best = np.argmin(cost, axis=0)
    idx = best * N + np.arange(N)
    return refine_cameras(W, vis, X, ref.take(idx), c, iters=iters)
