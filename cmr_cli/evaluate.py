"""Evaluation metrics, computed the way the release's evaluation code computes them.

2D (every collection):

- :func:`mask_iou`: per image ``sum(gt * p) / sum(gt + p - gt * p)`` of soft masks, then
  averaged by the caller (:class:`MaskScores`).
- :func:`iou_curve`: the fraction of instances whose IoU is at least each threshold of
  ``linspace(0, 1, 50)`` (paper Fig. 7).
- :func:`pck`: keypoint error as the L2 distance in normalised crop coordinates [-1, 1]
  times 0.55 (= pixels / max(bbox w, h) for the release's 5 % padded square crops); per
  keypoint, the fraction of *visible* instances under each threshold, then the mean over
  keypoints that are visible at least once.

3D (where the collection has ground truth, e.g. ``cmr synth``):

- :func:`rotation_errors`: geodesic angle in degrees between predicted and true rotations.
- :func:`fit_similarity` / :func:`apply_similarity`: the least-squares similarity
  (scale, rotation, translation; Umeyama, no reflection) that maps the predicted 3D
  keypoints onto the true ones; the predicted mesh is aligned with it before the shape
  measures.
- :func:`align_frames`: the similarity between a model's (SfM) frame and the true frame,
  fitted on the two *mean* keypoint shapes, with its residual (:class:`FrameAlignment`);
  :func:`align_rotations` is the rotation-only fit used when no shape is at hand.
- :func:`chamfer_distance`: symmetric mean nearest-neighbour distance of surface samples.
- :func:`voxelize` / :func:`voxel_iou`: solid occupancy of closed meshes on a ``32^3`` grid
  by ray parity (a vertical ray per voxel column, crossings sorted and filled pairwise),
  and the IoU of two occupancies on a shared grid that covers both meshes.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from .rotation import rotation_angle_deg

__all__ = ["IOU_THRESHOLDS", "PCK_THRESHOLDS", "PCK_SCALE", "mask_iou", "iou_curve", "PCKResult", "pck",
           "keypoint_errors", "rotation_errors", "Similarity", "fit_similarity", "apply_similarity",
           "FrameAlignment", "align_frames", "align_rotations", "share_under",
           "chamfer_distance", "sample_surface", "mesh_chamfer", "mesh_components", "voxelize", "voxel_grid", "voxel_iou",
           "MaskScores", "summarise_masks"]

IOU_THRESHOLDS = np.linspace(0.0, 1.0, 50)
PCK_THRESHOLDS = (0.1, 0.15)
PCK_SCALE = 0.55  # normalised crop units -> fraction of max(bbox w, h)


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


# --------------------------------------------------------------------------- masks

def mask_iou(gt, pred) -> np.ndarray:
    """Per-image soft IoU ``sum(gt * p) / sum(gt + p - gt * p)``.

    Args:
        gt, pred: ``(N, H, W)`` masks in [0, 1] (numpy or torch).

    Returns:
        ``(N,)`` float64; an image where both masks are empty scores 1.
    """
    g, p = _np(gt), _np(pred)
    if g.shape != p.shape:
        raise ValueError(f"mask shapes differ: {g.shape} vs {p.shape}")
    g = g.reshape(len(g), -1)
    p = p.reshape(len(p), -1)
    inter = (g * p).sum(1)
    union = (g + p - g * p).sum(1)
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 1.0)


def iou_curve(ious, thresholds: np.ndarray = IOU_THRESHOLDS) -> tuple[np.ndarray, np.ndarray]:
    """``(thresholds, fraction)``: the fraction of ``ious (N,)`` that are ``>= t`` for each
    threshold (``linspace(0, 1, 50)`` by default)."""
    i = _np(ious).ravel()
    t = np.asarray(thresholds, dtype=np.float64)
    if i.size == 0:
        return t, np.zeros_like(t)
    return t, (i[None, :] >= t[:, None] - 1e-12).mean(1)


class MaskScores(NamedTuple):
    """Mean IoU and the Fig. 7 curve of a set of per-image IoUs."""

    mean_iou: float
    thresholds: np.ndarray
    curve: np.ndarray


def summarise_masks(ious) -> MaskScores:
    i = _np(ious).ravel()
    t, c = iou_curve(i)
    return MaskScores(float(i.mean()) if i.size else float("nan"), t, c)


# --------------------------------------------------------------------------- keypoints

def keypoint_errors(kp_pred, kp_gt) -> tuple[np.ndarray, np.ndarray]:
    """``(err (N, K), visible (N, K))``: L2 errors in normalised crop units times
    :data:`PCK_SCALE`, and the visibility of ``kp_gt (N, K, 3)``; ``kp_pred (N, K, 2)``."""
    p, g = _np(kp_pred), _np(kp_gt)
    err = np.linalg.norm(p[..., :2] - g[..., :2], axis=-1) * PCK_SCALE
    return err, g[..., 2] > 0


class PCKResult(NamedTuple):
    """PCK at several thresholds.

    Attributes:
        thresholds: ``(T,)``.
        per_keypoint: ``(T, K)`` fraction of visible instances under the threshold (NaN for
            a keypoint never visible).
        mean: ``(T,)`` mean over keypoints visible at least once.
    """

    thresholds: np.ndarray
    per_keypoint: np.ndarray
    mean: np.ndarray


def pck(kp_pred, kp_gt, thresholds: Sequence[float] = PCK_THRESHOLDS) -> PCKResult:
    """The release's PCK: per keypoint over visible instances, then averaged over keypoints.

    Args:
        kp_pred: ``(N, K, 2)`` predicted keypoints in normalised crop coordinates.
        kp_gt: ``(N, K, 3)`` true ``[x, y, visible]`` in the same coordinates.
    """
    err, vis = keypoint_errors(kp_pred, kp_gt)
    t = np.asarray(thresholds, dtype=np.float64)
    nvis = vis.sum(0)  # (K,)
    hits = ((err[None] < t[:, None, None]) & vis[None]).sum(1)  # (T, K)
    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.where(nvis[None] > 0, hits / np.maximum(nvis[None], 1), np.nan)
    mean = np.array([np.nanmean(r) if np.any(nvis > 0) else np.nan for r in per])
    return PCKResult(t, per, mean)


# --------------------------------------------------------------------------- cameras

def rotation_errors(R_pred, R_gt) -> np.ndarray:
    """Geodesic angles ``(N,)`` in degrees between rotation matrices ``(N, 3, 3)`` (numpy
    or torch): :func:`cmr_cli.camera.rotation_angle_deg`."""
    return rotation_angle_deg(_np(R_pred), _np(R_gt))


# --------------------------------------------------------------------------- 3D alignment

class Similarity(NamedTuple):
    """``x -> scale * R @ x + t``."""

    scale: float
    R: np.ndarray
    t: np.ndarray


def fit_similarity(src, dst, weights=None) -> Similarity:
    """Least-squares similarity mapping ``src (K, 3)`` onto ``dst (K, 3)`` (Umeyama 1991,
    proper rotation). ``weights (K,)`` (e.g. visibility) weight the points; at least three
    non-collinear points with positive weight are needed for a unique rotation. A
    degenerate ``src`` (spread below 1 % of the target's, e.g. the keypoints of an
    untrained, near-uniform keypoint assignment) gets the identity rotation and scale and
    only the centroid shift."""
    X, Y = _np(src), _np(dst)
    w = np.ones(len(X)) if weights is None else _np(weights).ravel()
    w = w / max(w.sum(), 1e-12)
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    cov = (Yc * w[:, None]).T @ Xc
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (w * (Xc ** 2).sum(1)).sum()
    var_dst = (w * (Yc ** 2).sum(1)).sum()
    if var <= 1e-4 * max(var_dst, 1e-12):
        return Similarity(1.0, np.eye(3), my - mx)
    s = float(np.trace(np.diag(S) @ D) / var)
    t = my - s * R @ mx
    return Similarity(s, R, t)


def apply_similarity(sim: Similarity, points) -> np.ndarray:
    """``sim.scale * R @ p + t`` for ``points (N, 3)``."""
    return sim.scale * _np(points) @ sim.R.T + sim.t


# --------------------------------------------------------------------------- Chamfer

UNRELIABLE_RESIDUAL = 0.25
"""A frame alignment whose residual exceeds this share of the target's spread is flagged."""


