"""Texture transfer (the paper's Fig. 8): image B's predicted shape and camera with image
A's predicted texture. The spherical UV map is shared by every prediction of a model (and
of any model with the same mesh), so A's UV image maps onto B's mesh as it is."""

from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import numpy as np

from ..errors import CmrError
from .preprocess import prepare_image
from .result import Prediction

__all__ = ["TransferResult", "category_names", "check_compatible", "transfer_texture", "combine"]


class TransferResult(NamedTuple):
    """``a``, ``b``: the two predictions; ``result``: B with A's texture
    (``texture_mode="transferred"``, ``texture_source`` = A); ``view_a``, ``view_b``: the two
    crops at the preview size (or None); ``messages``: ``(image, kind, text)`` per note or
    warning of the two crops (as :attr:`cmr_cli.predict.batch.BatchResult.messages`)."""

    a: Prediction
    b: Prediction
    result: Prediction
    view_a: np.ndarray | None
    view_b: np.ndarray | None
    messages: tuple = ()


def category_names(category: str) -> set[str]:
    """The lower-case names ``category`` (a ``--category`` value) accepts: itself, and for
    a built-in spec key (``cub``, ``aeroplane``, ``car``) also the spec's display name
    (``bird`` for ``cub``), which is what a checkpoint records."""
    from ..data.category import BUILTIN, load_category

    c = str(category).strip().lower()
    names = {c}
    if c in BUILTIN:
        names.add(load_category(c).name.lower())
    return names


def check_compatible(pa, pb, category: str | None = None) -> None:
    """Refuse (CmrError) models of another category than ``category`` (a built-in spec key
    such as ``cub`` or a category name such as ``bird``, see :func:`category_names`), or
    two models whose category (keypoints) or mesh (faces, UV map) differ."""
    accepted = category_names(category) if category is not None else None
    for p in (pa, pb):
        if accepted is not None and p.category.lower() not in accepted:
            raise CmrError(f"checkpoint is a model of category {p.category or '(unnamed)'!r}, not {category!r}",
                           p.path)
    if pa is pb:
        return
    if pa.category != pb.category or pa.keypoint_names != pb.keypoint_names:
        raise CmrError(f"A and B need models of the same category: {pa.path.name} is {pa.category!r} "
                       f"({len(pa.keypoint_names)} keypoints), this one {pb.category!r} "
                       f"({len(pb.keypoint_names)} keypoints)", pb.path)
    if (pa.faces_np.shape != pb.faces_np.shape or not np.array_equal(pa.faces_np, pb.faces_np)
            or not np.allclose(pa.face_uvs_np, pb.face_uvs_np)):
        raise CmrError(f"A and B need models with the same mesh and UV map; {pa.path.name} and this one differ",
                       pb.path)


def combine(a: Prediction, b: Prediction) -> Prediction:
    """B's prediction with A's UV image (resized bilinearly if the two models' UV sizes
    differ)."""
    uv = a.uv_image
    if uv.shape != b.uv_image.shape:
        import cv2

        H, W = b.uv_image.shape[1:]
        uv = cv2.resize(np.ascontiguousarray(uv.transpose(1, 2, 0)), (W, H), interpolation=cv2.INTER_LINEAR)
        uv = np.clip(uv.transpose(2, 0, 1), 0.0, 1.0)
    return dataclasses.replace(b, uv_image=np.array(uv, np.float32), texture_mode="transferred",
                               texture_source=a.source)


def transfer_texture(pa, pb, image_a: str | os.PathLike, image_b: str | os.PathLike,
                     view_size: int | None = None, refine=None) -> TransferResult:
    """Predict A with ``pa`` and B with ``pb`` (two :class:`Predictor` s, or one twice;
    whole images as boxes) and combine them. ``refine`` (a
    :class:`~cmr_cli.predict.refine.RefineSettings`, or None) fits each prediction to its
    image first (``--refine``), so B's shape and camera and A's texture are the fitted ones."""
    from .predictor import SAMPLED_DETAIL_SIZE

    detail = SAMPLED_DETAIL_SIZE if refine is not None else None
    ca = prepare_image(image_a, pa.crop_size, view_size=view_size, detail_size=detail)
    cb = prepare_image(image_b, pb.crop_size, view_size=view_size, detail_size=detail)
    warned: list = []

    def run(pr, crops, images):
        if refine is None:
            return pr.predict(crops, [str(i) for i in images])
        from .refine import predict_fitted, prepare_fits

        fits = prepare_fits(pr, crops, images, size=refine.iou_size)
        for img, f in zip(images, fits):
            if isinstance(f, Exception):
                raise f
            warned.extend((img, "warning", t) for t in f.warnings)
        return predict_fitted(pr, crops, [str(i) for i in images], fits, refine)

    if pa is pb:
        a, b = run(pa, [ca, cb], [image_a, image_b])
    else:
        [a], [b] = run(pa, [ca], [image_a]), run(pb, [cb], [image_b])
    msgs = tuple((img, kind, t) for img, c in ((image_a, ca), (image_b, cb))
                 for kind, ts in (("note", c.notes), ("warning", c.warnings)) for t in ts) + tuple(warned)
    return TransferResult(a, b, combine(a, b), ca.view, cb.view, msgs)
