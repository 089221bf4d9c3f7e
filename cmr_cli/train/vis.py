"""Training visualisations: one PNG grid a person can read at a glance.

Each row is one image; the columns are

1. the input crop;
2. the rendered mask over the true mask (green: both, red: rendered only, blue: true only);
3. the textured mesh rendered from the *predicted* camera, over white;
4. and 5. the textured mesh, lightly shaded, from two novel views: the predicted camera
   turned by +90 and 180 degrees about the image's vertical axis, centred.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import Tensor

from ..render import Renderer, novel_view_cameras, resize_images, to_render_ndc
from ..utils import atomic_path

__all__ = ["render_grid", "save_grid"]


@torch.no_grad()
def render_grid(net, image: Tensor, mask: Tensor, renderer: Renderer, size: int | None = None) -> np.ndarray:
    """The grid ``(rows * size, 5 * size, 3)`` uint8 for ``image (B, 3, S, S)`` and
    ``mask (B, S, S)`` (model in eval mode inside; the caller's mode is restored)."""
    was = net.training
    net.eval()
    try:
        out = net(image, texture=True)
    finally:
        net.train(was)
    B, _, S, _ = image.shape
    size = size or S
    faces = net.faces
    cols = [resize_images(image, size)]
    sil = renderer.silhouette(to_render_ndc(out.verts, out.cam, S), faces, size)
    gt = resize_images(mask[:, None], size)[:, 0]
    overlay = torch.stack([sil * (1 - gt), sil * gt, gt * (1 - sil)], dim=1)
    cols.append(overlay.clamp(0, 1))
    tex = out.uv_image if out.uv_image is not None else torch.full((B, 3, 8, 16), 0.7, device=image.device)
    views = ((out.cam, "none"), (novel_view_cameras(out.cam, out.verts, 90.0), "lambert"),
             (novel_view_cameras(out.cam, out.verts, 180.0), "lambert"))
    for cam, shading in views:
        img, _ = renderer.textured(to_render_ndc(out.verts, cam, S), faces, net.face_uvs, tex, size, shading)
        cols.append(img.clamp(0, 1))
    grid = torch.cat([torch.cat(list(c), dim=1) for c in cols], dim=2)  # (3, B*size, 5*size)
    return (grid.permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def save_grid(path: str | os.PathLike, grid: np.ndarray) -> None:
    """Write ``grid`` as a PNG atomically."""
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(grid).save(tmp, format="PNG")
