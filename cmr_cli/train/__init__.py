"""Training and evaluation runs: options and presets, the run's inputs (:mod:`.data`),
the objective, the loop (:class:`.loop.Trainer`), scoring, visualisations. The ``cmr
train`` / ``cmr evaluate`` commands (:mod:`cmr_cli.commands`) parse flags and call these."""

__all__ = ["PRESETS", "TrainOptions", "preset_options"]


def __getattr__(name: str):
    # Lazy: the options import torch (through the loss weights), and ``cmr --help`` must not.
    if name in __all__:
        from . import options

        return getattr(options, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
