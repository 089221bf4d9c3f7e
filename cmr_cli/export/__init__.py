"""Mesh export: UV atlas baking and GLB / OBJ / PLY writers.

Typical use, from a prediction (``verts (642, 3)`` canonical, ``uv_image (3, 128, 256)``)::

    from cmr_cli.mesh import symmetric_icosphere
    from cmr_cli.export import bake_atlas, export_mesh

    sm = symmetric_icosphere(3)
    tm = bake_atlas(verts, sm.faces, sm.face_uvs, uv_image, atlas_size=1024,
                    keypoints=kp3d, keypoint_names=names)
    export_mesh(tm, "bird.glb")      # or bird.obj (+ bird.mtl, bird.png), bird.ply

Frames: meshes are held in the canonical frame (+X object's right->left, +Y crown->tail,
+Z dorsal); every writer applies the one fixed rotation :func:`canonical_to_gltf`
(``(x, y, z) -> (x, z, -y)``: +Y up, head towards +Z) unless ``frame="canonical"``.

- :class:`TexturedMesh` -- vertices, outward faces, per-vertex UVs + texture, keypoints.
- :func:`bake_atlas` -- xatlas atlas + texture baked from the spherical UV image.
- :func:`compute_atlas`, :func:`bake_texture`, :func:`rasterize_atlas`,
  :func:`sample_spherical_image` -- its stages.
- :func:`export_mesh` -- write by extension; :func:`glb_bytes`, :func:`write_glb`,
  :func:`write_obj`, :func:`write_ply` -- the writers.
- :mod:`cmr_cli.export.shapes` (imported on its own) -- a model's learned mean shape with
  its keypoints (:func:`~cmr_cli.export.shapes.model_mean_shape`) and shape space (PCA of
  predicted deformations, :func:`~cmr_cli.export.shapes.shape_pca`), for ``cmr export``.
- :mod:`cmr_cli.export.shape_space` (imported on its own) -- ``cmr export --shape-space``'s
  workflow: :class:`~cmr_cli.export.shape_space.ShapeSpaceSettings`, the checks before any
  work, and :func:`~cmr_cli.export.shape_space.export_shape_space` writing every file.
- :func:`check_outputs`, :func:`overwritten_input` -- refuse a write onto an input;
  :func:`check_atlas_size`, :func:`auto_atlas_size` -- the atlas side.
"""

from .atlas import (Atlas, auto_atlas_size, bake_atlas, bake_texture, check_atlas_size, compute_atlas,
                    rasterize_atlas, sample_spherical_image, uv_image_to_hwc)
from .frame import CANONICAL_TO_GLTF, FRAMES, canonical_to_gltf, gltf_to_canonical, to_frame
from .gltf import encode_png, glb_bytes, write_glb
from .obj import write_obj
from .ply import ply_bytes, write_ply
from .textured import TexturedMesh, sample_image_bilinear, vertex_normals_np
from .writers import EXPORT_FORMATS, check_outputs, export_mesh, output_files, overwritten_input

__all__ = [
    "TexturedMesh", "Atlas", "bake_atlas", "bake_texture", "compute_atlas", "rasterize_atlas",
    "sample_spherical_image", "uv_image_to_hwc", "sample_image_bilinear", "vertex_normals_np",
    "CANONICAL_TO_GLTF", "canonical_to_gltf", "gltf_to_canonical", "encode_png", "glb_bytes",
    "write_glb", "write_obj", "ply_bytes", "write_ply", "EXPORT_FORMATS", "export_mesh", "output_files",
    "FRAMES", "to_frame", "check_outputs", "overwritten_input", "check_atlas_size", "auto_atlas_size",
]
