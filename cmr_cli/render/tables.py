"""The per-face tables and the per-pixel rules read from them (the module doc of
:mod:`cmr_cli.render.raster`, "Conventions" and step 1), shared by the tiled rasterisers
and the dense reference.

- :func:`face_tables`: per face, the affine functions of the pixel position (edge lines,
  bevels, positions along the edges, depth); :func:`pixel_centres`.
- ``_order_key``: the int64 key that orders a pixel's candidates into slots.
- ``_nearest3`` / ``_on_nearest`` / ``_argmin3`` / ``_segments``: the nearest edge and the
  signed squared distance to the face.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .settings import FaceTables

__all__ = ["face_tables", "pixel_centres"]


def face_tables(verts: Tensor, faces: Tensor, cull_backfaces: bool = False) -> FaceTables:
    """The :class:`FaceTables` of projected meshes (differentiable in ``verts``).

    Args:
        verts: ``(B, V, 3)`` projected vertices ``[x, y, depth]`` in NDC.
        faces: ``(F, 3)`` long vertex indices, shared by the batch.
        cull_backfaces: mark faces with ``cross(v1 - v0, v2 - v0) >= 0`` as not kept.
    """
    v = verts[:, faces]  # (B, F, 3, 3)
    xy, z = v[..., :2], v[..., 2]
    a = xy.roll(-1, dims=2)  # a_k = corner k + 1
    e = xy.roll(-2, dims=2) - a  # edge k: corner k + 1 -> corner k + 2
    d1, d2 = xy[:, :, 1] - xy[:, :, 0], xy[:, :, 2] - xy[:, :, 0]
    area2 = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]  # twice the signed area
    tiny = torch.finfo(verts.dtype).tiny ** 0.5
    keep = area2.abs() > tiny
    if cull_backfaces:
        keep = keep & (area2 < 0)
    length = e.norm(dim=-1).clamp_min(tiny)  # (B, F, 3)
    sign = torch.where(area2 < 0, -1.0, 1.0).to(verts.dtype)[..., None]
    nx, ny = -e[..., 1] * sign / length, e[..., 0] * sign / length
    line = torch.stack([nx, ny, -(nx * a[..., 0] + ny * a[..., 1])], dim=-1)
    tx, ty = e[..., 0] / length, e[..., 1] / length
    mid = a + e / 2
    along = torch.stack([tx, ty, -(tx * mid[..., 0] + ty * mid[..., 1])], dim=-1)
    height = (area2.abs()[..., None] / length).clamp_min(tiny)
    depth = ((z / height)[..., None] * line).sum(dim=2)
    with torch.no_grad():
        x, y = xy[..., 0], xy[..., 1]
        bbox = torch.stack([x.amin(-1), x.amax(-1), y.amin(-1), y.amax(-1)], dim=-1)
        u = e / length[..., None]  # corner k sits between edges k + 1 and k + 2
        out = u.roll(-1, dims=2) - u.roll(-2, dims=2)  # away from the face at corner k
        out = out / out.norm(dim=-1, keepdim=True).clamp_min(tiny)
        bevel = torch.stack([-out[..., 0], -out[..., 1], (out * xy).sum(-1)], dim=-1)
    return FaceTables(line, along, length / 2, height, depth, z, bevel, keep, bbox)


def pixel_centres(n: int, device=None, dtype=torch.float32) -> Tensor:
    """``(n,)`` NDC centres ``(i + 0.5) / n * 2 - 1`` of ``n`` pixels along one axis."""
    return (torch.arange(n, device=device, dtype=dtype) + 0.5) * (2.0 / n) - 1.0


_INDEX_BITS = 20  # candidate (and, in the dense reference, face) indices are below this
_OUTSIDE = 1 << 53  # key offset of candidates that do not cover the pixel centre
_INVALID = 1 << 62  # key offset of faces whose blur region misses the pixel centre


def _order_key(line_min: Tensor, region_min: Tensor, z: Tensor, index: Tensor, r: float) -> Tensor:
    """int64 keys in slot order: faces covering the pixel centre by depth, then the other
    candidates by region distance, then non-candidates; ties by ``index``.

    Args:
        line_min: smallest signed distance to the face's edge lines (``> 0`` inside).
        region_min: smallest signed distance to its edge lines and corner bevels.
        z: depth of the face's plane. All three of one shape; compared after rounding to
            float32.
        index: non-negative ints below ``2 ** _INDEX_BITS``, broadcastable to ``z``.
        r: blur radius; candidates have ``region_min >= -r``.
    """
    inside = line_min > 0
    value = torch.where(inside, z, -region_min)
    s = value.float().view(torch.int32).long()
    key = ((s ^ ((s >> 31) & 0x7FFFFFFF)) << _INDEX_BITS) | index  # monotone in value
    key.add_(~inside, alpha=_OUTSIDE)
    return key.add_(region_min < -r, alpha=_INVALID)


def _nearest3(v: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Minimum over dim 0 (size 3) of ``v`` and which entry attains it first, as two
    bools: ``first`` (entry 0 is not above entry 1) and ``third`` (entry 2 is below both)."""
    v0, v1, v2 = v.unbind(0)
    low = torch.minimum(v0, v1)
    third = v2 < low
    return torch.minimum(low, v2), v0 <= v1, third


def _on_nearest(w: Tensor, first: Tensor, third: Tensor) -> Tensor:
    """``(3, ...)``: ``w`` on the entry :func:`_nearest3` picked, 0 on the other two."""
    out = torch.empty((3,) + w.shape, dtype=w.dtype, device=w.device)
    rest = w.masked_fill(third, 0)
    torch.mul(rest, first, out=out[0])
    torch.sub(rest, out[0], out=out[1])
    torch.sub(w, rest, out=out[2])
    return out


def _argmin3(v: Tensor) -> tuple[Tensor, Tensor]:
    """Minimum over dim 0 (size 3) of ``v`` and a float one-hot mask ``(3, ...)`` of the
    first entry attaining it."""
    vmin, first, third = _nearest3(v)
    return vmin, _on_nearest(torch.ones_like(vmin), first, third)


def _segments(l: Tensor, c: Tensor, h: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Signed squared distances from edge terms stacked on dim 0 (size 3).

    With ``ex_k = relu(|c_k| - h_k)`` the squared distance to edge segment ``k`` is
    ``seg_k = l_k ** 2 + ex_k ** 2``; the signed squared distance to the face is
    ``d = s * min_k seg_k`` with ``s = -1`` inside (every ``l_k > 0``), else ``+1``.

    Args:
        l: signed distances to the edges' lines (positive inside).
        c: positions along the edges (0 at their midpoints).
        h: half edge lengths (broadcastable).

    Returns:
        ``d``, ``s``, ``ex (3, ...)`` and the one-hot ``(3, ...)`` of the nearest edge.
    """
    ex = c.abs().sub_(h).clamp_min_(0)
    dmin, onehot = _argmin3(torch.addcmul(ex * ex, l, l))
    s = torch.copysign(torch.ones_like(dmin), -l.amin(0))
    return dmin * s, s, ex, onehot
