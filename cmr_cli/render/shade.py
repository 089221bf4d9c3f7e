"""Silhouettes and textured images from rasterised fragments.

Conventions are those of :mod:`cmr_cli.render.raster`: vertices projected to NDC
(x right, y down, smaller depth nearer), images ``(B, C, H, W)`` with pixel ``(i, j)``
centred at ``((j + 0.5) / W * 2 - 1, (i + 0.5) / H * 2 - 1)``.

Colour (:func:`render_textured`) comes from the *front* face: the first fragment of a
pixel, which is the nearest face covering the pixel centre when there is one (fragments
list covering faces first). Its barycentrics, clipped to the face, interpolate the
face's corner UVs, and :func:`cmr_cli.mesh.sample_uv_texture` reads the UV image there.
The colour is composited over the background with a silhouette as alpha: by default the
soft one of :func:`render_silhouette` (every face within the blur radius, as for mask
losses), so the vertices get gradients from the image at the outline as well as through
the interpolated UVs. Colour needs only the first fragment, so ``faces_per_pixel=1``
renders textured images fastest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ..mesh import face_normals, sample_uv_texture, vertex_normals
from .raster import rasterize
from .settings import Fragments, RasterSettings
from .silhouette import rasterize_silhouette

__all__ = ["soft_silhouette", "hard_silhouette", "render_silhouette", "RenderResult",
           "ShadingSettings", "render_textured"]

_SIG_CLAMP = 40.0  # |d / sigma| beyond this changes sigmoid by under exp(-40)


class _SoftSilhouetteFromFragments(torch.autograd.Function):
    """``1 - prod_k q_k`` with ``q_k = sigmoid(d_k / sigma)`` (1 for empty slots); keeps
    only the distances and the result for the backward pass, which recomputes ``q``."""

    @staticmethod
    def forward(ctx, dists: Tensor, pix_to_face: Tensor, sigma: float):
        alpha = 1 - _keep(dists, pix_to_face, sigma).prod(dim=-1)
        ctx.sigma = sigma
        ctx.save_for_backward(dists, pix_to_face, alpha)
        return alpha

    @staticmethod
    def backward(ctx, g_alpha):
        dists, pix_to_face, alpha = ctx.saved_tensors
        # d alpha / d d_k = -(1 - alpha) (1 - q_k) / sigma for the filled slots.
        w = (g_alpha * (alpha - 1) * (1.0 / ctx.sigma))[..., None]
        return (1 - _keep(dists, pix_to_face, ctx.sigma)).mul_(w), None, None


def _keep(dists: Tensor, pix_to_face: Tensor, sigma: float) -> Tensor:
    """``q = sigmoid(d / sigma)`` for filled slots, exactly 1 for empty ones (their
    distance, -1, is pushed past the clamp, where sigmoid rounds to 1)."""
    x = (dists * (1.0 / sigma)).add_(pix_to_face < 0, alpha=1.0 / sigma + 2 * _SIG_CLAMP)
    return torch.sigmoid(x.clamp_(-_SIG_CLAMP, _SIG_CLAMP))


def soft_silhouette(fragments: Fragments, sigma: float = 1e-4) -> Tensor:
    """Soft silhouette ``1 - prod_k (1 - sigmoid(-d_k / sigma))`` over the ``K`` fragments.

    Args:
        fragments: :class:`Fragments` of ``(B, H, W, K)`` tensors.
        sigma: sharpness in squared NDC distance (use the rasteriser's
            ``RasterSettings.sigma``, which set its blur radius).

    Returns:
        ``(B, H, W)`` in [0, 1], differentiable through ``fragments.dists``.
    """
    return _SoftSilhouetteFromFragments.apply(fragments.dists, fragments.pix_to_face, float(sigma))


def hard_silhouette(fragments: Fragments) -> Tensor:
    """``(B, H, W)`` float mask, 1 where some face covers the pixel centre (the first
    fragment is a covering face, ``dists <= 0``); not differentiable."""
    first = fragments.pix_to_face[..., 0] >= 0
    return (first & (fragments.dists[..., 0] <= 0)).to(fragments.dists.dtype)


def render_silhouette(verts: Tensor, faces: Tensor,
                      settings: RasterSettings = RasterSettings()) -> Tensor:
    """Soft silhouettes of projected meshes, over every face within the blur radius.

    Args:
        verts: ``(B, V, 3)`` projected vertices ``[x, y, depth]`` in NDC.
        faces: ``(F, 3)`` long vertex indices shared by the batch (any winding).
        settings: a :class:`RasterSettings`; ``sigma`` and the blur radius matter,
            ``faces_per_pixel`` does not (see :func:`rasterize_silhouette`, the fused
            rasteriser this calls).

    Returns:
        ``(B, H, W)`` in [0, 1], differentiable with respect to ``verts``.
    """
    return rasterize_silhouette(verts, faces, settings)


class RenderResult(NamedTuple):
    """What :func:`render_textured` returns.

    Attributes:
        image: ``(B, C, H, W)`` colour composited over the background.
        alpha: ``(B, H, W)`` the silhouette used as alpha.
        depth: ``(B, H, W)`` depth of the front face where a face covers the pixel, 0
            elsewhere.
        normals: ``(B, 3, H, W)`` unit normals in the projected frame (x right, y down,
            z away from the camera), turned towards the camera; 0 where no face covers
            the pixel.
        fragments: the :class:`Fragments` the image was shaded from.
    """

    image: Tensor
    alpha: Tensor
    depth: Tensor
    normals: Tensor
    fragments: Fragments


@dataclass(frozen=True)
class ShadingSettings:
    """How :func:`render_textured` lights the texture and composites it (the lights,
    materials and blending that PyTorch3D keeps apart, in one object: previews need
    little of each).

    Attributes:
        mode: ``"none"`` (texture only), ``"flat"`` (face normals) or ``"lambert"``
            (interpolated vertex normals, which need outward winding); both shadings are
            ``ambient + (1 - ambient) * max(0, n . l)``, two-sided, for previews.
        light_dir: direction towards the light in the projected frame (x right, y down,
            z away from the camera); the default lights from above the camera.
        ambient: ambient share of the shading.
        background: ``C`` floats or a ``(C,)`` / ``(B, C, H, W)`` tensor, the colour
            the image is composited over.
    """

    mode: str = "none"
    light_dir: tuple[float, float, float] = (0.0, -1.0, -1.0)
    ambient: float = 0.5
    background: tuple[float, ...] | Tensor = (1.0, 1.0, 1.0)

    def __post_init__(self):
        if self.mode not in ("none", "flat", "lambert"):
            raise ValueError(f"shading must be 'none', 'flat' or 'lambert', got {self.mode!r}")


def _gather_faces(values: Tensor, face: Tensor) -> Tensor:
    """Per-face data ``values (B, F, ...)`` at ``face (B, H, W)``: ``(B, H, W, ...)``,
    zeros where ``face`` is ``-1`` (:func:`_gather_shared` on the batch's faces as rows)."""
    B, F_ = values.shape[:2]
    flat = torch.where(face >= 0, face + (torch.arange(B, device=face.device) * F_).view(B, 1, 1), -1)
    return _gather_shared(values.reshape(B * F_, *values.shape[2:]), flat)


def _gather_shared(values: Tensor, face: Tensor) -> Tensor:
    """Per-face data ``values (F, ...)`` shared by the batch at ``face (B, H, W)``:
    ``(B, H, W, ...)``, zeros where ``face`` is ``-1``. One row gather (``index_select``),
    much faster on a CPU than ``gather`` with an expanded index."""
    B, H, W = face.shape
    width = math.prod(values.shape[1:])
    rows = torch.cat([values.reshape(values.shape[0], width), values.new_zeros(1, width)])
    idx = torch.where(face >= 0, face, values.shape[0]).reshape(-1)
    return rows.index_select(0, idx).view(B, H, W, *values.shape[1:])


def render_textured(verts: Tensor, faces: Tensor, face_uvs: Tensor, texture: Tensor,
                    settings: RasterSettings = RasterSettings(),
                    shading: ShadingSettings = ShadingSettings(), alpha: str | Tensor = "soft",
                    fragments: Fragments | None = None) -> RenderResult:
    """Render meshes textured by a UV image.

    Args:
        verts: ``(B, V, 3)`` projected vertices ``[x, y, depth]`` in NDC.
        faces: ``(F, 3)`` long vertex indices shared by the batch.
        face_uvs: ``(F, 3, 2)`` per-corner UVs in [-1, 1] (``u`` along the texture's
            width, may pass 1 at the seam: it wraps), e.g. ``SymmetricMesh.face_uvs``.
        texture: ``(B, C, Huv, Wuv)`` UV images.
        settings: a :class:`RasterSettings`.
        shading: a :class:`ShadingSettings` (shading mode, light, ambient share,
            background); the default is the texture alone over white.
        alpha: ``"soft"`` (:func:`render_silhouette`), ``"fragments"``
            (:func:`soft_silhouette` of the ``K`` fragments), both differentiable in the
            vertices, ``"hard"`` (:func:`hard_silhouette`), or a ``(B, H, W)`` tensor: a
            coverage already rendered for these vertices (e.g. the soft silhouette of a
            mask loss), used as it is. Only ``"fragments"`` reads more than the first
            fragment, so ``settings.faces_per_pixel = 1`` gives the same image otherwise.
        fragments: fragments of these vertices rasterised with ``settings`` (e.g. by
            :func:`rasterize_dense`); ``None`` calls :func:`rasterize`.

    Returns:
        A :class:`RenderResult`; ``image`` is differentiable with respect to ``texture``
        and ``verts``.
    """
    if not torch.is_tensor(alpha) and alpha not in ("soft", "fragments", "hard"):
        raise ValueError(f"alpha must be 'soft', 'fragments', 'hard' or a tensor, got {alpha!r}")
    faces = faces.long().to(verts.device)
    B, C = texture.shape[:2]
    if texture.shape[0] != verts.shape[0]:
        raise ValueError(f"texture batch {texture.shape[0]} != verts batch {verts.shape[0]}")
    frags = rasterize(verts, faces, settings) if fragments is None else fragments
    H, W = frags.pix_to_face.shape[1:3]
    face = frags.pix_to_face[..., 0]  # (B, H, W) front face
    covered = (face >= 0) & (frags.dists[..., 0] <= 0)
    bary = frags.bary[..., 0, :].clamp_min(0)
    bary = bary / bary.sum(-1, keepdim=True).clamp_min(1e-12)  # clipped to the face
    uvs = _gather_shared(face_uvs.to(verts), face)  # (B, H, W, 3, 2)
    uv = torch.addcmul(torch.addcmul(bary[..., 0, None] * uvs[..., 0, :], bary[..., 1, None], uvs[..., 1, :]),
                       bary[..., 2, None], uvs[..., 2, :])
    colour = sample_uv_texture(texture, uv.reshape(B, H * W, 2)).view(B, C, H, W)

    def towards_camera(n):  # two-sided
        return n * torch.where(n[..., 2:] > 0, -1.0, 1.0)

    if shading.mode == "lambert":
        n_corner = vertex_normals(verts, faces)[:, faces]  # (B, F, 3, 3)
        normal = towards_camera(F.normalize((bary[..., None] * _gather_faces(n_corner, face)).sum(-2), dim=-1))
    else:  # unit face normals, turned face by face
        normal = _gather_faces(towards_camera(face_normals(verts, faces)), face)
    if shading.mode != "none":  # also where only the blur reaches: the outline's soft edge
        light = F.normalize(verts.new_tensor(shading.light_dir), dim=0)
        lit = shading.ambient + (1 - shading.ambient) * (normal * light).sum(-1).clamp_min(0)
        colour = colour * lit[:, None]
    normal = torch.where(covered[..., None], normal, 0.0)

    if torch.is_tensor(alpha):
        if alpha.shape != (B, H, W):
            raise ValueError(f"alpha tensor must be {(B, H, W)}, got {tuple(alpha.shape)}")
        a = alpha.to(colour.dtype)
    elif alpha == "soft":
        a = render_silhouette(verts, faces, settings)
    elif alpha == "fragments":
        a = soft_silhouette(frags, settings.sigma)
    else:
        a = hard_silhouette(frags)
    bg = torch.as_tensor(shading.background, dtype=colour.dtype, device=colour.device)
    if bg.dim() == 1:
        bg = bg.view(1, -1, 1, 1)
    image = colour * a[:, None] + bg * (1 - a[:, None])
    depth = torch.where(covered, frags.zbuf[..., 0], 0.0)
    return RenderResult(image, a, depth, normal.permute(0, 3, 1, 2), frags)
