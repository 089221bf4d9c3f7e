"""Fitting a prediction to the photo itself: ``cmr predict --refine``.

One pass of the network gives a shape and a camera; the photo usually holds a better
outline than that pass draws. :func:`refine` starts from the network's shape and camera
and takes a few dozen Adam steps on

- the camera: a log-scale, a translation and a small rotation applied on the camera side
  (``q = normalize([1, w]) * q_0``, ``w`` the half-angle axis vector, so ``w = 0`` is the
  network's rotation);
- the shape: an offset of the free vertices passed through the smooth shape basis
  ``(I + lam L)^-1`` (:func:`cmr_cli.model.net.free_smoothing_operators`, ``lam`` =
  :attr:`RefineSettings.shape_smoothing`) and mirrored, so the refined mesh stays exactly
  symmetric and no step can move one vertex without its neighbours;

against the silhouette terms of training (the soft silhouette's squared error and the
outline chamfer against a target mask) and its priors (the deformation's size, the
cotangent smoothness, the normal consistency), plus the keypoint term when the user gave
2D keypoints. The target mask is the user's (``--mask``) or GrabCut's from the box
(:func:`cmr_cli.data.masks.make_mask`, the ``cmr masks`` code), see :func:`target_mask`.

The camera's hypothesis: an outline looks much the same from the front and from the
back, so without keypoints the fit keeps the network's choice of anchor. With keypoints
every hypothesis of the ``anchors`` head is scored by the keypoints' reprojection error
after a closed-form scale and translation (:func:`keypoint_hypothesis`), and the fit
starts from the best one.

Coordinates: masks are ``(B, S, S)`` in the crop's pixels (the network's crop, rows y
down); keypoints ``(B, K, 3)`` are normalised crop coordinates ``x_n = 2 x / S - 1`` of
the pixel index with a visibility flag, as in training. Deterministic: no random draw,
and the renderer's reductions are ordered.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..camera import project, quat_mul
from ..model.camera_head import fit_scale_translation, keypoint_hypothesis
from ..errors import CmrError

__all__ = ["RefineSettings", "RefineResult", "refine", "keypoint_hypothesis", "fit_scale_translation",
           "mask_iou_t", "target_mask", "crop_mask", "read_keypoints_json", "TargetMask", "FitTarget",
           "fit_target", "MIN_INSIDE", "MAX_FILL", "silhouette_box", "prepare_fits", "predict_fitted"]


@dataclass(frozen=True)
class RefineSettings:
    """How :func:`refine` fits a prediction to a target mask.

    Attributes:
        steps: Adam steps (``--refine-steps``); 0 keeps the network's shape and camera
            (the hypothesis choice and the IoU report still run).
        lr: Adam's learning rate of the camera's scale and translation.
        lr_rotation: of the camera's rotation (0: the rotation is kept).
        lr_rotation_keypoints: of the rotation of an image with user keypoints, which, unlike
            an outline, tell the rotation well.
        lr_shape: of the shape offset (0: the shape is kept).
        render_size: side of the soft silhouette the mask term compares, pixels.
        iou_size: side at which the reported IoUs are measured (hard silhouettes).
        sigma: the soft silhouette's blur (the renderer's ``sigma``).
        faces_per_pixel: faces the soft silhouette blends per pixel.
        shape_smoothing: ``lam`` of the smooth basis the shape offset passes through.
        mask, mask_chamfer, kp, deform, smooth, normal: weights of the terms (the
            training objective's names; ``deform`` is the norm of the *offset* from the
            network's shape, ``smooth`` and ``normal`` act on the refined mesh).
        hold_kp: weight of the keypoint term against the network's own projected
            keypoints, for the images without user keypoints: the fit may change the
            outline, but the keypoints, which the network places better than its
            outline, stay where it put them.
        hypotheses: with keypoints, how many of the anchors head's hypotheses (best
            scores first) are scored by the keypoints (0: keep the network's).
    """

    steps: int = 40
    lr: float = 0.02
    lr_rotation: float = 0.005
    lr_rotation_keypoints: float = 0.02
    lr_shape: float = 0.02
    render_size: int = 64
    iou_size: int = 128
    sigma: float = 1e-4
    faces_per_pixel: int = 4
    shape_smoothing: float = 0.5
    mask: float = 2.0
    mask_chamfer: float = 5.0
    kp: float = 30.0
    hold_kp: float = 10.0
    deform: float = 0.3
    smooth: float = 10.0
    normal: float = 1.0
    hypotheses: int = 32

    def validate(self) -> "RefineSettings":
        if not (isinstance(self.steps, int) and 0 <= self.steps <= 10000):
            raise CmrError(f"--refine-steps must be a whole number from 0 to 10000, got {self.steps}")
        for k in ("lr", "lr_rotation", "lr_rotation_keypoints", "lr_shape", "sigma", "shape_smoothing", "mask",
                  "mask_chamfer", "kp", "hold_kp", "deform", "smooth", "normal"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise CmrError(f"refine setting {k} must be a finite number >= 0, got {v}")
        if self.render_size < 16 or self.iou_size < 16:
            raise CmrError("refine render sizes must be at least 16 pixels")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


class RefineResult(NamedTuple):
    """What :func:`refine` returns for B images (V vertices, K keypoints).

    Attributes:
        verts: ``(B, V, 3)`` refined vertices, canonical frame (symmetric).
        cam: ``(B, 7)`` refined cameras ``[s, tx, ty, qw, qx, qy, qz]``.
        kp3d: ``(B, K, 3)`` the refined mesh's 3D keypoints.
        iou_before: ``(B,)`` hard-silhouette IoU with the target, the network's camera and shape.
        iou_after: ``(B,)`` the same for the refined mesh and camera.
        hypothesis: ``(B,)`` long, the anchor the fit started from (-1: not an anchors head).
        network_hypothesis: ``(B,)`` long, the anchor the network chose (-1: not an anchors head).
        steps: Adam steps taken.
        seconds: wall time of the fit (all B images).
    """

    verts: Tensor
    cam: Tensor
    kp3d: Tensor
    iou_before: Tensor
    iou_after: Tensor
    hypothesis: Tensor
    network_hypothesis: Tensor
    steps: int
    seconds: float


# --------------------------------------------------------------------------- helpers

def mask_iou_t(a: Tensor, b: Tensor) -> Tensor:
    """``(B,)`` IoU of two ``(B, H, W)`` masks binarised at 0.5 (1 where both are empty)."""
    a, b = a > 0.5, b > 0.5
    inter = (a & b).flatten(1).sum(1).float()
    union = (a | b).flatten(1).sum(1).float()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))


def _rotate_left(w: Tensor, q0: Tensor) -> Tensor:
    """``normalize([1, w]) * q0``: a rotation ``w`` (half-angle axis vector, camera frame)
    applied after ``q0``."""
    dq = F.normalize(torch.cat([torch.ones_like(w[..., :1]), w], dim=-1), dim=-1)
    return quat_mul(dq, q0)


class _Adam:
    """Adam (Kingma and Ba 2015; betas 0.9 / 0.999, eps 1e-8) on a few tensors, in place.

    ``torch.optim`` would do the same, but its first use imports ``torch._dynamo``, which
    costs a fresh ``cmr predict`` process about 1.8 s on a 2-core CPU, longer than the fit.
    """

    def __init__(self, params: list[Tensor], lrs: list, betas=(0.9, 0.999), eps: float = 1e-8):
        """``lrs``: one rate per tensor, a number or a tensor broadcast against it (per image)."""
        self.params, self.lrs, self.betas, self.eps = params, lrs, betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = 0

    @torch.no_grad()
    def step(self, grads) -> None:
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1.0 - b1 ** self.t, 1.0 - b2 ** self.t
        for p, g, m, v, lr in zip(self.params, grads, self.m, self.v, self.lrs):
            m.mul_(b1).add_(g, alpha=1.0 - b1)
            v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            p.sub_(lr * (m / c1) / ((v / c2).sqrt() + self.eps))


# --------------------------------------------------------------------------- the fit

def refine(net, out, target: Tensor, keypoints: Tensor | None = None,
           settings: RefineSettings = RefineSettings()) -> RefineResult:
    """Fit the network's prediction ``out`` to the target masks (see the module doc).

    Args:
        net: the :class:`~cmr_cli.model.CMRNet` that made ``out`` (its mesh, keypoint
            assignment and anchors; its weights are not changed).
        out: the network's :class:`~cmr_cli.model.ModelOutput` for B images (``cam`` may
            be a better camera than the head's own, e.g. from mirrored scores).
        target: ``(B, M, M)`` target masks in [0, 1], the crop's pixels (any ``M``; resized
            to the render sizes by area).
        keypoints: ``(B, K, 3)`` user keypoints (normalised crop coordinates, visibility), or
            None. Images whose visibility is all 0 have no keypoint term.
        settings: :class:`RefineSettings`.

    Returns:
        A :class:`RefineResult`; the network's output is not modified.
    """
    from ..losses import face_adjacency, keypoint_loss, mask_chamfer_loss, mask_loss, mask_outline
    from ..losses import normal_consistency_loss, smoothness_loss
    from ..mesh import Laplacian, expand_free
    from ..model.net import apply_free_smoothing, free_smoothing_operators
    from ..render.renderer import RasterRenderer, resize_masks, to_render_ndc

    st = settings.validate()
    t_start = time.perf_counter()
    dev = out.verts.device
    B = out.verts.shape[0]
    mesh = net.mesh
    faces = net.faces
    target = target.to(dev, torch.float32)
    if target.dim() != 3 or target.shape[0] != B:
        raise ValueError(f"target must be (B, M, M) with B = {B}, got {tuple(target.shape)}")
    tgt_r = resize_masks(target, st.render_size)
    tgt_iou = resize_masks(target, st.iou_size)
    tgt_crop = resize_masks(target, int(net.cfg.image_size))
    outline = mask_outline(tgt_crop)
    renderer = RasterRenderer(faces_per_pixel=st.faces_per_pixel, sigma=st.sigma)
    A = net.vert2kp().detach()

    def coverage(verts: Tensor, cam: Tensor) -> Tensor:
        return renderer.coverage(to_render_ndc(verts, cam, st.iou_size), faces, st.iou_size)

    with torch.no_grad():
        verts0 = out.verts.detach().float()
        cam0 = out.cam.detach().float().clone()
        iou_before = mask_iou_t(coverage(verts0, cam0), tgt_iou)
        head = out.cam_head
        anchors = head is not None and head.kind == "anchors" and head.hyp_quats is not None
        none = torch.full((B,), -1, dtype=torch.long, device=dev)
        net_hyp = head.logits.argmax(1) if anchors else none
        kp = None
        if keypoints is not None:
            kp = keypoints.to(dev, torch.float32)
            has_kp = (kp[..., 2] > 0).sum(1) >= 2
            if anchors and st.hypotheses > 0 and bool(has_kp.any()):
                kp3d0 = torch.einsum("kv,bvc->bkc", A, verts0)
                _, cam_kp = keypoint_hypothesis(head.hyp_quats.detach().float(), kp3d0, kp,
                                                head.logits.detach().float(), st.hypotheses)
                cam0 = torch.where(has_kp[:, None], cam_kp, cam0)
        # the anchor whose hypothesis the fit starts from (out.cam may come from mirrored
        # scores, cam0 from the keypoints): the one nearest the starting rotation
        hyp = ((head.hyp_quats.detach().float() * cam0[:, None, 3:7]).sum(-1).abs().argmax(1) if anchors
               else none)

    with torch.no_grad():  # the network's own 2D keypoints, all visible, where no user keypoint is
        own = project(torch.einsum("kv,bvc->bkc", A, verts0), out.cam.detach().float())
        hold = torch.cat([own, torch.ones_like(own[..., :1])], -1)
        if kp is not None:
            hold = hold * (~has_kp).to(hold.dtype)[:, None, None]
    P = torch.from_numpy(free_smoothing_operators(mesh, st.shape_smoothing)).to(dev) if st.shape_smoothing > 0 \
        else None
    nf, ni = mesh.num_free, mesh.num_indep
    u = torch.zeros(B, nf, 3, device=dev, requires_grad=True)
    log_s = torch.zeros(B, 1, device=dev, requires_grad=True)
    dt = torch.zeros(B, 2, device=dev, requires_grad=True)
    w = torch.zeros(B, 3, device=dev, requires_grad=True)
    lap = Laplacian(mesh.verts, mesh.faces).to(dev)
    pairs = face_adjacency(mesh.faces).to(dev)

    def current() -> tuple[Tensor, Tensor, Tensor]:
        off = expand_free(u if P is None else apply_free_smoothing(P, u), ni)
        verts = verts0 + off
        cam = torch.cat([cam0[:, :1] * log_s.exp(), cam0[:, 1:3] + dt, _rotate_left(w, cam0[:, 3:7])], dim=-1)
        return verts, cam, off

    lr_w = torch.full((B, 1), st.lr_rotation, device=dev)
    if kp is not None:
        lr_w = torch.where(has_kp[:, None], torch.full_like(lr_w, st.lr_rotation_keypoints), lr_w)
    params = [(log_s, st.lr), (dt, st.lr), (w, lr_w), (u, st.lr_shape)]
    params = [(p, lr) for p, lr in params if (float(lr.max()) if isinstance(lr, Tensor) else lr) > 0]
    adam = _Adam([p for p, _ in params], [lr for _, lr in params])
    for _ in range(st.steps):
        verts, cam, off = current()
        sil = renderer.silhouette(to_render_ndc(verts, cam, st.render_size), faces, st.render_size)
        loss = st.mask * mask_loss(sil, tgt_r) * B  # per-image terms summed: images do not share a scale
        if st.mask_chamfer > 0:
            loss = loss + st.mask_chamfer * mask_chamfer_loss(project(verts, cam), outline) * B
        if (kp is not None and st.kp > 0) or st.hold_kp > 0:
            kp2d = project(torch.einsum("kv,bvc->bkc", A, verts), cam)
            if kp is not None and st.kp > 0:
                loss = loss + st.kp * keypoint_loss(kp2d, kp) * B
            if st.hold_kp > 0:
                loss = loss + st.hold_kp * keypoint_loss(kp2d, hold) * B
        if st.deform > 0:
            loss = loss + st.deform * off.norm(dim=-1).mean() * B
        if st.smooth > 0:
            loss = loss + st.smooth * smoothness_loss(lap, verts) * B
        if st.normal > 0:
            loss = loss + st.normal * normal_consistency_loss(verts, faces, pairs) * B
        adam.step(torch.autograd.grad(loss, adam.params))
    with torch.no_grad():
        verts, cam, _ = current()
        iou_after = mask_iou_t(coverage(verts, cam), tgt_iou)
        kp3d = torch.einsum("kv,bvc->bkc", A, verts)
    return RefineResult(verts.detach(), cam.detach(), kp3d, iou_before, iou_after, hyp, net_hyp, st.steps,
                        time.perf_counter() - t_start)


# --------------------------------------------------------------------------- targets

class TargetMask(NamedTuple):
    """A target for :func:`refine`, made by :func:`target_mask`.

    Attributes:
        full: ``(H, W)`` uint8 0/1, the whole image.
        source: ``mask`` (the user's) or ``grabcut`` (from the box).
        fallback: True when GrabCut found nothing (the mask is then unusable: the
            prediction stays the one-pass one).
    """

    full: np.ndarray
    source: str
    fallback: bool


def target_mask(image: np.ndarray, object_box: np.ndarray, mask: np.ndarray | None = None,
                keypoints0: np.ndarray | None = None) -> TargetMask:
    """The target of the fit for one image.

    Args:
        image: ``(H, W, 3)`` uint8 RGB, the whole image.
        object_box: ``(4,)`` the object's 0-indexed inclusive box ``[x1, y1, x2, y2]``.
        mask: the user's ``(H, W)`` mask, or None: GrabCut from the box
            (:func:`cmr_cli.data.masks.make_mask`, seeded also by ``keypoints0``).
        keypoints0: ``(K, 3)`` 0-indexed pixel keypoints with visibility, or None.
    """
    if mask is not None:
        return TargetMask((np.asarray(mask) > 0).astype(np.uint8), "mask", False)
    from ..data.masks import make_mask

    r = make_mask(image, object_box, keypoints0)
    return TargetMask(r.mask, "grabcut", bool(r.fallback))


def crop_mask(mask: np.ndarray, crop, size: int) -> np.ndarray:
    """The ``(size, size)`` float32 crop in [0, 1] of a whole-image ``mask (H, W)`` for the
    crop box ``crop = (x0, y0, L)``, resampled as the image crop is
    (:func:`cmr_cli.predict.preprocess.crop_square`); 0 outside the image."""
    from .preprocess import crop_square

    inv = np.repeat(((1 - (np.asarray(mask) > 0)) * 255).astype(np.uint8)[..., None], 3, axis=2)
    c = crop_square(inv, crop, size)  # white (background) outside the image
    return 1.0 - c[..., 0].astype(np.float32) / 255.0


def read_keypoints_json(path, names: list[str], width: int, height: int) -> np.ndarray:
    """``(K, 3)`` float64 0-indexed pixel keypoints and visibility from a JSON file.

    The file is an object of named points in the image's 0-indexed pixels, ``{"beak":
    [x, y], ...}`` (or the same object under ``"keypoints"``, as ``cmr predict --json``
    writes it under ``"keypoints_2d"``); names are the model's keypoint names, in any
    case, and a keypoint not named is not visible. Raises CmrError naming the file and the item: not
    JSON, not an object, an unknown name, a point that is not two finite numbers, or one
    outside the ``width x height`` image.
    """
    import json
    from pathlib import Path

    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise CmrError("no such keypoints file", p) from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise CmrError(f"keypoints file is not JSON ({type(e).__name__})", p) from None
    if isinstance(doc, dict):
        for key in ("keypoints", "keypoints_2d"):
            if isinstance(doc.get(key), dict):
                doc = doc[key]
                break
    if not isinstance(doc, dict) or not doc:
        raise CmrError('keypoints file must be a JSON object of named points, e.g. {"beak": [120, 80]}', p)
    index = {n.lower(): i for i, n in enumerate(names)}
    out = np.zeros((len(names), 3), np.float64)
    for name, xy in doc.items():
        if str(name).lower() not in index:
            raise CmrError(f"unknown keypoint {name!r}: the model's keypoints are {', '.join(names)}", p)
        ok = (isinstance(xy, (list, tuple)) and len(xy) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in xy))
        if not ok:
            raise CmrError(f"keypoint {name!r} must be two finite numbers [x, y], got {json.dumps(xy)[:60]}", p)
        x, y = float(xy[0]), float(xy[1])
        if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
            raise CmrError(f"keypoint {name!r} at ({x:g}, {y:g}) is outside the image, which is {width} x {height} "
                           f"pixels (0-indexed)", p)
        out[index[str(name).lower()]] = (x, y, 1.0)
    return out


class FitTarget(NamedTuple):
    """What :func:`fit_target` made for one image.

    Attributes:
        target: ``(M, M)`` float32 target mask in [0, 1] in the crop's pixels, or None:
            no usable target (the prediction stays the one-pass one; ``warnings`` says why).
        keypoints: ``(K, 3)`` float32 user keypoints in normalised crop coordinates with
            visibility, or None.
        view_mask: ``(P, P)`` float32 the target at the preview size (for its outline), or None.
        source: ``mask`` (the user's) or ``grabcut`` (from the box).
        warnings: one-line warnings for the user.
        seconds: the time it took (decoding, GrabCut, cropping).
    """

    target: np.ndarray | None
    keypoints: np.ndarray | None
    view_mask: np.ndarray | None
    source: str
    warnings: tuple[str, ...]
    seconds: float


MIN_INSIDE = 0.5
"""A ``--mask`` given with ``--bbox`` must have at least this share of its pixels inside the box."""

MAX_FILL = 0.8
"""For a whole image, a GrabCut mask filling more than this share of its box (the one pass's
silhouette's) has not told the object from the background: the fit is skipped. (On the
example and demo images the masks fill 0.18-0.50 of that box; on ``bird-1.jpg``, a bird
that fills its frame against a blurred background of its own colours, 0.88.)"""


def silhouette_box(pred, margin: float = 0.1) -> np.ndarray:
    """``(4,)`` the box of a prediction's projected vertices in its image's 0-indexed pixels,
    grown by ``margin`` of its size per side and clipped to the image: the box GrabCut is
    seeded with when the input is a whole image (no ``--bbox`` or ``--mask``)."""
    from ..camera import project
    from .result import crop_to_image

    xy = crop_to_image(project(torch.from_numpy(pred.verts)[None], torch.from_numpy(pred.cam)[None])[0].numpy(),
                       pred.crop)
    (x1, y1), (x2, y2) = xy.min(0), xy.max(0)
    mx, my = margin * (x2 - x1), margin * (y2 - y1)
    W, H = (int(v) for v in pred.image_size)
    return np.array([max(0.0, x1 - mx), max(0.0, y1 - my), min(W - 1.0, x2 + mx), min(H - 1.0, y2 + my)])


def fit_target(image_path, crop, mask=None, keypoints_file=None, names: list[str] | None = None, size: int = 128,
               view_size: int | None = None, box: np.ndarray | None = None,
               max_fill: float | None = None) -> FitTarget:
    """The target mask (and keypoints) :func:`refine` fits one image's prediction to.

    Args:
        image_path: the image (decoded again, whole, for GrabCut).
        crop: its :class:`~cmr_cli.predict.preprocess.InputCrop` (the crop box, the object's
            box, the image size).
        mask: ``--mask`` (a file or an ``(H, W)`` array), or None: GrabCut from the object's
            box (:func:`cmr_cli.data.masks.make_mask`, the ``cmr masks`` code), seeded by
            the user's keypoints when there are some.
        keypoints_file: ``--keypoints`` (:func:`read_keypoints_json`), or None.
        names: the model's keypoint names.
        size: side of the target crop.
        view_size: also crop the target at this size (the preview's outline).
        box: the box GrabCut is seeded with, 0-indexed inclusive (None: the object's box of
            the crop; for a whole image, :func:`silhouette_box` of the one pass is better).
        max_fill: a GrabCut mask filling more than this share of ``box`` is no target (the
            one pass is kept, with a warning); None: no limit.

    Raises:
        CmrError naming the file: a mask of the wrong size, empty, or (with ``--bbox``)
        mostly outside the box; a bad keypoints file (:func:`read_keypoints_json`).
    """
    from ..data.images import load_image, load_mask
    from .result import image_to_crop

    t0 = time.perf_counter()
    W, H = crop.image_size
    kp_pix = None
    if keypoints_file is not None:
        kp_pix = read_keypoints_json(keypoints_file, list(names or []), W, H)
    warnings: list[str] = []
    if mask is not None:
        where = None if isinstance(mask, np.ndarray) else mask
        m = np.asarray(mask) if isinstance(mask, np.ndarray) else load_mask(mask)
        if m.shape != (H, W):
            raise CmrError(f"mask is {m.shape[1]} x {m.shape[0]} pixels but the image is {W} x {H}", where)
        m = (m > 0).astype(np.uint8)
        total = int(m.sum())
        if total == 0:
            raise CmrError("mask is empty: no foreground pixel", where)
        if crop.box.source != "mask" and crop.object_box is not None:
            x1, y1, x2, y2 = crop.object_box
            inside = int(m[max(0, int(round(y1))):int(round(y2)) + 1, max(0, int(round(x1))):int(round(x2)) + 1].sum())
            if inside < MIN_INSIDE * total:
                raise CmrError(f"mask lies outside the box: {100 * inside / total:.0f}% of its pixels are inside "
                               f"--bbox {x1:g},{y1:g},{x2:g},{y2:g}", where)
        src = "mask"
    else:
        src = "grabcut"
        if box is None:
            box = crop.object_box if crop.object_box is not None else np.array([0.0, 0.0, W - 1.0, H - 1.0])
        tm = target_mask(load_image(image_path), box, None, kp_pix)
        if tm.fallback:
            return FitTarget(None, None, None, src, ("GrabCut found no object in the box, so this is the one-pass "
                                                     "prediction (give --mask to refine it)",),
                             time.perf_counter() - t0)
        x1, y1, x2, y2 = (float(v) for v in box)
        fill = float(tm.full.sum()) / max(1.0, (x2 - x1 + 1) * (y2 - y1 + 1))
        if max_fill is not None and fill > max_fill:
            return FitTarget(None, None, None, src, (f"GrabCut's mask fills {100 * fill:.0f}% of the object's box, so "
                                                     "it did not tell the object from the background and this is "
                                                     "the one-pass prediction (give --bbox or --mask to refine it)",),
                             time.perf_counter() - t0)
        m = tm.full
    target = crop_mask(m, crop.box, size)
    kp = None
    if kp_pix is not None:
        xy = image_to_crop(kp_pix[:, :2], crop.box.as_array())
        kp = np.concatenate([xy, kp_pix[:, 2:]], 1).astype(np.float32)
    view = crop_mask(m, crop.box, view_size) if view_size else None
    return FitTarget(target.astype(np.float32), kp, view, src, tuple(warnings), time.perf_counter() - t0)


def prepare_fits(predictor, crops, images, *, mask=None, keypoints=None, size: int = 128,
                 view_sizes=None) -> list:
    """:func:`fit_target` for each crop of a batch: a :class:`FitTarget`, or the
    :class:`~cmr_cli.errors.CmrError` that image's target raised (so a batch can skip it).

    A crop of a whole image (no box, no mask) is predicted once first, and GrabCut is
    seeded with that one pass's :func:`silhouette_box`: the whole image as the box gives
    GrabCut no background to learn from; a mask that fills more than :data:`MAX_FILL`
    of that box is refused (the one pass is kept, with a warning).

    Args:
        predictor: the :class:`~cmr_cli.predict.predictor.Predictor`.
        crops: the :class:`~cmr_cli.predict.preprocess.InputCrop` s; ``images`` their files.
        mask, keypoints: ``--mask`` / ``--keypoints`` (one image).
        size: the target's side; ``view_sizes`` per crop, the preview's side or None.
    """
    whole = [i for i, c in enumerate(crops) if c.box.source == "image" and mask is None]
    seed = {}
    if whole:
        firsts = predictor.predict([crops[i] for i in whole], [str(images[i]) for i in whole], errors="keep")
        seed = {i: silhouette_box(p) for i, p in zip(whole, firsts) if not isinstance(p, CmrError)}
    out: list = []
    for i, (crop, image) in enumerate(zip(crops, images)):
        try:
            out.append(fit_target(image, crop, mask, keypoints, predictor.keypoint_names, size,
                                  None if view_sizes is None else view_sizes[i], box=seed.get(i),
                                  max_fill=MAX_FILL if i in seed else None))
        except CmrError as e:
            out.append(e)
    return out


def predict_fitted(predictor, crops, sources, fits, settings: RefineSettings, texture_mode: str = "predicted",
                   errors: str = "raise") -> list:
    """:meth:`~cmr_cli.predict.predictor.Predictor.predict` of ``crops`` fitted to their
    :class:`FitTarget` s ``fits`` (one each, from :func:`prepare_fits`); each fitted
    Prediction's :attr:`~cmr_cli.predict.result.Prediction.refine` also gets the target's
    ``mask_source`` and ``mask_seconds``."""
    preds = predictor.predict(crops, sources, texture_mode, errors=errors, targets=[f.target for f in fits],
                              keypoints=[f.keypoints for f in fits], refine=settings)
    for p, f in zip(preds, fits):
        if not isinstance(p, CmrError) and p.refine:
            p.refine.update(mask_source=f.source, mask_seconds=round(f.seconds, 4))
    return preds
