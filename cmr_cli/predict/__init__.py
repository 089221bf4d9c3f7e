"""Single-image prediction: image in, textured mesh + camera out (``cmr predict``,
``cmr texture-transfer``).

- :mod:`cmr_cli.predict.result` -- :class:`Prediction` (numpy, no torch), its ``.npz``
  file (:func:`save_prediction` / :func:`load_prediction`), the exportable mesh
  (:func:`prediction_mesh`) and the ``--json`` summary.
- :mod:`cmr_cli.predict.preprocess` -- decoding and the crop (``--bbox``, ``--mask`` or
  the whole image padded white to a square), as the release's pipeline does.
- :mod:`cmr_cli.predict.predictor` -- :class:`Predictor`: a checkpoint loaded for
  inference (half-precision checkpoints cast to float32), batched prediction, the
  texture modes.
- :mod:`cmr_cli.predict.refine` -- ``--refine``: the prediction fitted to the photo (a
  target mask from ``--mask`` or GrabCut, optional user keypoints, a few dozen Adam steps
  on the camera and a smooth shape offset).
- :mod:`cmr_cli.predict.views` -- the ``--preview`` PNG and the ``--turntable`` GIF.
- :mod:`cmr_cli.predict.run`, :mod:`cmr_cli.predict.batch` -- the commands' input lists,
  output names and checks, and batched runs over :class:`~cmr_cli.predict.batch.PredictJob`.
- :mod:`cmr_cli.predict.source` -- finding a saved prediction (its ``.npz``, or the
  ``--json`` file naming one) for ``cmr export``.

Importing this package imports neither torch nor xatlas; the predictor modules do.
"""

from .result import (PREDICTION_FORMAT, TEXTURE_MODES, Prediction, crop_to_image, image_to_crop, load_prediction,
                     prediction_json, prediction_mesh, save_prediction, write_prediction_json)

__all__ = ["Prediction", "PREDICTION_FORMAT", "TEXTURE_MODES", "save_prediction", "load_prediction",
           "prediction_mesh", "prediction_json", "write_prediction_json", "crop_to_image", "image_to_crop"]
