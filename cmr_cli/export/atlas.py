"""UV atlas (xatlas) and texture baking from the spherical UV image.

The network predicts a texture as a UV image ``(3, Huv, Wuv)`` (``128 x 256``) in the
release's spherical map (:func:`cmr_cli.mesh.sphere_uv`): each face carries per-corner
sphere UVs ``(F, 3, 2)`` in ``[-1, 1]`` whose ``u`` runs past 1 on faces that cross the
seam, and the lookup wraps around horizontally (:func:`cmr_cli.mesh.sample_uv_texture`).
Exporting those UVs as they are makes viewers smear the seam (and the poles); instead
:func:`bake_atlas` gives the mesh a proper atlas (xatlas charts) and bakes the texture
into it:

1. :func:`compute_atlas` -- xatlas charts, packed with a few texels of padding;
2. :func:`rasterize_atlas` -- every atlas texel whose centre is inside a chart triangle
   (or within ``gutter`` texels outside a chart's border, so bilinear filtering there
   reads the continuation of the surface) gets that triangle and its barycentric
   coordinates -- a vectorised scanline rasteriser: all (triangle, row) spans are solved
   and expanded at once with numpy, no per-triangle loop;
3. the corners' sphere UVs are interpolated with those barycentrics and the UV image is
   sampled bilinearly, wrapping in ``u`` and clamping in ``v`` (exactly the model's
   lookup, :func:`sample_spherical_image`);
4. every texel left empty takes the colour of the nearest baked texel, so mip-mapping
   and bilinear filtering never pull in a background colour (no dark seams).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from ..errors import CmrError
from .textured import TexturedMesh

__all__ = ["Atlas", "compute_atlas", "rasterize_atlas", "sample_spherical_image", "bake_texture",
           "bake_atlas", "uv_image_to_hwc", "MIN_ATLAS_SIZE", "MAX_ATLAS_SIZE", "check_atlas_size", "auto_atlas_size"]

#: The atlas sides ``--atlas-size`` accepts (besides 0, automatic).
MIN_ATLAS_SIZE, MAX_ATLAS_SIZE = 16, 8192


def check_atlas_size(atlas_size: int, zero: str = "") -> None:
    """Refuse (one-line CmrError) an ``--atlas-size`` other than 0 (automatic) or
    :data:`MIN_ATLAS_SIZE` .. :data:`MAX_ATLAS_SIZE`; ``zero`` (e.g. ``" (0: ...)"``) follows
    the range in the message, to say what 0 means."""
    if atlas_size != 0 and not MIN_ATLAS_SIZE <= atlas_size <= MAX_ATLAS_SIZE:
        raise CmrError(f"--atlas-size must be between {MIN_ATLAS_SIZE} and {MAX_ATLAS_SIZE}{zero}, got {atlas_size}")


def auto_atlas_size(uv_width: int) -> int:
    """The atlas side ``--atlas-size 0`` picks for a model whose UV image is ``uv_width``
    texels wide: four atlas texels per UV texel along the width, between 256 and 1024
    (256 for the CPU preset's 32 x 64 texture, 1024 for the release's 128 x 256): the bake
    and the PNG cost grow with its area."""
    return int(min(1024, max(256, 4 * int(uv_width))))


@dataclass(frozen=True)
class Atlas:
    """An xatlas parameterisation of a mesh ``(verts (V, 3), faces (F, 3))``.

    Attributes:
        vmapping: ``(V', )`` int64 original vertex of each atlas vertex.
        faces: ``(F, 3)`` int64 faces over the atlas vertices, same order and corner order
            as the input faces (``vmapping[faces] == input faces``).
        uv: ``(V', 2)`` float64 in [0, 1], *image* convention: ``(u, v) = (x / W, y / H)``
            with ``y`` down from the top row.
        chart_count: number of charts.
    """

    vmapping: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    chart_count: int


def compute_atlas(verts: np.ndarray, faces: np.ndarray, atlas_size: int = 1024,
                  padding: int = 4, *, pack_resolution: int | None = 512,
                  chart_iterations: int = 0) -> Atlas:
    """Charts and packs ``verts (V, 3), faces (F, 3)`` with xatlas for an
    ``atlas_size`` square texture with about ``padding`` texels between charts.

    Args:
        pack_resolution: xatlas packs at this resolution (padding scaled to match) and
            the normalised UVs are used at ``atlas_size``: packing at 512 is faster than at
            1024 (``benchmarks/README.md``) and fills the square as well. ``None``: pack at
            ``atlas_size``.
        chart_iterations: xatlas ``ChartOptions.max_iterations``; 0 (xatlas's fastest)
            gives fewer, larger charts on these smooth blobs -- more texels per unit area
            than xatlas's default of 1, with the same stretch.

    The atlas depends on the geometry only through chart shapes, so one atlas computed
    on a template (e.g. the mean shape) may be reused for meshes of the same topology
    (:func:`bake_atlas` ``atlas=``), at the cost of some texel stretch.
    """
    import xatlas

    v = np.ascontiguousarray(verts, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.uint32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"need verts (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("verts contain NaN or infinite values")
    # xatlas works in absolute units (it fails on very small meshes): chart a copy scaled
    # to a unit bounding box (UVs are normalised, so the scale does not matter).
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = (v - (lo + hi) / 2) / max(float(np.linalg.norm(hi - lo)), 1e-30)
    res = int(atlas_size) if pack_resolution is None else min(int(pack_resolution), int(atlas_size))
    pack = xatlas.PackOptions()
    pack.resolution = res
    pack.padding = max(1, int(np.ceil(padding * res / int(atlas_size))))
    pack.bilinear = True
    charts = xatlas.ChartOptions()
    charts.max_iterations = int(chart_iterations)
    atlas = xatlas.Atlas()
    atlas.add_mesh(v, f)
    atlas.generate(charts, pack)
    if atlas.atlas_count != 1:
        # Should not happen with resolution set and texels_per_unit estimated, but be safe.
        pack.resolution = 0
        pack.texels_per_unit = 0.0
        atlas = xatlas.Atlas()
        atlas.add_mesh(v, f)
        atlas.generate(charts, pack)
    vmapping, new_faces, uv = atlas[0]
    if not np.all(np.isfinite(uv)):
        raise ValueError("xatlas failed to parameterise the mesh (non-finite UVs)")
    vmapping = vmapping.astype(np.int64)
    new_faces = new_faces.astype(np.int64)
    if new_faces.shape != f.shape or not np.array_equal(vmapping[new_faces], f.astype(np.int64)):
        raise RuntimeError("xatlas changed the face order; cannot map face UVs onto the atlas")
    return Atlas(vmapping, new_faces, uv.astype(np.float64), int(atlas.chart_count))


def uv_image_to_hwc(uv_image) -> np.ndarray:
    """A UV image ``(3, H, W)`` or ``(H, W, 3)`` (numpy or torch; float in [0, 1] or
    uint8) as a contiguous ``(H, W, 3)`` float32 array in [0, 1]."""
    torch = sys.modules.get("torch")  # a tensor implies torch is imported; never import it here
    if torch is not None and isinstance(uv_image, torch.Tensor):
        uv_image = uv_image.detach().to("cpu", torch.float32).numpy()
    img = np.asarray(uv_image)
    if img.ndim == 4 and img.shape[0] == 1:
        img = img[0]
    if img.ndim != 3:
        raise ValueError(f"uv_image must be (3, H, W) or (H, W, 3), got {img.shape}")
    if img.shape[0] == 3 and img.shape[2] != 3:
        img = img.transpose(1, 2, 0)
    elif img.shape[2] != 3:
        raise ValueError(f"uv_image must be (3, H, W) or (H, W, 3), got {img.shape}")
    if img.dtype == np.uint8:
        out = img.astype(np.float32) / 255.0
    else:
        out = img.astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise ValueError("uv_image contains NaN or infinite values")
        out = np.clip(out, 0.0, 1.0)
    return np.ascontiguousarray(out)


def sample_spherical_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup ``(N, C)`` float32 in a spherical UV image ``(H, W, C)`` at sphere
    UVs ``(N, 2)`` in ``[-1, 1]`` (``grid_sample`` order and ``align_corners=False``):
    ``u`` wraps (``u`` and ``u + 2`` read the same), ``v`` clamps to the border -- the
    numpy twin of :func:`cmr_cli.mesh.sample_uv_texture`."""
    image = np.asarray(image, dtype=np.float32)
    H, W, Cn = image.shape
    uv = np.asarray(uv)
    x = (uv[:, 0].astype(np.float32) + 1.0) * np.float32(W / 2.0) - np.float32(0.5)
    y = np.clip((uv[:, 1].astype(np.float32) + 1.0) * np.float32(H / 2.0) - np.float32(0.5), 0.0, H - 1)
    xf = np.floor(x)
    fx = x - xf
    x0 = xf.astype(np.int64) % W
    x1 = x0 + 1
    x1[x1 == W] = 0
    y0 = np.minimum(y.astype(np.int64), max(H - 2, 0))
    fy = y - y0
    i00 = y0 * W + x0
    i01 = y0 * W + x1
    step = W if H > 1 else 0
    i10 = i00 + step
    i11 = i01 + step
    w11 = fx * fy
    w01 = fx - w11
    w10 = fy - w11
    w00 = 1.0 - fx - w10
    out = np.empty((len(x), Cn), np.float32)
    for c in range(Cn):
        ch = np.ascontiguousarray(image[..., c]).reshape(-1)
        out[:, c] = ch.take(i00) * w00 + ch.take(i01) * w01 + ch.take(i10) * w10 + ch.take(i11) * w11
    return out


def rasterize_atlas(uv: np.ndarray, faces: np.ndarray, size: int | tuple[int, int], gutter: float = 2.0,
                    corner_values: np.ndarray | None = None):
    """Which triangle (and where in it) each texel of a ``size`` atlas shows.

    A vectorised scanline rasteriser: for every (triangle, texel row) pair the span of
    texel centres inside the triangle -- grown by ``gutter`` texels (its chart-border edges
    moved outwards) -- is solved in closed form, and all spans are expanded at once; no
    per-triangle Python loop. Barycentrics (and interpolated values) are affine along a
    row, so each texel costs a multiply-add from its span's start.

    Args:
        uv: ``(V', 2)`` atlas UVs in [0, 1], image convention (``y`` down).
        faces: ``(F, 3)`` triangles over them.
        size: atlas side ``S`` (or ``(H, W)``).
        gutter: texels *outside* every triangle whose centre lies within this distance
            outside a triangle's chart-border edges (edges no other triangle shares;
            within its other edge lines and its bounding box grown by as much) are also
            assigned, to the nearest such triangle, with extrapolated barycentrics -- the
            colour continues across the chart border.
        corner_values: optional ``(F, 3, C)`` per-corner values to interpolate with the
            barycentrics (e.g. the sphere UVs).

    Returns:
        ``(pix (N,), face (N,), bary (N, 3) float64, inside (N,) bool)``: the flat texel
        index ``row * W + col`` of every assigned texel (each at most once), its
        triangle, its barycentric coordinates (they sum to 1; some are negative outside
        the triangle) and whether its centre is inside a triangle; with
        ``corner_values``, a fifth item ``(N, C)`` float64: the values interpolated
        (extrapolated in the gutter) at each texel.
    """
    Hs, Ws = (size, size) if np.isscalar(size) else (int(size[0]), int(size[1]))
    f = np.asarray(faces, dtype=np.int64)
    P = np.asarray(uv, dtype=np.float64)[f] * np.array([Ws, Hs])  # (F, 3, 2) texel units
    if not np.all(np.isfinite(P)):
        raise ValueError("atlas UVs contain NaN or infinite values")
    x0, y0 = P[:, 0, 0], P[:, 0, 1]
    e1 = P[:, 1] - P[:, 0]
    e2 = P[:, 2] - P[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # twice the signed area
    ok = np.abs(det) > 1e-9
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    # Barycentrics are affine: b_k(x, y) = A[:, k] x + B[:, k] y + C[:, k].
    A1, B1 = e2[:, 1] * inv, -e2[:, 0] * inv
    A2, B2 = -e1[:, 1] * inv, e1[:, 0] * inv
    C1 = -(A1 * x0 + B1 * y0)
    C2 = -(A2 * x0 + B2 * y0)
    A = np.stack([-A1 - A2, A1, A2], axis=1)
    B = np.stack([-B1 - B2, B1, B2], axis=1)
    C = np.stack([1.0 - C1 - C2, C1, C2], axis=1)
    # Signed distance (texels) to the edge opposite corner k is b_k * alt_k.
    elen = np.stack([np.linalg.norm(P[:, 2] - P[:, 1], axis=1), np.linalg.norm(P[:, 2] - P[:, 0], axis=1),
                     np.linalg.norm(P[:, 1] - P[:, 0], axis=1)], axis=1)
    alt = np.abs(det)[:, None] / np.maximum(elen, 1e-12)
    g = float(gutter)
    # Only edges on a chart's border grow by the gutter (an inner edge's far side is its
    # neighbour's); accept b_k >= bmin_k.
    ed = np.stack([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]], axis=1).reshape(-1, 2)  # opposite corner k
    nv = int(f.max()) + 1
    border = ~np.isin(ed[:, 1] * nv + ed[:, 0], ed[:, 0] * nv + ed[:, 1])
    bmin = np.where(border.reshape(-1, 3), -g / np.maximum(alt, 1e-12), -1e-9)

    # (triangle, row) pairs over each triangle's grown bounding box.
    ylo = np.maximum(np.ceil(P[:, :, 1].min(axis=1) - 0.5 - g), 0).astype(np.int64)
    yhi = np.minimum(np.floor(P[:, :, 1].max(axis=1) - 0.5 + g), Hs - 1).astype(np.int64)
    nrow = np.where(ok, yhi - ylo + 1, 0).clip(min=0)
    tri = np.repeat(np.arange(len(f)), nrow)
    if len(tri) == 0:
        return _empty_raster(corner_values)
    row = np.arange(len(tri)) - np.repeat(np.cumsum(nrow) - nrow, nrow) + ylo[tri]
    yc = row + 0.5
    Ar, Br, Cr = A[tri], B[tri], C[tri]
    rc = Br * yc[:, None] + Cr  # b_k = Ar x + rc on this row
    # Span of x with Ar x + rc >= bmin for all k.
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = (bmin[tri] - rc) / Ar
    xl = np.max(np.where(Ar > 0, bound, -np.inf), axis=1)
    xr = np.min(np.where(Ar < 0, bound, np.inf), axis=1)
    flat_bad = np.any((Ar == 0) & (rc < bmin[tri]), axis=1)
    xlo_bb = P[:, :, 0].min(axis=1)[tri] - g
    xhi_bb = P[:, :, 0].max(axis=1)[tri] + g
    c0 = np.maximum(np.ceil(np.maximum(xl, xlo_bb) - 0.5), 0).astype(np.int64)
    c1 = np.minimum(np.floor(np.minimum(xr, xhi_bb) - 0.5), Ws - 1).astype(np.int64)
    cnt = np.where(flat_bad, 0, c1 - c0 + 1).clip(min=0)
    total = int(cnt.sum())
    if total == 0:
        return _empty_raster(corner_values)
    # Expand the spans: per texel, the column and b_k = b_k(span start) + offset * A_k.
    off = (np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)).astype(np.float64)
    bstart = Ar * (c0 + 0.5)[:, None] + rc  # (pairs, 3)
    fid = np.repeat(tri, cnt)
    pix = np.repeat(row * Ws + c0, cnt) + off.astype(np.int64)
    altp = alt[tri]
    bary = []  # per corner, (N,) each: cheaper than (N, 3) row-wise reductions
    score = None
    for k in range(3):
        bk = np.repeat(bstart[:, k], cnt) + off * np.repeat(Ar[:, k], cnt)
        dk = bk * np.repeat(altp[:, k], cnt)
        score = dk if score is None else np.minimum(score, dk)
        bary.append(bk)
    inside = score >= 0
    # Inside texels: any claimant will do (ties only on shared edges, where colours agree).
    win_in = np.full(Hs * Ws, -1, dtype=np.int64)
    idx_in = np.flatnonzero(inside)
    win_in[pix[idx_in]] = idx_in
    # Gutter texels not inside any triangle: the nearest triangle (largest score) wins.
    idx_out = np.flatnonzero(~inside)
    idx_out = idx_out[win_in[pix[idx_out]] < 0]
    if len(idx_out):
        order = np.lexsort((score[idx_out], pix[idx_out]))
        srt = idx_out[order]
        last = np.ones(len(srt), bool)
        last[:-1] = pix[srt[1:]] != pix[srt[:-1]]
        idx_out = srt[last]
    sel = np.concatenate([win_in[win_in >= 0], idx_out])
    out = (pix[sel], fid[sel], np.stack([b[sel] for b in bary], axis=1), inside[sel])
    if corner_values is None:
        return out
    cv = np.asarray(corner_values, dtype=np.float64)
    if cv.shape[:2] != (len(f), 3) or cv.ndim != 3:
        raise ValueError(f"corner_values must be ({len(f)}, 3, C), got {cv.shape}")
    cvp = cv[tri]  # (pairs, 3, C)
    vstart = np.einsum("pk,pkc->pc", bstart, cvp)
    dv = np.einsum("pk,pkc->pc", Ar, cvp)
    offs = off[sel]
    reps = [np.repeat(vstart[:, c], cnt)[sel] + offs * np.repeat(dv[:, c], cnt)[sel] for c in range(cv.shape[2])]
    return out + (np.stack(reps, axis=1),)


def _empty_raster(corner_values):
    e = np.zeros(0, np.int64)
    out = (e, e, np.zeros((0, 3)), np.zeros(0, bool))
    if corner_values is None:
        return out
    return out + (np.zeros((0, np.shape(corner_values)[2])),)


def bake_texture(atlas_uv: np.ndarray, atlas_faces: np.ndarray, face_uvs_sphere: np.ndarray, uv_image,
                 size: int = 1024, gutter: float = 2.0, fill: bool = True,
                 return_mask: bool = False):
    """Bake a spherical UV image into an atlas texture.

    Args:
        atlas_uv: ``(V', 2)`` atlas UVs, image convention (:class:`Atlas` ``.uv``).
        atlas_faces: ``(F, 3)`` atlas faces, in the order of ``face_uvs_sphere``.
        face_uvs_sphere: ``(F, 3, 2)`` per-corner sphere UVs in [-1, 1] (``u`` may exceed
            1 on seam faces), e.g. :attr:`cmr_cli.mesh.SymmetricMesh.face_uvs`.
        uv_image: ``(3, H, W)`` or ``(H, W, 3)`` spherical UV image, values in [0, 1].
        size: atlas side in texels.
        gutter: see :func:`rasterize_atlas`.
        fill: give every unassigned texel the colour of the nearest assigned one.
        return_mask: also return the ``(size, size)`` bool mask of texels inside charts.

    Returns:
        ``(size, size, 3)`` uint8 RGB atlas (top row first), and the mask if asked.
    """
    import cv2

    src = uv_image_to_hwc(uv_image)
    fu = np.asarray(face_uvs_sphere, dtype=np.float64)
    if fu.shape != (len(atlas_faces), 3, 2):
        raise ValueError(f"face_uvs_sphere must be ({len(atlas_faces)}, 3, 2), got {fu.shape}")
    S = int(size)
    pix, fid, bary, inside, suv = rasterize_atlas(atlas_uv, atlas_faces, S, gutter, corner_values=fu)
    q = np.clip(sample_spherical_image(src, suv) * 255.0 + 0.5, 0, 255).astype(np.uint32)
    # RGB packed into one little-endian uint32 per texel: scatter / gather one word.
    out = np.zeros(S * S, dtype="<u4")
    out[pix] = q[:, 0] | (q[:, 1] << 8) | (q[:, 2] << 16)
    if fill and 0 < len(pix) < S * S:
        covered = np.zeros(S * S, dtype=bool)
        covered[pix] = True
        # Nearest assigned texel for every empty one (DIST_LABEL_PIXEL labels the zero
        # pixels of the input 1, 2, ... in raster order).
        holes = (~covered).reshape(S, S).view(np.uint8)
        _, labels = cv2.distanceTransformWithLabels(holes, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        src_pix = np.flatnonzero(covered)
        lab = labels.reshape(-1)
        empty = np.flatnonzero(~covered)
        out[empty] = out[src_pix[lab[empty] - 1]]
    img = out.view(np.uint8).reshape(S, S, 4)[..., :3].copy()
    if return_mask:
        mask = np.zeros(S * S, dtype=bool)
        mask[pix[inside]] = True
        return img, mask.reshape(S, S)
    return img


def bake_atlas(verts: np.ndarray, faces: np.ndarray, face_uvs_sphere: np.ndarray, uv_image,
               atlas_size: int = 1024, *, padding: int = 4, gutter: float = 2.0,
               atlas: Atlas | None = None, keypoints: np.ndarray | None = None,
               keypoint_names: list[str] | None = None, name: str = "cmr_mesh") -> TexturedMesh:
    """A :class:`TexturedMesh` with an xatlas atlas and the spherical texture baked into it.

    Args:
        verts: ``(V, 3)`` vertices, canonical frame (e.g. a predicted shape).
        faces: ``(F, 3)`` outward faces (e.g. :attr:`SymmetricMesh.faces`).
        face_uvs_sphere: ``(F, 3, 2)`` per-corner sphere UVs of those faces
            (:attr:`SymmetricMesh.face_uvs`).
        uv_image: the predicted texture, ``(3, Huv, Wuv)`` or ``(Huv, Wuv, 3)`` in [0, 1]
            (numpy or torch), in the spherical map.
        atlas_size: side of the square atlas texture, texels.
        padding: texels between packed charts (xatlas).
        gutter: texels baked past each chart's border (see :func:`rasterize_atlas`).
        atlas: a precomputed :func:`compute_atlas` of this topology, to skip xatlas.
        keypoints, keypoint_names, name: passed to :class:`TexturedMesh`.

    Returns:
        a :class:`TexturedMesh` over the atlas vertices (``source_index`` = xatlas's
        vertex mapping) with ``(atlas_size, atlas_size, 3)`` uint8 ``texture``.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if atlas is None:
        atlas = compute_atlas(verts, faces, atlas_size, padding)
    elif atlas.faces.shape != faces.shape or not np.array_equal(atlas.vmapping[atlas.faces], faces):
        raise ValueError("the given atlas was computed for other faces")
    tex = bake_texture(atlas.uv, atlas.faces, face_uvs_sphere, uv_image, atlas_size, gutter)
    uv_obj = np.stack([atlas.uv[:, 0], 1.0 - atlas.uv[:, 1]], axis=1)
    return TexturedMesh(verts[atlas.vmapping], atlas.faces, uv=uv_obj, texture=tex,
                        source_index=atlas.vmapping, keypoints=keypoints, keypoint_names=keypoint_names,
                        name=name)
