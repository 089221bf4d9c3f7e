"""The renderer the objective, the evaluation, the previews and the shape export draw with,
and the camera and image helpers that go with it.

- :class:`Renderer`: what the objective needs from a renderer (the interface);
  :class:`RasterRenderer`: it on :func:`~cmr_cli.render.render_silhouette` and
  :func:`~cmr_cli.render.render_textured` (like PyTorch3D's ``MeshRenderer``, a
  rasteriser composed with a shader).
- :func:`to_render_ndc`: model vertices and cameras to the rasteriser's NDC.
- :func:`novel_view_cameras`: cameras turned about the image's vertical axis.
- :func:`resize_masks` / :func:`resize_images`: targets at a render size.

Pixel conventions: keypoints and SfM cameras follow the release's ``x_n = 2 x / S - 1``
for a pixel *index* ``x`` of the ``S`` px crop, while the rasteriser (and ``grid_sample``
with ``align_corners=False``) puts pixel ``j``'s centre at ``(2 j + 1) / S - 1``. Projected
vertices are therefore shifted by ``+1 / S`` in x and y before rendering
(:func:`to_render_ndc`), so that renders line up with the crop's pixels at any render size.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from ..camera import project, project_with_depth, quat_mul
from .settings import Fragments, RasterSettings
from .raster import rasterize
from .silhouette import rasterize_silhouette_front
from .shade import ShadingSettings, hard_silhouette, render_silhouette, render_textured

__all__ = ["Renderer", "RasterRenderer", "to_render_ndc", "novel_view_cameras", "resize_masks",
           "resize_images"]


def to_render_ndc(verts: Tensor, cam: Tensor, crop_size: int) -> Tensor:
    """``(B, V, 3)`` projected vertices in the rasteriser's NDC: :func:`project_with_depth`
    plus the half-pixel shift ``1 / crop_size`` in x and y (see the module doc)."""
    p = project_with_depth(verts, cam)
    return torch.cat([p[..., :2] + 1.0 / crop_size, p[..., 2:]], dim=-1)


def novel_view_cameras(cam: Tensor, verts: Tensor, angle_deg: float) -> Tensor:
    """``(B, 7)`` cameras turned by ``angle_deg`` about the image's y axis (applied after
    the predicted rotation), with the translation re-centring the mesh."""
    a = math.radians(angle_deg) / 2
    q = cam.new_tensor([math.cos(a), 0.0, math.sin(a), 0.0]).expand(cam.shape[0], 4)
    q_new = quat_mul(q, cam[:, 3:7])
    out = torch.cat([cam[:, :1], torch.zeros_like(cam[:, 1:3]), q_new], dim=-1)
    centre = project(verts, out).mean(1)
    out[:, 1:3] = -centre
    return out


def resize_masks(mask: Tensor, size: int) -> Tensor:
    """``(B, H, W)`` -> ``(B, size, size)`` by area averaging (or bilinear upsampling)."""
    if mask.shape[-1] == size and mask.shape[-2] == size:
        return mask
    mode = "area" if size < mask.shape[-1] else "bilinear"
    kw = {} if mode == "area" else {"align_corners": False}
    return F.interpolate(mask[:, None], size=(size, size), mode=mode, **kw)[:, 0]


def resize_images(img: Tensor, size: int) -> Tensor:
    """``(B, C, H, W)`` -> ``(B, C, size, size)`` (area averaging or bilinear)."""
    if img.shape[-1] == size and img.shape[-2] == size:
        return img
    mode = "area" if size < img.shape[-1] else "bilinear"
    kw = {} if mode == "area" else {"align_corners": False}
    return F.interpolate(img, size=(size, size), mode=mode, **kw)


class Renderer:
    """What the objective needs from a renderer (verts already in render NDC).

    ``silhouette(verts (B, V, 3), faces (F, 3), size) -> (B, size, size)`` soft mask;
    ``coverage(verts, faces, size) -> (B, size, size)`` the hard mask (1 where a face covers
    the pixel centre, else 0; not differentiable), what the evaluation scores;
    ``textured(verts, faces, face_uvs (F, 3, 2), texture (B, C, Huv, Wuv), size, shading,
    alpha) -> (image (B, C, size, size) composited over white, alpha (B, size, size))`` with
    ``shading`` ``"none"`` (texture only, for the loss) or ``"lambert"`` (previews) and
    ``alpha`` None (render the soft silhouette) or a ``(B, size, size)`` silhouette of the
    same vertices already rendered, and ``fragments`` None (rasterise) or the front
    fragments of the same vertices at that size;
    ``silhouette_front(verts, faces, size) -> (alpha (B, size, size), fragments or None)``:
    the soft mask and, where the renderer can make them in the same pass, the front
    fragments (:class:`~cmr_cli.render.Fragments` of ``(B, size, size, 1)``) that
    ``textured`` reads, so that a mask term and a textured render of the same vertices
    rasterise once (the base class renders the mask and returns None).
    """

    def silhouette(self, verts: Tensor, faces: Tensor, size: int) -> Tensor:  # pragma: no cover
        raise NotImplementedError

    @torch.no_grad()
    def coverage(self, verts: Tensor, faces: Tensor, size: int) -> Tensor:
        """The mesh's own silhouette ``(B, size, size)``, 1 where a face covers the pixel
        centre, as a ray cast or a hard rasteriser (the release's Neural Mesh Renderer in
        its forward pass) sees it: no blur, so unlike the soft silhouette it does not spread
        past the outline. The same for every renderer (it is geometry, not shading), so
        what the evaluation scores does not depend on the renderer a model trained with."""
        cache = self.__dict__.setdefault("_hard_settings", {})
        s = cache.get(size)
        if s is None:
            s = cache[size] = RasterSettings(image_size=int(size), faces_per_pixel=1, blur_radius=0.0)
        return hard_silhouette(rasterize(verts, faces, s))

    def textured(self, verts: Tensor, faces: Tensor, face_uvs: Tensor, texture: Tensor,
                 size: int, shading: str = "none", alpha: Tensor | None = None,
                 fragments: Fragments | None = None) -> tuple[Tensor, Tensor]:  # pragma: no cover
        raise NotImplementedError

    def silhouette_front(self, verts: Tensor, faces: Tensor, size: int) -> tuple[Tensor, Fragments | None]:
        return self.silhouette(verts, faces, size), None


class RasterRenderer(Renderer):
    """:class:`Renderer` on :mod:`cmr_cli.render` (``render_silhouette`` /
    ``render_textured`` with :class:`~cmr_cli.render.RasterSettings`). Textured renders
    rasterise one face per pixel: they read only the front one."""

    def __init__(self, faces_per_pixel: int = 8, sigma: float = 1e-4):
        self.faces_per_pixel = int(faces_per_pixel)
        self.sigma = float(sigma)
        self._settings: dict[tuple[int, int | str], RasterSettings] = {}

    def settings(self, size: int, faces_per_pixel: int | None = None) -> RasterSettings:
        k = self.faces_per_pixel if faces_per_pixel is None else int(faces_per_pixel)
        s = self._settings.get((size, k))
        if s is None:
            s = self._settings[(size, k)] = RasterSettings(image_size=int(size), faces_per_pixel=k,
                                                           sigma=self.sigma)
        return s

    def silhouette(self, verts, faces, size):
        return render_silhouette(verts, faces, self.settings(size))

    def silhouette_front(self, verts, faces, size):
        """The soft mask and the front fragments from one pass
        (:func:`~cmr_cli.render.rasterize_silhouette_front`): the fragments equal what
        :meth:`textured` rasterises for these vertices at this size. A subclass that
        changes :meth:`silhouette` changes this too (the objective calls it instead of
        :meth:`silhouette` when it renders a texture at the mask's size)."""
        r = rasterize_silhouette_front(verts, faces, self.settings(size))
        return r.alpha, r.front

    def textured(self, verts, faces, face_uvs, texture, size, shading="none", alpha=None, fragments=None):
        r = render_textured(verts, faces, face_uvs, texture, self.settings(size, 1),
                            ShadingSettings(shading, ambient=0.55),
                            alpha="soft" if alpha is None else alpha, fragments=fragments)
        return r.image, r.alpha
