"""A keypoint-only synthetic bird collection with ground truth, for SfM tests and benchmarks.

This is *not* ``cmr synth`` (which renders images); it draws only what SfM consumes, fast
enough for thousands of images in a test:

- a bilaterally symmetric 15-keypoint bird (CUB part order) in the canonical frame
  (+X from the bird's right to its left, +Y crown -> tail, +Z dorsal, right-handed),
  centred, largest pairwise keypoint distance 2;
- per-instance shapes = mean + a random symmetric deformation (+ a little asymmetric noise);
- cameras over every azimuth, elevations in [-20, 45] degrees and a small roll, with scale
  and translation in pixels, in the SfM convention ``x_pix0 = s * (R X)[:2] + t``;
- visibility by self-occlusion: a keypoint is hidden when its outward normal faces away
  from the camera or the body ellipsoid lies between it and the camera;
- optional pixel noise, randomly dropped visible keypoints and gross outliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BIRD_KEYPOINTS", "bird_mean_shape", "ToyCollection", "make_toy_collection",
           "toy_to_annotations"]

BIRD_KEYPOINTS = ("Back", "Beak", "Belly", "Breast", "Crown", "FHead", "LEye", "LLeg", "LWing",
                  "Nape", "REye", "RLeg", "RWing", "Tail", "Throat")

# (x, y, z) in the canonical frame before normalisation: y from the beak (-) to the tail
# (+), z dorsal, x towards the bird's left.
_BIRD = np.array([
    [0.00, 0.25, 0.38],    # Back
    [0.00, -1.05, 0.12],   # Beak
    [0.00, 0.20, -0.42],   # Belly
    [0.00, -0.35, -0.30],  # Breast
    [0.00, -0.70, 0.36],   # Crown
    [0.00, -0.85, 0.26],   # FHead
    [0.14, -0.76, 0.22],   # LEye
    [0.13, 0.12, -0.62],   # LLeg
    [0.30, 0.30, 0.18],    # LWing
    [0.00, -0.48, 0.32],   # Nape
    [-0.14, -0.76, 0.22],  # REye
    [-0.13, 0.12, -0.62],  # RLeg
    [-0.30, 0.30, 0.18],   # RWing
    [0.00, 1.05, 0.02],    # Tail
    [0.00, -0.62, -0.06],  # Throat
])
_FLIP = np.array([0, 1, 2, 3, 4, 5, 10, 11, 12, 9, 6, 7, 8, 13, 14])


def _normalise(S: np.ndarray) -> np.ndarray:
    S = S - S.mean(axis=0)
    # Rotate about X so that Crown -> Tail is exactly +Y (the cub spec's y_axis).
    d = S[13] - S[4]
    a = np.arctan2(d[2], d[1])
    c, s = np.cos(a), np.sin(a)
    S = S @ np.array([[1.0, 0, 0], [0, c, s], [0, -s, c]]).T
    d = np.linalg.norm(S[:, None] - S[None], axis=-1).max()
    return S * (2.0 / d)


def bird_mean_shape() -> np.ndarray:
    """``(15, 3)`` the toy bird's mean keypoints (canonical frame, diameter 2, centred)."""
    return _normalise(_BIRD.copy())


@dataclass
class ToyCollection:
    """A synthetic keypoint collection and its ground truth (N images, K = 15).

    Attributes:
        keypoints: ``(N, K, 3)`` 0-indexed pixel x, y and visibility (invisible: 0, 0, 0).
        bbox: ``(N, 4)`` 0-indexed inclusive ``[x1, y1, x2, y2]`` (the keypoints' extent,
            padded).
        rot, scale, trans: ``(N, 3, 3)``, ``(N,)``, ``(N, 2)`` true cameras, SfM convention,
            pixels.
        keypoints3d: ``(N, K, 3)`` the instance shapes (canonical frame).
        mean_keypoints3d: ``(K, 3)`` the mean shape.
        visible: ``(N, K)`` bool, after dropping.
        outlier: ``(N,)`` bool, images given one grossly wrong keypoint.
        image_size: ``(N, 2)`` width, height in pixels.
    """

    keypoints: np.ndarray
    bbox: np.ndarray
    rot: np.ndarray
    scale: np.ndarray
    trans: np.ndarray
    keypoints3d: np.ndarray
    mean_keypoints3d: np.ndarray
    visible: np.ndarray
    outlier: np.ndarray
    image_size: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(a.shape + (3, 3))


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(a.shape + (3, 3))


def _sym_deform(rng, n: int, sigma: float) -> np.ndarray:
    d = rng.normal(0.0, sigma, size=(n, 15, 3))
    d = 0.5 * (d + d[:, _FLIP] * np.array([-1.0, 1.0, 1.0]))
    return d


