"""Scoring SfM against ground truth (``cmr synth``'s ``gt/<split>.npz`` or the toy collection).

- **Frame alignment**: ``Q``, the proper rotation of the best similarity taking the SfM
  mean shape onto the true mean shape (Umeyama). Both live in the canonical frame, so
  ``Q`` should be close to the identity; its angle is reported.
- **Rotation error**: per valid image, the geodesic angle between ``rot_sfm @ Q^T`` and the
  true rotation (the same world point then maps to the same camera direction); median and
  90th percentile.
- **Shape error**: RMS keypoint distance after the similarity alignment, divided by the
  true mean shape's largest pairwise keypoint distance.
- **Handedness**: right when the proper alignment fits better than aligning the mirrored
  SfM shape (``z -> -z``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rotation import rotation_angle_deg
from .geometry import max_pairwise, similarity_align

__all__ = ["SfmScore", "score_sfm"]


@dataclass
class SfmScore:
    """Figures of :func:`score_sfm` (angles in degrees, shape error a fraction)."""

    rot_median: float
    rot_p90: float
    rot_mean: float
    align_angle: float
    shape_error: float
    handedness_ok: bool
    num_scored: int
    scale_rel_median: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def score_sfm(rot: np.ndarray, S: np.ndarray, gt_rot: np.ndarray, gt_mean: np.ndarray,
              valid: np.ndarray | None = None, scale: np.ndarray | None = None,
              gt_scale: np.ndarray | None = None) -> SfmScore:
    """Score SfM cameras ``rot (N, 3, 3)`` and shape ``S (K, 3)`` against ground truth.

    Args:
        gt_rot: ``(N, 3, 3)`` true rotations (same convention).
        gt_mean: ``(K, 3)`` true mean keypoint shape.
        valid: ``(N,)`` images to score (default all).
        scale, gt_scale: ``(N,)`` optional scales; the median of
            ``|scale * c - gt_scale| / gt_scale`` (``c`` the similarity's scale) is reported.
    """
    valid = np.ones(len(rot), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    Q, c, _, rms = similarity_align(S, gt_mean)
    Sm = S * np.array([1.0, 1.0, -1.0])
    _, _, _, rms_m = similarity_align(Sm, gt_mean)
    err = rotation_angle_deg(rot[valid] @ Q.T, gt_rot[valid])
    ang = float(rotation_angle_deg(Q, np.eye(3)))
    srel = float("nan")
    if scale is not None and gt_scale is not None:
        # x = s R X = (s / c) R Q^T (c Q X): the true-frame scale is s / c.
        srel = float(np.median(np.abs(scale[valid] / c - gt_scale[valid]) / gt_scale[valid]))
    return SfmScore(rot_median=float(np.median(err)) if err.size else float("nan"),
                    rot_p90=float(np.percentile(err, 90)) if err.size else float("nan"),
                    rot_mean=float(err.mean()) if err.size else float("nan"),
                    align_angle=ang, shape_error=rms / max_pairwise(gt_mean),
                    handedness_ok=bool(rms < rms_m), num_scored=int(valid.sum()),
                    scale_rel_median=srel)
