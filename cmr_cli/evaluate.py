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
- :func:`chamfer_distance`: symmetric mean nearest-neighbour distance of surface samples
  (:func:`nearest_distances`).
- :func:`voxelize` / :func:`voxel_iou`: solid occupancy of closed meshes on a ``32^3`` grid
  by ray parity (a vertical ray per voxel column, crossings sorted and filled pairwise),
  and the IoU of two occupancies on a shared grid that covers both meshes.
- :func:`fscore` / :func:`fscore_from_distances`: F-score of two surface samplings at
  distances that are fractions (1 %, 2 %, 5 %) of the true mesh's bounding-box diagonal
  (Tatarchenko et al., CVPR 2019).
- :func:`angle_deficits` / :func:`spike_share`: the discrete Gaussian curvature (angle
  deficit) of each vertex, and the share of vertices where its magnitude exceeds
  :data:`SPIKE_DEG` degrees (a needle or a crumple fails, a smooth surface passes).
- :func:`axis_extents` / :func:`extent_ratios`: the trimmed extent of a surface sampling
  along x, y and z, and the predicted over the true extents (a shape that is flat seen
  from the side shows a small ratio on one axis).

Conventions: vertices ``(V, 3)`` float, faces ``(F, 3)`` integer vertex indices (0-based
triangles), point samples ``(N, 3)``; distances are in the units of the vertices.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from .rotation import rotation_angle_deg

__all__ = ["IOU_THRESHOLDS", "PCK_THRESHOLDS", "PCK_SCALE", "mask_iou", "iou_curve", "PCKResult", "pck",
           "keypoint_errors", "rotation_errors", "Similarity", "fit_similarity", "apply_similarity",
           "FrameAlignment", "align_frames", "align_rotations", "share_under",
           "chamfer_distance", "sample_surface", "mesh_chamfer", "mesh_components", "voxelize", "voxel_grid", "voxel_iou",
           "MaskScores", "summarise_masks", "nearest_distances", "FSCORE_THRESHOLDS", "FScore", "bbox_diagonal",
           "fscore", "fscore_from_distances",
           "SPIKE_DEG", "angle_deficits", "spike_share", "decimate", "EXTENT_TRIM", "axis_extents", "extent_ratios"]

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


def nearest_distances(a, b) -> tuple[np.ndarray, np.ndarray]:
    """``(d_a (N,), d_b (M,))``: the distance from each point of ``a (N, 3)`` to its nearest
    point of ``b (M, 3)``, and from each of ``b`` to its nearest of ``a`` (scipy cKDTree)."""
    from scipy.spatial import cKDTree

    A, B = _np(a).reshape(-1, 3), _np(b).reshape(-1, 3)
    if len(A) == 0 or len(B) == 0:
        return np.full(len(A), np.inf), np.full(len(B), np.inf)
    da, _ = cKDTree(B).query(A)
    db, _ = cKDTree(A).query(B)
    return da, db


def chamfer_distance(a, b) -> float:
    """Symmetric Chamfer distance ``mean_a min_b |a - b| + mean_b min_a |b - a|`` (not
    squared) of point sets ``(N, 3)`` and ``(M, 3)``."""
    da, db = nearest_distances(a, b)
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


# --------------------------------------------------------------------------- F-score

FSCORE_THRESHOLDS = (0.01, 0.02, 0.05)
"""F-score distances as fractions of the true mesh's bounding-box diagonal."""


class FScore(NamedTuple):
    """F-score of a predicted against a true surface sampling at several distances.

    Attributes:
        thresholds: ``(T,)`` the distances as fractions of ``diagonal``.
        distances: ``(T,)`` the distances themselves (``thresholds * diagonal``).
        precision: ``(T,)`` share of predicted samples within the distance of a true one.
        recall: ``(T,)`` share of true samples within the distance of a predicted one.
        fscore: ``(T,)`` ``2 P R / (P + R)`` (0 where both are 0).
        diagonal: the length the thresholds are fractions of.
    """

    thresholds: np.ndarray
    distances: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    fscore: np.ndarray
    diagonal: float


def bbox_diagonal(verts) -> float:
    """Length of the diagonal of the axis-aligned bounding box of ``verts (V, 3)``."""
    v = _np(verts)
    return float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 0.0