def make_toy_collection(n: int, seed: int = 0, *, deform: float = 0.03, noise: float = 0.005,
                        drop: float = 0.0, outlier_frac: float = 0.0,
                        elevation=(-20.0, 45.0), roll: float = 10.0) -> ToyCollection:
    """Draw ``n`` images of the toy bird.

    Args:
        n: number of images.
        seed: random seed (everything is deterministic given it).
        deform: std of the per-instance symmetric deformation (shape units, diameter 2).
        noise: std of the 2D keypoint noise as a fraction of the bbox size.
        drop: fraction of the visible keypoints marked invisible at random.
        outlier_frac: fraction of images whose one visible keypoint is moved to a random
            place in the bbox (a grossly wrong annotation).
        elevation: range of camera elevations in degrees (above the bird is positive).
        roll: maximal in-plane roll in degrees.
    """
    rng = np.random.default_rng(seed)
    mean = bird_mean_shape()
    K = mean.shape[0]
    X = mean[None] + _sym_deform(rng, n, deform) + rng.normal(0, deform * 0.2, size=(n, K, 3))
    # Cameras: the bird stands upright (dorsal +Z up in the image, i.e. towards -y), turned
    # about its vertical axis by the azimuth, seen from the elevation, rolled a little.
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.uniform(elevation[0], elevation[1], n))
    rl = np.deg2rad(rng.uniform(-roll, roll, n))
    # R0: object Y -> camera x, object Z -> camera -y, object X -> camera -z.
    R0 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    R = _rot_z(rl) @ _rot_x(-el) @ R0 @ _rot_z(az)
    # Image size and placement in pixels.
    width = rng.integers(300, 500, n).astype(np.float64)
    height = rng.integers(250, 450, n).astype(np.float64)
    size = rng.uniform(0.35, 0.8, n) * np.minimum(width, height)  # bird diameter in pixels
    scale = size / 2.0
    Y = np.einsum("nij,nkj->nki", R, X)
    p = scale[:, None, None] * Y[..., :2]
    lo, hi = p.min(axis=1), p.max(axis=1)
    ext = hi - lo
    free = np.stack([width, height], -1) - ext - 2
    offs = rng.uniform(0.05, 0.95, (n, 2)) * np.maximum(free, 1.0)
    trans = offs - lo
    uv = p + trans[:, None]
    # Visibility: outward normal (from the body ellipsoid centre) facing the camera, and
    # not hidden behind the body ellipsoid.
    centre = np.array([0.0, 0.0, -0.02])
    axes = np.array([0.26, 0.62, 0.30])
    nrm = (X - centre) / axes ** 2
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    view = -R[:, 2, :]  # direction towards the camera in object coordinates (n, 3)
    facing = np.einsum("nkj,nj->nk", nrm, view) > -0.4
    # ray X + t * view, t > 0, against the ellipsoid ((X - c) / axes)^2 <= 1
    o = (X - centre) / axes
    d = (view / axes)[:, None, :]
    a = (d ** 2).sum(-1)
    b = 2 * (o * d).sum(-1)
    c = (o ** 2).sum(-1) - 1.0
    disc = b ** 2 - 4 * a * c
    t_far = (-b + np.sqrt(np.maximum(disc, 0))) / (2 * a)
    t_near = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    hidden = (disc > 0) & (t_far > 0.05) & (np.maximum(t_near, 0) < t_far - 0.05) & (c > -0.3)
    vis = facing & ~hidden
    # Out-of-image keypoints cannot happen by construction. Noise, drops and outliers.
    pad = 0.05 * ext
    bbox = np.concatenate([lo + trans - pad, hi + trans + pad], axis=1)
    bsize = np.maximum(bbox[:, 2] - bbox[:, 0] + 1, bbox[:, 3] - bbox[:, 1] + 1)
    uv = uv + rng.normal(0, 1, uv.shape) * (noise * bsize)[:, None, None]
    if drop > 0:
        vis &= ~(rng.random(vis.shape) < drop)
    outlier = np.zeros(n, dtype=bool)
    if outlier_frac > 0:
        m = int(round(outlier_frac * n))
        idx = rng.choice(n, size=m, replace=False)
        for i in idx:
            ks = np.flatnonzero(vis[i])
            if len(ks) == 0:
                continue
            k = rng.choice(ks)
            # A grossly wrong keypoint: somewhere else in the box, far from the true place.
            for _ in range(20):
                q = bbox[i, :2] + rng.random(2) * (bbox[i, 2:] - bbox[i, :2])
                if np.linalg.norm(q - uv[i, k]) > 0.3 * bsize[i]:
                    break
            uv[i, k] = q
            outlier[i] = True
    uv = np.clip(uv, 0, np.stack([width, height], -1)[:, None] - 1)
    kp = np.concatenate([uv, np.ones((n, K, 1))], axis=-1)
    kp[~vis] = 0.0
    return ToyCollection(kp, bbox, R, scale, trans, X, mean, vis, outlier,
                         np.stack([width, height], -1))


def toy_to_annotations(col: ToyCollection):
    """The collection as CUB-layout :class:`~cmr_cli.data.annotations.ImageAnnotation` s
    (1-indexed parts and bbox, no masks), for writing with ``write_annotations``."""
    from ..data.annotations import ImageAnnotation

    out = []
    for i in range(len(col)):
        parts = col.keypoints[i].T.copy()
        vis = parts[2] > 0
        parts[:2, vis] += 1.0
        w, h = (int(v) for v in col.image_size[i])
        out.append(ImageAnnotation(rel_path=f"toy/{i:05d}.jpg", bbox=col.bbox[i] + 1.0, parts=parts,
                                   width=w, height=h, id=i + 1, class_id=1))
    return out
