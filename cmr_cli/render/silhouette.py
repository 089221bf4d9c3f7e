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
from .bins import _affine, _affine_grad, _affine_lhs, _image_grad, _Plan, _setup, _tile_index, _tile_view
from .raster import _fragment_buffers, _slots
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


class _Kept(NamedTuple):
    """What the fused silhouette's backward pass keeps of one chunk ``(C, M, T * T)``:
    the candidates' coefficients ``lhs (6, C, M, 3)`` (line distances, positions along
    the edges) and half lengths ``h (3, C, M, 1)``; ``signed_fill``: ``1 - q`` with the
    sign of ``-d``; the nearest edge as two bools, ``first`` (edge 0 before edge 1) and
    ``third`` (edge 2 nearest), so it need not compute the distances again."""

    lhs: Tensor
    h: Tensor
    signed_fill: Tensor
    first: Tensor
    third: Tensor


class _SoftSilhouette(torch.autograd.Function):
    """The soft silhouette over every face within the blur radius, fused with selection:
    the faces with ``d <= r ** 2`` each leave a pixel empty with probability
    ``q = sigmoid(d / sigma)``, and ``alpha = 1 - prod q``. The forward pass keeps
    :class:`_Kept` (the candidates' coefficients, ``1 - q`` with the sign of ``-d``, the
    nearest edge); the backward pass recomputes the line distances and positions along the
    edges from the coefficients."""

    @staticmethod
    def forward(ctx, line, along, half, tables: FaceTables, g: _Grid, sigma: float, front: bool):
        su = _setup(tables, g)
        if front:  # the front fragment as rasterize(..., faces_per_pixel=1) keeps it
            g1 = g._replace(K=1)
            frags, views = _fragment_buffers(g1, line.dtype, line.device, su.bins.empty)
        cut = _below(-(g.r * g.r), line.dtype)  # -d > cut is d <= r ** 2
        alpha = line.new_zeros(g.B, g.ty * g.T, g.tx * g.T)
        alpha_t = _tile_view(alpha, g)
        def chunk(plan: _Plan):
            C, M = plan.cand.shape
            if front:  # one evaluation of all 10 channels, as the rasteriser's; 3:9 for the silhouette
                lhs = _affine_lhs(su, plan, slice(0, 10))
                vals = _affine(su, lhs)
                _slots(su, plan, vals, g1, views, False)  # before the in-place ops below
                lhs, vals = lhs[3:9], vals[3:9]
            else:
                lhs = _affine_lhs(su, plan, slice(3, 9))  # line distances, positions along
                vals = _affine(su, lhs)  # (6, C, M, P)
            h = su.sizes[:3].index_select(1, plan.cand.flatten()).view(3, C, M, 1)
            l, c = vals[:3], vals[3:]
            ex = c.abs_().sub_(h).clamp_min_(0)
            dmin, first, third = _nearest3(ex.mul_(ex).addcmul_(l, l))  # to the nearest edge
            inside = l.amin(0)  # its sign is the sign of -d
            one_minus_q = _fill_probability(dmin, inside, sigma, cut)
            alpha_t.index_put_(_tile_index(plan.tiles, g),
                               (1 - torch.sub(1, one_minus_q).prod(1)).view(C, g.T, g.T))
            return _Kept(lhs, h, one_minus_q.copysign_(inside), first, third)

        kept = threads._map_chunks(chunk, su.bins.plans, line.device)  # each chunk writes its own tiles
        ctx.g, ctx.sigma, ctx.su, ctx.kept = g, sigma, su, kept
        ctx.save_for_backward(alpha)
        ctx.set_materialize_grads(False)
        if not front:
            return alpha[:, :g.H, :g.W]
        pix_to_face, zbuf, dists, bary = (t[:, :g.H, :g.W] for t in frags)
        ctx.mark_non_differentiable(pix_to_face, bary, zbuf, dists)
        return alpha[:, :g.H, :g.W], pix_to_face, bary, zbuf, dists

    @staticmethod
    def backward(ctx, g_alpha, *_g_front):
        if g_alpha is None:
            return None, None, None, None, None, None, None
        (alpha,) = ctx.saved_tensors
        g, sigma, su = ctx.g, ctx.sigma, ctx.su
        sink, P = g.B * g.F, g.T * g.T
        # d alpha / d d_m = -(1 - alpha) (1 - q_m) / sigma with d_m = sign(d_m) seg_m, and
        # d seg / d l = 2 l etc.; signed_fill is (1 - q_m) sign(-d_m).
        w_pix = _tile_view(_image_grad(g_alpha, g) * (1 - alpha) * (2 / sigma), g)
        n_edge = (sink + 1) * 3
        col7 = torch.arange(7, device=alpha.device)[:, None, None, None] * n_edge
        edges = torch.arange(3, device=alpha.device)[:, None, None]
        n = _split(len(su.bins.plans), alpha.device)
        # One accumulator per thread of _map_chunks (item i runs on thread i % n), summed
        # in a fixed order: per (face, edge) the line and along triples and the half length.
        accs = [alpha.new_zeros(7 * n_edge) for _ in range(n)]

        def chunk(item):
            i, plan, k = item
            acc = accs[i % n]
            C, M = plan.cand.shape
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
            idx = plan.cand[None] * 3 + edges  # (3, C, M)
            acc.index_add_(0, (idx[None] + col7).flatten(), vals.flatten())

        threads._map_chunks(chunk, [(i, p, k) for i, (p, k) in enumerate(zip(su.bins.plans, ctx.kept))], alpha.device)
        acc = accs[0]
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
    less than either (no top-``K`` selection, one value kept per pixel, the backward pass
    recomputes the distances).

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