class FrameAlignment(NamedTuple):
    """How one frame maps onto the true frame.

    Attributes:
        sim: the :class:`Similarity` (source frame -> true frame).
        source: what it was fitted on, in words (e.g. ``"the training SfM mean shape"``).
        residual: RMS of ``sim(src) - dst`` over the RMS spread of ``dst`` about its
            centroid (0: exact; about 1: no better than the centroid); NaN for a
            rotation-only fit.
        reliable: ``residual <= UNRELIABLE_RESIDUAL`` (a rotation-only fit is reliable).
    """

    sim: Similarity
    source: str
    residual: float
    reliable: bool

    def to_dict(self) -> dict:
        return {"source": self.source, "scale": float(self.sim.scale), "residual": float(self.residual),
                "reliable": bool(self.reliable)}


def align_frames(src, dst, source: str) -> FrameAlignment:
    """:func:`fit_similarity` of ``src (K, 3)`` (e.g. the SfM mean shape ``S.T``) onto
    ``dst (K, 3)`` (the true mean keypoints), with its relative residual."""
    X, Y = _np(src), _np(dst)
    sim = fit_similarity(X, Y)
    spread = float(np.sqrt(((Y - Y.mean(0)) ** 2).sum(1).mean()))
    rms = float(np.sqrt(((apply_similarity(sim, X) - Y) ** 2).sum(1).mean()))
    residual = rms / max(spread, 1e-12)
    return FrameAlignment(sim, source, residual, residual <= UNRELIABLE_RESIDUAL)


