"""Training and evaluation runs: options and presets, the objective, the loop, scoring,
visualisations. The ``cmr train`` / ``cmr evaluate`` commands are thin wrappers."""

from .options import PRESETS, TrainOptions, preset_options

__all__ = ["PRESETS", "TrainOptions", "preset_options"]
