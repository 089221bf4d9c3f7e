"""What a person looks at: the ``--preview`` PNG, the texture-transfer preview and the
``--turntable`` animation of a :class:`~cmr_cli.predict.result.Prediction` (written by
:func:`cmr_cli.export.images.save_image` / :func:`~cmr_cli.export.images.save_animation`,
in the format the file's extension names).

Renders use :mod:`cmr_cli.render` on the CPU or the GPU (whatever ``device`` says). A view
is a camera: the predicted one, or the predicted one turned by an angle about the image's
vertical axis (applied after the predicted rotation; as
:func:`cmr_cli.render.novel_view_cameras`, the training visualisation's), with a scale
and translation that fit the mesh's bounding sphere in the frame.

Pixel alignment: a view of ``P`` pixels cut from the same crop box puts crop coordinate
``x_n`` at view pixel centre ``x_n + 1 / P`` (see :func:`cmr_cli.render.to_render_ndc`),
so renders from the predicted camera line up with the input panel.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw

from .result import Prediction, image_to_crop

__all__ = ["PREVIEW_VIEWS", "render_views", "preview_image", "draw_outline", "transfer_preview", "turntable_frames"]

PREVIEW_VIEWS = (60.0, 180.0, -60.0)
"""Novel-view angles (degrees about the vertical axis) of the preview, as in the paper."""

_SHAPE_GREY = 0.72


def _renderer():
    from ..render import RasterRenderer

    return RasterRenderer(faces_per_pixel=4, sigma=2e-5)


def _fitted(cam: torch.Tensor, verts: torch.Tensor, fill: float = 0.92) -> torch.Tensor:
    """``cam (1, 7)`` with its scale and translation replaced so that the mesh's bounding
    sphere fills ``fill`` of the frame, centred: the same size from every angle (so a
    turntable does not zoom) and never cut by the frame."""
    from ..camera import quat_to_rotmat

    v = verts[0]
    c3 = (v.min(0).values + v.max(0).values) / 2
    r = (v - c3).norm(dim=-1).max().clamp_min(1e-6)
    s = fill / r
    R = quat_to_rotmat(cam[:, 3:7])[0]
    t = -s * (R @ c3)[:2]
    return torch.cat([s.view(1, 1), t.view(1, 2), cam[:, 3:7]], dim=-1)


@torch.no_grad()
def render_views(pred: Prediction, views: Sequence[tuple[float | None, str, bool]], size: int = 256,
                 device: str | torch.device = "cpu", chunk: int = 12) -> list[np.ndarray]:
    """Render ``pred`` for each ``(angle, shading, textured)``: ``angle`` None is the
    predicted camera (aligned with the crop), a number turns it about the vertical axis;
    ``shading`` ``none`` | ``lambert``; ``textured`` False paints the mesh grey.

    Returns:
        ``(size, size, 3)`` uint8 images over white.
    """
    from ..render import novel_view_cameras, to_render_ndc

    dev = torch.device(device)
    verts = torch.from_numpy(pred.verts).to(dev)[None]
    cam = torch.from_numpy(pred.cam).to(dev)[None]
    faces = torch.from_numpy(pred.faces).to(dev)
    fuv = torch.from_numpy(pred.face_uvs).to(dev)
    tex = torch.from_numpy(pred.uv_image).to(dev)[None]
    grey = torch.full_like(tex, _SHAPE_GREY)
    rend = _renderer()
    out: list[np.ndarray] = []
    for start in range(0, len(views), chunk):
        part = views[start:start + chunk]
        for shading in ("none", "lambert"):
            idx = [i for i, v in enumerate(part) if v[1] == shading]
            if not idx:
                continue
            cams = torch.cat([cam if part[i][0] is None else _fitted(novel_view_cameras(cam, verts, float(part[i][0])),
                                                                     verts)
                              for i in idx])
            n = len(idx)
            v = to_render_ndc(verts.expand(n, -1, -1), cams, size)
            t = torch.cat([tex if part[i][2] else grey for i in idx])
            img, _ = rend.textured(v, faces, fuv, t, size, shading)
            arr = (img.clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
            for k, i in enumerate(idx):
                part_i = start + i
                out.append((part_i, arr[k]))
    out.sort(key=lambda x: x[0])
    return [a for _, a in out]


def _label_row(panels: Sequence[np.ndarray], labels: Sequence[str], title: str | None = None) -> Image.Image:
    P = panels[0].shape[0]
    bar = 18
    top = bar + (18 if title else 0)
    W = len(panels) * P + (len(panels) - 1) * 4
    canvas = Image.new("RGB", (W, P + top), (255, 255, 255))
    d = ImageDraw.Draw(canvas)
    if title:
        d.text((4, 3), title, fill=(0, 0, 0))
    for i, (p, lab) in enumerate(zip(panels, labels)):
        x = i * (P + 4)
        canvas.paste(Image.fromarray(p), (x, top))
        d.text((x + 4, top - bar + 3), lab, fill=(40, 40, 40))
        d.rectangle([x, top, x + P - 1, top + P - 1], outline=(200, 200, 200))
    return canvas


def _draw_keypoints(view: np.ndarray, pred: Prediction) -> np.ndarray:
    """The input panel with the predicted 2D keypoints as small dots."""
    P = view.shape[0]
    im = Image.fromarray(view.copy())
    d = ImageDraw.Draw(im)
    xy = (image_to_crop(pred.kp2d, pred.crop) + 1.0) * P / 2.0  # view pixel coordinates (edge based)
    r = max(2, P // 90)
    for x, y in xy:
        d.ellipse([x - r, y - r, x + r, y + r], fill=(255, 40, 40), outline=(0, 0, 0))
    return np.asarray(im)


def draw_outline(view: np.ndarray, mask: np.ndarray, colour=(0, 200, 255), thickness: int = 0) -> np.ndarray:
    """``view (P, P, 3)`` uint8 with the outline of ``mask (P, P)`` (in [0, 1], binarised at
    0.5) drawn over it (``thickness`` 0: about P / 128 pixels)."""
    import cv2

    m = (np.asarray(mask) > 0.5).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.ascontiguousarray(view.copy())
    cv2.drawContours(out, contours, -1, colour, thickness or max(1, view.shape[0] // 128), lineType=cv2.LINE_AA)
    return out


def preview_image(pred: Prediction, view: np.ndarray, device: str | torch.device = "cpu",
                  keypoints: bool = True, outline: np.ndarray | None = None) -> Image.Image:
    """The paper's figure row for one image: the input (``view``, the crop at the panel
    size, with the predicted keypoints and, for a refined prediction, the outline of the
    target mask ``outline (P, P)`` it was fitted to), the predicted shape and the textured
    shape from the predicted camera, and the textured shape from novel views (60, 180, -60
    degrees)."""
    P = int(view.shape[0])
    views = [(None, "lambert", False), (None, "none", True)] + [(a, "lambert", True) for a in PREVIEW_VIEWS]
    renders = render_views(pred, views, P, device)
    first = draw_outline(view, outline) if outline is not None else view
    first = _draw_keypoints(first, pred) if keypoints else first
    labels = ["input" + (" (target outline)" if outline is not None else ""), "shape (predicted camera)",
              "textured"] + [f"{a:+.0f} deg" for a in PREVIEW_VIEWS]
    title = f"{os.path.basename(pred.source)}  --  {pred.category} model, texture {pred.texture_mode}"
    if pred.refine:
        r = pred.refine
        title += f", refined ({r.get('steps', 0)} steps, IoU {r.get('iou_before', 0):.2f} -> {r.get('iou_after', 0):.2f})"
    return _label_row([first] + renders, labels, title)


def transfer_preview(view_a: np.ndarray, view_b: np.ndarray, result: Prediction,
                     device: str | torch.device = "cpu") -> Image.Image:
    """A, B, and B's shape with A's texture from B's camera and from two novel views."""
    P = int(view_a.shape[0])
    renders = render_views(result, [(None, "none", True), (60.0, "lambert", True), (-60.0, "lambert", True)], P,
                           device)
    labels = ["A (texture)", "B (shape, camera)", "B with A's texture", "+60 deg", "-60 deg"]
    title = f"texture transfer: {os.path.basename(result.texture_source)} onto {os.path.basename(result.source)}"
    return _label_row([view_a, view_b] + renders, labels, title)


def turntable_frames(pred: Prediction, frames: int = 36, size: int = 256,
                     device: str | torch.device = "cpu") -> list[np.ndarray]:
    """``frames`` textured, lightly shaded views turning 360 degrees about the vertical
    axis from the predicted camera."""
    angles = [360.0 * k / frames for k in range(frames)]
    return render_views(pred, [(a, "lambert", True) for a in angles], size, device)
