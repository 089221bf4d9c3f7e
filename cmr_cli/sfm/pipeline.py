"""SfM from annotated keypoints: :func:`run_sfm` (shape and cameras) and :func:`fit_cameras`.

Input keypoints are ``(N, K, 3)``: 0-indexed original-image pixel x (right), y (down) and a
visibility flag (``ImageAnnotation.keypoints0()`` stacked). Output cameras follow the
release's SfM convention, in original-image pixels::

    x_pix0 = scale * (rot @ X)[:2] + trans,    x_pix0 = parts[:2] - 1

with ``rot`` a proper rotation (det +1) from the canonical object frame to the camera
(camera looks along +z; smaller ``(rot @ X)_z`` is nearer). The canonical frame: +X from
the object's right to its left (the spec's ``x_axis`` pairs point along +X), +Y along the
spec's ``y_axis`` pairs, +Z = X x Y; the shape is exactly symmetric about x = 0, centred,
and its largest pairwise keypoint distance is 2.

Pipeline of :func:`run_sfm` (all vectorised over images; no per-image Python loops):

1. Normalise each image's keypoints by its bbox (centre, size ``max(w, h)``), and add every
   image's mirrored copy (keypoints permuted by the spec's flip pairs, x negated).
2. Rigid factorisation with missing data and metric upgrade (:mod:`.factorize`) over the
   images with 4+ visible keypoints (an evenly spread subset of at most
   :data:`FACT_SUBSET`) and their mirrors; centre, rotate to the canonical frame
   (symmetry-plane normal = X, ``y_axis`` = Y) and symmetrise the shape; cameras of every
   image by an affine fit projected onto a scaled rotation.
3. Starting shape: the factorisation's and :data:`INIT_RANDOM` random symmetric shapes,
   each refined on an evenly spread subset of :data:`INIT_SUBSET` images by alternating a
   global per-image camera search (:func:`.refine.init_cameras`) and bundle adjustment; the
   lowest robust cost wins. On large clean collections the factorisation's shape wins; on
   small or messy ones this keeps a poor factorisation from trapping the refinement.
4. Robust (Cauchy) bundle adjustment of the symmetric shape (free-parameter form) and
   every camera (:func:`.refine.bundle_adjust`), alternated with a "Necker sweep" that
   moves cameras stuck in the depth-reversed minimum of their view.
5. Fix the gauge again (centre, axes, scale 2), settle the mirror ambiguity by the
   visibility vote (:mod:`.handedness`; the reflection is an exact symmetry of steps 1-4,
   so deciding last is the same as deciding first, with a better shape to vote with), and
   refit every camera against the final shape, images with only ``min_visible``
   (default 3) keypoints included; images with fewer are kept, marked invalid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..data.annotations import SfmAnnotations
from ..data.category import CategorySpec
from ..errors import CmrError
from .factorize import factorize
from .geometry import (D_Z, ShapeParam, canonical_rotation, delaunay_faces, max_pairwise,
                       symmetrize)
from threadpoolctl import threadpool_limits
from .handedness import handedness_score
from .refine import (Cams, _cost_per_image, affine_cameras, bundle_adjust, init_cameras, necker, refine_cameras, residuals,
                     robust_scale)

__all__ = ["SfmResult", "run_sfm", "fit_cameras", "normalise_keypoints", "MIN_IMAGES"]

MIN_IMAGES = 3  # images with 4+ visible keypoints that the factorisation needs
INIT_SUBSET = 200  # images used to pick the starting shape
FACT_SUBSET = 2000  # images (and their mirrors) in the factorisation
INIT_RANDOM = 8  # random starting shapes tried beside the factorisation's


@dataclass
class SfmResult:
    """Cameras for N images and the mean keypoint shape.

    Attributes:
        rot: ``(N, 3, 3)`` proper rotations, canonical frame -> camera (identity if invalid).
        scale: ``(N,)`` pixels (invalid: half the bbox size).
        trans: ``(N, 2)`` pixels, original-image 0-indexed coordinates (invalid: bbox centre).
        S: ``(K, 3)`` mean shape, canonical frame (transpose of the file's ``S``).
        conv_tri: ``(T, 3)`` 0-based faces of the Delaunay tetrahedralisation of S.
        error: ``(N,)`` mean reprojection error of the visible keypoints as a fraction of
            the bbox size ``max(w, h)`` (NaN if invalid).
        valid: ``(N,)`` bool: a camera was fitted.
        num_visible: ``(N,)`` visible keypoints per image.
        reason: ``(N,)`` why an image is invalid (empty string when valid).
        handedness: the visibility vote of :func:`.handedness.handedness_score` for the
            final solution (positive; near 0 = little evidence). NaN with a given shape.
        mirrored: True when the vote mirrored the bundle-adjusted solution (either outcome
            is normal: the factorisation's handedness is arbitrary).
        stats: timings (s) and other figures for reports.
    """

    rot: np.ndarray
    scale: np.ndarray
    trans: np.ndarray
    S: np.ndarray
    conv_tri: np.ndarray
    error: np.ndarray
    valid: np.ndarray
    num_visible: np.ndarray
    reason: np.ndarray
    handedness: float = float("nan")
    mirrored: bool = False
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rot.shape[0])

    def to_annotations(self) -> SfmAnnotations:
        """The release's file layout (``S`` 3 x K), for :func:`~cmr_cli.data.write_sfm`."""
        return SfmAnnotations(rot=self.rot, scale=self.scale, trans=self.trans, S=self.S.T.copy(),
                              conv_tri=self.conv_tri, error=self.error, valid=self.valid)


def normalise_keypoints(keypoints: np.ndarray, bbox: np.ndarray | None = None):
    """Normalised keypoints and the per-image centre and size.

    Args:
        keypoints: ``(N, K, 3)`` 0-indexed pixels and visibility.
        bbox: ``(N, 4)`` 0-indexed inclusive ``[x1, y1, x2, y2]``, or ``(N,)`` sizes, or
            None (size and centre from the visible keypoints' extent).

    Returns:
        ``(W (N, K, 2), vis (N, K), centre (N, 2), size (N,))`` with
        ``W = (xy - centre) / size``; invisible entries of W are 0.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[2] != 3:
        raise CmrError(f"keypoints must be N x K x 3, got shape {kp.shape}")
    N = kp.shape[0]
    vis = kp[..., 2] > 0
    xy = kp[..., :2]
    nv = np.maximum(vis.sum(1), 1)
    vmean = (xy * vis[..., None]).sum(1) / nv[:, None]
    big = np.where(vis[..., None], xy, np.nan)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ext = np.nanmax(big, axis=1) - np.nanmin(big, axis=1)
    ext = np.nan_to_num(ext, nan=0.0).max(axis=1) + 1.0
    if bbox is None:
        centre, size = vmean, ext
    else:
        bb = np.asarray(bbox, dtype=np.float64)
        if bb.shape == (N, 4):
            centre = 0.5 * (bb[:, :2] + bb[:, 2:])
            size = np.maximum(bb[:, 2] - bb[:, 0] + 1, bb[:, 3] - bb[:, 1] + 1)
        elif bb.shape == (N,):
            centre, size = vmean, bb
        else:
            raise CmrError(f"bbox must be N x 4 or N sizes, got shape {bb.shape}")
    size = np.where(np.isfinite(size) & (size > 0), size, ext)
    W = np.where(vis[..., None], (xy - centre[:, None]) / size[:, None, None], 0.0)
    return W, vis, centre, size


def _reproj_error(W, vis, S, cams):
    r, _ = residuals(W, S, cams)
    e = np.sqrt((r ** 2).sum(-1))
    with np.errstate(invalid="ignore"):
        return (e * vis).sum(1) / vis.sum(1)


def _shift_shape(S, cams: Cams, m):
    """Re-express ``S - m`` with the same projections (cams modified in place)."""
    cams.t = cams.t + cams.s[:, None] * np.einsum("nij,j->ni", cams.R, m)[:, :2]
    return S - m


def _rotate_frame(S, cams: Cams, Q):
    """Re-express the shape as ``S @ Q.T`` (cameras ``R Q^T``)."""
    cams.R = cams.R @ Q.T
    return S @ Q.T


def _scale_frame(S, cams: Cams, k):
    cams.s = cams.s / k
    return S * k


def _canonicalise(S, cams: Cams, spec: CategorySpec, perm, has_pairs):
    S = _shift_shape(S, cams, S.mean(0))
    Q = canonical_rotation(S, perm if has_pairs else None, spec.axis_pairs("x"), spec.axis_pairs("y"))
    S = _rotate_frame(S, cams, Q)
    if has_pairs:
        S = symmetrize(S, perm)
    S = _shift_shape(S, cams, S.mean(0) * np.array([0.0, 1.0, 1.0]) if has_pairs else S.mean(0))
    S = _scale_frame(S, cams, 2.0 / max(max_pairwise(S), 1e-12))
    return S, cams


def _canonical_or_none(S, cams, spec, perm, has_pairs):
    """The factorisation's shape in the canonical frame, or ``(None, None)`` if degenerate."""
    if not np.all(np.isfinite(S)) or not np.all(np.isfinite(cams.R)):
        return None, None
    sv = np.linalg.svd(S - S.mean(0), compute_uv=False)
    if sv[-1] < 1e-6 * sv[0]:
        return None, None
    try:
        return _canonicalise(S, cams, spec, perm, has_pairs)
    except CmrError:
        return None, None


def _subset(n: int, m: int) -> np.ndarray:
    """``m`` evenly spread indices of ``range(n)`` (all when ``n <= m``)."""
    if n <= m:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, m).round().astype(np.int64))


