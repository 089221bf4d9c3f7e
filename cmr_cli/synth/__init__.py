"""``cmr synth``: an annotated synthetic collection with ground truth: birds (the default),
aeroplanes or cars (``--category``; :mod:`.categories` holds what differs between them).
The layout below is the birds'; aeroplanes and cars have the same files with the 8 or 12
PASCAL3D+ keypoints of their built-in category specs (in the spec's order), their own
canonical frames (the spec's axes: :mod:`.aeroplane`, :mod:`.car`) and views from all
around (:mod:`.scenes`); each writes its own ``gt/README.txt``.

:func:`generate` writes, under ``OUT``:

- ``images/<split>/NNNNN.jpg`` (or ``.png``), ``split`` = ``train`` | ``test``: ray-cast
  birds over non-flat backgrounds; non-square, the longer side ``--image-size``.
- ``train.mat``, ``test.mat``: the release's CUB layout (struct array ``images`` with
  ``rel_path`` relative to ``images/``, 1-indexed inclusive ``bbox`` = the mask's extent,
  ``parts`` 3 x 15 with 1-indexed x, y and visibility, invisible = 0 0 0, full-image 0/1
  ``mask``, ``width``, ``height``, ``id``, ``class_id`` = 1, ``train``, ``test``), written
  atomically with :func:`cmr_cli.data.annotations.write_annotations`.
- ``category.json``: the built-in ``cub`` spec.
- ``gt/<split>.npz``: the true camera ``rot (N,3,3)``, ``scale (N,)``, ``trans (N,2)`` in
  the SfM file convention ``x_pix0 = scale * (rot @ X)[:2] + trans`` with ``x_pix0 =
  parts[:2] - 1``; ``keypoints3d (N,15,3)`` canonical keypoints per instance;
  ``mean_keypoints3d (15,3)`` of the template bird; ``visible (N,15)``; ``keypoints2d
  (N,15,2)`` exact projections; ``azimuth``/``elevation``/``roll`` (degrees),
  ``truncated``, ``posture (N,3,3)`` (each bird's turn about X into its canonical frame),
  ``shape_params``/``shape_param_names``, ``rel_path``, ``keypoint_names``.
- ``gt/meshes_<split>.npz``: the per-instance canonical meshes, packed: ``verts (N,V,3)``
  float32, one shared ``faces (F,3)`` int32, ``face_part (F,)`` and ``part_names``,
  ``mean_verts (V,3)`` (the template); ``gt/mean_mesh.ply`` the template as PLY;
  ``gt/README.txt`` describes all of this.
- ``README.txt`` (what the collection is) and ``preview.png`` (16 images with mask
  outlines and keypoints).

Canonical frame (the release's): +X from the bird's right to its left, +Y from crown
towards tail, +Z = X x Y dorsal; meshes are symmetric about x = 0; the template bird's
Crown -> Tail is exactly +Y and its largest keypoint distance is 2; each bird is turned
about X so that its keypoints best match the template's (its posture is the camera's).

Every image is drawn from its own generator seeded by ``SeedSequence(seed, spawn_key=
(split, index))``, so the output depends only on the seed (not on ``--workers`` nor on
how many images are made). Equal seeds give byte-identical files, except that each
``.mat`` header holds scipy's creation time (the contents are identical).

Modules: :mod:`.bird` (shape, mesh, keypoints), :mod:`.appearance` (colours,
backgrounds), :mod:`.render` (camera, ray casting, visibility, annotation noise),
:mod:`.collection` (the whole folder), :mod:`.preview` (contact sheet); for the rigid
categories :mod:`.loft` (closed lofted parts, instances), :mod:`.aeroplane`, :mod:`.car`,
:mod:`.scenes` (views, backgrounds, README texts) and :mod:`.categories` (the registry).
"""

from .collection import Summary, check_args, generate, image_seed

__all__ = ["generate", "check_args", "Summary", "image_seed"]
