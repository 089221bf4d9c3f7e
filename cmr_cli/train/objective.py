"""The training objective: renders the prediction and evaluates the loss terms.

How the release applies the losses (its training code), and this project's addition:

- the keypoint, mask and texture terms use the SfM camera (``render_camera="sfm"``) or,
  with ``render_camera="pred"``, the predicted one; the predicted camera always learns
  from the camera term;
- ``render_camera="both"`` (not in the release) keeps the SfM camera for everything the
  shape learns from and adds, to the keypoint and mask terms, the same terms through the
  *predicted* camera with the shape detached: the camera then also learns to reproject
  the current shape onto the annotations, which it does far faster than through the
  camera term alone, while the shape never bends to make up for camera errors (the
  paper's reason to prefer the SfM camera, section 3.3);
- ``mask_chamfer`` (not in the release; weight 0 in the release's weights) sees the same
  camera as the mask term;
- the texture terms reach only the texture head: shape and camera are detached before
  the textured render, and the distance-transform term only sees the flow.

The renders go through a :class:`cmr_cli.render.Renderer` on vertices that
:func:`cmr_cli.render.to_render_ndc` shifts by half a pixel onto the rasteriser's pixel
centres (see :mod:`cmr_cli.render.renderer`).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
from torch import Tensor, nn

from ..camera import project
from ..losses import (LossWeights, camera_loss, deform_loss, dt_barrier_batch, keypoint_loss,
                      face_adjacency, make_texture_loss, mask_chamfer_loss, mask_loss, mask_outline,
                      normal_consistency_loss, smoothness_loss,
                      texture_dt_loss, vert2kp_entropy, weighted_total)
from ..mesh import Laplacian
from ..model import MeshTopology, ModelOutput
from ..render.renderer import RasterRenderer, Renderer, resize_images, resize_masks, to_render_ndc
from ..model.camera_head import camera_head_loss

__all__ = ["Objective", "LossResult"]


class LossResult(NamedTuple):
    """One evaluation of the objective.

    Attributes:
        total: scalar, the weighted sum.
        terms: ``{name: scalar}`` unweighted terms (:data:`cmr_cli.losses.TERMS`).
        mask_pred: ``(B, M, M)`` the rendered silhouette the mask term saw.
        tex_pred: ``(B, 3, T, T)`` the textured render the texture term saw, or None.
    """

    total: Tensor
    terms: dict
    mask_pred: Tensor
    tex_pred: Tensor | None


class Objective(nn.Module):
    """The CMR objective for a batch.

    Args:
        mesh: the model's topology; the cotangent Laplacian is built once from its
            (initial mean-shape) vertices.
        weights: :class:`LossWeights`.
        texture_loss: ``l1-ssim`` or ``perceptual``.
        render_camera: ``sfm``, ``pred`` or ``both`` (see the module doc).
        mask_size, tex_render_size: render sizes of the mask and texture terms.
        renderer: a :class:`Renderer` (default :class:`RasterRenderer`).
        anchor_target_width: the ``anchors`` camera head's soft-target width, as a multiple
            of its anchors' spacing (:func:`~cmr_cli.model.camera_head.camera_head_loss`).
    """

    def __init__(self, mesh: MeshTopology, weights: LossWeights | None = None, texture_loss: str = "l1-ssim",
                 render_camera: str = "sfm", mask_size: int = 64, tex_render_size: int = 64,
                 renderer: Renderer | None = None, anchor_target_width: float = 1.0):
        super().__init__()
        self.weights = weights or LossWeights()
        self.laplacian = Laplacian(mesh.verts, mesh.faces)
        self.register_buffer("faces", torch.from_numpy(mesh.faces).long(), persistent=False)
        self.register_buffer("face_uvs", torch.from_numpy(mesh.face_uvs).float(), persistent=False)
        self.register_buffer("face_pairs", face_adjacency(mesh.faces), persistent=False)
        if render_camera not in ("sfm", "pred", "both"):
            raise ValueError(f"render_camera must be 'sfm', 'pred' or 'both', got {render_camera!r}")
        self.render_camera = render_camera
        self.mask_size = int(mask_size)
        self.tex_render_size = int(tex_render_size)
        self.renderer = renderer or RasterRenderer()
        self.anchor_target_width = float(anchor_target_width)
        need_tex = self.weights.tex > 0
        self.texture_fn: Callable | None = make_texture_loss(texture_loss) if need_tex else None

    def forward(self, out: ModelOutput, image: Tensor, mask: Tensor, keypoints: Tensor, sfm_cam: Tensor,
                dt: Tensor | None = None, has_mask: Tensor | None = None) -> LossResult:
        """Evaluate the terms.

        Args:
            out: the model's prediction for the batch.
            image: ``(B, 3, S, S)`` crops in [0, 1].
            mask: ``(B, S, S)`` true silhouettes.
            keypoints: ``(B, K, 3)`` normalised keypoints with visibility.
            sfm_cam: ``(B, 7)`` SfM cameras.
            dt: ``(B, S, S)`` distance-transform barrier of ``mask`` (computed if None).
            has_mask: ``(B,)`` bool, whether each image has a true mask (None: all). The
                terms that read the mask (``mask``, ``mask_chamfer``, ``tex``, ``tex_dt``)
                are then means over the images that have one, and 0 (with a gradient of 0)
                when none has; the keypoint, camera and prior terms see every image.
        """
        if has_mask is not None and not bool(has_mask.all()):
            return self._partial_masks(out, image, mask, keypoints, sfm_cam, dt, has_mask)
        S = image.shape[-1]
        w = self.weights
        cam = out.cam if self.render_camera == "pred" else sfm_cam
        terms: dict[str, Tensor] = {}
        kp2d = project(out.kp3d, cam)
        terms["kp"] = keypoint_loss(kp2d, keypoints)
        head_kp = getattr(out, "kp2d", None)  # the 2D keypoint head, against the same keypoints
        if head_kp is not None:
            terms["kp2d"] = keypoint_loss(head_kp, keypoints)
        verts_ndc = to_render_ndc(out.verts, cam, S)
        # The textured render below draws these vertices (detached) at the mask's size when
        # tex_render_size == mask_size: one pass then gives the mask and its front fragments.
        share = (out.uv_image is not None and self.texture_fn is not None
                 and self.tex_render_size == self.mask_size)
        if share:
            mask_pred, front = self.renderer.silhouette_front(verts_ndc, self.faces, self.mask_size)
        else:
            mask_pred, front = self.renderer.silhouette(verts_ndc, self.faces, self.mask_size), None
        mask_true = resize_masks(mask, self.mask_size)
        terms["mask"] = mask_loss(mask_pred, mask_true)
        if w.mask_chamfer > 0:  # the same camera as the mask term, on the crop-size mask
            terms["mask_chamfer"] = mask_chamfer_loss(project(out.verts, cam), mask_outline(mask))
        if self.render_camera == "both":  # the predicted camera against the detached shape
            terms["kp"] = terms["kp"] + keypoint_loss(project(out.kp3d.detach(), out.cam), keypoints)
            cam_sil = self.renderer.silhouette(to_render_ndc(out.verts.detach(), out.cam, S), self.faces,
                                               self.mask_size)
            terms["mask"] = terms["mask"] + mask_loss(cam_sil, mask_true)
        head = out.cam_head
        terms["cam"] = (camera_loss(out.cam, sfm_cam) if head is None or head.kind == "quat"
                        else camera_head_loss(head, sfm_cam, self.anchor_target_width).total)
        terms["deform"] = deform_loss(out.delta)
        terms["smooth"] = smoothness_loss(self.laplacian, out.verts)
        if w.normal > 0:
            terms["normal"] = normal_consistency_loss(out.verts, self.faces, self.face_pairs)
        terms["vert2kp"] = vert2kp_entropy(out.vert2kp)
        tex_pred = None
        if out.uv_image is not None:
            if self.texture_fn is not None:
                vt = to_render_ndc(out.verts.detach(), cam.detach(), S)
                T = self.tex_render_size
                # The mask term's silhouette is these vertices' (same camera) at that size.
                alpha = mask_pred.detach() if T == self.mask_size else None
                tex_pred, _ = self.renderer.textured(vt, self.faces, self.face_uvs, out.uv_image, T, alpha=alpha,
                                                     fragments=front)
                terms["tex"] = self.texture_fn(tex_pred, resize_images(image, T), resize_masks(mask, T))
            if w.tex_dt > 0:
                if dt is None:
                    dt = dt_barrier_batch(mask)
                terms["tex_dt"] = texture_dt_loss(out.tex_flow, dt)
        return LossResult(weighted_total(terms, w), terms, mask_pred, tex_pred)

    def _partial_masks(self, out: ModelOutput, image: Tensor, mask: Tensor, keypoints: Tensor, sfm_cam: Tensor,
                       dt: Tensor | None, has_mask: Tensor) -> LossResult:
        """:meth:`forward` for a batch where some images have no true mask: every term on the
        whole batch, then the mask-reading terms again on the images with one (or 0)."""
        full = self.forward(out, image, mask, keypoints, sfm_cam, dt)
        terms = dict(full.terms)
        keep = has_mask.to(image.device)
        masked = ("mask", "mask_chamfer", "tex", "tex_dt")
        if bool(keep.any()):
            sub = out.select(keep)
            part = self.forward(sub, image[keep], mask[keep], keypoints[keep], sfm_cam[keep],
                                None if dt is None else dt[keep])
            for k in masked:
                if k in terms:
                    terms[k] = part.terms[k]
        else:
            for k in masked:
                if k in terms:
                    terms[k] = terms[k] * 0.0
        return LossResult(weighted_total(terms, self.weights), terms, full.mask_pred, full.tex_pred)
