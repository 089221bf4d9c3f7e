"""Data layer: category specs, the release's annotation and SfM files, images, crops."""

from .annotations import (ImageAnnotation, SfmAnnotations, read_annotations, read_sfm,
                          write_annotations, write_sfm)
from .category import CategorySpec, category_for_keypoints, load_category

__all__ = ["ImageAnnotation", "SfmAnnotations", "read_annotations", "read_sfm", "write_annotations",
           "write_sfm", "CategorySpec", "category_for_keypoints", "load_category"]
