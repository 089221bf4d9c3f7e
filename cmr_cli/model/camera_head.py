"""Camera heads: how the network represents and is taught the weak-perspective camera.

Three heads share one output, the ``(B, 7)`` camera ``[s, tx, ty, qw, qx, qy, qz]`` of
:mod:`cmr_cli.camera` (active rotation ``X_cam = R X``, normalised crop coordinates, x right,
y down), so everything downstream (losses through the camera, evaluation, prediction,
export) is the same for all of them. They differ in how the rotation is predicted and in
the camera term of the objective (:func:`camera_head_loss`):

``quat`` (the paper's and the release's)
    ``normalize(Linear(latent, 4))``, taught by the release's ``1 - |<q, q_sfm>|``.
``6d``
    The continuous 6-D representation of Zhou et al. (CVPR 2019): two 3-vectors,
    orthonormalised by Gram-Schmidt into the first two columns of R; taught by the
    geodesic angle.
``anchors``
    Viewpoint classification plus a residual (as Tulsiani and Malik, CVPR 2015, with bins
    over azimuth / elevation / roll, generalised to SO(3)): ``K`` anchor rotations found by
    k-means on the training set's SfM rotations and their mirror images (so no category's
    axes are assumed); the head scores every anchor and predicts a small residual rotation
    for each. The camera is the best-scoring anchor times its residual. Taught by a
    cross-entropy against a soft target over the anchors (a Gaussian of the geodesic
    distance to the SfM rotation; as a KL divergence, so 0 at a perfect score) plus the geodesic angle of the nearest anchor's
    hypothesis. A front/back ambiguity stays two modes of the scores instead of being
    averaged into a rotation between them, which is what regression does.

Scale and translation are regressed the same way by all three heads (the release's
``relu(Linear + 1) + 1e-12`` and ``Linear(latent, 2)``, squared error against SfM).

Mirroring: a horizontally flipped crop sees ``D R D`` (``D = diag(-1, 1, 1)``);
:func:`rot6d_flip` is that map in 6-D, and the anchors come in mirror pairs
(:attr:`AnchorSet.flip_index`), so each head can represent both crops of a pair exactly.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..camera import quat_canonical, quat_conj, quat_flip, quat_mul, quat_to_rotmat, rotmat_to_quat
from .resnet import is_meta_module

__all__ = [
    "CAMERA_HEADS", "CameraHeadOutput", "fit_scale_translation", "keypoint_hypothesis",
    "keypoint_camera", "CameraHead", "CameraLoss", "AnchorSet", "rot6d_to_rotmat",
    "rotmat_to_rot6d", "rot6d_flip", "quat_angle", "geodesic_loss", "fit_anchors", "camera_head_loss",
    "mirror_averaged",
]

CAMERA_HEADS = ("quat", "6d", "anchors")

# Below this cosine of the half angle the loss is flat, so it is exactly 0 at the true rotation
# and its gradient finite everywhere (acos has an infinite slope at 1).
_COS_CAP = 1.0 - 1e-7


# --------------------------------------------------------------------------- representations

def rot6d_to_rotmat(x: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` from 6-D vectors ``(..., 6)`` (Zhou et al. 2019).

    ``x = [a1, a2]``; ``b1 = a1 / |a1|``, ``b2`` = ``a2`` minus its ``b1`` part, normalised,
    ``b3 = b1 x b2``; the columns of R are ``b1, b2, b3``.
    """
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = F.normalize(a1, dim=-1, eps=1e-12)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-12)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def rotmat_to_rot6d(R: Tensor) -> Tensor:
    """The 6-D representation ``(..., 6)`` (first two columns) of rotations ``(..., 3, 3)``."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rot6d_flip(x: Tensor) -> Tensor:
    """6-D vectors ``(..., 6)`` of ``D R D`` for those of ``R`` (``D = diag(-1, 1, 1)``).

    Column ``j`` of ``D R D`` is ``d_j D r_j``: the first column is ``-D r_1``, the second
    ``D r_2``; so ``[a, b] -> [a_x, -a_y, -a_z, -b_x, b_y, b_z]``.
    """
    return x * x.new_tensor([1.0, -1.0, -1.0, -1.0, 1.0, 1.0])


def quat_angle(qa: Tensor, qb: Tensor) -> Tensor:
    """Geodesic angle in radians ``(...)`` between unit quaternions ``(..., 4)`` (sign free).

    ``2 acos(|<qa, qb>|)``, with the cosine capped just below 1 and the angle of the cap
    subtracted: exactly 0 for equal rotations, with a finite gradient everywhere.
    """
    c = (qa * qb).sum(-1).abs().clamp(max=_COS_CAP)
    return 2.0 * (torch.acos(c) - math.acos(_COS_CAP))


def geodesic_loss(qa: Tensor, qb: Tensor) -> Tensor:
    """Mean geodesic angle (radians) between quaternion batches ``(B, 4)``."""
    return quat_angle(qa, qb).mean()


# --------------------------------------------------------------------------- anchors

class AnchorSet(NamedTuple):
    """Anchor rotations of the ``anchors`` head.

    Attributes:
        quats: ``(K, 4)`` unit quaternions ``[w, x, y, z]``, ``w >= 0``; ``K`` even, mirror
            pairs: anchor ``flip_index[k]`` is ``D R_k D``.
        flip_index: ``(K,)`` long, an involution.
        sigma: the soft target's width in radians (the median angle from an anchor to its
            nearest neighbour).
    """

    quats: Tensor
    flip_index: Tensor
    sigma: float


def _pairwise_angles(qa: Tensor, qb: Tensor) -> Tensor:
    """``(N, M)`` geodesic angles in radians between ``qa (N, 4)`` and ``qb (M, 4)``."""
    return 2.0 * torch.acos((qa @ qb.T).abs().clamp(max=1.0))


def fit_anchors(quats: Tensor, k: int, seed: int = 0, iters: int = 30) -> AnchorSet:
    """Mirror-symmetric k-means on SO(3) of training rotations and their mirror images.

    Args:
        quats: ``(N, 4)`` rotations (e.g. the SfM cameras of the training images).
        k: number of anchors, even: ``k // 2`` centres and their mirror images, fitted
            together (a centre's members are its own and the mirror images of its mirror's).
        seed: seed of the k-means++ start; the same inputs and seed give the same anchors.
        iters: Lloyd iterations. A centre is the principal eigenvector of the sum of
            ``q q^T`` over its members (the chordal mean, sign free).

    Returns:
        An :class:`AnchorSet` of ``k`` anchors.
    """
    if k < 2 or k % 2:
        raise ValueError(f"the number of anchors must be even and at least 2, got {k}")
    q = quat_canonical(quats.detach().to(torch.float64).reshape(-1, 4))
    if q.shape[0] == 0:
        raise ValueError("no rotations to fit anchors to")
    data = torch.cat([q, quat_canonical(quat_flip(q))], dim=0)
    n, half = data.shape[0], k // 2

    def full(C: Tensor) -> Tensor:  # the centres and their mirror images
        return torch.cat([C, quat_canonical(quat_flip(C))], dim=0)

    g = torch.Generator().manual_seed(seed)
    # k-means++ start, each pick adding a centre and its mirror image
    C = data[torch.randint(n, (1,), generator=g)]
    while C.shape[0] < half:
        d = _pairwise_angles(data, full(C)).min(dim=1).values ** 2
        idx = torch.randint(n, (1,), generator=g) if float(d.sum()) <= 0 else torch.multinomial(d / d.sum(), 1, generator=g)
        C = torch.cat([C, data[idx]])
    for _ in range(iters):
        assign = _pairwise_angles(data, full(C)).argmin(dim=1)
        newC = C.clone()
        for j in range(half):
            # members of anchor j, and the mirror images of the members of its mirror anchor
            m = torch.cat([data[assign == j], quat_flip(data[assign == j + half])])
            if m.shape[0] == 0:
                continue
            _, vecs = torch.linalg.eigh(m.T @ m)
            newC[j] = vecs[:, -1]
        newC = quat_canonical(newC)
        if torch.allclose(newC, C):
            break
        C = newC
    anchors = full(C)
    flip = torch.cat([torch.arange(half, k), torch.arange(0, half)])
    ang = _pairwise_angles(anchors, anchors) + torch.eye(k, dtype=anchors.dtype) * 10.0
    sigma = float(ang.min(dim=1).values.median().clamp_min(math.radians(2.0)))
    return AnchorSet(anchors.to(torch.float32), flip, sigma)


# --------------------------------------------------------------------------- the head

class CameraHeadOutput(NamedTuple):
    """What :class:`CameraHead` returns for a batch of B latents (K anchors).

    Attributes:
        kind: the head (``quat`` | ``6d`` | ``anchors``).
        cam: ``(B, 7)`` the camera ``[s, tx, ty, qw, qx, qy, qz]`` (q unit, sign free).
        raw: ``(B, 4)`` quaternion before normalisation (``quat``), ``(B, 6)`` (``6d``),
            or None.
        logits: ``(B, K)`` anchor scores (``anchors``), else None.
        hyp_quats: ``(B, K, 4)`` every anchor's hypothesis, anchor times residual
            (``anchors``), else None.
        anchor_quats: ``(K, 4)`` the anchors (``anchors``), else None.
        anchor_sigma: ``()`` the soft target's width in radians (``anchors``), else None.
    """

    kind: str
    cam: Tensor
    raw: Tensor | None
    logits: Tensor | None
    hyp_quats: Tensor | None
    anchor_quats: Tensor | None = None
    anchor_sigma: Tensor | None = None


class CameraHead(nn.Module):
    """Latent ``(B, nz)`` -> :class:`CameraHeadOutput`.

    Args:
        nz_feat: latent size.
        kind: ``quat`` | ``6d`` | ``anchors`` (see the module docstring).
        num_anchors: K for ``anchors`` (even). The anchors are a buffer: call
            :meth:`set_anchors` with the training rotations before training; they are saved
            in the state dict, so a loaded model predicts with the anchors it learned.
    """

    def __init__(self, nz_feat: int, kind: str = "quat", num_anchors: int = 32):
        super().__init__()
        if kind not in CAMERA_HEADS:
            raise ValueError(f"unknown camera head {kind!r} (heads: {', '.join(CAMERA_HEADS)})")
        self.kind = kind
        self.scale = nn.Linear(nz_feat, 1)
        self.trans = nn.Linear(nz_feat, 2)
        if kind == "quat":
            self.quat = nn.Linear(nz_feat, 4)
        elif kind == "6d":
            self.rot6d = nn.Linear(nz_feat, 6)
            # start at identity-ish columns rather than at a degenerate pair
            if not is_meta_module(self.rot6d):
                with torch.no_grad():
                    self.rot6d.weight.mul_(0.1)
                    self.rot6d.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))
        else:
            if num_anchors < 2 or num_anchors % 2:
                raise ValueError(f"the number of anchors must be even and at least 2, got {num_anchors}")
            self.num_anchors = num_anchors
            self.logits = nn.Linear(nz_feat, num_anchors)
            self.residual = nn.Linear(nz_feat, num_anchors * 3)
            if not is_meta_module(self.residual):
                with torch.no_grad():
                    self.residual.weight.mul_(0.1)
                    self.residual.bias.zero_()
            # identities until set_anchors (a constructor, not an op: cheap on the meta device too)
            self.register_buffer("anchor_quats", torch.tensor([[1.0, 0.0, 0.0, 0.0]] * num_anchors))
            self.register_buffer("anchor_flip", torch.tensor(list(range(num_anchors))))
            self.register_buffer("anchor_sigma", torch.tensor(math.radians(20.0)))

    def set_anchors(self, anchors: AnchorSet) -> None:
        """Install fitted anchors (``anchors`` head only)."""
        if self.kind != "anchors":
            raise ValueError("only the anchors head has anchors")
        if anchors.quats.shape != self.anchor_quats.shape:
            raise ValueError(f"expected {self.num_anchors} anchors, got {anchors.quats.shape[0]}")
        self.anchor_quats.copy_(anchors.quats)
        self.anchor_flip.copy_(anchors.flip_index)
        self.anchor_sigma.fill_(anchors.sigma)

    def forward(self, feat: Tensor) -> CameraHeadOutput:
        s = F.relu(self.scale(feat) + 1.0) + 1e-12
        t = self.trans(feat)
        raw = logits = hyp = None
        if self.kind == "quat":
            raw = self.quat(feat)
            q = F.normalize(raw, dim=-1, eps=1e-12)
        elif self.kind == "6d":
            raw = self.rot6d(feat)
            q = rotmat_to_quat(rot6d_to_rotmat(raw))
        else:
            logits = self.logits(feat)
            B, K = logits.shape
            # residual: half-angle axis vector; q_res = normalize([1, v])
            v = self.residual(feat).view(B, K, 3)
            q_res = F.normalize(torch.cat([torch.ones_like(v[..., :1]), v], dim=-1), dim=-1)
            hyp = quat_mul(self.anchor_quats.to(q_res.dtype).expand(B, K, 4), q_res)
            best = logits.argmax(dim=1)
            q = hyp[torch.arange(B, device=feat.device), best]
        cam = torch.cat([s, t, q], dim=-1)
        if self.kind != "anchors":
            return CameraHeadOutput(self.kind, cam, raw, None, None)
        return CameraHeadOutput(self.kind, cam, None, logits, hyp, self.anchor_quats, self.anchor_sigma)


class CameraLoss(NamedTuple):
    """The camera term, split.

    Attributes:
        total: scalar, ``rot + cls + st``.
        rot: scalar, the rotation part (release: ``1 - |<q, q_sfm>|``; ``6d`` / ``anchors``:
            mean geodesic angle in radians, for ``anchors`` of the nearest anchor's hypothesis).
        cls: scalar, the anchor classification term (0 for the other heads): the KL
            divergence from the soft target to the scores' softmax.
        st: scalar, squared error of ``[s, tx, ty]``.
    """

    total: Tensor
    rot: Tensor
    cls: Tensor
    st: Tensor


def camera_head_loss(out: CameraHeadOutput, cam_gt: Tensor, target_width: float = 1.0) -> CameraLoss:
    """The camera term of the objective for a head's output against ``cam_gt (B, 7)``.

    ``target_width`` scales the width of the ``anchors`` head's soft target (its
    ``anchor_sigma``): above 1 the target spreads over more neighbouring anchors, a
    smoother label for scores that must carry over to new images."""
    st = ((out.cam[:, :3] - cam_gt[:, :3]) ** 2).mean()
    q_gt = cam_gt[:, 3:7]
    zero = st.new_zeros(())
    if out.kind == "quat":
        qd = quat_mul(out.cam[:, 3:7], quat_conj(q_gt))
        rot = F.relu(1.0 - qd[:, 0].abs()).mean()
        cls = zero
    elif out.kind == "6d":
        rot = geodesic_loss(out.cam[:, 3:7], q_gt)
        cls = zero
    else:
        anchors = out.anchor_quats.to(q_gt.dtype)
        ang = 2.0 * torch.acos((q_gt.detach() @ anchors.T).abs().clamp(max=1.0))  # (B, K)
        sigma = out.anchor_sigma.to(q_gt.dtype) * float(target_width)
        target = torch.softmax(-(ang / sigma) ** 2 / 2.0, dim=1)
        # KL(target || softmax): the cross-entropy less the target's own entropy, so 0 when
        # the scores match the target (same gradient as the cross-entropy)
        cls = (target * (torch.log(target.clamp_min(1e-30)) - F.log_softmax(out.logits, dim=1))).sum(1).mean()
        near = ang.argmin(dim=1)
        hq = out.hyp_quats[torch.arange(q_gt.shape[0], device=q_gt.device), near]
        rot = geodesic_loss(hq, q_gt)
    return CameraLoss(rot + cls + st, rot, cls, st)



def mirror_averaged(out: CameraHeadOutput, flipped: CameraHeadOutput) -> CameraHeadOutput:
    """The anchors head's output with its scores averaged over an image and its mirror.

    A horizontally flipped crop sees ``D R D`` (``D = diag(-1, 1, 1)``), which anchor
    ``flip_index[k]`` represents for anchor ``k`` (the anchors come in mirror pairs), so
    anchor ``k``'s score for the image is also read from anchor ``flip_index[k]``'s score
    for its mirror. The log-softmax scores of the two are averaged and the camera is the
    image's own hypothesis (and scale and translation) of the best anchor of the average.

    Args:
        out: the head's output for the images ``(B, ...)``.
        flipped: its output for the same images flipped left-right.

    Returns:
        ``out`` with ``logits`` the averaged log-probabilities ``(B, K)`` and ``cam`` the
        camera of their best anchor; other heads' outputs unchanged.
    """
    if out.kind != "anchors" or out.logits is None or flipped.logits is None:
        return out
    # anchor_flip is a buffer of the head; the output carries only the anchors, so the
    # mirror pairs are found from them: D q D for q = [w, x, y, z] is [w, x, -y, -z]
    a = out.anchor_quats.to(out.logits.dtype)
    am = a * a.new_tensor([1.0, 1.0, -1.0, -1.0])
    flip = (am @ a.T).abs().argmax(dim=1)
    avg = 0.5 * (F.log_softmax(out.logits, dim=1) + F.log_softmax(flipped.logits, dim=1)[:, flip])
    best = avg.argmax(dim=1)
    B = out.cam.shape[0]
    q = out.hyp_quats[torch.arange(B, device=out.cam.device), best]
    cam = torch.cat([out.cam[:, :3], q], dim=-1)
    return out._replace(cam=cam, logits=avg)


def fit_scale_translation(p: Tensor, x: Tensor, vis: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares ``s > 0`` and ``t`` of ``x ~ s p + t`` over the visible points.

    Args:
        p: ``(..., K, 2)`` rotated, orthographically projected 3D points ``(R X)[:2]``.
        x: ``(..., K, 2)`` target 2D points.
        vis: ``(..., K)`` bool.

    Returns:
        ``(s (...), t (..., 2), rms (...))``: the scale (at least 1e-3), the translation and
        the root-mean-square residual over the visible points (inf with fewer than two).
    """
    w = vis.to(p.dtype)[..., None]
    n = w.sum(-2).clamp_min(1.0)  # (..., 1)
    pm = (p * w).sum(-2) / n
    xm = (x * w).sum(-2) / n
    pc, xc = (p - pm[..., None, :]) * w, (x - xm[..., None, :]) * w
    s = ((pc * xc).sum((-1, -2)) / (pc * pc).sum((-1, -2)).clamp_min(1e-12)).clamp_min(1e-3)
    t = xm - s[..., None] * pm
    r2 = (((s[..., None, None] * p + t[..., None, :] - x) ** 2).sum(-1) * w[..., 0]).sum(-1) / n[..., 0]
    rms = torch.where(vis.sum(-1) >= 2, r2.sqrt(), torch.full_like(r2, float("inf")))
    return s, t, rms


