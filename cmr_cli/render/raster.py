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
   barycentrics and depths; :func:`rasterize_silhouette` instead multiplies the soft
   silhouette's factors over every face within the blur radius, keeping one value per
   pixel. Either way the cost grows with the pixels times the faces listed in their
   tiles, not with ``H * W * F``.
4. *Backward* (analytic, in the same chunks): the gradient of a value with respect to
   its face's affine coefficients is ``dvalue * [x, y, 1]``, summed per face with one
   flat ``index_add_`` per chunk; autograd carries it from the tables to the vertices.
   The fused silhouette keeps, per (pixel, candidate), ``1 - q`` and which edge is
   nearest (two bools), and recomputes the line distances and positions along the edges
   from the candidates' coefficients rather than storing them.

Face selection is not differentiable; ``bary``, ``zbuf`` and ``dists`` of the kept
faces are, with respect to the vertices. Each call synchronises with the device three
times, to size buffers: for the number of (face, tile row) and of (tile, face) pairs and
for the per-tile counts (one small transfer each); the chunk plan made from those counts
goes back as one small list. Nothing else crosses between host and device, and there are
no per-pixel loops.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["RasterSettings", "Fragments", "FaceTables", "face_tables", "rasterize",
           "rasterize_dense", "rasterize_silhouette", "pixel_centres"]

# Line offset of the padding face that fills short candidate lists (every pixel is far
# outside it).
_FAR = 1.0e4


@dataclass(frozen=True)
class RasterSettings:
    """How to rasterise.

    Attributes:
        image_size: ``(H, W)``, or one int for a square image.
        faces_per_pixel: ``K``, the candidate faces kept per pixel.
        sigma: sharpness of the soft silhouette in squared NDC distance (PyTorch3D's
            unit; SoftRas uses 1e-5).
        eps: faces whose soft-silhouette weight ``sigmoid(-d / sigma)`` is below ``eps``
            everywhere may be skipped; sets the default :attr:`radius`.
        blur_radius: the candidate radius ``r`` in NDC (a distance, not squared);
            ``None`` gives ``sqrt(ln(1 / eps - 1) * sigma)``, ``0`` a hard rasteriser.
        tile_size: side in pixels of the square tiles faces are binned into.
        chunk_size: about how many (pixel, face) pairs one step evaluates; ``None``
            picks ``2 ** 17`` on CPU (cache sized) and ``2 ** 22`` on other devices.
        cull_backfaces: skip faces turned away from the camera (needs consistent
            outward winding; the default is two-sided).
    """

    image_size: int | tuple[int, int] = 64
    faces_per_pixel: int = 8
    sigma: float = 1e-4
    eps: float = 1e-4
    blur_radius: float | None = None
    tile_size: int = 4
    chunk_size: int | None = None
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
        if self.tile_size < 1 or (self.chunk_size is not None and self.chunk_size < 1):
            raise ValueError("tile_size and chunk_size must be >= 1")

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        s = self.image_size
        return (int(s), int(s)) if isinstance(s, int) else (int(s[0]), int(s[1]))

    @property
    def radius(self) -> float:
        """The candidate radius ``r`` in NDC units."""
        if self.blur_radius is not None:
            return float(self.blur_radius)
        return math.sqrt(math.log(1.0 / self.eps - 1.0) * self.sigma)


class Fragments(NamedTuple):
    """The ``K`` first candidate faces of every pixel (covering faces front to back, then
    the others closest first; see the module doc).

    Attributes:
        pix_to_face: ``(B, H, W, K)`` long index into the shared ``(F, 3)`` face list
            (not offset by the batch index), ``-1`` where empty.
        bary: ``(B, H, W, K, 3)`` barycentric coordinates of the pixel centre in the
            face's plane (they sum to 1 and some are negative outside the face);
            ``-1`` where empty.
        zbuf: ``(B, H, W, K)`` depth: the face's plane at the pixel centre, clamped to
            the face's depth range; ``-1`` where empty.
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
            face's side whatever its winding.
        along: ``(B, F, 3, 3)`` position along edge ``k``, 0 at its midpoint.
        half: ``(B, F, 3)`` half the length of edge ``k``.
        height: ``(B, F, 3)`` distance from corner ``k`` to edge ``k``'s line (so the
            barycentric coordinate ``k`` is ``line_k / height_k``).
        depth: ``(B, F, 3)`` depth of the face's plane.
        corner_depth: ``(B, F, 3)`` depth of the corners.
        bevel: ``(B, F, 3, 3)`` (no gradient) signed distance to the line through corner
            ``k`` normal to its outward bisector, positive on the face's side.
        keep: ``(B, F)`` bool, False for degenerate and culled faces.
        bbox: ``(B, F, 4)`` ``[xmin, xmax, ymin, ymax]`` of the projected face.
    """

    line: Tensor
    along: Tensor
    half: Tensor
    height: Tensor
    depth: Tensor
    corner_depth: Tensor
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