def fscore(pred_points, gt_points, thresholds: Sequence[float] = FSCORE_THRESHOLDS,
           diagonal: float | None = None) -> FScore:
    """F-score of ``pred_points (N, 3)`` against ``gt_points (M, 3)`` (Tatarchenko et al.,
    "What do single-view 3D reconstruction networks learn?", CVPR 2019).

    With ``d = t * diagonal`` for each ``t`` of ``thresholds``: precision is the share of
    predicted points whose nearest true point is at most ``d`` away, recall the share of
    true points whose nearest predicted point is at most ``d`` away, and ``F = 2 P R / (P +
    R)`` (0 when ``P + R = 0``, e.g. when either set is empty). Nearest neighbours are taken
    among the points (both sets are surface samples, e.g. the ones :func:`chamfer_distance`
    is computed on), so two independent samplings of one surface score below 1 at
    distances near the sample spacing.

    Args:
        diagonal: the length the thresholds are fractions of; None: :func:`bbox_diagonal`
            of ``gt_points`` (pass the true mesh's vertices' diagonal to follow the paper).
    """
    B = _np(gt_points).reshape(-1, 3)
    d_pred, d_gt = nearest_distances(pred_points, B)
    return fscore_from_distances(d_pred, d_gt, thresholds, bbox_diagonal(B) if diagonal is None else diagonal)


def fscore_from_distances(d_pred, d_gt, thresholds: Sequence[float] = FSCORE_THRESHOLDS,
                          diagonal: float = 1.0) -> FScore:
    """:func:`fscore` from the nearest-neighbour distances of :func:`nearest_distances`
    (``d_pred (N,)``: predicted to true; ``d_gt (M,)``: true to predicted), e.g. the ones a
    Chamfer distance was computed from."""
    da, db = _np(d_pred).ravel(), _np(d_gt).ravel()
    t = np.asarray(thresholds, dtype=np.float64).ravel()
    diag = float(diagonal)
    d = t * diag
    prec = (da[None, :] <= d[:, None]).mean(1) if da.size else np.zeros_like(t)
    rec = (db[None, :] <= d[:, None]).mean(1) if db.size else np.zeros_like(t)
    f = np.where(prec + rec > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-300), 0.0)
    return FScore(t, d, prec, rec, f, diag)


# --------------------------------------------------------------------------- spikes

SPIKE_DEG = 30.0
"""Angle-deficit magnitude, in degrees, above which a vertex counts as a spike (or crumple)."""