def _pick_start(W, vis, param: ShapeParam, S0, cams0, c, K, perm, rounds: int = 3, keep: int = 2):
    """Choose the starting shape (see :func:`run_sfm`).

    Every start gets one round of (global per-image resection, bundle adjustment) on an
    evenly spread subset of the images; the ``keep`` cheapest get ``rounds - 1`` more.

    Returns:
        ``(S, index, costs)``: the refined winning shape (index 0: the factorisation's),
        and each start's final subset cost (inf where it was dropped or degenerate).
    """
    sub = _subset(W.shape[0], INIT_SUBSET)
    Ws, vs = W[sub], vis[sub]
    rng = np.random.default_rng(0)
    starts = [S0]
    for _ in range(INIT_RANDOM):
        R = rng.normal(size=(K, 3)) * np.array([0.3, 0.6, 0.3])
        R = symmetrize(R, perm) if perm is not None else R
        starts.append(R * (2.0 / max(max_pairwise(R), 1e-12)))
    state = []
    for j, S in enumerate(starts):
        if S is None:
            state.append(None)
            continue
        theta = param.from_shape(S)
        extra = [cams0.take(sub)] if j == 0 else None
        cm, _ = init_cameras(Ws, vs, S, c, n_dirs=48, top=1, iters=15, extra=extra)
        theta, cm, cost = bundle_adjust(Ws, vs, param.G, theta, cm, c, iters=8)
        state.append([theta, cm, cost])
    costs = np.array([np.inf if st is None else st[2] for st in state])
    for j in np.argsort(costs)[:keep]:
        if not np.isfinite(costs[j]):
            continue
        theta, cm, cost = state[j]
        for _ in range(rounds - 1):
            cm, _ = init_cameras(Ws, vs, param.to_shape(theta), c, n_dirs=48, top=1, iters=15, extra=[cm])
            theta, cm, cost = bundle_adjust(Ws, vs, param.G, theta, cm, c, iters=10)
        state[j] = [theta, cm, cost]
    final = np.full(len(starts), np.inf)
    for j in np.argsort(costs)[:keep]:
        if np.isfinite(costs[j]):
            final[j] = state[j][2]
    best = int(np.argmin(final))
    # Prefer the factorisation's start on a near tie (its cameras for all images are known).
    if np.isfinite(final[0]) and final[0] <= final[best] * (1 + 1e-3):
        best = 0
    return param.to_shape(state[best][0]), best, final


