"""The fused soft silhouette: every face within the blur radius multiplied into one value per
pixel, with selection, in one autograd Function (the module doc of
:mod:`cmr_cli.render.raster`, steps 3 and 4), without materialising fragments.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from . import threads
from .bins import (_affine, _affine_grad, _affine_lhs, _chunk_pixels, _image_grad, _Pairs, _Pixels, _Plan, _setup,
                   _tile_index, _tile_view, _untile)
from .raster import _few_pairs, _fragment_buffers, _front
from .settings import FaceTables, Fragments, RasterSettings, _check, _grid, _Grid
from .tables import _nearest3, _on_nearest, face_tables
from .threads import _split

__all__ = ["rasterize_silhouette", "rasterize_silhouette_front", "SilhouetteFront"]


def _below(value: float, dtype: torch.dtype) -> float:
    """The largest number of ``dtype`` below ``value`` (as ``dtype`` rounds it)."""
    t = torch.tensor(value, dtype=dtype)
    return float(torch.nextafter(t, torch.tensor(-math.inf, dtype=dtype)))


def _fill_probability(dmin: Tensor, inside: Tensor, sigma: float, below_neg_r2: float) -> Tensor:
    """``1 - q = sigmoid(-d / sigma)`` where ``d <= r2``, else exactly 0, from the unsigned
    ``dmin = |d|`` and any ``inside`` that is positive inside the face (``d = -dmin``)
    and negative outside (``d = dmin``); ``below_neg_r2 = _below(-r2, dtype)``, so that
    ``-d > below_neg_r2`` is ``d <= r2`` exactly (also for ``r = 0``: a pixel centre on an
    edge counts)."""
    neg_d = torch.copysign(dmin, inside)
    x = torch.nn.functional.threshold_(neg_d, below_neg_r2, -math.inf).mul_(1 / sigma)
    return torch.sigmoid(x)


class _Dense(NamedTuple):
    """What the backward pass keeps of a chunk evaluated densely (too many of its pairs
    pass for the pair lists to pay, :data:`cmr_cli.render.raster._SPARSE_MAX`): the plan,
    the candidates' coefficients ``lhs (6, C, M, 3)`` (line distances, positions along
    the edges), half lengths ``h (3, C, M, 1)``, ``signed_fill`` (``1 - q`` with the sign of ``-d``) and the
    nearest edge as the two bools of :func:`~cmr_cli.render.tables._nearest3`; the
    backward pass recomputes the distances from the coefficients."""

    plan: _Plan
    lhs: Tensor
    h: Tensor
    signed_fill: Tensor
    first: Tensor
    third: Tensor


def _dense_silhouette(plan: _Plan, su, g: _Grid, lhs: Tensor, l: Tensor, c: Tensor, line_min: Tensor,
                      sigma: float, cut: float, need: bool) -> tuple[Tensor, _Dense | None]:
    """:func:`_chunk_silhouette` for a chunk where many pairs pass: every pair evaluated
    (``c`` is used up); ``lhs`` the coefficients ``l`` and ``c`` came from."""
    C, M = plan.cand.shape
    h = su.sizes[:3].index_select(1, plan.cand.flatten()).view(3, C, M, 1)
    ex = c.abs_().sub_(h).clamp_min_(0)
    dmin, first, third = _nearest3(ex.mul_(ex).addcmul_(l, l))  # to the nearest edge
    one_minus_q = _fill_probability(dmin, line_min, sigma, cut)
    sil = 1 - torch.sub(1, one_minus_q).prod(1)
    if not need:
        return sil, None
    return sil, _Dense(plan, lhs, h, one_minus_q.copysign_(line_min), first, third)


def _dense_backward(k: _Dense, w_pix: Tensor, su, g: _Grid, acc: Tensor, n_edge: int) -> None:
    """Add one densely evaluated chunk's gradient to ``acc`` (the layout of
    :meth:`_SoftSilhouette.backward`); ``w_pix (B, ty, tx, T, T)`` the pixel weights."""
    plan = k.plan
    C, M = plan.cand.shape
    P = g.T * g.T
    vals = _affine(su, k.lhs)
    l, c = vals[:3], vals[3:]
    ex = c.abs().sub_(k.h).clamp_min_(0)
    w = w_pix[_tile_index(plan.tiles, g)].view(C, 1, P) * k.signed_fill
    e = _on_nearest(w, k.first, k.third)  # 2 d loss / d seg_k, (3, C, M, P)
    wts = torch.empty((6, C, M, P), dtype=l.dtype, device=l.device)
    torch.mul(l, e, out=wts[:3])  # d loss / d l_k = 2 l_k d loss / d seg_k
    torch.mul(ex, e, out=wts[3:])  # d loss / d |c_k| = -d loss / d h_k
    wh = wts[3:].sum(-1)
    wts[3:].mul_(c.sign_())
    grads = _affine_grad(wts, plan, su).view(3, 2, 3, C, M).transpose(0, 1)
    vals = torch.cat([grads.reshape(6, 3, C, M), wh.neg_()[None]])  # (7, 3 edges, C, M)
    idx = plan.cand[None] * 3 + torch.arange(3, device=plan.cand.device)[:, None, None]  # (3, C, M)
    col7 = torch.arange(7, device=acc.device)[:, None, None, None] * n_edge
    acc.index_add_(0, (idx[None] + col7).flatten(), vals.flatten())


class _Kept(NamedTuple):
    """What the fused silhouette's backward pass keeps of one chunk: only the ``n``
    (pixel, candidate) pairs that weigh (``1 - q > 0``), each with its one nearest edge.

    ``edge (n,)``: flat index ``face * 3 + k`` of that edge (face ``b * F + f``);
    ``pixel (n,)``: flat index into the tile-padded image ``(B, ty T, tx T)``;
    ``xy (2, n)``: the pixel centre in NDC; ``w (3, n)``: with ``s = (1 - q) sign(-d)``,
    ``s * l_k``, ``s * ex_k * sign(c_k)`` and ``s * ex_k`` (``l_k`` the signed distance to
    the edge's line, ``c_k`` the position along it, ``ex_k = relu(|c_k| - half_k)``)."""

    edge: Tensor
    pixel: Tensor
    xy: Tensor
    w: Tensor


def _chunk_silhouette(plan: _Plan, su, g: _Grid, l: Tensor, c: Tensor, line_min: Tensor, pairs: _Pairs,
                      sigma: float, cut: float, pix: _Pixels | None) -> tuple[Tensor, _Kept | None]:
    """One chunk's silhouette ``(C, T * T)`` and, given the chunk's pixels ``pix``
    (:func:`~cmr_cli.render.bins._chunk_pixels`; None: no backward pass), its
    :class:`_Kept`.

    From the candidates' line distances ``l`` and positions along the edges ``c`` (each
    ``(3, C, M, T * T)``) and ``line_min = l.amin(0)``: only ``pairs``
    (:func:`~cmr_cli.render.bins._passing_pairs`) can lie within ``r`` of their face, so
    the distances, the fill probabilities and the product over each pixel's faces are
    computed on those pairs alone (and the backward pass keeps them all: those that do
    not weigh carry zeros).
    """
    C = plan.cand.shape[0]
    P = g.T * g.T
    pair, cm, at = pairs
    n = pair.numel()
    face = plan.cand.view(-1).index_select(0, cm)
    l_s = l.reshape(3, -1).index_select(1, pair)  # (3, n)
    c_s = c.reshape(3, -1).index_select(1, pair)
    ex = c_s.abs().sub_(su.sizes[:3].index_select(1, face)).clamp_min_(0)
    dmin, first, third = _nearest3(torch.addcmul(ex * ex, l_s, l_s))  # to the nearest edge
    inside = line_min.view(-1).index_select(0, pair)  # its sign is the sign of -d
    fill = _fill_probability(dmin, inside, sigma, cut)  # 1 - q, (n,)
    keep = l.new_ones(C * P).scatter_reduce_(0, at, torch.sub(1, fill), "prod")
    if pix is None:
        return 1 - keep.view(C, P), None
    k = torch.where(third, 2, (~first).long())  # the nearest edge
    flat = k * n + torch.arange(n, device=k.device)
    l_k, c_k, ex_k = (t.view(-1).index_select(0, flat) for t in (l_s, c_s, ex))
    s = fill.copysign_(inside)
    sex = s * ex_k
    xy = torch.stack([pix.x.index_select(0, at), pix.y.index_select(0, at)])
    kept = _Kept(face * 3 + k, pix.flat.index_select(0, at), xy, torch.stack([s * l_k, sex * c_k.sign(), sex]))
    return 1 - keep.view(C, P), kept


class _SoftSilhouette(torch.autograd.Function):
    """The soft silhouette over every face within the blur radius, fused with selection:
    the faces with ``d <= r ** 2`` each leave a pixel empty with probability
    ``q = sigmoid(d / sigma)``, and ``alpha = 1 - prod q``. The forward pass keeps
    :class:`_Kept` (for each pair that can weigh: its nearest edge, pixel and weights)
    or, for a chunk evaluated densely, :class:`_Dense`; the backward pass is one gather
    of the incoming gradient at the kept pairs' pixels and one ``index_add_``, plus the
    dense chunks' recomputation. With ``front`` it also returns the ``K = 1`` fragments of
    :func:`~cmr_cli.render.raster._front_slot`, from the same evaluation."""

    @staticmethod
    def forward(ctx, line, along, half, tables: FaceTables, g: _Grid, sigma: float, front: bool):
        su = _setup(tables, g)
        need = any(ctx.needs_input_grad[:3])
        if front:  # the front fragment as rasterize(..., faces_per_pixel=1) keeps it
            g1 = g._replace(K=1)
            frags = _fragment_buffers(g1, line.dtype, line.device, su.bins.empty)
        cut = _below(-(g.r * g.r), line.dtype)  # -d > cut is d <= r ** 2
        alpha_t = line.new_zeros(g.tiles, g.T * g.T)  # tile-major
        def chunk(plan: _Plan):
            lhs = _affine_lhs(su, plan, slice(3, 9))
            vals = _affine(su, lhs)  # line distances, positions along
            line_min = vals[:3].amin(0)
            pairs = _few_pairs(line_min, g)  # None: every pair, as rasterize does then
            pix = _chunk_pixels(plan, su, g) if pairs is not None and (need or front) else None
            if front:  # as rasterize(..., faces_per_pixel=1) keeps it, from the same values
                _front(su, plan, g1, frags, False, vals, line_min, pairs, pix)  # before vals is used up
            if pairs is None:
                sil, kept = _dense_silhouette(plan, su, g, lhs, vals[:3], vals[3:], line_min, sigma, cut, need)
            else:
                sil, kept = _chunk_silhouette(plan, su, g, vals[:3], vals[3:], line_min, pairs, sigma, cut,
                                              pix if need else None)
            alpha_t.index_copy_(0, plan.tiles, sil)
            return kept

        kept = threads._map_chunks(chunk, su.bins.plans, line.device)  # each chunk writes its own tiles
        dense = [k for k in kept if isinstance(k, _Dense)]
        pairs = [k for k in kept if isinstance(k, _Kept)]
        # One list of pairs, in chunk order (the backward's sums then follow no thread count).
        ctx.kept = _Kept(*(torch.cat(parts, dim=-1) for parts in zip(*pairs))) if pairs else None
        ctx.dense, ctx.su = dense, su
        ctx.g, ctx.sigma = g, sigma
        alpha = _untile(alpha_t.view(g.tiles, g.T, g.T), g)
        ctx.save_for_backward(alpha)
        ctx.set_materialize_grads(False)
        if not front:
            return alpha[:, :g.H, :g.W]
        pix_to_face, zbuf, dists, bary = (_untile(t, g1)[:, :g.H, :g.W] for t in frags)
        ctx.mark_non_differentiable(pix_to_face, bary, zbuf, dists)
        return alpha[:, :g.H, :g.W], pix_to_face, bary, zbuf, dists

    @staticmethod
    def backward(ctx, g_alpha, *_g_front):
        if g_alpha is None:
            return None, None, None, None, None, None, None
        (alpha,) = ctx.saved_tensors
        g, sigma, k = ctx.g, ctx.sigma, ctx.kept
        sink = g.B * g.F
        n_edge = (sink + 1) * 3
        acc = alpha.new_zeros(7 * n_edge)  # per (face, edge): line and along triples, half length
        # d alpha / d d_m = -(1 - alpha) (1 - q_m) / sigma with d_m = sign(d_m) seg_m and
        # seg = l ** 2 + ex ** 2 of the nearest edge, so d loss / d l = 2 l w etc.
        w_pix = _image_grad(g_alpha, g) * (1 - alpha) * (2 / sigma)  # (B, ty T, tx T)
        if k is not None and k.edge.numel():
            w = w_pix.reshape(-1)[k.pixel] * k.w  # (3, n): line, along and half-length weights
            x, y = k.xy
            vals = torch.stack([w[0] * x, w[0] * y, w[0], w[1] * x, w[1] * y, w[1], -w[2]])
            col7 = torch.arange(7, device=alpha.device)[:, None] * n_edge
            acc.index_add_(0, (k.edge[None] + col7).flatten(), vals.flatten())
        if ctx.dense:
            w_img = _tile_view(w_pix, g)
            n = _split(len(ctx.dense), alpha.device)
            # One accumulator per thread of _map_chunks (item i runs on thread i % n), summed
            # in a fixed order (so these sums depend on the thread count).
            accs = [acc] + [alpha.new_zeros(7 * n_edge) for _ in range(n - 1)]
            threads._map_chunks(lambda item: _dense_backward(item[1], w_img, ctx.su, g, accs[item[0] % n], n_edge),
                                list(enumerate(ctx.dense)), alpha.device)
            for other in accs[1:]:
                acc += other
        acc = acc.view(7, sink + 1, 3)[:, :sink].permute(1, 2, 0)  # (B F, 3 edges, 7)
        shape = (g.B, g.F, 3)
        return (acc[..., :3].reshape(shape + (3,)), acc[..., 3:6].reshape(shape + (3,)),
                acc[..., 6].reshape(shape), None, None, None, None)


def rasterize_silhouette(verts: Tensor, faces: Tensor,
                         settings: RasterSettings = RasterSettings()) -> Tensor:
    """Soft silhouette ``1 - prod(1 - sigmoid(-d / sigma))`` over *every* face within the
    blur radius of each pixel (no ``K`` limit), without materialising fragments.

    It matches ``soft_silhouette(rasterize(verts, faces, settings), settings.sigma)`` when
    ``faces_per_pixel`` covers every candidate, except for the bevelled corners' extra
    candidates (``dists > r ** 2``, weight below ``eps``), which it leaves out; it costs
    less than either (no top-``K`` selection, one value kept per pixel; where few pairs
    can lie within the blur radius, only those are evaluated and kept for the backward
    pass, see :mod:`cmr_cli.render.raster`).

    Args:
        verts: ``(B, V, 3)`` projected vertices ``[x, y, depth]`` in NDC.
        faces: ``(F, 3)`` long vertex indices shared by the batch.
        settings: a :class:`RasterSettings` (``faces_per_pixel`` is not used).

    Returns:
        ``(B, H, W)`` silhouette in [0, 1], differentiable with respect to ``verts``.
    """
    faces = _check(verts, faces)
    t = face_tables(verts, faces, settings.cull_backfaces)
    return _SoftSilhouette.apply(t.line, t.along, t.half, t, _grid(verts, faces, settings),
                                 float(settings.sigma), False)


class SilhouetteFront(NamedTuple):
    """What :func:`rasterize_silhouette_front` returns.

    Attributes:
        alpha: ``(B, H, W)`` the soft silhouette of :func:`rasterize_silhouette`,
            differentiable with respect to the vertices.
        front: :class:`Fragments` of ``(B, H, W, 1)`` tensors: every pixel's first
            fragment, equal to ``rasterize(verts, faces, settings)`` with
            ``faces_per_pixel=1`` (the front covering face, else the nearest face within
            the blur radius), not differentiable.
    """

    alpha: Tensor
    front: Fragments


def rasterize_silhouette_front(verts: Tensor, faces: Tensor,
                               settings: RasterSettings = RasterSettings()) -> SilhouetteFront:
    """The soft silhouette of :func:`rasterize_silhouette` and, from the same binning and
    the same per-chunk evaluation, the front fragment of every pixel: what a mask loss
    and a textured render of the same (detached) vertices need, for little more than the
    silhouette's cost.

    Args:
        verts: ``(B, V, 3)`` projected vertices ``[x, y, depth]`` in NDC.
        faces: ``(F, 3)`` long vertex indices shared by the batch.
        settings: a :class:`RasterSettings` (``faces_per_pixel`` is not used: one front
            fragment).

    Returns:
        A :class:`SilhouetteFront`; only ``alpha`` is differentiable (pass the front
        fragments to :func:`~cmr_cli.render.render_textured` for detached vertices).
    """
    faces = _check(verts, faces)
    t = face_tables(verts, faces, settings.cull_backfaces)
    alpha, *front = _SoftSilhouette.apply(t.line, t.along, t.half, t, _grid(verts, faces, settings),
                                          float(settings.sigma), True)
    return SilhouetteFront(alpha, Fragments(*front))