def angle_deficits(verts, faces) -> np.ndarray:
    """Discrete Gaussian curvature of each vertex: ``2 pi - sum of the incident triangle
    angles at it``, in radians, ``(V,)`` float64.

    Positive at a cone tip (a needle's tip nears ``2 pi``), negative at a saddle (the ring
    around a needle's base), near 0 on a smooth, finely meshed surface: on a closed genus-0
    mesh the deficits sum to ``4 pi`` (Gauss-Bonnet), so a smooth one with ``V`` vertices
    averages ``4 pi / V`` (about 1.1 degrees at 642 vertices). Angles only, so the value is
    unchanged by any similarity (scale, rotation, translation) of the vertices. NaN for a
    vertex no face uses, or one on an edge that does not have exactly two faces (an open
    boundary, whose deficit would be ``pi - sum``, or a non-manifold edge). A degenerate
    triangle contributes angles that sum to at most ``pi`` (``atan2``, 0 at a zero-length
    edge), never NaN.

    Args:
        verts: ``(V, 3)``; faces: ``(F, 3)`` 0-based vertex indices.
    """
    v, f = _np(verts), np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nv = len(v)
    if len(f) == 0:
        return np.full(nv, np.nan)
    tri = v[f]  # (F, 3, 3)
    ang = np.empty(f.shape, dtype=np.float64)
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        w = tri[:, (k + 2) % 3] - tri[:, k]
        ang[:, k] = np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), (u * w).sum(1))
    deficit = 2 * np.pi - np.bincount(f.ravel(), ang.ravel(), minlength=nv)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key = edges[:, 0] * nv + edges[:, 1]
    uk, cnt = np.unique(key, return_counts=True)
    bad = uk[cnt != 2]
    ok = np.zeros(nv, dtype=bool)
    ok[f.ravel()] = True
    ok[bad // nv] = False
    ok[bad % nv] = False
    deficit[~ok] = np.nan
    return deficit


def spike_share(verts, faces, threshold_deg: float = SPIKE_DEG) -> float:
    """The spike measure: the share of vertices whose angle deficit
    (:func:`angle_deficits`) has a magnitude above ``threshold_deg`` degrees (default
    :data:`SPIKE_DEG`, 30), over the vertices where it is defined (NaN if none is).

    30 degrees is the deficit of a cone tip with a half-angle of about 66 degrees
    (``2 pi (1 - sin 66) = 30`` degrees for a smooth cone), or of a vertex raised above a
    flat ring of six neighbours by about 0.42 of the ring's radius. A smooth, evenly meshed
    surface of 600-2600 vertices stays far below it everywhere (an icosphere: 1.3 degrees
    at 642 vertices, 0.3 at 2,562) and scores 0; a needle fails at its tip (near 360
    degrees) and at the saddles around its base, so moving 5 % of an icosphere's vertices
    out by half the radius scores about 0.29. A mesh's genuine corners count too: a box's
    8 corners (90 degrees each), a bird's beak tip. Scale- and rotation-invariant (angles
    only); it depends on the meshing, so compare meshes of similar vertex counts.

    Args:
        verts: ``(V, 3)``; faces: ``(F, 3)`` 0-based vertex indices.
    """
    d = angle_deficits(verts, faces)
    d = d[np.isfinite(d)]
    return float((np.abs(d) > np.radians(threshold_deg)).mean()) if d.size else float("nan")


def decimate(verts, faces, num_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """``(verts (V', 3), faces (F', 3))``: the mesh ``verts (V, 3)`` / ``faces (F, 3)``
    simplified by quadric edge collapse (Garland and Heckbert 1997; trimesh's
    ``simplify_quadric_decimation``, the fast-simplification package) to
    ``2 num_verts - 4`` faces, the face count of a closed genus-0 mesh of ``num_verts``
    vertices, so ``V'`` comes out near ``num_verts`` (more for a mesh of several parts or
    with open boundaries). A mesh at or below that size is returned as it is. The way to
    put a true mesh at a predicted mesh's vertex count before comparing their
    :func:`spike_share`, which depends on the meshing."""
    import trimesh

    v, f = _np(verts).astype(np.float64), np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    target = max(2 * int(num_verts) - 4, 4)
    if len(f) <= target:
        return v, f
    m = trimesh.Trimesh(v, f, process=False).simplify_quadric_decimation(face_count=target)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


# --------------------------------------------------------------------------- thickness

EXTENT_TRIM = 0.02
"""Share of the samples left out at each end of an axis by :func:`axis_extents`."""


def axis_extents(points, trim: float = EXTENT_TRIM) -> np.ndarray:
    """``(3,)`` extent of ``points (N, 3)`` along x, y and z: the spread between the
    ``trim`` and ``1 - trim`` quantiles of each coordinate (default 2 % and 98 %;
    ``trim=0``: the bounding box). On area-uniform surface samples
    (:func:`sample_surface`) the trim drops the outermost 2 % of the surface at each end,
    so a few needles do not stretch the extent the way they stretch a bounding box."""
    p = _np(points).reshape(-1, 3)
    if len(p) == 0:
        return np.full(3, np.nan)
    lo, hi = np.quantile(p, [trim, 1.0 - trim], axis=0)
    return hi - lo


def extent_ratios(pred_points, gt_points, trim: float = EXTENT_TRIM) -> np.ndarray:
    """``(3,)`` :func:`axis_extents` of ``pred_points (N, 3)`` over those of ``gt_points
    (M, 3)`` per axis (x, y, z), both in one frame (NaN where the true extent is 0): 1
    where the prediction is as thick as the truth along that axis, 0.1 where it is ten
    times flatter. Being quantiles of the surface, trimmed extents depend a little on how
    the area is spread, not only on the size: an ellipsoid flattened to a quarter of its
    height comes out about 4 % short of the round one across (its area thins out towards
    the rim); a box's faces hold the trim whatever its proportions, so a box flattened to
    10 % along z gives exactly ``(1, 1, 0.1)`` against the unit box."""
    a, b = axis_extents(pred_points, trim), axis_extents(gt_points, trim)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(b > 0, a / np.where(b > 0, b, 1.0), np.nan)
