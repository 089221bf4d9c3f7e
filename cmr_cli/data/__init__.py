"""Data layer: category specs, the release's annotation and SfM files, images, crops.

The crop dataset (``CropDataset``, ``CropSample``, ``CropBatch``, ``collate_crops``) is
imported lazily, so ``import cmr_cli.data`` does not pull in torch and OpenCV.
"""

from .annotations import (ImageAnnotation, SfmAnnotations, read_annotations, read_sfm,
                          write_annotations, write_sfm)
from .category import CategorySpec, category_for_keypoints, load_category
from .images import check_image, image_size, load_image, load_mask, resolve_image_path
from .validate import BadImage, ValidationResult, validate_annotations, validate_file

_LAZY = {"CropDataset", "CropSample", "CropBatch", "collate_crops", "crop_geometry"}

__all__ = ["ImageAnnotation", "SfmAnnotations", "read_annotations", "read_sfm", "write_annotations",
           "write_sfm", "CategorySpec", "category_for_keypoints", "load_category",
           "load_image", "load_mask", "image_size", "check_image", "resolve_image_path",
           "BadImage", "ValidationResult", "validate_annotations", "validate_file", *sorted(_LAZY)]


def __getattr__(name):
    if name in _LAZY:
        from . import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
