"""Tile-binned rasterisation of triangle meshes in plain PyTorch, for CPU and CUDA.

Conventions
-----------
* Vertices arrive already projected (:func:`cmr_cli.camera.project_with_depth`):
  ``verts[..., 0]`` is x (right) and ``verts[..., 1]`` is y (down), both in normalised
  device coordinates (NDC) in which the image spans [-1, 1] edge to edge, and
  ``verts[..., 2]`` is depth, smaller is nearer.
* Pixel ``(i, j)`` of an ``H x W`` image has its centre at
  ``x = (j + 0.5) / W * 2 - 1``, ``y = (i + 0.5) / H * 2 - 1``.
* The camera is weak perspective, so depth and barycentrics are affine in screen
  space: no perspective correction is needed.
* ``dists`` is the squared NDC distance from the pixel centre to the triangle's
  boundary, negative when the centre lies inside the triangle (PyTorch3D's sign).
* A face is a *candidate* for a pixel when ``dists <= blur_radius ** 2``; of the
  candidates the ``K`` nearest in depth are kept, front to back. Empty slots have
  ``pix_to_face == -1`` and ``-1`` in ``bary``, ``zbuf`` and ``dists``.
* Faces are two-sided unless ``cull_backfaces``; a face is front-facing when its
  projected corners run clockwise on screen with y down (``cross(v1 - v0, v2 - v0) < 0``),
  which is what outward, counter-clockwise-from-outside winding gives.
  Degenerate faces (zero projected area) cover nothing.

Algorithm
---------
1. *Face tables* (:func:`face_tables`, plain autograd): every quantity the rasteriser
   needs is an affine function of the pixel position ``(x, y)`` with per-face
   coefficients: the signed distance to each edge's line, the position along each edge,
   and depth.
2. *Binning*: the image is cut into ``tile_size`` squared tiles. A face is listed in
   the tiles that its blur-expanded bounding box touches and that pass a
   separating-axis test against its blur-expanded edge lines. The (tile, face) pairs are
   sorted by tile.
3. *Selection*, in chunks of tiles sized to stay in cache: one batched matmul evaluates
   the affine functions for every pixel of a tile and every face listed in it, the
   exact signed distance follows elementwise, ``torch.topk`` keeps the ``K`` nearest
   candidates, and their values are written into the ``(B, H, W, K)`` buffers. Cost
   grows with the pixels times the faces listed in their tiles, not ``H * W * F``.
4. *Backward* (analytic, chunked the same way): the gradient of every kept value with
   respect to its face's affine coefficients is ``dvalue * [x, y, 1]``, scattered with
   ``index_add_``; autograd carries it from the tables to the vertices.

Face selection is not differentiable; ``bary``, ``zbuf`` and ``dists`` of the kept
faces are, with respect to the vertices. Each call synchronises with the device twice
to size buffers (the number of (tile, face) pairs and the per-tile counts, one small
transfer each); nothing else leaves the device, and there are no per-pixel loops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["RasterSettings", "Fragments", "FaceTables", "face_tables", "rasterize",
           "rasterize_dense", "pixel_centres"]

# Line offset of the padding face that fills short candidate lists: every pixel is far
# outside it, so it is never a candidate.
_FAR = 1.0e4


@dataclass(frozen=True)
class RasterSettings:
    """How to rasterise.

    Attributes:
        image_size: ``(H, W)``, or one int for a square image.
        faces_per_pixel: ``K``, the faces kept per pixel, nearest first.
        sigma: sharpness of the soft silhouette in squared NDC distance (PyTorch3D's
            unit; SoftRas uses 1e-5).
        eps: faces whose soft-silhouette weight ``sigmoid(-d / sigma)`` would be below
            ``eps`` are skipped; sets the default :attr:`radius`.
        blur_radius: the candidate radius in NDC (a distance, not squared); ``None``
            gives ``sqrt(ln(1 / eps - 1) * sigma)``; ``0`` gives a hard rasteriser.
        tile_size: side of the square pixel tiles faces are binned into.
        chunk_size: about how many (pixel, face, edge) terms one step evaluates; bounds
            the working memory (about ``40 * chunk_size`` bytes in float32).
        cull_backfaces: skip faces that face away from the camera (needs consistent
            outward winding; the default is two-sided).
    """

    image_size: int | tuple[int, int] = 64
    faces_per_pixel: int = 8
    sigma: float = 1e-4
    eps: float = 1e-4
    blur_radius: float | None = None
    tile_size: int = 8
    chunk_size: int = 1 << 15
    cull_backfaces: bool = False

    def __post_init__(self):
        H, W = self.size
        if H < 1 or W < 1:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        if self.faces_per_pixel < 1:
            raise ValueError(f"faces_per_pixel must be >= 1, got {self.faces_per_pixel}")
        if self.sigma <= 0 or not 0 < self.eps < 0.5:
            raise ValueError(f"need sigma > 0 and 0 < eps < 0.5, got {self.sigma}, {self.eps}")
        if self.blur_radius is not None and self.blur_radius < 0:
            raise ValueError(f"blur_radius must be >= 0, got {self.blur_radius}")
        if self.tile_size < 1 or self.chunk_size < 1:
            raise ValueError("tile_size and chunk_size must be >= 1")

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        s = self.image_size
        return (int(s), int(s)) if isinstance(s, int) else (int(s[0]), int(s[1]))

    @property
    def radius(self) -> float:
        """The candidate radius in NDC units."""
        if self.blur_radius is not None:
            return float(self.blur_radius)
        return math.sqrt(math.log(1.0 / self.eps - 1.0) * self.sigma)


class Fragments(NamedTuple):
    """The ``K`` nearest faces of every pixel, front to back.

    Attributes:
        pix_to_face: ``(B, H, W, K)`` long, index into the shared ``(F, 3)`` face list
            (not offset by the batch index), ``-1`` where empty.
        bary: ``(B, H, W, K, 3)`` barycentric coordinates of the pixel centre in the
            face (they sum to 1; outside the face, within the blur radius, some are
            negative); ``-1`` where empty.
        zbuf: ``(B, H, W, K)`` depth of the face's plane at the pixel centre; ``-1``
            where empty.
        dists: ``(B, H, W, K)`` signed squared NDC distance from the pixel centre to the
            face's boundary, negative inside; ``-1`` where empty.
    """

    pix_to_face: Tensor
    bary: Tensor
    zbuf: Tensor
    dists: Tensor


class FaceTables(NamedTuple):
    """Per-face affine functions of the pixel position ``(x, y)``.

    A coefficient triple ``(a, b, c)`` stands for ``a * x + b * y + c``. Edge ``k`` is the
    one opposite corner ``k`` (from corner ``k + 1`` to corner ``k + 2``).

    Attributes:
        line: ``(B, F, 3, 3)`` signed distance to edge ``k``'s line, positive on the
            triangle's side whatever its winding.
        along: ``(B, F, 3, 3)`` position along edge ``k``, 0 at its midpoint.
        half: ``(B, F, 3)`` half the length of edge ``k``.
        height: ``(B, F, 3)`` distance from corner ``k`` to edge ``k``'s line (so the
            barycentric coordinate ``k`` is ``line_k / height_k``).
        depth: ``(B, F, 3)`` depth of the face's plane.
        bevel: ``(B, F, 3, 3)`` (no gradient) distance from corner ``k`` along its outward
            bisector; with ``line`` it bounds the face grown by the blur radius with
            bevelled corners (``min(line, bevel) >= -r``), the candidate region.
        keep: ``(B, F)`` bool, False for degenerate and culled faces.
        bbox: ``(B, F, 4)`` ``[xmin, xmax, ymin, ymax]`` of the projected face.
    """

    line: Tensor
    along: Tensor
    half: Tensor
    height: Tensor
    depth: Tensor
    bevel: Tensor
    keep: Tensor
    bbox: Tensor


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
    area2 = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]  # (B, F), twice the signed area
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
        u = e / length[..., None]  # unit edge directions; corner k sits between edges k+1, k+2
        out = u.roll(-1, dims=2) - u.roll(-2, dims=2)  # away from the face at corner k
        out = out / out.norm(dim=-1, keepdim=True).clamp_min(tiny)
        bevel = torch.stack([-out[..., 0], -out[..., 1], (out * xy).sum(-1)], dim=-1)
    return FaceTables(line, along, length / 2, height, depth, bevel, keep, bbox)


def pixel_centres(n: int, device=None, dtype=torch.float32) -> Tensor:
    """``(n,)`` NDC centres ``(i + 0.5) / n * 2 - 1`` of ``n`` pixels along one axis."""
    return (torch.arange(n, device=device, dtype=dtype) + 0.5) * (2.0 / n) - 1.0


class _Bins(NamedTuple):
    """The (tile, face) pairs of one call, sorted by tile.

    ``face``: ``(P,)`` flat face index ``b * F + f`` of each pair; ``start``/``count``:
    ``(B * T,)`` where each tile's run begins and how long it is; ``chunks``: list of
    ``(tiles (C,), width)`` with the tiles of a chunk in ``width`` padded columns.
    """

    face: Tensor
    start: Tensor
    count: Tensor
    chunks: list


class _Grid(NamedTuple):
    B: int
    F: int
    H: int
    W: int
    T: int  # tile side
    ty: int  # tiles down
    tx: int  # tiles across
    K: int
    r: float
    chunk: int

    @property
    def Hp(self) -> int:
        return self.ty * self.T

    @property
    def Wp(self) -> int:
        return self.tx * self.T


def _bin_faces(t: FaceTables, g: _Grid) -> _Bins:
    """List every kept face in the tiles it may reach (see the module doc, step 2)."""
    B, F, H, W, T = g.B, g.F, g.H, g.W, g.T
    dev = t.line.device
    r = g.r
    grow = r * math.sqrt(2.0)  # the bevelled region reaches r * sqrt(2) past the corners
    xmin, xmax, ymin, ymax = t.bbox.unbind(-1)
    j0 = torch.ceil((xmin - grow + 1) * (W / 2) - 0.5).clamp_min(0)
    j1 = torch.floor((xmax + grow + 1) * (W / 2) - 0.5).clamp_max(W - 1)
    i0 = torch.ceil((ymin - grow + 1) * (H / 2) - 0.5).clamp_min(0)
    i1 = torch.floor((ymax + grow + 1) * (H / 2) - 0.5).clamp_max(H - 1)
    ok = t.keep & (j0 <= j1) & (i0 <= i1) & torch.isfinite(xmin + xmax + ymin + ymax)
    j0, j1, i0, i1 = (torch.where(ok, q, 0).long() for q in (j0, j1, i0, i1))
    tx0, ty0 = j0 // T, i0 // T
    nx = torch.where(ok, j1 // T - tx0 + 1, 0)
    ny = torch.where(ok, i1 // T - ty0 + 1, 0)
    n = (nx * ny).flatten()
    total = int(n.sum())  # host sync 1: number of (tile, face) pairs
    face = torch.repeat_interleave(torch.arange(B * F, device=dev), n, output_size=total)
    local = torch.arange(total, device=dev) - (torch.cumsum(n, 0) - n)[face]
    nxf = nx.flatten()[face]
    ty = ty0.flatten()[face] + local // nxf
    tx = tx0.flatten()[face] + local % nxf
    # Separating-axis test of the tile's pixel centres against the candidate region.
    dt = t.line.dtype
    cx = (tx.to(dt) * T + (T - 1) / 2 + 0.5) * (2.0 / W) - 1
    cy = (ty.to(dt) * T + (T - 1) / 2 + 0.5) * (2.0 / H) - 1
    ln = torch.cat([t.line.detach(), t.bevel], dim=2).reshape(B * F, 6, 3)[face]  # (P, 6, 3)
    reach = (ln[..., 0] * cx[:, None] + ln[..., 1] * cy[:, None] + ln[..., 2]
             + ln[..., 0].abs() * ((T - 1) / W) + ln[..., 1].abs() * ((T - 1) / H))
    hit = (reach >= -r).all(dim=-1)
    ntiles = B * g.ty * g.tx
    key = torch.where(hit, (face // F) * (g.ty * g.tx) + ty * g.tx + tx, ntiles)
    key, order = torch.sort(key, stable=True)
    face = face[order]
    count = torch.bincount(key, minlength=ntiles + 1)[:ntiles]
    start = torch.cumsum(count, 0) - count
    tile_order = torch.argsort(count, descending=True, stable=True)
    counts = count[tile_order].tolist()  # host sync 2: candidates per tile, to plan chunks
    chunks, i, P = [], 0, T * T
    while i < len(counts) and counts[i] > 0:
        width = counts[i]
        n_tiles = max(1, g.chunk // (P * width))
        chunks.append((tile_order[i:i + n_tiles], width))
        i += n_tiles
    return _Bins(face, start, count, chunks)


def _tile_pixels(tiles: Tensor, g: _Grid, dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Pixels of ``tiles (C,)``: flat index into ``(B, Hp, Wp)`` and NDC ``x``, ``y``,
    each ``(C, T * T)``."""
    T = g.T
    per_image = g.ty * g.tx
    b, t = tiles // per_image, tiles % per_image
    p = torch.arange(T * T, device=tiles.device)
    i = (t // g.tx * T)[:, None] + p // T
    j = (t % g.tx * T)[:, None] + p % T
    flat = (b[:, None] * g.Hp + i) * g.Wp + j
    x = (j.to(dtype) + 0.5) * (2.0 / g.W) - 1
    y = (i.to(dtype) + 0.5) * (2.0 / g.H) - 1
    return flat, x, y


def _padded(t: Tensor, fill: float) -> Tensor:
    """``(B * F + 1, ...)``: ``t (B, F, ...)`` flattened, detached, plus one padding row."""
    flat = t.detach().reshape((-1,) + t.shape[2:])
    return torch.cat([flat, torch.full_like(flat[:1], fill)])


def _dist_terms(l: Tensor, c: Tensor, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Signed squared distance and its derivatives from edge terms ``(..., 3, n)``.

    Args:
        l: signed distances to the edges' lines (positive inside).
        c: positions along the edges (0 at their midpoints).
        h: half edge lengths.

    Returns:
        ``d (..., n)``: ``-min(l) ** 2`` inside (every ``l > 0``), else the squared
        distance to the nearest edge segment ``min(l ** 2 + relu(|c| - h) ** 2)``;
        ``edge (..., n)`` long: the edge that attains it; ``grad (..., n, 3)``: the
        derivatives of ``d`` with respect to that edge's ``l``, ``c`` and ``h``.
    """
    ex = (c.abs() - h).clamp_min(0)
    seg = l * l + ex * ex

    def argmin3(v):  # min over the 3 edges and which one, by elementwise steps
        v0, v1, v2 = v.unbind(-2)
        first = v1 < v0
        low = torch.minimum(v0, v1)
        last = v2 < low
        return torch.minimum(low, v2), torch.where(last, 2, first.long())

    d_out, k_out = argmin3(seg)
    m, k_in = argmin3(l)
    inside = m > 0
    d = torch.where(inside, -m * m, d_out)
    edge = torch.where(inside, k_in, k_out)
    pick = edge.unsqueeze(-2)
    le, exe = l.gather(-2, pick).squeeze(-2), ex.gather(-2, pick).squeeze(-2)
    se = c.gather(-2, pick).squeeze(-2).sign()
    out = (~inside).to(l.dtype)
    grad = torch.stack([(2 * out - 1) * 2 * le, out * 2 * exe * se, -out * 2 * exe], dim=-1)
    return d, edge, grad


class _Chunk(NamedTuple):
    """What the backward pass needs of one chunk of tiles; ``(C * T * T, K)`` rows.

    ``pixels``: flat pixel index into ``(B, Hp, Wp)`` of each row; ``edge``: int32
    ``face * 3 + edge`` (flat face, padding face for empty slots) of the edge nearest to
    the pixel; ``dist_grad``: ``(.., K, 3)`` derivatives of ``dists`` with respect to that
    edge's line distance, position along it and half length (zero for empty slots).
    """

    pixels: Tensor
    edge: Tensor
    dist_grad: Tensor


class _Rasterize(torch.autograd.Function):
    """Selection and values in ``forward``; the analytic gradient in ``backward``."""

    @staticmethod
    def forward(ctx, line, along, half, height, depth, tables: FaceTables, g: _Grid):
        B, F, K, P = g.B, g.F, g.K, g.T * g.T
        dev, dt = line.device, line.dtype
        bins = _bin_faces(tables, g)
        sink = B * F
        pad_line = _padded(line, 0.0)
        pad_line[sink, :, 2] = -_FAR
        # (B F + 1, 3, 10): coefficients of the bevels (3), line distances (3), positions
        # along the edges (3) and depth, in the order the matmul below wants.
        coef = torch.cat([_padded(tables.bevel, 0.0), pad_line, _padded(along, 0.0),
                          _padded(depth, 0.0)[:, None]], dim=1).transpose(1, 2).contiguous()
        sizes = torch.cat([_padded(half, 0.0), _padded(height, 1.0)], dim=1)  # (B F + 1, 6)

        flat_shape = (B * g.Hp * g.Wp, K)
        pix_to_face = torch.full(flat_shape, -1, dtype=torch.long, device=dev)
        zbuf = torch.full(flat_shape, -1.0, dtype=dt, device=dev)
        dists = torch.full(flat_shape, -1.0, dtype=dt, device=dev)
        bary = torch.full(flat_shape + (3,), -1.0, dtype=dt, device=dev)
        saved = []
        for tiles, width in bins.chunks:
            C, M = tiles.shape[0], width
            col = torch.arange(M, device=dev)
            slot = (bins.start[tiles][:, None] + col).clamp_max(max(bins.face.shape[0] - 1, 0))
            cand = torch.where(col < bins.count[tiles][:, None], bins.face[slot], sink)  # (C, M)
            flat, x, y = _tile_pixels(tiles, g, dt)
            xy1 = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # (C, P, 3)
            vals = torch.bmm(xy1, coef[cand].permute(0, 2, 3, 1).reshape(C, 3, 10 * M))
            vals = vals.view(C, P, 10, M)
            # Candidates: inside the face grown by r with bevelled corners; nearest first.
            outside = vals[:, :, :6].amin(2) < -g.r
            key = torch.add(vals[:, :, 9], outside, alpha=_FAR)  # (C, P, M)
            kk = min(K, M)
            kz, ki = key.topk(kk, dim=-1, largest=False, sorted=True)  # (C, P, kk)
            hit = kz < _FAR / 2
            f = torch.where(hit, cand[:, None, :].expand(C, P, M).gather(2, ki), sink)
            lc = vals[:, :, 3:9].gather(3, ki[:, :, None].expand(C, P, 6, kk))
            hh = sizes[cand].transpose(1, 2)[:, None].expand(C, P, 6, M)
            hh = hh.gather(3, ki[:, :, None].expand(C, P, 6, kk))  # (C, P, 6, kk)
            dk, e, grad = _dist_terms(lc[:, :, 0:3], lc[:, :, 3:6], hh[:, :, 0:3])
            grad = grad * hit[..., None]
            bk = (lc[:, :, 0:3] / hh[:, :, 3:6]).transpose(2, 3)  # (C, P, kk, 3)

            flat = flat.flatten()
            local = f - (tiles // (g.ty * g.tx) * F)[:, None, None]
            pix_to_face[flat, :kk] = torch.where(hit, local, -1).view(-1, kk)
            zbuf[flat, :kk] = torch.where(hit, kz, -1.0).view(-1, kk)
            dists[flat, :kk] = torch.where(hit, dk, -1.0).view(-1, kk)
            bary[flat, :kk] = torch.where(hit[..., None], bk, -1.0).view(-1, kk, 3)
            saved.append(_Chunk(flat, (f * 3 + e).view(-1, kk), grad.view(-1, kk, 3)))
        ctx.g = g
        ctx.chunks = saved
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(height, pix_to_face, bary)
        H, W = g.H, g.W
        shape = (B, g.Hp, g.Wp, K)
        out = (pix_to_face.view(shape)[:, :H, :W], bary.view(shape + (3,))[:, :H, :W],
               zbuf.view(shape)[:, :H, :W], dists.view(shape)[:, :H, :W])
        ctx.mark_non_differentiable(out[0])
        return out

    @staticmethod
    def backward(ctx, _g_face, g_bary, g_z, g_d):
        height, pix_to_face, bary = ctx.saved_tensors
        g = ctx.g
        B, F, K, H, W = g.B, g.F, g.K, g.H, g.W
        dt, sink = height.dtype, B * F

        def flat_grad(gr, tail=()):
            if gr is None:
                return None
            if g.Hp != H or g.Wp != W:
                out = gr.new_zeros((B, g.Hp, g.Wp, K) + tail)
                out[:, :H, :W] = gr
                gr = out
            return gr.reshape((-1, K) + tail)

        g_bary, g_z, g_d = flat_grad(g_bary, (3,)), flat_grad(g_z), flat_grad(g_d)
        p_height = _padded(height, 1.0)
        # Per (face, edge): line coef (3), along coef (3), half, from dists; per face:
        # line coef (3 x 3), height (3) and depth coef (3), from bary and zbuf. One flat
        # accumulator per column: 1-D index_add_ is much faster than a 2-D one on CPU.
        acc_edge = height.new_zeros(7, (sink + 1) * 3)
        acc_face = height.new_zeros(15, sink + 1)
        for ch in ctx.chunks:
            kk = ch.edge.shape[1]
            j = ch.pixels % g.Wp
            i = ch.pixels // g.Wp % g.Hp
            x = ((j.to(dt) + 0.5) * (2.0 / W) - 1)[:, None]  # (N, 1)
            y = ((i.to(dt) + 0.5) * (2.0 / H) - 1)[:, None]
            if g_d is not None:
                idx = ch.edge.flatten()
                w = g_d[ch.pixels, :kk][..., None] * ch.dist_grad  # (N, kk, 3)
                wl, wc, wh = w.unbind(-1)
                for col, val in enumerate((wl * x, wl * y, wl, wc * x, wc * y, wc, wh)):
                    acc_edge[col].index_add_(0, idx, val.flatten())
            if g_bary is not None or g_z is not None:
                idx = (ch.edge // 3).flatten()
                cols = []
                if g_bary is not None:
                    f = idx.view(-1, kk)
                    q = g_bary[ch.pixels, :kk] / p_height[f]  # (N, kk, 3)
                    qb = -q * bary[ch.pixels, :kk]
                    for k in range(3):
                        cols += [(k * 4 + 0, q[..., k] * x), (k * 4 + 1, q[..., k] * y),
                                 (k * 4 + 2, q[..., k]), (k * 4 + 3, qb[..., k])]
                if g_z is not None:
                    w = g_z[ch.pixels, :kk]
                    cols += [(12, w * x), (13, w * y), (14, w)]
                for col, val in cols:
                    acc_face[col].index_add_(0, idx, val.flatten())
        acc_edge = acc_edge.t().reshape(sink + 1, 3, 7)[:sink]
        acc_face = acc_face.t()[:sink]
        shape = (B, F, 3)
        gf = acc_face[:, :12].view(sink, 3, 4)
        g_line = (acc_edge[..., :3] + gf[..., :3]).view(shape + (3,))
        g_along = acc_edge[..., 3:6].reshape(shape + (3,))
        g_half = acc_edge[..., 6].reshape(shape)
        g_height = gf[..., 3].reshape(shape)
        g_depth = acc_face[:, 12:].reshape(shape)
        return g_line, g_along, g_half, g_height, g_depth, None, None


def _grid(verts: Tensor, faces: Tensor, s: RasterSettings) -> _Grid:
    H, W = s.size
    T = s.tile_size
    return _Grid(verts.shape[0], faces.shape[0], H, W, T, -(-H // T), -(-W // T),
                 s.faces_per_pixel, s.radius, s.chunk_size)


def _check(verts: Tensor, faces: Tensor) -> None:
    if verts.dim() != 3 or verts.shape[-1] != 3:
        raise ValueError(f"verts must be (B, V, 3), got {tuple(verts.shape)}")
    if faces.dim() != 2 or faces.shape[-1] != 3 or faces.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"faces must be an integer (F, 3) tensor, got {tuple(faces.shape)} {faces.dtype}")


def rasterize(verts: Tensor, faces: Tensor, settings: RasterSettings = RasterSettings()) -> Fragments:
    """The ``K`` nearest faces of every pixel (tile-binned; see the module doc).

    Args:
        verts: ``(B, V, 3)`` projected vertices ``[x, y, depth]`` in NDC (x right, y
            down, smaller depth nearer), float32 or float64.
        faces: ``(F, 3)`` long vertex indices shared by the batch, any winding.
        settings: a :class:`RasterSettings`.

    Returns:
        :class:`Fragments` with ``(B, H, W, K)`` tensors; ``bary``, ``zbuf`` and ``dists``
        are differentiable with respect to ``verts``.
    """
    _check(verts, faces)
    faces = faces.long().to(verts.device)
    t = face_tables(verts, faces, settings.cull_backfaces)
    return Fragments(*_Rasterize.apply(t.line, t.along, t.half, t.height, t.depth, t,
                                       _grid(verts, faces, settings)))


def rasterize_dense(verts: Tensor, faces: Tensor, settings: RasterSettings = RasterSettings(),
                    rows_per_step: int = 8) -> Fragments:
    """Reference rasteriser: every face against every pixel (tests and benchmarks only).

    Same rule and outputs as :func:`rasterize`, computed directly from the corners with
    plain autograd (point-to-segment distances, edge-function barycentrics): the
    ``H x W x F`` selection runs without gradients, ``rows_per_step`` image rows at a
    time, and the values of the kept faces are then recomputed with gradients.

    Args:
        verts: ``(B, V, 3)`` projected vertices.
        faces: ``(F, 3)`` long vertex indices.
        settings: a :class:`RasterSettings` (tiles and chunks are ignored).
        rows_per_step: image rows per selection step (memory ``B * rows * W * F``).
    """
    _check(verts, faces)
    faces = faces.long().to(verts.device)
    H, W = settings.size
    B, F, K = verts.shape[0], faces.shape[0], settings.faces_per_pixel
    v = verts[:, faces]  # (B, F, 3, 3)
    d1, d2 = v[:, :, 1, :2] - v[:, :, 0, :2], v[:, :, 2, :2] - v[:, :, 0, :2]
    area2 = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    keep = area2.abs() > torch.finfo(verts.dtype).tiny ** 0.5
    if settings.cull_backfaces:
        keep = keep & (area2 < 0)
    xs = pixel_centres(W, verts.device, verts.dtype)
    ys = pixel_centres(H, verts.device, verts.dtype)

    def values(p, tri):
        """Signed squared distance, barycentrics and depth of points ``p (..., 2)`` in
        triangles ``tri (..., 3, 3)``: ``(...)``, ``(..., 3)``, ``(...)``."""
        q = tri[..., :2]
        a, b = q.roll(-1, dims=-2), q.roll(-2, dims=-2)  # edge k: corner k+1 -> k+2
        e, pa = b - a, p[..., None, :] - a
        t = ((pa * e).sum(-1) / (e * e).sum(-1).clamp_min(1e-30)).clamp(0, 1)
        seg = ((pa - t[..., None] * e) ** 2).sum(-1).amin(-1)
        cross = e[..., 0] * pa[..., 1] - e[..., 1] * pa[..., 0]
        e1, e2 = q[..., 1, :] - q[..., 0, :], q[..., 2, :] - q[..., 0, :]
        area = (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])[..., None]
        w = cross / torch.where(area.abs() > 0, area, 1.0)
        inside = (w > 0).all(-1)
        return torch.where(inside, -seg, seg), w, (w * tri[..., 2]).sum(-1)

    def region(p, tri):
        """Smallest of the signed distances (positive inside) from ``p (..., 2)`` to the
        edge lines and corner bevels of ``tri (..., 3, 3)``: the candidate test is
        ``region >= -r``."""
        q = tri[..., :2]
        a, b = q.roll(-1, dims=-2), q.roll(-2, dims=-2)
        e = b - a
        length = e.norm(dim=-1).clamp_min(1e-30)
        e1, e2 = q[..., 1, :] - q[..., 0, :], q[..., 2, :] - q[..., 0, :]
        sign = torch.where(e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0] < 0, -1.0, 1.0)
        pa = p[..., None, :] - a
        lines = sign[..., None] * (e[..., 0] * pa[..., 1] - e[..., 1] * pa[..., 0]) / length
        u = e / length[..., None]
        out = u.roll(-1, dims=-2) - u.roll(-2, dims=-2)
        out = out / out.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        bevels = -((p[..., None, :] - q) * out).sum(-1)
        return torch.minimum(lines.amin(-1), bevels.amin(-1))

    chosen = []
    with torch.no_grad():
        for i0 in range(0, H, rows_per_step):
            yy = ys[i0:i0 + rows_per_step]
            p = torch.stack(torch.broadcast_tensors(xs[None, :], yy[:, None]), -1)  # (h, W, 2)
            p, tri = p[None, :, :, None], v[:, None, None]
            valid = (region(p, tri) >= -settings.radius) & keep[:, None, None]  # (B, h, W, F)
            key = torch.where(valid, values(p, tri)[2], math.inf)
            kz, ki = key.topk(min(K, F), dim=-1, largest=False, sorted=True)
            chosen.append(torch.where(kz < math.inf, ki, -1))
    pix_to_face = torch.cat(chosen, dim=1)
    if pix_to_face.shape[-1] < K:
        pix_to_face = torch.cat([pix_to_face, pix_to_face.new_full(
            pix_to_face.shape[:-1] + (K - pix_to_face.shape[-1],), -1)], dim=-1)
    hit = pix_to_face >= 0
    tri = v[torch.arange(B, device=verts.device)[:, None, None, None], pix_to_face.clamp_min(0)]
    p = torch.stack(torch.broadcast_tensors(xs[None, :], ys[:, None]), -1)[None, :, :, None]
    d, w, z = values(p, tri)
    return Fragments(pix_to_face, torch.where(hit[..., None], w, -1.0),
                     torch.where(hit, z, -1.0), torch.where(hit, d, -1.0))
