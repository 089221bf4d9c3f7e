"""``cmr evaluate``: score a trained model the way the release does (see :mod:`cmr_cli.train.evaluation`)."""

from __future__ import annotations


def register(app) -> None:
    from ..train.cli import register_evaluate

    register_evaluate(app)
