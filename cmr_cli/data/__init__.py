"""Data layer: category specs, the release's annotation and SfM files, images, crops.

The crop dataset (``CropDataset``, ``CropSample``, ``CropBatch``, ``collate_crops``) is
imported lazily, so ``import cmr_cli.data`` does not pull in torch and OpenCV; the other
names are imported on first use too (``cmr predict`` then never loads scipy's ``.mat``
reader).
"""

_LAZY = {"CropDataset", "CropSample", "CropBatch", "collate_crops", "crop_geometry"}

__all__ = ["ImageAnnotation", "SfmAnnotations", "read_annotations", "read_sfm", "write_annotations",
           "write_sfm", "CategorySpec", "category_for_keypoints", "load_category",
           "load_image", "load_mask", "image_size", "check_image", "resolve_image_path",
           "BadImage", "ValidationResult", "validate_annotations", "validate_file", *sorted(_LAZY)]


_MODULE_OF = {
    **dict.fromkeys(("ImageAnnotation", "SfmAnnotations", "read_annotations", "read_sfm", "write_annotations",
                     "write_sfm"), "annotations"),
    **dict.fromkeys(("CategorySpec", "category_for_keypoints", "load_category"), "category"),
    **dict.fromkeys(("check_image", "image_size", "load_image", "load_mask", "resolve_image_path"), "images"),
    **dict.fromkeys(("BadImage", "ValidationResult", "validate_annotations", "validate_file"), "validate"),
}


def __getattr__(name):
    if name in _MODULE_OF:
        import importlib

        return getattr(importlib.import_module(f".{_MODULE_OF[name]}", __name__), name)
    if name in _LAZY:
        from . import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