def _necker_sweep(W, vis, S, cams: Cams, c: float):
    """Try each (converged) camera's Necker alternative; keep it where it fits better.

    Returns ``(cams, cost (N,), number of cameras that switched)``.
    """
    cams = cams.copy()
    cost = _cost_per_image(W, vis.astype(np.float64), S, cams, c)
    alt, acost = refine_cameras(W, vis, S, necker(cams, W, vis, S), c, iters=4)
    # only the promising alternatives are refined to convergence
    cand = np.flatnonzero(acost < 1.5 * cost + 1e-12)
    flip = np.zeros(len(cams), dtype=bool)
    if cand.size:
        alt2, acost2 = refine_cameras(W[cand], vis[cand], S, alt.take(cand), c, iters=20)
        better = acost2 < cost[cand] * (1 - 1e-6) - 1e-12
        idx = cand[better]
        # a real switch: another rotation (not the same minimum reached again)
        tr = np.einsum("nij,nij->n", cams.R[idx], alt2.R[better])
        moved = tr < 1 + 2 * np.cos(np.deg2rad(5.0))
        cams.put(idx, alt2.take(better))
        cost[idx] = acost2[better]
        flip[idx[moved]] = True
    return cams, cost, int(flip.sum())


def _finish(W, vis, valid, centre, size, S, cams_valid: Cams) -> dict:
    N = W.shape[0]
    rot = np.tile(np.eye(3), (N, 1, 1))
    scale = size / 2.0
    trans = centre.copy()
    error = np.full(N, np.nan)
    idx = np.flatnonzero(valid)
    err = _reproj_error(W[idx], vis[idx], S, cams_valid)
    ok = np.isfinite(err) & np.isfinite(cams_valid.s) & np.all(np.isfinite(cams_valid.R), axis=(1, 2))
    good = idx[ok]
    rot[good] = cams_valid.R[ok]
    scale[good] = cams_valid.s[ok] * size[good]
    trans[good] = cams_valid.t[ok] * size[good, None] + centre[good]
    error[good] = err[ok]
    v = np.zeros(N, dtype=bool)
    v[good] = True
    return dict(rot=rot, scale=scale, trans=trans, error=error, valid=v, failed=idx[~ok])


