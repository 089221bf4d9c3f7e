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
  radius (the fast path for mask losses); :func:`rasterize_silhouette_front`, the same
  and every pixel's front fragment from one pass (a mask loss and a textured render of
  the same vertices).
- :func:`render_textured` -> :class:`RenderResult`: UV-textured, optionally shaded
  (:class:`ShadingSettings`) images with alpha, depth and normal maps.
- :class:`Renderer` / :class:`RasterRenderer`: the renderer of the objective, evaluation,
  previews and shape export; :func:`to_render_ndc`, :func:`novel_view_cameras`,
  :func:`resize_masks`, :func:`resize_images` (:mod:`cmr_cli.render.renderer`).

See :mod:`cmr_cli.render.raster` for the exact rules, the algorithm and the modules that
implement it.
"""

from .dense import rasterize_dense
from .raster import rasterize
from .renderer import (RasterRenderer, Renderer, novel_view_cameras, resize_images, resize_masks,
                       to_render_ndc)
from .settings import FaceTables, Fragments, RasterSettings
from .shade import (RenderResult, ShadingSettings, hard_silhouette, render_silhouette,
                    render_textured, soft_silhouette)
from .silhouette import SilhouetteFront, rasterize_silhouette, rasterize_silhouette_front
from .tables import face_tables, pixel_centres

__all__ = ["RasterSettings", "Fragments", "rasterize", "rasterize_dense", "soft_silhouette",
           "hard_silhouette", "render_silhouette", "render_textured", "RenderResult",
           "ShadingSettings", "rasterize_silhouette", "rasterize_silhouette_front", "SilhouetteFront",
           "FaceTables", "face_tables", "pixel_centres",
           "Renderer", "RasterRenderer", "to_render_ndc", "novel_view_cameras", "resize_masks",
           "resize_images"]
