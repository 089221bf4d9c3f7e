"""``cmr train``: learn the CMR model from an annotated collection (see :mod:`cmr_cli.train`)."""

from __future__ import annotations


def register(app) -> None:
    from ..train.cli import register_train

    register_train(app)
