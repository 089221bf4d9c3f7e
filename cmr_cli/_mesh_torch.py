"""The torch half of :mod:`cmr_cli.mesh` (import it from there).

Free-vertex expansion, the cotangent :class:`Laplacian` as a sparse autograd operator,
normals and the wrapping UV texture lookup. Conventions are those of :mod:`cmr_cli.mesh`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .mesh import cotangent_entries


def expand_free(free: Tensor, num_indep: int) -> Tensor:
    """All vertices from the free parameterisation.

    Args:
        free: ``(..., num_free, 3)`` vertices ``[independent | left]``.
        num_indep: number of independent vertices (their x is set to 0).

    Returns:
        ``(..., num_indep + 2 * num_sym, 3)``: ``[independent | left | mirrored left]``.
    """
    flip = free.new_tensor([-1.0, 1.0, 1.0])
    zero_x = free.new_tensor([0.0, 1.0, 1.0])
    indep = free[..., :num_indep, :] * zero_x
    left = free[..., num_indep:, :]
    return torch.cat([indep, left, left * flip], dim=-2)


def to_free(verts: Tensor, num_free: int) -> Tensor:
    """The free part ``(..., num_free, 3)`` of symmetric vertices ``(..., V, 3)``."""
    return verts[..., :num_free, :]


class Laplacian(torch.nn.Module):
    """A fixed cotangent Laplacian, built once from rest vertices, usable inside autograd.

    ``forward(verts)`` takes ``(B, V, 3)`` (or ``(V, 3)``) and returns ``L @ verts`` of the
    same shape. The operator is a sparse buffer, so ``.to(device)`` moves it; gradients
    flow to ``verts`` on CPU and CUDA.
    """

    def __init__(self, verts: np.ndarray, faces: np.ndarray):
        super().__init__()
        # :func:`cotangent_laplacian` ``I - D^-1 W`` from the weights' triplets (duplicates
        # summed by ``coalesce``), without SciPy's import (0.2-0.4 s of a fresh process).
        rows, cols, vals = cotangent_entries(verts, faces)
        n = len(verts)
        d = np.bincount(rows, weights=vals, minlength=n)
        d = np.where(np.abs(d) < 1e-12, 1.0, d)
        diag = np.arange(n)
        idx = torch.from_numpy(np.stack([np.r_[diag, rows], np.r_[diag, cols]]).astype(np.int64))
        data = torch.from_numpy(np.r_[np.ones(n), -vals / d[rows]]).float()
        self.register_buffer("L", torch.sparse_coo_tensor(idx, data, (n, n), check_invariants=False).coalesce())

    def forward(self, verts: Tensor) -> Tensor:
        squeeze = verts.dim() == 2
        x = verts[None] if squeeze else verts
        B, V, C = x.shape
        L = self.L if self.L.dtype == x.dtype else self.L.to(x.dtype)
        flat = x.permute(1, 0, 2).reshape(V, B * C)
        out = torch.sparse.mm(L, flat).reshape(V, B, C).permute(1, 0, 2)
        return out[0] if squeeze else out


def smoothness_energy(laplacian: Laplacian, verts: Tensor) -> Tensor:
    """The smoothness loss ``mean_i ||(L V)_i||`` over vertices and the batch (scalar)."""
    return laplacian(verts).norm(dim=-1).mean()


def face_normals(verts: Tensor, faces: Tensor) -> Tensor:
    """Unit face normals ``(B, F, 3)`` of ``verts (B, V, 3)`` and outward ``faces (F, 3)``."""
    v0, v1, v2 = verts[:, faces].unbind(2)  # one gather: one scatter-add in the backward pass
    return F.normalize(torch.cross(v1 - v0, v2 - v0, dim=-1), dim=-1)


def vertex_normals(verts: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals ``(B, V, 3)``."""
    v0, v1, v2 = (verts[:, faces[:, k]] for k in range(3))
    fn = torch.cross(v1 - v0, v2 - v0, dim=-1)
    out = torch.zeros_like(verts)
    for k in range(3):
        out = out.index_add(1, faces[:, k], fn)
    return F.normalize(out, dim=-1)


def sample_uv_texture(texture: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup in a UV texture that wraps around horizontally (the seam).

    Args:
        texture: ``(B, C, H, W)`` UV image; ``u`` runs along W, ``v`` along H, both
            spanning [-1, 1] edge to edge (``align_corners=False``).
        uv: ``(B, N, 2)`` coordinates; ``u`` may lie outside [-1, 1] (it is wrapped, so
            ``u`` and ``u + 2`` read the same texel), ``v`` is clamped to the border.

    Returns:
        ``(B, C, N)`` sampled values, differentiable in ``texture`` and ``uv``.
    """
    B, C, H, W = texture.shape
    u = torch.remainder(uv[..., 0] + 1.0, 2.0) - 1.0
    # One wrapped column on each side so bilinear weights blend across the seam.
    padded = torch.cat([texture[..., -1:], texture, texture[..., :1]], dim=-1)
    grid = torch.stack([u * (W / (W + 2)), uv[..., 1]], dim=-1)[:, None]  # (B, 1, N, 2)
    out = F.grid_sample(padded, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, :, 0]
