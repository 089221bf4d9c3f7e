"""cmr: category-specific mesh reconstruction from image collections.

The package holds both the command-line interface (:mod:`cmr_cli.cli`) and the core
library it calls. The library follows the data:

- :mod:`cmr_cli.mesh`    icosphere, bilateral symmetry, cotangent Laplacian, UV map
- :mod:`cmr_cli.camera`  quaternions, weak-perspective projection, camera flip
- :mod:`cmr_cli.data`    CUB-layout annotation and SfM ``.mat`` files, category specs,
                         image decoding and the crop pipeline
- :mod:`cmr_cli.synth`   the synthetic annotated bird collection with ground truth
"""

__version__ = "0.1.0"
