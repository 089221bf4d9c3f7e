"""cmr: category-specific mesh reconstruction from image collections.

The package holds both the command-line interface (:mod:`cmr_cli.cli`, one module per
subcommand in :mod:`cmr_cli.commands`) and the core library it calls. The library follows
the data (docs/architecture.md has one line per module and the layers CI enforces):

- :mod:`cmr_cli.data`      CUB-layout annotation and SfM ``.mat`` files, category specs,
                           image decoding and the crop pipeline
- :mod:`cmr_cli.synth`     synthetic annotated collections with ground truth
- :mod:`cmr_cli.sfm`       cameras and a mean keypoint shape from the annotations; the
                           initial mean mesh
- :mod:`cmr_cli.model`     the network, its camera heads, checkpoint loading
- :mod:`cmr_cli.render`    the differentiable rasteriser and the renderer composition
- :mod:`cmr_cli.losses`    the loss terms
- :mod:`cmr_cli.train`     options, presets, the trainer, the objective, evaluation
- :mod:`cmr_cli.evaluate`  the metrics (numpy)
- :mod:`cmr_cli.predict`   image in, textured mesh and camera out
- :mod:`cmr_cli.export`    UV atlases and the GLB / OBJ / PLY writers
- core: :mod:`cmr_cli.mesh`, :mod:`cmr_cli.camera`, :mod:`cmr_cli.rotation`,
  :mod:`cmr_cli.checkpoint`, :mod:`cmr_cli.compact`, :mod:`cmr_cli.errors`,
  :mod:`cmr_cli.utils`, :mod:`cmr_cli.ui`
"""

__version__ = "0.1.0"