def keypoint_hypothesis(hyp_quats: Tensor, kp3d: Tensor, kp2d: Tensor, logits: Tensor | None = None,
                        top: int = 0) -> tuple[Tensor, Tensor]:
    """The anchors head's hypothesis that best reprojects the 3D keypoints onto the user's.

    Args:
        hyp_quats: ``(B, A, 4)`` every anchor's rotation hypothesis.
        kp3d: ``(B, K, 3)`` the predicted 3D keypoints.
        kp2d: ``(B, K, 3)`` target keypoints, normalised crop coordinates and visibility.
        logits: ``(B, A)`` the anchor scores; with ``top`` > 0 only the ``top`` best-scored
            hypotheses are candidates (0: all).

    Returns:
        ``(index (B,) long, cam (B, 7))``: the chosen anchor and its camera with the
        closed-form scale and translation (:func:`fit_scale_translation`).
    """
    B, A, _ = hyp_quats.shape
    R = quat_to_rotmat(hyp_quats)  # (B, A, 3, 3)
    p = torch.einsum("baij,bkj->baki", R, kp3d)[..., :2]  # (B, A, K, 2)
    x = kp2d[:, None, :, :2].expand(B, A, -1, -1)
    vis = (kp2d[:, None, :, 2] > 0).expand(B, A, -1)
    s, t, rms = fit_scale_translation(p, x, vis)
    if logits is not None and 0 < top < A:
        keep = torch.zeros_like(rms, dtype=torch.bool)
        keep.scatter_(1, logits.topk(top, dim=1).indices, True)
        rms = torch.where(keep, rms, torch.full_like(rms, float("inf")))
    idx = rms.argmin(1)
    ar = torch.arange(B, device=hyp_quats.device)
    cam = torch.cat([s[ar, idx][:, None], t[ar, idx], hyp_quats[ar, idx]], dim=-1)
    return idx, cam


def keypoint_camera(head: CameraHeadOutput, kp3d: Tensor, kp2d: Tensor, top: int = 5) -> Tensor:
    """``(B, 7)`` the camera an ``anchors`` head's hypotheses give with 2D keypoints the
    network predicts (:attr:`cmr_cli.model.net.ModelConfig.kp2d_head`): of the ``top``
    best-scored hypotheses (0: all), the one whose rotated ``kp3d (B, K, 3)`` fit
    ``kp2d (B, K, 2)`` (every keypoint, normalised crop coordinates) best, with the
    closed-form scale and translation (:func:`keypoint_hypothesis`)."""
    vis = torch.ones_like(kp2d[..., :1])
    return keypoint_hypothesis(head.hyp_quats, kp3d, torch.cat([kp2d, vis], dim=-1), head.logits, top=top)[1]