def align_rotations(R_src, R_dst, source: str) -> FrameAlignment:
    """The rotation ``R_a`` that best maps the frame of the cameras ``R_src (N, 3, 3)``
    onto the true frame of ``R_dst (N, 3, 3)`` (``R_src_i ~ R_dst_i @ R_a``, least squares
    in the Frobenius norm: the projection of ``sum R_dst_i^T R_src_i`` onto SO(3))."""
    M = np.einsum("nji,njk->ik", _np(R_dst), _np(R_src))
    U, _, Vt = np.linalg.svd(M)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    return FrameAlignment(Similarity(1.0, U @ D @ Vt, np.zeros(3)), source, float("nan"), True)


def share_under(errors_deg, limit: float = 30.0) -> float:
    """The fraction of ``errors_deg`` below ``limit`` degrees (NaN for none)."""
    e = _np(errors_deg).ravel()
    return float((e < limit).mean()) if e.size else float("nan")


def chamfer_distance(a, b) -> float:
    """Symmetric Chamfer distance ``mean_a min_b |a - b| + mean_b min_a |b - a|`` (not
    squared) of point sets ``(N, 3)`` and ``(M, 3)``."""
    from scipy.spatial import cKDTree

    A, B = _np(a), _np(b)
    da, _ = cKDTree(B).query(A)
    db, _ = cKDTree(A).query(B)
    return float(da.mean() + db.mean())


def sample_surface(verts, faces, n: int = 10000, seed: int = 0) -> np.ndarray:
    """``(n, 3)`` points uniformly on the surface (area weighted, fixed ``seed``)."""
    v, f = _np(verts), np.asarray(faces, dtype=np.int64)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    if area.sum() <= 0:
        return v[rng.integers(0, len(v), n)]
    idx = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkc->nc", w, tri[idx])


def mesh_chamfer(verts_a, faces_a, verts_b, faces_b, n: int = 10000, seed: int = 0) -> float:
    """:func:`chamfer_distance` of ``n`` surface samples of each mesh."""
    return chamfer_distance(sample_surface(verts_a, faces_a, n, seed), sample_surface(verts_b, faces_b, n, seed + 1))


# --------------------------------------------------------------------------- voxels