def _reasons(nvis, valid, min_visible, failed) -> np.ndarray:
    reason = np.full(len(nvis), "", dtype=object)
    reason[~valid] = f"fewer than {min_visible} visible keypoints"
    reason[np.asarray(failed, dtype=np.int64)] = "camera fit failed"
    return reason


def run_sfm(keypoints: np.ndarray, bbox: np.ndarray | None, spec: CategorySpec, *,
            min_visible: int = 3, ba_iters: int = 30) -> SfmResult:
    """Mean keypoint shape and a camera per image from annotated 2D keypoints.

    Args:
        keypoints: ``(N, K, 3)`` 0-indexed pixel x, y and visibility (K = the spec's count).
        bbox: ``(N, 4)`` 0-indexed inclusive boxes (or ``(N,)`` sizes, or None): sets the
            normalisation, so residuals and ``error`` are fractions of ``max(w, h)``.
        spec: the category (flip pairs, axis pairs).
        min_visible: images with fewer visible keypoints get ``valid = False`` (at least 3,
            the number that fixes a scaled-orthographic camera).
        ba_iters: bundle-adjustment iterations (LM steps).

    Raises:
        CmrError: on a keypoint count that does not match the spec, every keypoint
            invisible, fewer than :data:`MIN_IMAGES` images with 4+ visible keypoints, or
            a keypoint never seen (not even through its mirror partner).
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _run_sfm(keypoints, bbox, spec, min_visible=min_visible, ba_iters=ba_iters)


def _run_sfm(keypoints, bbox, spec, *, min_visible, ba_iters):
    t0 = time.perf_counter()
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[2] != 3:
        raise CmrError(f"keypoints must be N x K x 3, got shape {kp.shape}")
    N, K, _ = kp.shape
    if K != spec.num_keypoints:
        raise CmrError(f"the annotations have {K} keypoints per image but the category "
                       f"'{spec.name}' has {spec.num_keypoints}")
    if min_visible < 3:
        raise CmrError(f"--min-visible must be at least 3 (fewer keypoints cannot fix a camera), got {min_visible}")
    W, vis, centre, size = normalise_keypoints(kp, bbox)
    nvis = vis.sum(1)
    if not vis.any():
        raise CmrError("every keypoint is invisible in every image: nothing to reconstruct")
    fact = nvis >= max(4, min_visible)
    if fact.sum() < MIN_IMAGES:
        raise CmrError(f"SfM needs at least {MIN_IMAGES} images with 4 or more visible keypoints; "
                       f"only {int(fact.sum())} of the {N} images have them")
    valid = nvis >= min_visible
    perm = spec.flip_permutation()
    has_pairs = bool(np.any(perm != np.arange(K)))
    fi = np.flatnonzero(fact)
    Wf, vf = W[fi], vis[fi]
    fs = _subset(len(fi), FACT_SUBSET)
    if has_pairs:
        Wv = np.concatenate([Wf[fs], Wf[fs][:, perm] * np.array([-1.0, 1.0])])
        vv = np.concatenate([vf[fs], vf[fs][:, perm]])
    else:
        Wv, vv = Wf[fs], vf[fs]
    seen = (np.concatenate([vf, vf[:, perm]]) if has_pairs else vf).any(0)
    if not seen.all():
        names = [spec.keypoints[k] for k in np.flatnonzero(~seen)]
        raise CmrError(f"keypoint{'s' if len(names) > 1 else ''} {', '.join(names)} "
                       f"{'are' if len(names) > 1 else 'is'} never visible (nor {'their' if len(names) > 1 else 'its'} "
                       "mirror partner) in an image with 4 or more visible keypoints: cannot place "
                       f"{'them' if len(names) > 1 else 'it'}")
    t1 = time.perf_counter()
    fac = factorize(Wv, vv)
    t2 = time.perf_counter()
    param = ShapeParam.for_perm(perm if has_pairs else None, K)
    # Cameras of every image for the factorisation's shape (affine fit projected onto a
    # scaled rotation); the bundle adjustment below refines them.
    S0, cams = _canonical_or_none(fac.S, affine_cameras(Wf, vf, fac.S), spec, perm, has_pairs)
    if S0 is not None:
        r, _ = residuals(Wf, S0, cams)
        c = robust_scale(np.sqrt((r ** 2).sum(-1)), vf)
    else:
        c = robust_scale(np.zeros(0), np.zeros(0, bool))
    # Pick the starting shape on a subset: the factorisation's and a few random symmetric
    # shapes, each refined by alternating global per-image resection and bundle
    # adjustment; the lowest robust cost wins. (The factorisation alone can land in a
    # wrong basin on small or messy collections; the multi-start makes that rare.)
    S, picked, init_costs = _pick_start(Wf, vf, param, S0, cams, c, K, perm if has_pairs else None)
    if picked == 0:
        theta = param.from_shape(S0)  # with the factorisation's cameras for every image
    else:
        theta = param.from_shape(S)
        cams, _ = init_cameras(Wf, vf, S, c)
    flips = []
    ba_stats: dict = {}
    for _ in range(3):
        theta, cams, _ = bundle_adjust(Wf, vf, param.G, theta, cams, c, iters=ba_iters, stats=ba_stats)
        # Cameras stuck in the depth-reversed ("Necker") minimum of their view: swap them
        # and adjust again.
        cams, _, nflip = _necker_sweep(Wf, vf, param.to_shape(theta), cams, c)
        flips.append(nflip)
        if nflip <= max(1, len(fi) // 500):
            break
    t3 = time.perf_counter()
    S = param.to_shape(theta)
    S, cams = _canonicalise(S, cams, spec, perm, has_pairs)
    # The mirror ambiguity: the reflected solution fits every keypoint equally well; the
    # visibility vote decides (see handedness.py). Bundle adjustment is equivariant under
    # the reflection, so deciding after it is the same as deciding before, with a better
    # shape to vote with.
    score, pairs = handedness_score(cams.R, S, vf)
    mirrored = score < 0
    if mirrored:
        S = S @ D_Z
        cams.R = D_Z @ cams.R @ D_Z
        score = -score
    # Final cameras for every image with enough keypoints, against the final shape.
    vi = np.flatnonzero(valid)
    final = Cams(np.tile(np.eye(3), (len(vi), 1, 1)), np.ones(len(vi)), np.zeros((len(vi), 2)))
    pos = np.full(N, -1)
    pos[fi] = np.arange(len(fi))
    has = pos[vi] >= 0
    if has.any():
        a = vi[has]
        cm, _, _ = _necker_sweep(W[a], vis[a], S, cams.take(pos[a]), c)
        final.put(np.flatnonzero(has), cm)
    if (~has).any():
        b = vi[~has]
        cm, _ = init_cameras(W[b], vis[b], S, c)
        final.put(np.flatnonzero(~has), cm)
    t4 = time.perf_counter()
    out = _finish(W, vis, valid, centre, size, S, final)
    reason = _reasons(nvis, valid, min_visible, out["failed"])
    stats = dict(time_total=t4 - t0, time_factorisation=t2 - t1, time_bundle_adjustment=t3 - t2,
                 time_cameras=t4 - t3, factorisation_rms=fac.rms, robust_scale=c,
                 handedness_votes=pairs, necker_flips=flips, ba_steps=ba_stats.get("steps", 0),
                 ba_tries=ba_stats.get("tries", 0), start=int(picked),
                 start_costs=[round(float(v), 6) for v in init_costs],
                 images_factorised=int(len(fs)), images_adjusted=int(len(fi)))
    return SfmResult(rot=out["rot"], scale=out["scale"], trans=out["trans"], S=S,
                     conv_tri=delaunay_faces(S), error=out["error"], valid=out["valid"],
                     num_visible=nvis, reason=reason, handedness=float(score), mirrored=bool(mirrored),
                     stats=stats)


def fit_cameras(keypoints: np.ndarray, bbox: np.ndarray | None, S: np.ndarray, *,
                min_visible: int = 3, conv_tri: np.ndarray | None = None) -> SfmResult:
    """Cameras for every image against a known shape (``--shape``); the shape is kept as is.

    Args:
        keypoints: ``(N, K, 3)`` 0-indexed pixels and visibility.
        bbox: as in :func:`run_sfm`.
        S: ``(K, 3)`` known mean shape (for example the train split's ``S.T``).
        conv_tri: ``(T, 3)`` 0-based faces to carry along (default: Delaunay of S).

    Raises:
        CmrError: on a keypoint count that differs from S's or every keypoint invisible.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_cameras(keypoints, bbox, S, min_visible=min_visible, conv_tri=conv_tri)


def _fit_cameras(keypoints, bbox, S, *, min_visible, conv_tri):
    t0 = time.perf_counter()
    kp = np.asarray(keypoints, dtype=np.float64)
    S = np.asarray(S, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[2] != 3:
        raise CmrError(f"keypoints must be N x K x 3, got shape {kp.shape}")
    N, K, _ = kp.shape
    if S.shape != (K, 3):
        raise CmrError(f"the shape has {S.shape[0]} keypoints but the annotations have {K} per image")
    if min_visible < 3:
        raise CmrError(f"--min-visible must be at least 3 (fewer keypoints cannot fix a camera), got {min_visible}")
    W, vis, centre, size = normalise_keypoints(kp, bbox)
    nvis = vis.sum(1)
    if not vis.any():
        raise CmrError("every keypoint is invisible in every image: no camera can be fitted")
    valid = nvis >= min_visible
    vi = np.flatnonzero(valid)
    # scale the robust loss to the data: a first pass with a broad scale, then refine.
    cams, _ = init_cameras(W[vi], vis[vi], S, 0.1)
    r, _ = residuals(W[vi], S, cams)
    c = robust_scale(np.sqrt((r ** 2).sum(-1)), vis[vi])
    cams, _ = refine_cameras(W[vi], vis[vi], S, cams, c)
    t1 = time.perf_counter()
    out = _finish(W, vis, valid, centre, size, S, cams)
    reason = _reasons(nvis, valid, min_visible, out["failed"])
    return SfmResult(rot=out["rot"], scale=out["scale"], trans=out["trans"], S=S.copy(),
                     conv_tri=delaunay_faces(S) if conv_tri is None else np.asarray(conv_tri, dtype=np.int64),
                     error=out["error"], valid=out["valid"], num_visible=nvis, reason=reason,
                     stats=dict(time_total=t1 - t0, robust_scale=c))
