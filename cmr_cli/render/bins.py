"""Binning faces into tiles, the chunk plans, and evaluating the per-face affine functions
over a chunk's tiles (the module doc of :mod:`cmr_cli.render.raster`, steps 2 and 3), for
the rasteriser (:mod:`cmr_cli.render.raster`) and the fused silhouette
(:mod:`cmr_cli.render.silhouette`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .settings import FaceTables, _Grid
from .tables import _INDEX_BITS
from .threads import _split


# Line offset of the padding face that fills short candidate lists (every pixel is far
# outside it).
_FAR = 1.0e4


class _Plan(NamedTuple):
    """One chunk of tiles: ``tiles (C,)``, their candidates ``cand (C, M)`` (flat face
    index ``b * F + f``, the padding face ``B * F`` past a tile's list) and the NDC centre
    ``x0``, ``y0`` ``(C, 1)`` of each tile's first pixel."""

    tiles: Tensor
    cand: Tensor
    x0: Tensor
    y0: Tensor


class _Bins(NamedTuple):
    """The chunks of one call (longest candidate lists first) and ``empty (E,)``, the
    tiles no face reaches."""

    plans: list
    empty: Tensor


def _bin_faces(t: FaceTables, g: _Grid) -> _Bins:
    """List every kept face in the tiles its blur region may reach (:mod:`cmr_cli.render.raster`, step 2).

    For each face and each tile row of its grown bounding box, the separating-axis test
    of a tile's pixel centres against the region's six lines is linear in the tile
    column, so the passing tiles of the row form an interval, found without visiting the
    tiles (rounded outwards: a superset is harmless, the pixel test decides).
    """
    B, F, H, W, T = g.B, g.F, g.H, g.W, g.T
    dev, dt = t.line.device, t.line.dtype
    grow = g.r * math.sqrt(2.0)  # the bevelled region reaches r * sqrt(2) past the corners
    xmin, xmax, ymin, ymax = t.bbox.unbind(-1)
    j0 = torch.ceil((xmin - grow + 1) * (W / 2) - 0.5).clamp_min(0)
    j1 = torch.floor((xmax + grow + 1) * (W / 2) - 0.5).clamp_max(W - 1)
    i0 = torch.ceil((ymin - grow + 1) * (H / 2) - 0.5).clamp_min(0)
    i1 = torch.floor((ymax + grow + 1) * (H / 2) - 0.5).clamp_max(H - 1)
    ok = t.keep & (j0 <= j1) & (i0 <= i1) & torch.isfinite(xmin + xmax + ymin + ymax)
    j0, j1, i0, i1 = (torch.where(ok, q, 0).long().flatten() for q in (j0, j1, i0, i1))
    ny = torch.where(ok.flatten(), i1 // T - i0 // T + 1, 0)
    rows = int(ny.sum())  # host sync 1: the number of (face, tile row) pairs
    face = torch.repeat_interleave(torch.arange(B * F, device=dev), ny, output_size=rows)
    ty = (i0 // T).index_select(0, face) + torch.arange(rows, device=dev) - (
        torch.cumsum(ny, 0) - ny).index_select(0, face)
    # The six lines in tile units: the largest value over a tile's pixel centres is
    # a' tx + b' ty + c', and the tile passes when it is >= -r for all six.
    ln = torch.cat([t.line.detach(), t.bevel], dim=2).reshape(B * F, 6, 3)
    hx, hy = (T - 1) / W, (T - 1) / H  # half extent of a tile's pixel centres
    a, b = ln[..., 0], ln[..., 1]
    c = ln[..., 2] + a * (hx + 1.0 / W - 1) + b * (hy + 1.0 / H - 1) + a.abs() * hx + b.abs() * hy
    a_t = (a * (2.0 * T / W)).index_select(0, face)  # (rows, 6)
    need = (-g.r - c.index_select(0, face) - (b * (2.0 * T / H)).index_select(0, face)
            * ty[:, None].to(dt))  # a' tx >= need
    bound = need / a_t
    slack = 1e-4  # tile units, against rounding
    lo = torch.where(a_t > 0, torch.ceil(bound - slack), -math.inf).amax(1)
    hi = torch.where(a_t < 0, torch.floor(bound + slack), math.inf).amin(1)
    flat = (a_t == 0) & (need > 1e-6)  # a line parallel to the row that misses it
    lo = torch.maximum(lo, (j0 // T).index_select(0, face).to(dt))
    hi = torch.minimum(hi, (j1 // T).index_select(0, face).to(dt))
    n = torch.where(flat.any(1), 0, (hi - lo + 1).clamp_min(0)).long()
    total = int(n.sum())  # host sync 2: the number of (tile, face) pairs
    pair_row = torch.repeat_interleave(torch.arange(rows, device=dev), n, output_size=total)
    # A pair's tile is its row's first tile plus its rank within the row.
    first = (face // F) * (g.ty * g.tx) + ty * g.tx + lo.long() - (torch.cumsum(n, 0) - n)
    key = (first.index_select(0, pair_row) + torch.arange(total, device=dev)).int()
    key, order = torch.sort(key, stable=True)  # int32 sorts faster than int64
    face = face.index_select(0, pair_row.index_select(0, order))
    count = torch.bincount(key, minlength=g.tiles)
    start = torch.cumsum(count, 0) - count
    tile_order = torch.argsort(count, descending=True, stable=True)
    count, start = count.index_select(0, tile_order), start.index_select(0, tile_order)
    counts = count.tolist()  # host sync 3: candidates per tile, to plan the chunks
    local_tile = tile_order % (g.ty * g.tx)
    x0 = ((local_tile % g.tx * T).to(dt) + 0.5) * (2.0 / W) - 1
    y0 = ((local_tile // g.tx * T).to(dt) + 0.5) * (2.0 / H) - 1
    # Chunks: runs of tiles (longest lists first), each padded to its first tile's list.
    if counts and counts[0] >= 1 << _INDEX_BITS:
        raise ValueError(f"{counts[0]} faces reach one tile; use a smaller tile_size")
    chunks = _plan_chunks(counts, T * T, g.chunk, _split(len(counts), dev))  # (tiles C, list length M)
    tiles = [C for C, _ in chunks]
    i = sum(tiles)
    if not chunks:
        return _Bins([], tile_order)
    # Every chunk's candidate table at once, flat (tile by tile, M slots each), then split.
    sizes = [C * M for C, M in chunks]
    width = torch.tensor([M for C, M in chunks for _ in range(C)], device=dev)  # (i,) slots per tile
    tile = torch.repeat_interleave(torch.arange(i, device=dev), width, output_size=sum(sizes))
    col = torch.arange(tile.shape[0], device=dev) - (torch.cumsum(width, 0) - width).index_select(0, tile)
    slot = (start.index_select(0, tile) + col).clamp_max_(total - 1)
    cand = torch.where(col < count.index_select(0, tile), face.index_select(0, slot), B * F)
    plans = [_Plan(t, c.view(C, M), x, y) for t, c, x, y, (C, M) in zip(
        tile_order[:i].split(tiles), cand.split(sizes), x0[:i, None].split(tiles),
        y0[:i, None].split(tiles), chunks)]
    return _Bins(plans, tile_order[i:])


def _plan_chunks(counts: list, P: int, chunk: int, threads: int) -> list:
    """``[(C, M), ...]``: runs of ``C`` tiles from the start of ``counts`` (list lengths,
    longest first), each padded to its first tile's ``M`` and holding at most about
    ``chunk`` (pixel, face) pairs, up to the first empty tile. With several threads the
    chunk size shrinks a little (at most 10 tries, 4% each) until the number of chunks is
    a multiple of ``threads``, so that the threads of :func:`_map_chunks` get equal
    shares."""
    filled = next((k for k, c in enumerate(counts) if c <= 0), len(counts))

    def plan(per_chunk):
        out, i = [], 0
        while i < filled:
            C = min(max(1, per_chunk // (P * counts[i])), filled - i)
            out.append((C, counts[i]))
            i += C
        return out

    best = plan(chunk)
    size = chunk
    for _ in range(10 if threads > 1 and len(best) % threads else 0):
        size = int(size * 0.96)
        got = plan(size)
        if len(got) % threads == 0:
            return got
    return best


def _padded(t: Tensor, fill: float) -> Tensor:
    """``(B * F + 1, ...)``: ``t (B, F, ...)`` flattened, detached, plus one padding row."""
    flat = t.detach().reshape((-1,) + t.shape[2:])
    return torch.cat([flat, flat.new_full((1,) + flat.shape[1:], fill)])


class _Setup(NamedTuple):
    """What every chunk of one call reads.

    ``bins``; ``coef (10, B F + 1, 3)``: coefficients of the bevels (3), line distances
    (3), positions along the edges (3) and depth; ``sizes (8, B F + 1)``: half lengths
    (3), heights (3), lowest and highest corner depth; row ``B F`` is the padding face;
    ``local (3, T * T)``: pixel offsets ``[dx; dy; 1]`` from a tile's first pixel;
    ``rows (B F + 1, 30)``: ``coef`` face by face (channel, then coefficient), and
    ``bevel_depth (B F + 1, 12)``: its bevels and depth, to gather a few faces' coefficients.
    """

    bins: _Bins
    coef: Tensor
    sizes: Tensor
    local: Tensor
    rows: Tensor
    bevel_depth: Tensor


def _setup(t: FaceTables, g: _Grid) -> _Setup:
    n = g.B * g.F
    # Face by face (channel, coefficient), written in place: one buffer instead of a padded
    # copy of every table and their concatenation.
    rows = t.line.new_zeros(n + 1, 10, 3)
    rows[:n, 0:3] = t.bevel.reshape(n, 3, 3)
    rows[:n, 3:6] = t.line.detach().reshape(n, 3, 3)
    rows[:n, 6:9] = t.along.detach().reshape(n, 3, 3)
    rows[:n, 9] = t.depth.detach().reshape(n, 3)
    rows[n, 3:6, 2] = -_FAR  # the padding face: every pixel is far outside it
    coef = rows.transpose(0, 1).contiguous()
    zc = t.corner_depth.detach().reshape(n, 3)
    sizes = t.line.new_zeros(8, n + 1)
    sizes[0:3, :n] = t.half.detach().reshape(n, 3).t()
    sizes[3:6] = 1.0
    sizes[3:6, :n] = t.height.detach().reshape(n, 3).t()
    sizes[6, :n] = zc.amin(1)
    sizes[7, :n] = zc.amax(1)
    p = torch.arange(g.T * g.T, device=coef.device).to(coef.dtype)
    local = torch.stack([p.remainder(g.T) * (2.0 / g.W), (p // g.T) * (2.0 / g.H),
                         torch.ones_like(p)])
    return _Setup(_bin_faces(t, g), coef, sizes, local, rows.view(n + 1, 30),
                  torch.cat([rows[:, :3], rows[:, 9:]], dim=1).view(n + 1, 12))


def _affine_lhs(su: _Setup, plan: _Plan, channels: slice | list) -> Tensor:
    """The coefficients ``coef[channels]`` of the plan's candidates in tile-local
    coordinates: ``(n_channels, C, M, 3)``, for :func:`_affine`."""
    C, M = plan.cand.shape
    cf = su.coef[channels].index_select(1, plan.cand.flatten()).view(-1, C, M, 3)  # a fresh copy
    cf[..., 2].addcmul_(cf[..., 0], plan.x0).addcmul_(cf[..., 1], plan.y0)  # c + a x0 + b y0
    return cf


def _affine(su: _Setup, lhs: Tensor) -> Tensor:
    """The affine functions with coefficients ``lhs (n, C, M, 3)`` (from
    :func:`_affine_lhs`) at every pixel of their tiles: ``(n, C, M, T * T)``, one matmul."""
    return (lhs.view(-1, 3) @ su.local).view(*lhs.shape[:3], su.local.shape[1])


def _affine_grad(w: Tensor, plan: _Plan, su: _Setup) -> Tensor:
    """Transpose of :func:`_affine`: ``w (n, C, M, T * T)`` to the gradient ``(3, n, C, M)``
    of the coefficient triples ``(a, b, c)`` of ``sum(w * (a x + b y + c))``."""
    n, C, M, P = w.shape
    s = (su.local @ w.reshape(-1, P).t()).view(3, n, C, M)  # sums of w dx, w dy, w
    s[0].addcmul_(plan.x0, s[2])
    s[1].addcmul_(plan.y0, s[2])
    return s


class _Pixels(NamedTuple):
    """The pixels of one chunk's tiles, ``(C * T * T,)`` each, tile by tile: ``flat`` index
    into the tile-padded image ``(B, ty T, tx T)``, and NDC centre ``x``, ``y``."""

    flat: Tensor
    x: Tensor
    y: Tensor


def _chunk_pixels(plan: _Plan, su: _Setup, g: _Grid) -> _Pixels:
    T = g.T
    per_image = g.ty * g.tx
    t = plan.tiles[:, None]
    p = torch.arange(T * T, device=t.device)
    row = t % per_image // g.tx * T + p // T
    col = t % g.tx * T + p % T
    flat = (t // per_image * (g.ty * T) + row) * (g.tx * T) + col
    return _Pixels(flat.view(-1), (plan.x0 + su.local[0]).view(-1), (plan.y0 + su.local[1]).view(-1))


class _Pairs(NamedTuple):
    """The (pixel, candidate) pairs of one chunk that can lie within ``r`` of their face:
    ``flat`` index into ``(C, M, T * T)``, the candidate's ``cm = c * M + m`` and the
    pixel's ``at = c * T * T + p`` within the chunk, each ``(n,)``."""

    flat: Tensor
    cm: Tensor
    at: Tensor


def _pass_bound(g: _Grid) -> float:
    """The smallest line distance a pair may have and still lie within ``r`` of its face:
    ``-r``, a little less against rounding."""
    return -(g.r * (1 + 1e-3))


def _passing_pairs(passing: Tensor, M: int) -> _Pairs:
    """The pairs of ``passing (C, M, T * T)`` (bool, ``line_min >= _pass_bound``): every
    candidate and every pair within ``r`` of its face, 10-22% of a chunk's pairs at
    64 px and ``sigma`` 1e-5."""
    P = passing.shape[-1]
    flat = passing.view(-1).nonzero().squeeze(1)
    cm = flat // P
    return _Pairs(flat, cm, cm // M * P + flat % P)


def _untile(t: Tensor, g: _Grid) -> Tensor:
    """A tile-major ``(B * ty * tx, T, T, ...)`` (rows by flat tile index) in image
    layout ``(B, ty * T, tx * T, ...)`` (a copy)."""
    rest = t.shape[3:]
    return t.view(g.B, g.ty, g.tx, g.T, g.T, *rest).transpose(2, 3).reshape(g.B, g.ty * g.T, g.tx * g.T, *rest)


def _tile_view(t: Tensor, g: _Grid) -> Tensor:
    """An image-layout ``(B, ty * T, tx * T, ...)`` as ``(B, ty, tx, T, T, ...)`` (a view,
    to read and write whole tiles)."""
    return t.view(g.B, g.ty, g.T, g.tx, g.T, *t.shape[3:]).transpose(2, 3)


def _tile_index(tiles: Tensor, g: _Grid) -> tuple[Tensor, Tensor, Tensor]:
    """Batch, tile row and tile column of flat tile indices ``(C,)``."""
    per_image = g.ty * g.tx
    return tiles // per_image, tiles % per_image // g.tx, tiles % g.tx


def _image_grad(t: Tensor | None, g: _Grid) -> Tensor | None:
    """An incoming gradient ``(B, H, W, ...)`` zero padded to whole tiles."""
    if t is None or (g.ty * g.T == g.H and g.tx * g.T == g.W):
        return t
    pad = (0, 0) * (t.dim() - 3) + (0, g.tx * g.T - g.W, 0, g.ty * g.T - g.H)
    return torch.nn.functional.pad(t, pad)
