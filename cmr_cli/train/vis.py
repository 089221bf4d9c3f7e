"""Training visualisations: one PNG grid a person can read at a glance.

Each row is one image; the columns are

1. the input crop;
2. the rendered mask over the true mask (green: both, red: rendered only, blue: true only);
3. the textured mesh rendered from the *predicted* camera, over white;
4. and 5. the textured mesh, lightly shaded, from two novel views: the predicted camera
   turned by +90 and 180 degrees about the image's vertical axis, centred.

Cells are at least :data:`MIN_CELL` pixels (small crops are drawn larger); a header row
names the columns and a footer gives the colours of the mask overlay.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import Tensor

from ..render import Renderer, novel_view_cameras, resize_images, to_render_ndc
from ..utils import atomic_path

__all__ = ["render_grid", "save_grid", "label_grid", "MIN_CELL", "COLUMNS", "OVERLAY_KEY"]

MIN_CELL = 128
"""The least side of a grid cell, in pixels."""
COLUMNS = ("input", "masks (key below)", "predicted camera", "turned +90 deg", "turned 180 deg")
OVERLAY_KEY = (((0, 255, 0), "both"), ((255, 0, 0), "rendered only"), ((0, 0, 255), "true only"))
"""The mask overlay's colours: rendered and true mask, rendered only, true only."""


@torch.no_grad()
def render_grid(net, image: Tensor, mask: Tensor, renderer: Renderer, size: int | None = None) -> np.ndarray:
    """The grid ``(rows * size, 5 * size, 3)`` uint8 for ``image (B, 3, S, S)`` and
    ``mask (B, S, S)`` (model in eval mode inside; the caller's mode is restored); ``size``
    defaults to ``max(S, MIN_CELL)``. Unlabelled: :func:`label_grid` adds the labels."""
    was = net.training
    net.eval()
    try:
        out = net(image, texture=True)
    finally:
        net.train(was)
    B, _, S, _ = image.shape
    size = size or max(S, MIN_CELL)
    faces = net.faces
    cols = [resize_images(image, size)]
    sil = renderer.coverage(to_render_ndc(out.verts, out.cam, S), faces, size)  # as the evaluation scores it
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


def label_grid(grid: np.ndarray, columns=COLUMNS, key=OVERLAY_KEY):
    """``grid (H, W, 3)`` uint8 with a header naming its ``columns`` (equal widths) and a
    footer with the mask overlay's colour ``key``; a ``PIL.Image``."""
    from PIL import Image, ImageDraw

    from ..sfm.preview import _font

    H, W, _ = grid.shape
    cell = W // len(columns)
    font = _font(max(11, min(16, cell // 10)))
    head = foot = 24
    img = Image.new("RGB", (W, H + head + foot), (255, 255, 255))
    img.paste(Image.fromarray(grid), (0, head))
    d = ImageDraw.Draw(img)
    for j, name in enumerate(columns):
        d.text((j * cell + 4, 5), name, fill=(0, 0, 0), font=font)
    x = 4
    d.text((x, H + head + 5), "mask overlay:", fill=(0, 0, 0), font=font)
    x += int(d.textlength("mask overlay: ", font=font)) + 4
    for colour, label in key:
        d.rectangle([x, H + head + 6, x + 12, H + head + 18], fill=colour, outline=(0, 0, 0))
        d.text((x + 16, H + head + 5), label, fill=(0, 0, 0), font=font)
        x += 16 + int(d.textlength(label, font=font)) + 14
    return img


def save_grid(path: str | os.PathLike, grid: np.ndarray) -> None:
    """Write ``grid`` as a PNG atomically, labelled (:func:`label_grid`)."""
    with atomic_path(path) as tmp:
        label_grid(grid).save(tmp, format="PNG")