def voxel_grid(*vert_sets, res: int = 32, pad: float = 0.02) -> tuple[np.ndarray, float]:
    """``(origin (3,), spacing)`` of a cubic ``res^3`` grid centred on the joint bounding box
    of the vertex sets, its side the largest extent plus ``pad`` of it."""
    allv = np.concatenate([_np(v) for v in vert_sets])
    lo, hi = allv.min(0), allv.max(0)
    side = float((hi - lo).max()) * (1 + pad)
    side = side if side > 0 else 1.0
    centre = (lo + hi) / 2
    return centre - side / 2, side / res


def mesh_components(faces, num_verts: int | None = None) -> list[np.ndarray]:
    """Face index arrays of the connected components (sharing vertices) of a mesh."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    n = int(f.max()) + 1 if num_verts is None else int(num_verts)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(g, directed=False)
    flab = label[f[:, 0]]
    return [np.flatnonzero(flab == c) for c in np.unique(flab)]


def voxelize(verts, faces, origin, spacing: float, res: int = 32, components: bool = True) -> np.ndarray:
    """Solid occupancy ``(res, res, res)`` bool, indexed ``[ix, iy, iz]``, of a closed mesh.

    Voxel ``(i, j, k)`` has its centre at ``origin + (i + 1/2, j + 1/2, k + 1/2) * spacing``.
    For each ``(x, y)`` column (nudged by a tiny fixed offset so that rays miss edges and
    vertices) the ray along +z is intersected with every face; sorted crossings are paired
    (entry, exit) and the voxel centres between them are filled (ray parity). With
    ``components`` each connected component is filled on its own and the results are
    OR-ed, so a mesh made of overlapping closed parts (like ``cmr synth``'s birds) fills
    as the union of its parts.
    """
    f = np.asarray(faces, dtype=np.int64)
    if components:
        parts = mesh_components(f, len(_np(verts)))
        if len(parts) > 1:
            occ = np.zeros((res, res, res), dtype=bool)
            for idx in parts:
                occ |= voxelize(verts, f[idx], origin, spacing, res, components=False)
            return occ
    v = _np(verts)
    o = _np(origin)
    c = (np.arange(res) + 0.5) * spacing
    xs = o[0] + c + 1.234567e-6 * spacing
    ys = o[1] + c + 2.345678e-6 * spacing
    zs = o[2] + c
    tri = v[f]  # (F, 3, 3)
    occ = np.zeros((res, res, res), dtype=bool)
    px, py = np.meshgrid(xs, ys, indexing="ij")
    P = np.stack([px.ravel(), py.ravel()], axis=1)  # (R, 2) columns
    a, b, cc = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (cc[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-15
    a, b, cc, det = a[ok], b[ok], cc[ok], det[ok]
    chunk = max(1, 4_000_000 // max(len(a), 1))
    for s in range(0, len(P), chunk):
        p = P[s:s + chunk, None, :]  # (r, 1, 2)
        w1 = ((p[..., 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (cc[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1])) / det
        w2 = ((b[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1]) - (p[..., 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
        w0 = 1 - w1 - w2
        hit = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        z = w0 * a[:, 2] + w1 * b[:, 2] + w2 * cc[:, 2]
        for r in np.flatnonzero(hit.any(1)):
            zr = np.sort(z[r][hit[r]])
            col = np.zeros(res, dtype=bool)
            for k in range(0, len(zr) - 1, 2):
                col |= (zs >= zr[k]) & (zs <= zr[k + 1])
            ix, iy = divmod(s + r, res)
            occ[ix, iy] = col
    return occ


def voxel_iou(verts_a, faces_a, verts_b, faces_b, res: int = 32) -> float:
    """IoU of the solid occupancies of two meshes on one ``res^3`` grid covering both
    (the paper's 32^3 measure)."""
    origin, spacing = voxel_grid(verts_a, verts_b, res=res)
    A = voxelize(verts_a, faces_a, origin, spacing, res)
    B = voxelize(verts_b, faces_b, origin, spacing, res)
    union = np.logical_or(A, B).sum()
    return float(np.logical_and(A, B).sum() / union) if union else 1.0
