"""Settling the mirror (depth-reversal) ambiguity of orthographic SfM from visibility.

Why it is ambiguous: under (scaled) orthographic projection, replacing the shape by its
mirror image ``S' = D_z S`` (``D_z = diag(1, 1, -1)`` in the canonical frame, after X and
Y are fixed by the category's axis pairs) and every camera by ``R' = D_z R D_z`` reproduces
every 2D keypoint exactly, while negating every depth: ``(R' S'_k)_z = -(R S_k)_z``.
Reprojection error cannot tell the two apart; this is why the release asked a person.

The cue: in annotated collections a keypoint is marked invisible mostly because the object
itself hides it (the far eye, the far wing, a leg behind the body). Such a keypoint lies
*behind* the visible surface that covers it in the image, and the visible keypoints that
project near it belong to that surface. So, in the true solution, an invisible keypoint is
deeper (larger ``z``, the camera looks along +z) than the visible keypoints around it in
the image; in the mirrored solution it is in front of them. We score each candidate by

    score = sum_i sum_{u invisible, v visible} w_uv * sign(z_iu - z_iv) / sum w_uv,
    w_uv = exp(-|p_iu - p_iv|^2 / (2 sigma^2)),

with ``p`` the projected 2D positions and ``z`` the depths (shape units; sigma a quarter
of the shape's diameter, so nearby pairs count most but every pair counts). Because the
mirror negates every depth and keeps every projection, the mirrored candidate's score is
exactly ``-score``: we keep the current solution when ``score > 0`` and mirror it
otherwise. Over a collection this is a vote of thousands of pairs; occlusions by other
objects or out-of-frame keypoints only add noise to it. ``|score|`` (in [0, 1]) is a
confidence: values near 0 mean the collection carries little visibility information
(for example, every keypoint annotated visible), in which case the choice is arbitrary
and the caller should warn.
"""

from __future__ import annotations

import numpy as np

__all__ = ["handedness_score"]


def handedness_score(R: np.ndarray, S: np.ndarray, vis: np.ndarray, sigma: float | None = None,
                     chunk: int = 4096) -> tuple[float, int]:
    """Visibility vote for the current handedness (see the module doc).

    Args:
        R: ``(N, 3, 3)`` object -> camera rotations.
        S: ``(K, 3)`` shape in the object frame.
        vis: ``(N, K)`` bool visibility.
        sigma: 2D kernel width in shape units (default: a quarter of the shape diameter).

    Returns:
        ``(score, pairs)``: score in [-1, 1] (positive: invisible keypoints lie behind
        visible ones, keep; negative: mirror) and the number of (invisible, visible) pairs
        that voted.
    """
    if sigma is None:
        sigma = 0.25 * float(np.linalg.norm(S[:, None] - S[None], axis=-1).max())
    num = 0.0
    den = 0.0
    pairs = 0
    for a in range(0, R.shape[0], chunk):
        Y = np.einsum("nij,kj->nki", R[a:a + chunk], S)
        v = vis[a:a + chunk]
        pu = Y[:, :, None, :2] - Y[:, None, :, :2]  # (n, K, K, 2) u minus v
        d2 = (pu ** 2).sum(-1)
        w = np.exp(-d2 / (2 * sigma ** 2))
        m = (~v)[:, :, None] & v[:, None, :]  # u invisible, v visible
        dz = Y[:, :, None, 2] - Y[:, None, :, 2]
        num += float((w * np.sign(dz) * m).sum())
        den += float((w * m).sum())
        pairs += int(m.sum())
    if den <= 0:
        return 0.0, 0
    return num / den, pairs
