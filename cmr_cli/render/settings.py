"""Settings and result types of the rasteriser (conventions: :mod:`cmr_cli.render.raster`).

- :class:`RasterSettings`: how to rasterise; :class:`Fragments`: what :func:`rasterize`
  returns; :class:`FaceTables`: what :func:`cmr_cli.render.tables.face_tables` returns.
- ``_Grid``, ``_grid`` and ``_check``: the sizes of one call and the input checks that
  every rasteriser entry point shares.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["RasterSettings", "Fragments", "FaceTables"]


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
    the others closest first; see :mod:`cmr_cli.render.raster`).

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

    The field order differs from PyTorch3D's ``Fragments`` (``pix_to_face, zbuf,
    bary_coords, dists``): here ``bary`` comes before ``zbuf``. Code ported between the
    two should read the fields by name, not unpack them by position.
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
