"""What a trained model learned about shape: its mean shape and its shape space.

- :class:`LearnedMeanShape` / :func:`model_mean_shape`: the learned mean shape ``(V, 3)`` of a
  :class:`~cmr_cli.model.CMRNet` with its 3D keypoints ``vert2kp @ mean`` ``(K, 3)``;
  :func:`mean_shape_mesh` makes it an exportable, untextured :class:`TexturedMesh` whose
  keypoints the GLB writer turns into named nodes.
- :func:`predict_deformations`: the model's per-image deformations ``delta (N, V, 3)``
  over a :class:`~cmr_cli.data.dataset.CropDataset` (batched forward passes, no texture).
- :func:`shape_pca` -> :class:`ShapeSpace`: PCA of those deformations (the paper's
  Fig. 6, "principal deformation modes ... across all instances in the training set");
  :meth:`ShapeSpace.shape` gives the mesh ``k`` standard deviations along a mode.
- :func:`render_shape_grid`: a labelled PNG-ready grid, one row per mode, one column per
  step from ``-k`` to ``+k`` standard deviations, each a shaded render from a fixed
  three-quarter view.

All 3D arrays are in the model's canonical frame (+X the object's right -> left, +Y crown
-> tail, +Z dorsal); the writers apply :func:`~cmr_cli.export.canonical_to_gltf`.

PCA conventions. With ``D`` the ``(N, 3V)`` flattened deformations and ``d_bar`` their mean,
the centre of the shape space is ``mean_shape + d_bar`` (the average predicted shape; the
learned mean shape itself when the deformations average to zero). ``D - d_bar = U S Wt``;
mode ``m`` is row ``m`` of ``Wt`` reshaped to ``(V, 3)`` (unit Frobenius norm), its
standard deviation ``sigma_m = S_m / sqrt(N - 1)`` and its share of the variance
``S_m^2 / sum(S^2)``. The sign of each mode is fixed so that its entry of largest magnitude
is positive (the SVD leaves it free).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, NamedTuple, Sequence

import numpy as np

from ..rotation import axis_rotation_np
from ..errors import CmrError
from .textured import TexturedMesh

if TYPE_CHECKING:  # pragma: no cover
    import torch
    from PIL import Image

__all__ = ["LearnedMeanShape", "model_mean_shape", "mean_shape_mesh", "ShapeSpace", "shape_pca",
           "predict_deformations", "mode_steps", "render_shapes", "render_shape_grid", "shape_view_rotation"]


class LearnedMeanShape(NamedTuple):
    """A trained model's learned mean shape with its 3D keypoints, for export (not the SfM
    initialisation :class:`cmr_cli.sfm.meanshape.MeanShape`, which a model starts from).

    Attributes:
        verts: ``(V, 3)`` float64 vertices, canonical frame (``CMRNet.mean_shape()``).
        faces: ``(F, 3)`` int64 outward faces.
        keypoints: ``(K, 3)`` float64 3D keypoints ``vert2kp @ verts``.
        keypoint_names: the K names (the checkpoint's category order).
        category: the category name.
    """

    verts: np.ndarray
    faces: np.ndarray
    keypoints: np.ndarray
    keypoint_names: list
    category: str


def model_mean_shape(net, keypoint_names: Sequence[str] | None = None, category: str = "") -> LearnedMeanShape:
    """The :class:`LearnedMeanShape` of a :class:`~cmr_cli.model.CMRNet` (any device)."""
    import torch

    with torch.no_grad():
        mean = net.mean_shape().double()
        kp = net.vert2kp().double() @ mean
    K = int(kp.shape[0])
    names = [f"kp{i}" for i in range(K)] if keypoint_names is None else [str(n) for n in keypoint_names]
    if len(names) != K:
        raise CmrError(f"the model has {K} keypoints but {len(names)} keypoint names were given")
    return LearnedMeanShape(mean.cpu().numpy(), net.faces.cpu().numpy().astype(np.int64), kp.cpu().numpy(), names,
                     str(category))


def mean_shape_mesh(ms: LearnedMeanShape, name: str = "mean_shape", with_keypoints: bool = True) -> TexturedMesh:
    """An untextured :class:`TexturedMesh` of ``ms`` (the GLB writer gives it a white
    non-metallic material), with the keypoints as named points unless ``with_keypoints``
    is false."""
    if with_keypoints:
        return TexturedMesh(ms.verts, ms.faces, keypoints=ms.keypoints, keypoint_names=list(ms.keypoint_names),
                            name=name)
    return TexturedMesh(ms.verts, ms.faces, name=name)


@dataclass
class ShapeSpace:
    """PCA of predicted deformations (see the module doc for the conventions).

    Attributes:
        center: ``(V, 3)`` the centre, ``mean_verts + mean_delta``.
        mean_verts: ``(V, 3)`` the learned mean shape.
        mean_delta: ``(V, 3)`` the average deformation.
        modes: ``(M, V, 3)`` orthonormal modes (unit Frobenius norm each).
        sigma: ``(M,)`` standard deviation of the deformations along each mode.
        explained: ``(M,)`` each mode's share of the total variance.
        num_samples: N, the deformations the PCA saw.
    """

    center: np.ndarray
    mean_verts: np.ndarray
    mean_delta: np.ndarray
    modes: np.ndarray
    sigma: np.ndarray
    explained: np.ndarray
    num_samples: int

    @property
    def num_modes(self) -> int:
        return int(len(self.modes))

    def shape(self, mode: int, k: float) -> np.ndarray:
        """``(V, 3)``: the centre moved ``k`` standard deviations along ``mode`` (0-based)."""
        if not 0 <= mode < self.num_modes:
            raise IndexError(f"mode {mode} out of range 0..{self.num_modes - 1}")
        return self.center + float(k) * float(self.sigma[mode]) * self.modes[mode]

    def coefficients(self, deltas: np.ndarray) -> np.ndarray:
        """``(N, M)`` coordinates of deformations ``(N, V, 3)`` along the modes (about
        :attr:`mean_delta`)."""
        d = np.asarray(deltas, np.float64).reshape(len(deltas), -1) - self.mean_delta.reshape(1, -1)
        return d @ self.modes.reshape(self.num_modes, -1).T


def shape_pca(deltas: np.ndarray, mean_verts: np.ndarray, num_modes: int = 3, rtol: float = 1e-9) -> ShapeSpace:
    """PCA of deformations ``deltas (N, V, 3)`` of the mean shape ``mean_verts (V, 3)``.

    Raises:
        CmrError: fewer than two deformations, mismatched shapes, or fewer than
            ``num_modes`` directions in which the deformations vary (at most ``N - 1``).
    """
    D = np.asarray(deltas, np.float64)
    mean = np.asarray(mean_verts, np.float64)
    if D.ndim != 3 or D.shape[2] != 3 or mean.shape != D.shape[1:]:
        raise CmrError(f"deformations must be (N, V, 3) with the mean shape's V: got {D.shape} and {mean.shape}")
    N = len(D)
    if num_modes < 1:
        raise CmrError(f"the number of modes must be at least 1, got {num_modes}")
    if N < 2:
        raise CmrError(f"a shape space needs the deformations of at least 2 images, got {N}")
    if not np.all(np.isfinite(D)):
        raise CmrError("the predicted deformations contain NaN or infinite values")
    X = D.reshape(N, -1)
    d_bar = X.mean(axis=0)
    _, S, Wt = np.linalg.svd(X - d_bar, full_matrices=False)
    smax = float(S[0]) if S.size else 0.0
    rank = int(np.sum(S > rtol * smax)) if smax > 0 else 0
    if rank < num_modes:
        raise CmrError(f"{num_modes} modes asked for, but the deformations of the {N} images vary in only {rank} "
                       "direction(s) (at most one fewer than the images): use more images or fewer --modes")
    W = Wt[:num_modes].copy()
    big = np.argmax(np.abs(W), axis=1)
    W *= np.sign(W[np.arange(num_modes), big])[:, None]
    V = mean.shape[0]
    return ShapeSpace(center=mean + d_bar.reshape(V, 3), mean_verts=mean, mean_delta=d_bar.reshape(V, 3),
                      modes=W.reshape(num_modes, V, 3), sigma=S[:num_modes] / np.sqrt(N - 1),
                      explained=S[:num_modes] ** 2 / np.sum(S ** 2), num_samples=N)


def predict_deformations(net, dataset, device, batch_size: int = 16, max_images: int | None = None,
                         on_batch: Callable[[int], None] | None = None) -> np.ndarray:
    """``(N, V, 3)`` float64 predicted deformations ``delta`` (``verts = mean + delta``) of
    the images of ``dataset`` (a :class:`~cmr_cli.data.dataset.CropDataset` in test mode),
    in dataset order, ``batch_size`` at a time; ``on_batch(n)`` after each batch."""
    import torch

    from ..data.dataset import collate_crops

    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    if n == 0:
        raise CmrError("there are no images to predict")
    net.eval()
    out = []
    with torch.no_grad():
        for start in range(0, n, int(batch_size)):
            b = collate_crops([dataset[i] for i in range(start, min(n, start + int(batch_size)))])
            o = net(b.image.to(device), texture=False)
            out.append(o.delta.double().cpu().numpy())
            if on_batch:
                on_batch(int(b.image.shape[0]))
    return np.concatenate(out)


def mode_steps(steps: int, extent: float = 2.0) -> np.ndarray:
    """``(steps,)`` multiples of the standard deviation from ``-extent`` to ``+extent``
    (an odd ``steps`` includes 0, the centre)."""
    if steps < 2:
        raise CmrError(f"--steps must be at least 2, got {steps}")
    if not (np.isfinite(extent) and extent > 0):
        raise CmrError(f"the range must be a finite positive number, got {extent}")
    return np.linspace(-extent, extent, int(steps))


def shape_view_rotation(azimuth_deg: float = -40.0, elevation_deg: float = 25.0) -> np.ndarray:
    """``(3, 3)`` rotation from the canonical frame to the view (x right, y down, z away
    from the viewer): the object seen from its right side, head to the right and back up,
    turned by ``azimuth_deg`` about its dorsal axis (negative: the head towards the viewer)
    and looked at from ``elevation_deg`` above (positive: the direction to the viewer,
    ``R.T @ (0, 0, -1)`` in the canonical frame, has ``z = sin(elevation) > 0``, so the
    back, not the belly, is seen)."""
    side = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    # Looking from above: tilt the view about its x axis (top of the object towards the viewer).
    # In view coordinates (y down, z away) the object's dorsal axis is -y; turning it
    # towards the viewer (-z) by e: y' = cos(e) y - sin(e) z, z' = sin(e) y + cos(e) z.
    return axis_rotation_np("x", e) @ side @ axis_rotation_np("z", a)


def render_shapes(verts: np.ndarray, faces: np.ndarray, size: int = 160, rotation: np.ndarray | None = None,
                  device="cpu", margin: float = 0.9) -> np.ndarray:
    """Shaded grey renders ``(N, size, size, 3)`` uint8 on white of meshes ``verts (N, V, 3)``
    sharing ``faces``, all at one scale and centre (so sizes compare) from ``rotation``
    (default :func:`shape_view_rotation`)."""
    import torch

    from ..render import RasterRenderer

    R = shape_view_rotation() if rotation is None else np.asarray(rotation, np.float64)
    P = np.asarray(verts, np.float64) @ R.T  # (N, V, 3): x right, y down, depth
    lo, hi = P[..., :2].min(axis=(0, 1)), P[..., :2].max(axis=(0, 1))
    c = (lo + hi) / 2
    s = 2 * margin / max(float((hi - lo).max()), 1e-9)
    P[..., :2] = (P[..., :2] - c) * s
    P[..., 2] *= s
    dev = torch.device(device)
    v = torch.from_numpy(P).float().to(dev)
    f = torch.from_numpy(np.asarray(faces, np.int64)).to(dev)
    fuv = torch.zeros(len(faces), 3, 2, device=dev)
    tex = torch.full((len(P), 3, 2, 2), 0.72, device=dev)
    out = []
    rend = RasterRenderer(faces_per_pixel=4, sigma=2e-5)
    with torch.no_grad():
        for i in range(0, len(P), 8):
            img, _ = rend.textured(v[i:i + 8], f, fuv, tex[i:i + 8], int(size), "lambert")
            out.append((img.clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8))
    return np.concatenate(out)


def render_shape_grid(space: ShapeSpace, faces: np.ndarray, ks: Sequence[float], size: int = 160,
                      title: str | None = None, device="cpu") -> "Image.Image":
    """The shape-space figure: row ``m`` shows mode ``m + 1`` at ``ks`` standard deviations
    (columns), labelled with the multiples and each mode's share of the variance."""
    from PIL import Image, ImageDraw

    M, S = space.num_modes, len(ks)
    verts = np.stack([space.shape(m, k) for m in range(M) for k in ks])
    tiles = render_shapes(verts, faces, size, device=device)
    left, top, head = 120, 26, (28 if title else 0)
    img = Image.new("RGB", (left + S * size, head + top + M * size), "white")
    d = ImageDraw.Draw(img)
    if title:
        d.text((8, 8), title, fill=(0, 0, 0))
    for j, k in enumerate(ks):
        lab = "centre" if abs(k) < 1e-12 else f"{k:+.1f} sd"
        d.text((left + j * size + size // 2 - 3 * len(lab), head + 8), lab, fill=(0, 0, 0))
    for m in range(M):
        y = head + top + m * size
        d.text((8, y + size // 2 - 12), f"mode {m + 1}", fill=(0, 0, 0))
        d.text((8, y + size // 2 + 2), f"{100 * space.explained[m]:.1f}% of var.", fill=(90, 90, 90))
        for j in range(S):
            img.paste(Image.fromarray(tiles[m * S + j]), (left + j * size, y))
        d.line([(left, y), (left + S * size, y)], fill=(220, 220, 220))
    return img
