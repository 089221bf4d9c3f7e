"""The eight terms of the CMR objective (paper section 3.2 / 3.3, the release's forms).

Every term is a plain function of tensors and returns a scalar (mean over the batch).
:class:`LossWeights` holds the release's weights; :func:`weighted_total` combines the
terms. The rendering that feeds the mask and texture terms lives in the training objective
(:class:`cmr_cli.train.objective.Objective`), which also applies the release's rules: the keypoint, mask
and texture terms see the SfM camera by default, and the texture terms see shape and
camera detached.

Conventions: keypoints and cameras in normalised crop coordinates [-1, 1] (x right, y
down), cameras ``(B, 7)`` ``[s, tx, ty, qw, qx, qy, qz]``, masks ``(B, H, W)`` in [0, 1],
images ``(B, 3, H, W)`` in [0, 1].

==================  ======  =====================================================
term                weight  definition
==================  ======  =====================================================
``kp``              30      MSE of visible keypoints (invisible ones zeroed on both
                            sides, mean over all B*K*2 entries, as the release)
``mask``            2       MSE between rendered and true silhouette
``cam``             2       ``1 - |w(q * conj(q_gt))|`` + MSE on ``[s, tx, ty]``
``deform``          10      mean L2 norm of the per-vertex deformation
``smooth``          30      mean ``||(L V)_i||``, cotangent Laplacian
``vert2kp``         0.16    mean row entropy of the keypoint assignment
``tex``             0.5     texture distance of the GT-masked images
``tex_dt``          0.5     mean distance-transform barrier sampled at the flow
``mask_chamfer``    0       (not in the release) 2D chamfer between the true mask's
                            outline and the projected vertices
                            (:func:`mask_chamfer_loss`)
==================  ======  =====================================================
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .camera import quat_conj, quat_mul
from .errors import CmrError
from .mesh import Laplacian, smoothness_energy

__all__ = ["LossWeights", "TERMS", "keypoint_loss", "mask_loss", "camera_loss", "deform_loss",
           "smoothness_loss", "vert2kp_entropy", "ssim", "ms_ssim", "l1_ssim_loss", "PerceptualLoss",
           "make_texture_loss", "texture_loss", "dt_barrier", "dt_barrier_batch", "texture_dt_loss",
           "weighted_total", "TEXTURE_LOSSES", "mask_outline", "mask_chamfer_loss"]

TERMS = ("kp", "mask", "cam", "deform", "smooth", "vert2kp", "tex", "tex_dt", "mask_chamfer", "normal", "kp2d")
TEXTURE_LOSSES = ("perceptual", "l1-ssim")


@dataclass
class LossWeights:
    """Weights of the terms; defaults are the release's (``mask_chamfer``, not in the
    release, is off, and so is ``normal``, the normal consistency; the cpu preset's are
    :data:`cmr_cli.train.options.CPU_WEIGHTS`)."""

    kp: float = 30.0
    mask: float = 2.0
    cam: float = 2.0
    deform: float = 10.0
    smooth: float = 30.0
    vert2kp: float = 0.16
    tex: float = 0.5
    tex_dt: float = 0.5
    mask_chamfer: float = 0.0
    normal: float = 0.0
    kp2d: float = 30.0  # the 2D keypoint head's MSE (a model with ModelConfig.kp2d_head only)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping) -> "LossWeights":
        names = {f.name for f in fields(LossWeights)}
        bad = [k for k in d if k not in names]
        if bad:
            raise CmrError(f"unknown loss term {bad[0]!r} (terms: {', '.join(TERMS)})")
        w = LossWeights(**{k: float(v) for k, v in d.items()})
        for k, v in w.to_dict().items():
            if not math.isfinite(v) or v < 0:
                raise CmrError(f"loss weight {k} must be a finite number >= 0, got {v}")
        return w


def weighted_total(terms: Mapping[str, Tensor], weights: LossWeights) -> Tensor:
    """``sum_k weights.k * terms[k]`` over the terms present (scalar tensor)."""
    w = weights.to_dict()
    total = None
    for k, v in terms.items():
        if w.get(k, 0.0) == 0.0:
            continue
        total = w[k] * v if total is None else total + w[k] * v
    if total is None:
        return next(iter(terms.values())).new_zeros(()) if terms else torch.zeros(())
    return total


# --------------------------------------------------------------------------- shape terms

def keypoint_loss(kp_pred: Tensor, kp_gt: Tensor) -> Tensor:
    """Keypoint reprojection MSE on visible keypoints (the release's ``kp_l2_loss``).

    Args:
        kp_pred: ``(B, K, 2)`` projected 3D keypoints.
        kp_gt: ``(B, K, 3)`` annotated ``[x, y, visible]``.

    Returns:
        ``mean((vis * (kp_pred - kp_gt[..., :2]))**2)`` over all ``B * K * 2`` entries.
    """
    vis = (kp_gt[..., 2:3] > 0).to(kp_pred.dtype)
    return F.mse_loss(kp_pred * vis, kp_gt[..., :2] * vis)


def mask_loss(mask_pred: Tensor, mask_gt: Tensor) -> Tensor:
    """MSE ``mean((mask_pred - mask_gt)**2)`` of ``(B, H, W)`` silhouettes."""
    if mask_pred.shape != mask_gt.shape:
        raise ValueError(f"mask shapes differ: {tuple(mask_pred.shape)} vs {tuple(mask_gt.shape)}")
    return F.mse_loss(mask_pred, mask_gt.to(mask_pred.dtype))


class MaskOutline(NamedTuple):
    """The outline pixels of a batch of masks, padded to one length.

    Attributes:
        points: ``(B, P, 2)`` pixel positions in normalised crop coordinates
            (``x_n = 2 x / S - 1`` of the pixel index, as keypoints), padding at 0.
        valid: ``(B, P)`` bool, False on the padding.
        inside: ``(B, S, S)`` bool, the binarised mask (``> 0.5``).
    """

    points: Tensor
    valid: Tensor
    inside: Tensor


def mask_outline(mask: Tensor) -> MaskOutline:
    """The outline of each ``(B, S, S)`` mask: its pixels (``> 0.5``) with at least one of
    the 4 neighbours outside (the image border counts as outside)."""
    m = mask > 0.5
    B, H, W = m.shape
    pad = F.pad(m[:, None].float(), (1, 1, 1, 1))  # outside the image is background
    # all 4 neighbours inside: the product of the shifted masks
    cross = pad[:, 0, :-2, 1:-1] * pad[:, 0, 2:, 1:-1] * pad[:, 0, 1:-1, :-2] * pad[:, 0, 1:-1, 2:]
    edge = m & (cross < 0.5)
    flat = edge.flatten(1)
    P = max(int(flat.sum(1).max()) if B else 0, 1)
    # each image's outline pixels first, in row-major order (a stable sort of the 0/1 flags)
    idx = torch.sort(flat.to(torch.uint8), dim=1, descending=True, stable=True).indices[:, :P]
    valid = flat.gather(1, idx)
    dtype = mask.dtype if mask.is_floating_point() else torch.float32
    xy = torch.stack([2.0 * (idx % W).to(dtype) / W - 1.0, 2.0 * (idx // W).to(dtype) / H - 1.0], -1)
    points = xy * valid[..., None]  # padding at 0
    return MaskOutline(points, valid, m)


def mask_chamfer_loss(verts2d: Tensor, outline: MaskOutline) -> Tensor:
    """A silhouette term whose pull reaches any distance (not in the release).

    The soft silhouette of the mask term moves only the edges within its blur radius
    (about a pixel), so a part the mesh lacks (a wing, a leg, a tail) pulls on nothing.
    This term adds two squared 2D distances, in normalised crop units:

    - every outline pixel of the true mask to its nearest projected vertex (mean over the
      outline): a missing part pulls the vertices nearest to it out towards it;
    - every projected vertex outside the true mask (nearest pixel) to its nearest outline
      pixel (mean over all vertices): the mesh does not spill out of the mask.

    Each is averaged per image, then over the batch. An image with an empty mask adds 0.

    Args:
        verts2d: ``(B, V, 2)`` projected vertices, normalised crop coordinates.
        outline: :func:`mask_outline` of the ``(B, S, S)`` true masks.

    Returns:
        A scalar.
    """
    pts, valid, inside = outline
    B, V, _ = verts2d.shape
    if B == 0:
        return verts2d.sum() * 0
    pts = pts.to(verts2d.dtype)
    with torch.no_grad():  # which pairs are nearest; the distances are recomputed with a gradient
        far = torch.where(valid[..., None], pts, torch.full_like(pts, 1e4))  # padding: never nearest
        vd = verts2d.detach()
        # (B, P, V) squared distances up to the per-pixel constant |p|^2, which no argmin over V needs
        d2 = torch.baddbmm((vd * vd).sum(-1)[:, None, :], far, vd.transpose(1, 2), alpha=-2.0)
        near_vert = d2.min(2).indices  # (B, P) each outline pixel's nearest vertex
        d2.add_((far * far).sum(-1)[..., None])
        near_pix = d2.min(1).indices  # (B, V) each vertex's nearest outline pixel
        H, W = inside.shape[-2:]
        col = ((verts2d[..., 0].detach() + 1) * W / 2).round().long()
        row = ((verts2d[..., 1].detach() + 1) * H / 2).round().long()
        on = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        flat = row.clamp(0, H - 1) * W + col.clamp(0, W - 1)
        outside = ~(inside.flatten(1).gather(1, flat) & on)  # (B, V)
    n_out = valid.sum(1).clamp_min(1).to(verts2d.dtype)
    has = valid.any(1).to(verts2d.dtype)
    v_near = verts2d.gather(1, near_vert[..., None].expand(-1, -1, 2))  # (B, P, 2)
    to_vert = (((pts - v_near) ** 2).sum(-1) * valid).sum(1) / n_out  # outline -> nearest vertex
    p_near = pts.gather(1, near_pix[..., None].expand(-1, -1, 2))  # (B, V, 2)
    to_mask = (((verts2d - p_near) ** 2).sum(-1) * outside).mean(1)  # vertices outside -> outline
    return ((to_vert + to_mask) * has).mean()


def camera_loss(cam_pred: Tensor, cam_gt: Tensor, margin: float = 0.0) -> Tensor:
    """Camera regression (the release's ``camera_loss``).

    ``mean(relu(1 - |w(q_pred * conj(q_gt))| - margin)) + mean(relu((c_pred - c_gt)**2 - margin))``
    with ``c = [s, tx, ty]``; the quaternion part is sign invariant and 0 for equal
    rotations. ``cam_*``: ``(B, 7)``.
    """
    q = quat_mul(cam_pred[:, 3:7], quat_conj(cam_gt[:, 3:7]))
    rot = F.relu(1.0 - q[:, 0].abs() - margin).mean()
    st = F.relu((cam_pred[:, :3] - cam_gt[:, :3]) ** 2 - margin).mean()
    return rot + st


def deform_loss(delta: Tensor) -> Tensor:
    """Mean L2 norm of per-vertex deformations ``(B, V, 3)``."""
    return delta.norm(dim=-1).mean()


def smoothness_loss(laplacian: Laplacian, verts: Tensor) -> Tensor:
    """Mean ``||(L V)_i||`` of ``verts (B, V, 3)`` (:func:`cmr_cli.mesh.smoothness_energy`)."""
    return smoothness_energy(laplacian, verts)


def face_adjacency(faces) -> Tensor:
    """``(P, 2)`` int64: the pairs of faces of ``faces (F, 3)`` (0-based vertex indices)
    that share an edge, each pair once (an edge of more than two faces gives every pair)."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(f)), 3)
    key = e[:, 0] * (int(f.max()) + 1 if len(f) else 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, owner = key[order], owner[order]
    _, first, count = np.unique(key, return_index=True, return_counts=True)
    two = first[count == 2]
    pairs = [np.stack([owner[two], owner[two + 1]], 1)]
    for s0, c in zip(first[count > 2], count[count > 2]):  # non-manifold edges
        run = owner[s0:s0 + c]
        pairs.append(np.array([(run[a], run[b]) for a in range(c) for b in range(a + 1, c)]))
    return torch.from_numpy(np.concatenate(pairs).reshape(-1, 2).astype(np.int64))


def normal_consistency_loss(verts: Tensor, faces: Tensor, pairs: Tensor, eps: float = 1e-12) -> Tensor:
    """Mean over the face pairs ``pairs (P, 2)`` that share an edge of ``1 - cos`` of the
    angle between their normals, for ``verts (B, V, 3)`` and ``faces (F, 3)``: 0 for a flat
    surface, small for a smooth one, near 2 at a needle's tip or a fold (not in the
    release; PyTorch3D's ``mesh_normal_consistency`` is the same idea). Degenerate faces
    count with a zero normal (their pairs add 1)."""
    v = verts[:, faces]  # (B, F, 3, 3)
    n = torch.cross(v[:, :, 1] - v[:, :, 0], v[:, :, 2] - v[:, :, 0], dim=-1)
    n = n / (n.norm(dim=-1, keepdim=True) + eps)
    cos = (n[:, pairs[:, 0]] * n[:, pairs[:, 1]]).sum(-1)
    return (1.0 - cos).mean()


def vert2kp_entropy(A: Tensor, eps: float = 1e-12) -> Tensor:
    """Mean over keypoints of the row entropy ``-sum_v A_kv log A_kv`` of ``A (K, V)``."""
    return -(A * torch.log(A.clamp_min(eps))).sum(-1).mean()


# --------------------------------------------------------------------------- SSIM

def _gauss_window(size: int, sigma: float, device, dtype) -> Tensor:
    x = torch.arange(size, device=device, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
    return g / g.sum()


def _blur_matrix(n: int, win: Tensor) -> Tensor:
    """``(n - k + 1, n)`` banded matrix whose row ``i`` holds the window ``win (k,)`` at
    columns ``i .. i + k - 1``: ``G @ v`` is the valid correlation of ``v (n,)`` with it."""
    k = win.numel()
    rows = torch.arange(n - k + 1, device=win.device)[:, None]
    g = win.new_zeros(n - k + 1, n)
    g[rows, rows + torch.arange(k, device=win.device)] = win
    return g


def _ssim_parts(x: Tensor, y: Tensor, win: Tensor, data_range: float) -> tuple[Tensor, Tensor]:
    """Per-image mean SSIM and contrast-structure ``(B,)`` with a separable window.

    The five local moments are blurred together, each direction one matrix product with a
    banded matrix (the valid part of the separable Gaussian filter): on a CPU several
    times faster, forward and backward, than depthwise convolutions at these sizes
    (benchmarks/README.md, training throughput)."""
    C, H, W = x.shape[1:]
    t = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 5 C, H, W)
    t = _blur_matrix(H, win) @ (t @ _blur_matrix(W, win).t())
    mx, my, bxx, byy, bxy = t.split(C, dim=1)
    C1 = (0.01 * data_range) ** 2
    C2 = (0.03 * data_range) ** 2
    sxx = bxx - mx * mx
    syy = byy - my * my
    sxy = bxy - mx * my
    cs = (2 * sxy + C2) / (sxx + syy + C2)
    lum = (2 * mx * my + C1) / (mx * mx + my * my + C1)
    return (lum * cs).flatten(1).mean(1), cs.flatten(1).mean(1)


def ssim(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5, data_range: float = 1.0) -> Tensor:
    """Mean SSIM ``(B,)`` of images ``(B, C, H, W)`` (Gaussian window, valid part only;
    the window shrinks to the image if the image is smaller)."""
    window = min(window, x.shape[-1], x.shape[-2])
    win = _gauss_window(window, sigma, x.device, x.dtype)
    return _ssim_parts(x, y, win, data_range)[0]


MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


def ms_ssim(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5, data_range: float = 1.0,
            weights: tuple[float, ...] = MS_SSIM_WEIGHTS) -> Tensor:
    """Multi-scale SSIM ``(B,)`` (Wang et al. 2003) of ``(B, C, H, W)`` images.

    ``prod_{l<L} cs_l^{w_l} * ssim_L^{w_L}`` over scales halved by 2x2 average pooling.
    Scales are dropped (and the weights renormalised) until the coarsest one is at least
    ``window`` pixels, so small crops work; negative parts are clamped to a small positive
    value before the power.
    """
    n = len(weights)
    side = min(x.shape[-1], x.shape[-2])
    while n > 1 and side // 2 ** (n - 1) < window:
        n -= 1
    w = torch.tensor(weights[:n], device=x.device, dtype=x.dtype)
    w = w / w.sum()
    win = _gauss_window(min(window, side), sigma, x.device, x.dtype)
    vals = []
    for level in range(n):
        s, cs = _ssim_parts(x, y, win, data_range)
        vals.append((s if level == n - 1 else cs).clamp_min(1e-6))
        if level < n - 1:
            x = F.avg_pool2d(x, 2)
            y = F.avg_pool2d(y, 2)
    v = torch.stack(vals, dim=-1)  # (B, n)
    return torch.prod(v ** w, dim=-1)


def l1_ssim_loss(img_pred: Tensor, img_gt: Tensor, mask: Tensor) -> Tensor:
    """``mean|m*a - m*b| + mean(1 - MS-SSIM(m*a, m*b))`` of images ``(B, 3, H, W)`` in [0, 1]
    masked by ``mask (B, H, W)`` (the true silhouette): 0 for identical foregrounds."""
    m = mask[:, None].to(img_pred.dtype)
    a, b = img_pred * m, img_gt * m
    return (a - b).abs().mean() + (1 - ms_ssim(a, b)).mean()


# --------------------------------------------------------------------------- perceptual

_LPIPS_BACKBONES = {"alex": "alexnet-owt-7be5be79.pth", "vgg": "vgg16-397923af.pth",
                    "squeeze": "squeezenet1_1-b8a52dc0.pth"}


class PerceptualLoss(torch.nn.Module):
    """The perceptual metric of Zhang et al. (LPIPS) through the ``lpips`` package, with
    locally available weights only (nothing is downloaded).

    The backbone file (torchvision's ImageNet weights, e.g. ``alexnet-owt-7be5be79.pth``)
    must be in ``$TORCH_HOME/hub/checkpoints/`` (default ``~/.cache/torch/hub/checkpoints``)
    and the linear-layer weights in the ``lpips`` package. ``forward(pred, gt)`` takes
    ``(B, 3, H, W)`` images in [-1, 1] and returns the mean distance.

    Raises:
        CmrError: the package or a weights file is missing.
    """

    def __init__(self, net: str = "alex"):
        super().__init__()
        try:
            import lpips  # noqa: F401
        except Exception as e:
            raise CmrError("--texture-loss perceptual needs the 'lpips' package (with torchvision), which is "
                           f"not importable here ({type(e).__name__}); use --texture-loss l1-ssim") from e
        if net not in _LPIPS_BACKBONES:
            raise CmrError(f"unknown LPIPS backbone {net!r} (alex, vgg, squeeze)")
        hub = Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch")) / "hub" / "checkpoints"
        backbone = hub / _LPIPS_BACKBONES[net]
        linear = Path(lpips.__file__).parent / "weights" / "v0.1" / f"{net}.pth"
        for f, what in ((backbone, "backbone"), (linear, "linear-layer")):
            if not f.is_file():
                raise CmrError(f"--texture-loss perceptual: LPIPS {what} weights are not available locally "
                               "(nothing is downloaded); put the file there or use --texture-loss l1-ssim", f)
        try:
            self.model = lpips.LPIPS(net=net, verbose=False)
        except Exception as e:
            raise CmrError(f"--texture-loss perceptual: cannot build LPIPS ({type(e).__name__}: {e})") from e
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    def forward(self, pred: Tensor, gt: Tensor) -> Tensor:
        return self.model(pred, gt).mean()


def make_texture_loss(kind: str):
    """The texture distance ``f(img_pred, img_gt, mask) -> scalar`` for ``kind``
    (``perceptual`` or ``l1-ssim``); images ``(B, 3, H, W)`` in [0, 1], ``mask (B, H, W)``.

    ``perceptual`` compares the masked images mapped to [-1, 1] (the release); ``l1-ssim``
    is :func:`l1_ssim_loss`. Returns a module-like callable (``.to(device)`` works).
    """
    if kind == "l1-ssim":
        class _L1SSIM(torch.nn.Module):
            def forward(self, img_pred, img_gt, mask):
                return l1_ssim_loss(img_pred, img_gt, mask)
        return _L1SSIM()
    if kind == "perceptual":
        class _Perceptual(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.metric = PerceptualLoss()

            def forward(self, img_pred, img_gt, mask):
                m = mask[:, None].to(img_pred.dtype)
                return self.metric((img_pred * 2 - 1) * m, (img_gt * 2 - 1) * m)
        return _Perceptual()
    raise CmrError(f"unknown texture loss {kind!r}: use {' or '.join(TEXTURE_LOSSES)}")


def texture_loss(fn, img_pred: Tensor, img_gt: Tensor, mask_gt: Tensor) -> Tensor:
    """``fn(img_pred, img_gt, mask_gt)``: both images masked by the *true* silhouette."""
    return fn(img_pred, img_gt, mask_gt)


# --------------------------------------------------------------------------- distance transform

def dt_barrier(mask: np.ndarray, k: float = 50.0) -> np.ndarray:
    """Distance-transform barrier of a binary mask ``(H, W)`` -> float32 ``(H, W)``.

    ``sigmoid(k * (dt_out - dt_in) / max(H, W))`` where ``dt_out`` is each background
    pixel's Euclidean distance to the foreground and ``dt_in`` each foreground pixel's
    distance to the background (``scipy.ndimage.distance_transform_edt``, exact L2). It is
    below 0.5 inside, 0.5 on the boundary and tends to 1 away from the object. An empty
    mask gives all ones, a full one all zeros-ish (``sigmoid(-k * dt_in / max(H, W))``).

    (OpenCV's exact ``distanceTransform(..., DIST_MASK_PRECISE)`` gives the same values to
    1e-5 but depends on uninitialised memory: its result changed with ``MALLOC_PERTURB_``,
    which made resumed training runs differ from uninterrupted ones.)
    """
    from scipy.ndimage import distance_transform_edt

    m = np.asarray(mask) > 0.5
    H, W = m.shape
    if not m.any():
        return np.ones((H, W), np.float32)
    dt_out = distance_transform_edt(~m)
    if m.all():
        dt_in = np.full((H, W), float(max(H, W)))
    else:
        dt_in = distance_transform_edt(m)
    z = k * (dt_out - dt_in) / max(H, W)
    return (1.0 / (1.0 + np.exp(-z))).astype(np.float32)


def dt_barrier_batch(masks: Tensor, k: float = 50.0) -> Tensor:
    """:func:`dt_barrier` of each mask of ``(B, H, W)`` -> ``(B, H, W)`` on the same device
    (computed on the CPU, no gradient)."""
    arr = masks.detach().float().cpu().numpy()
    out = np.stack([dt_barrier(m, k) for m in arr]) if len(arr) else np.zeros_like(arr)
    return torch.from_numpy(out).to(device=masks.device, dtype=masks.dtype if masks.is_floating_point()
                                    else torch.float32)


def texture_dt_loss(tex_flow: Tensor, dt: Tensor) -> Tensor:
    """Mean of the barrier ``dt (B, H, W)`` sampled at the texture flow ``(B, Huv, Wuv, 2)``
    (bilinear, ``align_corners=False``, border padding): small when the flow reads from
    inside the object."""
    s = F.grid_sample(dt[:, None].to(tex_flow.dtype), tex_flow, mode="bilinear", padding_mode="border",
                      align_corners=False)
    return s.mean()
