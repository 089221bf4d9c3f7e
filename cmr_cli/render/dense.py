"""The dense reference rasteriser: every face against every pixel, with the rule and
outputs of :func:`cmr_cli.render.raster.rasterize` (tests and benchmarks only).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .settings import Fragments, RasterSettings, _check
from .tables import _INDEX_BITS, _INVALID, _order_key, face_tables, pixel_centres

__all__ = ["rasterize_dense"]


def rasterize_dense(verts: Tensor, faces: Tensor, settings: RasterSettings = RasterSettings(),
                    pairs_per_step: int = 1 << 22) -> Fragments:
    """Reference rasteriser: every face against every pixel (tests and benchmarks only).

    The rule and outputs of :func:`rasterize` without tiles: the selection evaluates
    every face's edge lines, bevels and depth at every pixel (``H x W x F`` pairs, without
    gradients, ``pairs_per_step`` at a time), then the kept faces' values are recomputed
    directly from the corners with plain autograd (point-to-segment distances,
    edge-function barycentrics), independently of :func:`face_tables`.

    Args:
        verts: ``(B, V, 3)`` projected vertices.
        faces: ``(F, 3)`` long vertex indices.
        settings: a :class:`RasterSettings` (tiles and chunks are ignored).
        pairs_per_step: (pixel, face) pairs per selection step (memory about
            ``100 * pairs_per_step`` bytes).
    """
    faces = _check(verts, faces)
    H, W = settings.size
    B, F, K = verts.shape[0], faces.shape[0], settings.faces_per_pixel
    if F >= 1 << _INDEX_BITS:
        raise ValueError(f"the dense reference takes fewer than {1 << _INDEX_BITS} faces")
    v = verts[:, faces]  # (B, F, 3, 3)
    xs = pixel_centres(W, verts.device, verts.dtype)
    ys = pixel_centres(H, verts.device, verts.dtype)
    p_all = torch.stack(torch.broadcast_tensors(xs[None, :], ys[:, None]), -1).view(-1, 2)

    chosen = []
    with torch.no_grad():
        t = face_tables(verts, faces, settings.cull_backfaces)
        # (B, 3, 7 F): coefficients of the lines, bevels and depth of every face.
        coef = torch.cat([t.line, t.bevel, t.depth[:, :, None]], dim=2).reshape(B, F * 7, 3)
        coef = coef.transpose(1, 2)
        index = torch.arange(F, device=verts.device)
        step = max(1, pairs_per_step // (B * F))
        for i0 in range(0, H * W, step):
            p = p_all[i0:i0 + step]
            xy1 = torch.cat([p, torch.ones_like(p[:, :1])], dim=1)  # (n, 3)
            vals = torch.matmul(xy1, coef).view(B, -1, F, 7)  # (B, n, F, 7)
            line_min = vals[..., 0:3].amin(-1)
            region_min = torch.minimum(line_min, vals[..., 3:6].amin(-1))
            region_min = torch.where(t.keep[:, None], region_min, -math.inf)
            key = _order_key(line_min, region_min, vals[..., 6], index, settings.radius)
            kz, ki = key.topk(min(K, F), dim=-1, largest=False, sorted=True)
            chosen.append(torch.where(kz < _INVALID // 2, ki, -1))
    pix_to_face = torch.cat(chosen, dim=1).view(B, H, W, -1)
    if pix_to_face.shape[-1] < K:
        pix_to_face = torch.nn.functional.pad(pix_to_face, (0, K - pix_to_face.shape[-1]), value=-1)
    hit = pix_to_face >= 0

    tri = v[torch.arange(B, device=verts.device)[:, None, None, None], pix_to_face.clamp_min(0)]
    p = p_all.view(1, H, W, 1, 2)
    q = tri[..., :2]
    a, b = q.roll(-1, dims=-2), q.roll(-2, dims=-2)  # edge k: corner k+1 -> k+2
    e, pa = b - a, p[..., None, :] - a
    tt = ((pa * e).sum(-1) / (e * e).sum(-1).clamp_min(1e-30)).clamp(0, 1)
    seg = ((pa - tt[..., None] * e) ** 2).sum(-1).amin(-1)
    cross = e[..., 0] * pa[..., 1] - e[..., 1] * pa[..., 0]
    e1, e2 = q[..., 1, :] - q[..., 0, :], q[..., 2, :] - q[..., 0, :]
    area = (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])[..., None]
    w = cross / torch.where(area.abs() > 0, area, 1.0)  # barycentrics
    d = torch.where((w > 0).all(-1), -seg, seg)
    zc = tri[..., 2]
    z = torch.minimum(torch.maximum((w * zc).sum(-1), zc.amin(-1)), zc.amax(-1))
    return Fragments(pix_to_face, torch.where(hit[..., None], w, -1.0),
                     torch.where(hit, z, -1.0), torch.where(hit, d, -1.0))
