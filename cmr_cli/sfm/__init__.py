"""Structure from motion on annotated keypoints, and the mean-shape initialisation.

Public API:

- :func:`run_sfm` ``(keypoints (N,K,3), bbox (N,4), spec) -> SfmResult``: the mean keypoint
  shape (canonical frame, exactly symmetric, diameter 2) and a scaled-orthographic camera
  per image in the release's SfM convention (pixels).
- :func:`fit_cameras` ``(keypoints, bbox, S (K,3)) -> SfmResult``: cameras against a known
  shape (``cmr sfm --shape``).
- :class:`SfmResult` (``.to_annotations()`` gives the file layout for
  :func:`cmr_cli.data.write_sfm`).
- :func:`score_sfm`: rotation / shape / handedness figures against ground truth.
- :func:`init_meanshape`, :func:`save_meanshape`, :func:`load_meanshape`,
  :class:`MeanShape`: the icosphere pushed onto the keypoint shape's convex hull.
- :func:`handedness_score`: the visibility vote that settles the mirror ambiguity.

See :mod:`.pipeline` for the method and conventions.
"""

from .handedness import handedness_score
from .meanshape import MeanShape, init_meanshape, load_meanshape, save_meanshape
from .pipeline import SfmResult, fit_cameras, normalise_keypoints, run_sfm
from .score import SfmScore, score_sfm

__all__ = ["run_sfm", "fit_cameras", "SfmResult", "normalise_keypoints", "score_sfm", "SfmScore",
           "init_meanshape", "save_meanshape", "load_meanshape", "MeanShape", "handedness_score"]
