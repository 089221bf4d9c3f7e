"""Tile-binned rasterisation of triangle meshes in plain PyTorch, for CPU and CUDA.

Conventions
-----------
* Vertices arrive already projected (:func:`cmr_cli.camera.project_with_depth`):
  ``verts[..., 0]`` is x (right) and ``verts[..., 1]`` is y (down), both in normalised
  device coordinates (NDC) in which the image spans [-1, 1] edge to edge, and
  ``verts[..., 2]`` is depth, smaller is nearer.
* Pixel ``(i, j)`` of an ``H x W`` image has its centre at
  ``x = (j + 0.5) / W * 2 - 1``, ``y = (i + 0.5) / H * 2 - 1``.
* The camera is weak perspective, so depth and barycentrics are affine in screen space
  and need no perspective correction.
* ``dists`` is the squared NDC distance from the pixel centre to the face's boundary,
  negative when the centre lies inside the face (PyTorch3D's sign convention).
* *Candidates* of a pixel: the faces whose blur region holds the pixel centre. The blur
  region is the face grown by ``r = blur_radius`` with bevelled corners (every signed
  distance to an edge line and to a corner's bevel line is at least ``-r``): it holds
  every point within ``r`` of the face and none further than ``r * sqrt(2)``, and it
  costs far less to test than the rounded region. Extra candidates from the corners have
  ``dists > r ** 2``, so their soft-silhouette weight is below ``eps``. With ``r = 0``
  the region is the face itself.
* *Slots*: the ``K`` first candidates in this order: the faces covering the pixel centre
  (every line distance positive), nearest first, by the depth of their plane; then the
  others, closest first by region distance (the most violated line or bevel distance: the
  true distance except near corners). Ties, after rounding the key to float32, go to the
  lower face index. So slot 0 holds the front covering face whenever there is one (what
  hard silhouettes and texturing read) and the soft silhouette of the slots keeps the
  faces that weigh most. Empty slots have ``pix_to_face == -1`` and ``-1`` in ``bary``,
  ``zbuf`` and ``dists``.
* ``zbuf`` is the depth of the face's plane at the pixel centre clamped to the face's
  depth range (outside the face the plane is extrapolated, and the clamp keeps nearly
  edge-on faces from claiming absurd depths).
* Faces are two-sided unless ``cull_backfaces``. A face is front-facing when its
  projected corners turn clockwise on the screen (x right, y down), that is
  ``cross(v1 - v0, v2 - v0) < 0``: what outward winding gives. Degenerate faces (zero
  projected area) have no candidates.

Algorithm
---------
1. *Face tables* (:func:`face_tables`, plain autograd): everything the rasteriser needs
   is an affine function of the pixel position ``(x, y)`` with per-face coefficients:
   signed distances to the edge lines and bevels, positions along the edges, depth.
2. *Binning*: the image is cut into square tiles (``tile_size``). For each face and each
   tile row of its grown bounding box, the tiles passing a separating-axis test against
   the blur region form an interval, computed in closed form; the (tile, face) pairs are
   sorted by tile, and the tiles are taken longest list first in chunks sized to stay in
   cache (``chunk_size``), each chunk padded to its longest list.
3. *Evaluation*: one matmul per chunk evaluates the affine functions at every pixel of
   its tiles for every face listed there (in tile-local coordinates); the rest is
   elementwise. :func:`rasterize` then keeps the ``K`` first candidates with
   ``torch.topk`` on an int64 key (see above) and computes their exact distances,
   barycentrics and depths. A candidate has every line distance at least ``-r``, and at
   64 px with a thin blur band only 10-22% of the listed pairs do, so with ``K = 1`` the
   line distances are evaluated for every pair and, in a chunk where at most 30%
   pass (``_SPARSE_MAX``; otherwise every pair as above), the keys of the pairs that pass
   are computed pair by pair, ``scatter_reduce`` keeps each pixel's smallest and the kept
   face is evaluated at its pixel. :func:`rasterize_silhouette` likewise computes the
   distances of the pairs that pass alone (the same rule) and multiplies the soft
   silhouette's factors per pixel (``scatter_reduce``), keeping one value per pixel;
   :func:`~cmr_cli.render.silhouette.rasterize_silhouette_front` gives it and the
   ``K = 1`` front fragment from one evaluation. Either way the cost grows with the
   pixels times the faces listed in their tiles, not with ``H * W * F``.
4. *Backward* (analytic, in the same chunks): the gradient of a value with respect to
   its face's affine coefficients is ``dvalue * [x, y, 1]``, summed per face with one
   flat ``index_add_`` per chunk; autograd carries it from the tables to the vertices.
   The fused silhouette keeps, for each pair that passed, its nearest edge, pixel, pixel
   centre and three weights, so that its backward pass is one gather and one
   ``index_add_`` over the pairs of every such chunk, in chunk order, recomputing
   nothing; a densely evaluated chunk keeps ``1 - q`` and which edge is nearest (two
   bools) and recomputes the line distances and positions along the edges.

Face selection is not differentiable; ``bary``, ``zbuf`` and ``dists`` of the kept
faces are, with respect to the vertices. Each call synchronises with the device three
times, to size buffers: for the number of (face, tile row) and of (tile, face) pairs and
for the per-tile counts (one small transfer each); the chunk plan made from those counts
goes back as one small list. The ``K = 1`` rasteriser and the fused silhouette add one
per chunk (``nonzero`` sizes the list of pairs that pass). Nothing else crosses between
host and device, and there are no per-pixel loops.

Modules
-------
This module holds the rasteriser (:func:`rasterize`, its autograd Function); the rest of
the algorithm lives beside it: :mod:`~cmr_cli.render.settings` (settings and result
types), :mod:`~cmr_cli.render.tables` (face tables, slot order, nearest edge),
:mod:`~cmr_cli.render.bins` (binning, chunk plans, chunk evaluation),
:mod:`~cmr_cli.render.threads` (the CPU thread helpers), :mod:`~cmr_cli.render.silhouette`
(the fused soft silhouette) and :mod:`~cmr_cli.render.dense` (the every-face reference).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from . import threads
from .bins import (_affine, _affine_lhs, _chunk_pixels, _image_grad, _padded, _Pairs, _pass_bound,
                   _passing_pairs, _Pixels, _Plan, _setup, _Setup, _tile_index, _tile_view, _untile)
from .settings import FaceTables, Fragments, RasterSettings, _check, _grid, _Grid
from .tables import _INDEX_BITS, _INVALID, _nearest3, _order_key, _segments, face_tables

__all__ = ["rasterize"]


class _Chunk(NamedTuple):
    """What the backward pass needs of one chunk of fragments ``(C, T * T, kk)``.

    ``edge``: int32 flat index ``face * 3 + k`` of the edge that sets ``dists`` (the padding
    face for empty slots); ``dist_grad (3, C, T * T, kk)``: derivatives of ``dists`` with
    respect to that edge's line distance, position along it and half length (zero for
    empty slots); ``zsrc`` int8: which of the face's plane (0), lowest corner (1) or
    highest corner (2) sets ``zbuf``.
    """

    edge: Tensor
    dist_grad: Tensor
    zsrc: Tensor


def _fragment_buffers(g: _Grid, dt: torch.dtype, dev: torch.device, empty: Tensor) -> list:
    """Tile-major fragment buffers ``[pix_to_face, zbuf, dists, bary]``, ``(B * ty * tx, T,
    T, K)`` (``bary`` ``(..., 3)``; rows by flat tile index, :func:`~cmr_cli.render.bins._untile`
    gives the image), -1 in the ``empty (E,)`` tiles; the other tiles are for
    :func:`_slots` to write."""
    shape = (g.tiles, g.T, g.T, g.K)
    bufs = [torch.empty(shape, dtype=torch.long, device=dev), torch.empty(shape, dtype=dt, device=dev),
            torch.empty(shape, dtype=dt, device=dev), torch.empty(shape + (3,), dtype=dt, device=dev)]
    for buf in bufs:
        buf.index_fill_(0, empty, -1)
    return bufs


def _slots(su: _Setup, plan: _Plan, vals: Tensor, g: _Grid, bufs: list, need_grad: bool) -> _Chunk | None:
    """Keep the ``g.K`` first candidates of every pixel of one chunk (dense: every
    candidate's key, then ``topk``) and write their fragments into ``bufs`` (the
    tile-major buffers of :func:`_fragment_buffers`).

    Args:
        vals: ``(10, C, M, T * T)`` the chunk's candidates' bevels (3), line distances
            (3), positions along the edges (3) and depth at every pixel of its tiles.
        need_grad: also return the :class:`_Chunk` the backward pass reads (else None).
    """
    C, M = plan.cand.shape
    P = g.T * g.T
    line_min = vals[3:6].amin(0)
    key = _order_key(line_min, torch.minimum(vals[0:3].amin(0), line_min), vals[9],
                     torch.arange(M, device=vals.device)[:, None], g.r)
    kk = min(g.K, M)
    kz, ki = key.topk(kk, dim=1, largest=False, sorted=True)  # (C, kk, P)
    hit = kz < _INVALID // 2
    f = torch.where(hit, plan.cand.gather(1, ki.view(C, kk * P)).view(C, kk, P), g.B * g.F)
    got = vals[3:10].gather(2, ki[None].expand(7, C, kk, P))  # (7, C, kk, P)
    return _write_slots(su, plan, g, bufs, need_grad, hit, f, got)


def _front_slot(su: _Setup, plan: _Plan, g: _Grid, bufs: list, need_grad: bool, line_min: Tensor,
                pairs: _Pairs, pix: _Pixels | None = None) -> _Chunk | None:
    """:func:`_slots` for ``K = 1``, from the pairs that can be candidates alone.

    A candidate's region distance is at least ``-r``, so its every line distance is too:
    the keys are computed only for the pairs with ``line_min (C, M, T * T) >= -r``
    (10-22% at 64 px with ``sigma`` 1e-5; their bevels and depth evaluated pair by pair)
    and each pixel keeps the smallest (``scatter_reduce``; keys are unique). The kept
    face's line distances, positions along the edges and depth are then evaluated at its
    pixel. ``pairs``: the
    chunk's :func:`~cmr_cli.render.bins._passing_pairs`; ``pix``: its
    :func:`~cmr_cli.render.bins._chunk_pixels`, where the caller has them.
    """
    C, M = plan.cand.shape
    P = g.T * g.T
    pix = _chunk_pixels(plan, su, g) if pix is None else pix
    pair, cm, at = pairs
    x, y = pix.x.index_select(0, at), pix.y.index_select(0, at)
    bz = su.bevel_depth.index_select(0, plan.cand.view(-1).index_select(0, cm)).view(-1, 4, 3)
    bz = torch.addcmul(torch.addcmul(bz[..., 2], bz[..., 0], x[:, None]), bz[..., 1], y[:, None])  # (n, 4)
    lm = line_min.view(-1).index_select(0, pair)
    key = _order_key(lm, torch.minimum(bz[:, :3].amin(1), lm), bz[:, 3], cm % M, g.r)
    best = torch.full((C * P,), _NO_KEY, dtype=key.dtype, device=key.device)
    best.scatter_reduce_(0, at, key, "amin")
    hit = best < _INVALID // 2
    m = best & ((1 << _INDEX_BITS) - 1)  # the kept candidate's place in its tile's list
    sel = torch.where(hit, torch.arange(C, device=m.device).repeat_interleave(P) * M + m, 0)
    f = torch.where(hit, plan.cand.view(-1).index_select(0, sel), g.B * g.F)
    cf = su.rows.index_select(0, f).view(-1, 10, 3)[:, 3:10]  # (C P, 7, 3)
    got = torch.addcmul(torch.addcmul(cf[..., 2], cf[..., 0], pix.x[:, None]), cf[..., 1], pix.y[:, None])
    return _write_slots(su, plan, g, bufs, need_grad, hit.view(C, 1, P), f.view(C, 1, P),
                        got.t().reshape(7, C, 1, P))


_NO_KEY = (1 << 63) - 1  # above every key: a pixel without candidates


_SPARSE_MAX = 0.3
"""Above this share of passing pairs a chunk's ``K = 1`` slots and its fused soft
silhouette (:func:`_few_pairs`) are computed densely, for every pair: pair lists cost a
few gathers per pair and a scattered add per pair and weight in the backward pass, which
pays only where few pairs pass (the cpu preset's 64 px at ``sigma`` 1e-5: 10-22%; 1e-4 at
64 px: 26-29%, 128 px: 45-48%, 256 px: 65-68%). On
the cpu preset's renders (64 px, ``sigma`` 1e-5) the pair lists take the renderer and
texture loss to 0.82 of the dense time at 0.3 (0.93 at 0.2); at ``sigma`` 1e-4, where
26-29% of the pairs pass at 64 px, 1.04 of it (benchmarks/README.md, training throughput; 2026-12-18)."""


def _few_pairs(line_min: Tensor, g: _Grid) -> _Pairs | None:
    """A chunk's passing pairs (:func:`~cmr_cli.render.bins._passing_pairs`) from its
    ``line_min (C, M, T * T)`` where at most :data:`_SPARSE_MAX` of them pass; None where
    more do and the chunk is evaluated densely."""
    passing = line_min >= _pass_bound(g)
    if int(passing.sum()) > _SPARSE_MAX * line_min.numel():
        return None
    return _passing_pairs(passing, line_min.shape[1])


def _front(su: _Setup, plan: _Plan, g: _Grid, bufs: list, need_grad: bool, vals: Tensor, line_min: Tensor,
           pairs: _Pairs | None, pix: _Pixels | None = None) -> _Chunk | None:
    """The ``K = 1`` slots of one chunk from ``vals (6, C, M, T * T)`` (line distances,
    positions along the edges) and ``line_min``: :func:`_front_slot` on ``pairs`` (from
    :func:`_few_pairs`), or, where that is None, :func:`_slots` on every pair with the
    bevels and depth evaluated here."""
    if pairs is not None:
        return _front_slot(su, plan, g, bufs, need_grad, line_min, pairs, pix)
    bz = _affine(su, _affine_lhs(su, plan, [0, 1, 2, 9]))
    return _slots(su, plan, torch.cat([bz[:3], vals, bz[3:]]), g, bufs, need_grad)


def _write_slots(su: _Setup, plan: _Plan, g: _Grid, bufs: list, need_grad: bool, hit: Tensor, f: Tensor,
                 got: Tensor) -> _Chunk | None:
    """Write the kept candidates' fragments into ``bufs`` (and return the backward's
    :class:`_Chunk` if ``need_grad``), from ``hit`` and the flat face index ``f`` (the
    padding face where not ``hit``), both ``(C, kk, P)``, and ``got (7, C, kk, P)``, the
    kept faces' line distances, positions along the edges and depth at their pixels."""
    C, kk, P = f.shape
    K, F = g.K, g.F
    sz = su.sizes.index_select(1, f.flatten()).view(8, C, kk, P)
    l, c, zp = got[0:3], got[3:6], got[6]
    if need_grad:
        dk, s, ex, onehot = _segments(l, c, sz[0:3])
    else:  # the same distances, without the nearest edge's one-hot
        ex = c.abs().sub_(sz[0:3]).clamp_min_(0)
        dmin = _nearest3(torch.addcmul(ex * ex, l, l))[0]
        dk = dmin * torch.copysign(torch.ones_like(dmin), -l.amin(0))
    zk = torch.minimum(torch.maximum(zp, sz[6]), sz[7])
    outs = [torch.where(hit, f - (plan.tiles // (g.ty * g.tx) * F)[:, None, None], -1),
            torch.where(hit, zk, -1.0), torch.where(hit, dk, -1.0),
            torch.where(hit, l / sz[3:6], -1.0)]
    for buf, out in zip(bufs, outs):  # ([3,] C, kk, P) -> (C, T, T, K[, 3])
        out = out.transpose(1, 2) if out.dim() == 3 else out.permute(1, 3, 2, 0)
        if kk < K:
            pad = (0, K - kk) if out.dim() == 3 else (0, 0, 0, K - kk)
            out = torch.nn.functional.pad(out, pad, value=-1)
        buf.index_copy_(0, plan.tiles, out.reshape(C, g.T, g.T, *out.shape[2:]))
    if not need_grad:
        return None
    ds = 2 * s * hit
    grad = torch.stack([ds * (onehot * l).sum(0), ds * (onehot * ex * c.sign()).sum(0),
                        -ds * (onehot * ex).sum(0)])
    zsrc = (zp < sz[6]).to(torch.int8) + 2 * (zp > sz[7]).to(torch.int8)
    edge = f * 3 + (onehot[1] + 2 * onehot[2]).long()
    return _Chunk(edge.int().transpose(1, 2).contiguous(), grad.transpose(2, 3).contiguous(),
                  zsrc.transpose(1, 2).contiguous())


class _Rasterize(torch.autograd.Function):
    """Selection and values in ``forward``; the analytic gradient in ``backward``."""

    @staticmethod
    def forward(ctx, line, along, half, height, depth, corner_depth, tables: FaceTables,
                g: _Grid):
        su = _setup(tables, g)
        bufs = _fragment_buffers(g, line.dtype, line.device, su.bins.empty)

        def chunk(plan: _Plan) -> _Chunk:
            if g.K > 1:
                return _slots(su, plan, _affine(su, _affine_lhs(su, plan, slice(0, 10))), g, bufs, True)
            # K = 1: the line distances of every pair, the rest of the candidates' alone unless
            # too many pairs pass (as the fused silhouette decides, from the same values)
            vals = _affine(su, _affine_lhs(su, plan, slice(3, 9)))
            line_min = vals[:3].amin(0)
            return _front(su, plan, g, bufs, True, vals, line_min, _few_pairs(line_min, g))

        saved = threads._map_chunks(chunk, su.bins.plans, line.device)  # each chunk writes its own tiles
        pix_to_face, zbuf, dists, bary = (_untile(buf, g) for buf in bufs)
        ctx.g, ctx.su, ctx.chunks = g, su, saved
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(height, corner_depth, bary)
        out = tuple(t[:, :g.H, :g.W] for t in (pix_to_face, bary, zbuf, dists))
        ctx.mark_non_differentiable(out[0])
        return out

    @staticmethod
    def backward(ctx, _g_face, g_bary, g_z, g_d):
        height, corner_depth, bary = ctx.saved_tensors
        g, su = ctx.g, ctx.su
        B, F, P = g.B, g.F, g.T * g.T
        sink = B * F
        g_bary, g_z, g_d = (None if q is None else _tile_view(_image_grad(q, g), g)
                            for q in (g_bary, g_z, g_d))
        bary_t = _tile_view(bary, g)
        p_height = _padded(height, 1.0)
        zc = _padded(corner_depth, 0.0)
        z_arg = torch.stack([zc.argmin(1), zc.argmax(1)], dim=1)  # (B F + 1, 2)
        # Flat accumulators (one 1-D index_add_ per chunk is much faster than 2-D ones):
        # per (face, edge) 7 columns: line and along coefficient triples and half length;
        # per face 15 columns: barycentric line triples (3 x 3), heights (3) and depth
        # triple (3); per (face, corner) the corner depth.
        n_edge = (sink + 1) * 3
        acc_edge = height.new_zeros(7 * n_edge)
        acc_face = height.new_zeros(15 * (sink + 1))
        acc_corner = height.new_zeros(n_edge)
        col7 = torch.arange(7, device=height.device)[:, None] * n_edge
        col15 = torch.arange(15, device=height.device)[:, None] * (sink + 1)
        for plan, ch in zip(su.bins.plans, ctx.chunks):
            C, kk = plan.tiles.shape[0], ch.edge.shape[2]
            where = _tile_index(plan.tiles, g)
            x = (plan.x0 + su.local[0])[..., None]  # (C, P, 1)
            y = (plan.y0 + su.local[1])[..., None]

            def read(t):  # (C, P, kk[, 3]) of a tile-view gradient
                return t[where].reshape(C, P, *t.shape[5:])[:, :, :kk]

            edge = ch.edge.long()
            if g_d is not None:
                wl, wc, wh = (read(g_d) * ch.dist_grad).unbind(0)  # (C, P, kk) each
                vals = torch.stack([wl * x, wl * y, wl, wc * x, wc * y, wc, wh]).view(7, -1)
                acc_edge.index_add_(0, (edge.view(1, -1) + col7).flatten(), vals.flatten())
            if g_bary is None and g_z is None:
                continue
            f = edge // 3
            zero = torch.zeros(f.shape, dtype=height.dtype, device=f.device)
            cols = [zero] * 15
            if g_bary is not None:
                q = read(g_bary) / p_height.index_select(0, f.flatten()).view(*f.shape, 3)
                qb = -q * read(bary_t)
                for k in range(3):
                    cols[4 * k:4 * k + 4] = [q[..., k] * x, q[..., k] * y, q[..., k], qb[..., k]]
            if g_z is not None:
                w = read(g_z)
                plane = w * (ch.zsrc == 0)
                cols[12:] = [plane * x, plane * y, plane]
                corner = z_arg[f, (ch.zsrc.long() - 1).clamp_min(0)]
                acc_corner.index_add_(0, (f * 3 + corner).flatten(), (w * (ch.zsrc > 0)).flatten())
            vals = torch.stack(cols).view(15, -1)
            acc_face.index_add_(0, (f.view(1, -1) + col15).flatten(), vals.flatten())
        acc_edge = acc_edge.view(7, sink + 1, 3)[:, :sink]  # (7, B F, 3 edges)
        acc_face = acc_face.view(15, sink + 1)[:, :sink]
        shape = (B, F, 3)
        gl = acc_face[:12].view(3, 4, sink).permute(2, 0, 1)  # (B F, 3 edges, 4)
        g_line = (acc_edge[0:3].permute(1, 2, 0) + gl[..., :3]).reshape(shape + (3,))
        g_along = acc_edge[3:6].permute(1, 2, 0).reshape(shape + (3,))
        g_half = acc_edge[6].reshape(shape)
        g_height = gl[..., 3].reshape(shape)
        g_depth = acc_face[12:].t().reshape(shape)
        g_corner = acc_corner.view(sink + 1, 3)[:sink].reshape(shape)
        return g_line, g_along, g_half, g_height, g_depth, g_corner, None, None


def rasterize(verts: Tensor, faces: Tensor,
              settings: RasterSettings = RasterSettings()) -> Fragments:
    """The ``K`` first candidate faces of every pixel (tile-binned; see the module doc).

    Args:
        verts: ``(B, V, 3)`` projected vertices ``[x, y, depth]`` in NDC (x right, y
            down, smaller depth nearer), float32 or float64.
        faces: ``(F, 3)`` long vertex indices shared by the batch, any winding.
        settings: a :class:`RasterSettings`.

    Returns:
        :class:`Fragments` of ``(B, H, W, K)`` tensors; ``bary``, ``zbuf`` and ``dists``
        are differentiable with respect to ``verts``.
    """
    faces = _check(verts, faces)
    t = face_tables(verts, faces, settings.cull_backfaces)
    return Fragments(*_Rasterize.apply(t.line, t.along, t.half, t.height, t.depth,
                                       t.corner_depth, t, _grid(verts, faces, settings)))
