"""Differentiable mesh rendering in plain PyTorch (CPU and CUDA, no compiled extension).

Meshes arrive projected by the weak-perspective camera
(:func:`cmr_cli.camera.project_with_depth`): ``verts (B, V, 3)`` holds ``[x, y, depth]``
with x right and y down in NDC ([-1, 1] edge to edge) and smaller depth nearer; the batch
shares one ``faces (F, 3)`` list. Pixel ``(i, j)`` of an ``H x W`` image is centred at
``x = (j + 0.5) / W * 2 - 1``, ``y = (i + 0.5) / H * 2 - 1``.

- :func:`rasterize` -> :class:`Fragments`: per pixel the ``K`` first candidate faces
  (covering faces nearest first, then faces within the blur radius), with face index,
  barycentrics, depth and signed squared distance; tile-binned, so the cost follows the
  faces that actually reach each pixel. :func:`rasterize_dense` is the every-face
  reference for tests and benchmarks.
- :func:`soft_silhouette` / :func:`hard_silhouette` of fragments;
  :func:`render_silhouette`, the fused soft silhouette over every face within the blur
  radius (the fast path for mask losses).
- :func:`render_textured` -> :class:`RenderResult`: UV-textured, optionally shaded images
  with alpha, depth and normal maps.

See :mod:`cmr_cli.render.raster` for the exact rules and the algorithm.
"""

from .raster import (FaceTables, Fragments, RasterSettings, face_tables, pixel_centres,
                     rasterize, rasterize_dense, rasterize_silhouette)
from .shade import (RenderResult, hard_silhouette, render_silhouette, render_textured,
                    soft_silhouette)

__all__ = ["RasterSettings", "Fragments", "rasterize", "rasterize_dense", "soft_silhouette",
           "hard_silhouette", "render_silhouette", "render_textured", "RenderResult",
           "rasterize_silhouette", "FaceTables", "face_tables", "pixel_centres"]