class _Grid(NamedTuple):
    """Sizes of one call: batch, faces, image, tile side, tiles down and across, ``K``,
    blur radius and (pixel, face) pairs per chunk."""

    B: int
    F: int
    H: int
    W: int
    T: int
    ty: int
    tx: int
    K: int
    r: float
    chunk: int

    @property
    def tiles(self) -> int:
        return self.B * self.ty * self.tx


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
    """List every kept face in the tiles its blur region may reach (module doc, step 2).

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
    key, order = torch.sort(key, stable=True)  # int32 sorts about twice as fast as int64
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


class _Setup(NamedTuple):
    """What every chunk of one call reads.

    ``bins``; ``coef (10, B F + 1, 3)``: coefficients of the bevels (3), line distances
    (3), positions along the edges (3) and depth; ``sizes (8, B F + 1)``: half lengths
    (3), heights (3), lowest and highest corner depth; row ``B F`` is the padding face;
    ``local (3, T * T)``: pixel offsets ``[dx; dy; 1]`` from a tile's first pixel.
    """

    bins: _Bins
    coef: Tensor
    sizes: Tensor
    local: Tensor


def _setup(t: FaceTables, g: _Grid) -> _Setup:
    pad_line = _padded(t.line, 0.0)
    pad_line[-1, :, 2] = -_FAR
    coef = torch.cat([_padded(t.bevel, 0.0), pad_line, _padded(t.along, 0.0),
                      _padded(t.depth, 0.0)[:, None]], dim=1).transpose(0, 1).contiguous()
    zc = _padded(t.corner_depth, 0.0)
    sizes = torch.cat([_padded(t.half, 0.0), _padded(t.height, 1.0),
                       zc.amin(1, keepdim=True), zc.amax(1, keepdim=True)], dim=1).t().contiguous()
    p = torch.arange(g.T * g.T, device=coef.device).to(coef.dtype)
    local = torch.stack([p.remainder(g.T) * (2.0 / g.W), (p // g.T) * (2.0 / g.H),
                         torch.ones_like(p)])
    return _Setup(_bin_faces(t, g), coef, sizes, local)


def _affine_lhs(su: _Setup, plan: _Plan, channels: slice) -> Tensor:
    """The coefficients ``coef[channels]`` of the plan's candidates in tile-local
    coordinates: ``(n_channels, C, M, 3)``, for :func:`_affine`."""
    C, M = plan.cand.shape
    cf = su.coef[channels].index_select(1, plan.cand.flatten()).view(-1, C, M, 3)
    a, b = cf[..., 0], cf[..., 1]
    base = torch.addcmul(torch.addcmul(cf[..., 2], a, plan.x0), b, plan.y0)
    return torch.stack([a, b, base], dim=-1)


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


_POOL: dict = {}  # {"pid", "size", "pool"}: single-threaded helper threads, made on first use
MAX_SPLIT = 8
"""Most threads one call shares its chunks between (see :func:`_map_chunks`)."""


_POOL_LOCK = threading.Lock()


def _helpers(n: int):
    """A pool of at least ``n`` helper threads that run one-threaded torch ops (made
    again in a forked child, where the parent's threads do not exist). A smaller pool is
    replaced, not shut down: another thread may still be submitting to it."""
    import os

    with _POOL_LOCK:
        if _POOL.get("pid") != os.getpid() or _POOL["size"] < n:
            from concurrent.futures import ThreadPoolExecutor

            _POOL.update(pid=os.getpid(), size=n, pool=ThreadPoolExecutor(
                n, thread_name_prefix="cmr-raster", initializer=torch.set_num_threads, initargs=(1,)))
        return _POOL["pool"]


def _split(n_items: int, device: torch.device) -> int:
    """How many threads :func:`_map_chunks` shares ``n_items`` items between (1: a plain
    loop)."""
    if device.type != "cpu" or torch.is_inference_mode_enabled():
        return 1
    return max(1, min(torch.get_num_threads(), MAX_SPLIT, n_items))


def _map_chunks(fn, items: list, device: torch.device) -> list:
    """``[fn(item) for item in items]``, on the CPU shared between ``n`` threads that run
    one-threaded ops, ``n`` = torch's intra-op threads (at most :data:`MAX_SPLIT`).

    A chunk's work is dozens of small ops that OpenMP barely spreads over two cores (the
    fused silhouette gained ~30% from a second thread); whole chunks per thread use them
    fully. Item ``i`` goes to thread ``i % n`` (the chunks come longest lists first and
    hold similar amounts of work), every op of a chunk runs on one thread, so results do
    not depend on timing (but sums over chunks, as in the silhouette's backward pass, do
    depend on ``n``: a bit-exact rerun needs the same thread count). ``fn`` must write only
    to its own items' outputs. One thread, CUDA, a single item, or inference mode: a plain
    loop.
    """
    n = _split(len(items), device)
    if n < 2:
        return [fn(it) for it in items]
    pool = _helpers(n - 1)
    grad = torch.is_grad_enabled()  # thread-local: carry the caller's mode to the helpers

    def run(k):
        with torch.set_grad_enabled(grad):
            return [fn(it) for it in items[k::n]]

    futures = [pool.submit(run, k) for k in range(1, n)]
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        parts = [[fn(it) for it in items[0::n]]]
    finally:
        # Wait for every helper before restoring the thread count: a helper thread's
        # start-up set_num_threads(1) also sets the default that new threads start from.
        done = [f.exception() is None for f in futures]
        torch.set_num_threads(threads)
    if not all(done):
        raise next(f.exception() for f in futures if f.exception() is not None)
    parts += [f.result() for f in futures]
    out = [None] * len(items)
    for k, part in enumerate(parts):
        out[k::n] = part
    return out


class _Rasterize(torch.autograd.Function):
    """Selection and values in ``forward``; the analytic gradient in ``backward``."""

    @staticmethod
    def forward(ctx, line, along, half, height, depth, corner_depth, tables: FaceTables,
                g: _Grid):
        B, F, K, P = g.B, g.F, g.K, g.T * g.T
        dev, dt = line.device, line.dtype
        su = _setup(tables, g)
        sink = B * F
        shape = (B, g.ty * g.T, g.tx * g.T, K)
        pix_to_face = torch.empty(shape, dtype=torch.long, device=dev)
        zbuf = torch.empty(shape, dtype=dt, device=dev)
        dists = torch.empty(shape, dtype=dt, device=dev)
        bary = torch.empty(shape + (3,), dtype=dt, device=dev)
        bufs = [_tile_view(buf, g) for buf in (pix_to_face, zbuf, dists, bary)]
        empty = _tile_index(su.bins.empty, g)
        for buf in bufs:
            buf.index_put_(empty, buf.new_tensor(-1))
        def chunk(plan: _Plan) -> _Chunk:
            C, M = plan.cand.shape
            vals = _affine(su, _affine_lhs(su, plan, slice(0, 10)))  # (10, C, M, P)
            line_min = vals[3:6].amin(0)
            key = _order_key(line_min, torch.minimum(vals[0:3].amin(0), line_min), vals[9],
                             torch.arange(M, device=dev)[:, None], g.r)
            kk = min(K, M)
            if kk == 1:  # keys are unique (they end in the candidate's index); min is faster
                kz, ki = key.min(1, keepdim=True)  # (C, 1, P)
            else:
                kz, ki = key.topk(kk, dim=1, largest=False, sorted=True)  # (C, kk, P)
            hit = kz < _INVALID // 2
            f = torch.where(hit, plan.cand.gather(1, ki.view(C, kk * P)).view(C, kk, P), sink)
            got = vals[3:10].gather(2, ki[None].expand(7, C, kk, P))  # (7, C, kk, P)
            sz = su.sizes.index_select(1, f.flatten()).view(8, C, kk, P)
            l, c, zp = got[0:3], got[3:6], got[6]
            dk, s, ex, onehot = _segments(l, c, sz[0:3])
            ds = 2 * s * hit
            grad = torch.stack([ds * (onehot * l).sum(0), ds * (onehot * ex * c.sign()).sum(0),
                                -ds * (onehot * ex).sum(0)])
            zk = torch.minimum(torch.maximum(zp, sz[6]), sz[7])
            outs = [torch.where(hit, f - (plan.tiles // (g.ty * g.tx) * F)[:, None, None], -1),
                    torch.where(hit, zk, -1.0), torch.where(hit, dk, -1.0),
                    torch.where(hit, l / sz[3:6], -1.0)]
            where = _tile_index(plan.tiles, g)
            for buf, out in zip(bufs, outs):  # ([3,] C, kk, P) -> (C, T, T, K[, 3])
                out = out.transpose(1, 2) if out.dim() == 3 else out.permute(1, 3, 2, 0)
                if kk < K:
                    pad = (0, K - kk) if out.dim() == 3 else (0, 0, 0, K - kk)
                    out = torch.nn.functional.pad(out, pad, value=-1)
                buf.index_put_(where, out.reshape(C, g.T, g.T, *out.shape[2:]))
            zsrc = (zp < sz[6]).to(torch.int8) + 2 * (zp > sz[7]).to(torch.int8)
            edge = f * 3 + (onehot[1] + 2 * onehot[2]).long()
            return _Chunk(edge.int().transpose(1, 2).contiguous(), grad.transpose(2, 3).contiguous(),
                          zsrc.transpose(1, 2).contiguous())

        saved = _map_chunks(chunk, su.bins.plans, dev)  # each chunk writes its own tiles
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
    def forward(ctx, line, along, half, tables: FaceTables, g: _Grid, sigma: float):
        su = _setup(tables, g)
        cut = _below(-(g.r * g.r), line.dtype)  # -d > cut is d <= r ** 2
        alpha = line.new_zeros(g.B, g.ty * g.T, g.tx * g.T)
        alpha_t = _tile_view(alpha, g)
        def chunk(plan: _Plan):
            C, M = plan.cand.shape
            lhs = _affine_lhs(su, plan, slice(3, 9))  # line distances, positions along
            h = su.sizes[:3].index_select(1, plan.cand.flatten()).view(3, C, M, 1)
            vals = _affine(su, lhs)  # (6, C, M, P)
            l, c = vals[:3], vals[3:]
            ex = c.abs_().sub_(h).clamp_min_(0)
            dmin, first, third = _nearest3(ex.mul_(ex).addcmul_(l, l))  # to the nearest edge
            inside = l.amin(0)  # its sign is the sign of -d
            one_minus_q = _fill_probability(dmin, inside, sigma, cut)
            alpha_t.index_put_(_tile_index(plan.tiles, g),
                               (1 - torch.sub(1, one_minus_q).prod(1)).view(C, g.T, g.T))
            return _Kept(lhs, h, one_minus_q.copysign_(inside), first, third)

        kept = _map_chunks(chunk, su.bins.plans, line.device)  # each chunk writes its own tiles
        ctx.g, ctx.sigma, ctx.su, ctx.kept = g, sigma, su, kept
        ctx.save_for_backward(alpha)
        return alpha[:, :g.H, :g.W]

    @staticmethod
    def backward(ctx, g_alpha):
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

        _map_chunks(chunk, [(i, p, k) for i, (p, k) in enumerate(zip(su.bins.plans, ctx.kept))], alpha.device)
        acc = accs[0]
        for other in accs[1:]:
            acc += other
        acc = acc.view(7, sink + 1, 3)[:, :sink].permute(1, 2, 0)  # (B F, 3 edges, 7)
        shape = (g.B, g.F, 3)
        return (acc[..., :3].reshape(shape + (3,)), acc[..., 3:6].reshape(shape + (3,)),
                acc[..., 6].reshape(shape), None, None, None)


def _grid(verts: Tensor, faces: Tensor, s: RasterSettings) -> _Grid:
    H, W = s.size
    T = s.tile_size
    chunk = s.chunk_size or (1 << 17 if verts.device.type == "cpu" else 1 << 22)
    return _Grid(verts.shape[0], faces.shape[0], H, W, T, -(-H // T), -(-W // T),
                 s.faces_per_pixel, s.radius, chunk)


def _check(verts: Tensor, faces: Tensor) -> Tensor:
    if verts.dim() != 3 or verts.shape[-1] != 3:
        raise ValueError(f"verts must be (B, V, 3), got {tuple(verts.shape)}")
    if faces.dim() != 2 or faces.shape[-1] != 3 or faces.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"faces must be an integer (F, 3) tensor, got {tuple(faces.shape)} "
                         f"{faces.dtype}")
    return faces.long().to(verts.device)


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
                                 float(settings.sigma))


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
