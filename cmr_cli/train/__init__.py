"""Training and evaluation runs: options and presets, the objective, the loop, scoring,
visualisations. The ``cmr train`` / ``cmr evaluate`` commands are thin wrappers."""

__all__ = ["PRESETS", "TrainOptions", "preset_options"]


def __getattr__(name: str):
    # Lazy: the options import torch (through the loss weights), and ``cmr --help`` must not.
    if name in __all__:
        from . import options

        return getattr(options, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
