"""Shared helpers for the tests: tiny annotated collections written into tmp dirs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cmr_cli.data.annotations import ImageAnnotation, write_annotations

K_CUB = 15


def save_rgb(path: Path, arr: np.ndarray, **kw) -> Path:
    """Save a ``(H, W, 3)`` uint8 array (format from the suffix)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(arr, dtype=np.uint8)).save(path, **kw)
    return path


def make_record(rel: str, W: int, H: int, rng: np.random.Generator, K: int = K_CUB, n_visible: int | None = None,
                bbox0: tuple[float, float, float, float] | None = None, mask: bool = True) -> ImageAnnotation:
    """An annotation of a ``W x H`` image: a bbox (1-indexed), K keypoints inside it
    (the first ``n_visible`` visible), and a full-image mask filling the bbox."""
    if bbox0 is None:
        bbox0 = (W * 0.2, H * 0.25, W * 0.75, H * 0.8)
    x1, y1, x2, y2 = bbox0
    parts = np.zeros((3, K))
    nv = K if n_visible is None else n_visible
    parts[0, :nv] = rng.uniform(x1, x2, nv) + 1
    parts[1, :nv] = rng.uniform(y1, y2, nv) + 1
    parts[2, :nv] = 1
    m = None
    if mask:
        m = np.zeros((H, W), np.uint8)
        m[int(round(y1)):int(round(y2)) + 1, int(round(x1)):int(round(x2)) + 1] = 1
    return ImageAnnotation(rel_path=rel, bbox=np.array([x1, y1, x2, y2], dtype=np.float64) + 1, parts=parts,
                           mask=m, width=W, height=H, id=0, class_id=1)


@dataclass
class Collection:
    root: Path
    images_dir: Path
    ann_path: Path
    records: list[ImageAnnotation]

    def write(self, records: list[ImageAnnotation] | None = None, name: str = "train.mat") -> Path:
        """(Re)write the annotation file, e.g. after breaking a record."""
        if records is not None:
            self.records = records
        self.ann_path = self.root / name
        write_annotations(self.ann_path, self.records)
        return self.ann_path


def build_collection(root: Path, n: int = 4, K: int = K_CUB, size=(64, 48), seed: int = 0) -> Collection:
    """``n`` small RGB JPEGs under ``root/images/sub/`` with valid annotations in ``root/train.mat``."""
    rng = np.random.default_rng(seed)
    images = root / "images"
    recs = []
    W, H = size
    for i in range(n):
        rel = f"sub/img_{i:03d}.jpg"
        arr = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        save_rgb(images / rel, arr, quality=90)
        recs.append(make_record(rel, W, H, rng, K=K))
    c = Collection(root, images, root / "train.mat", recs)
    c.write()
    return c


@pytest.fixture
def collection(tmp_path) -> Collection:
    """Four valid 64 x 48 images with 15 keypoints, masks and a written ``train.mat``."""
    return build_collection(tmp_path)


def synth_training_folder(d: Path, n_train: int, n_test: int, image_size: int, seed: int,
                          subdivisions: int) -> Path:
    """A ``cmr synth`` collection at ``d`` with its SfM cameras and initial mean mesh, laid out
    as ``cmr train DIR`` expects (``train.mat``, ``sfm_train.mat``, ``meanshape_train.npz``)."""
    from cmr_cli.cli import main

    assert main(["synth", str(d), "--n-train", str(n_train), "--n-test", str(n_test), "--image-size",
                 str(image_size), "--seed", str(seed), "--workers", "1"]) == 0
    assert main(["sfm", str(d / "train.mat")]) == 0
    assert main(["init-meanshape", str(d / "sfm_train.mat"), "--subdivisions", str(subdivisions)]) == 0
    return d


SMALL = ["--image-size", "48", "--mask-size", "48", "--tex-render-size", "48", "--uv-size", "16x32",
         "--tex-upconv", "2", "--batch-size", "8", "--device", "cpu"]
"""`cmr train` options for the tiny runs of the tests (48 px, small texture, batch 8, CPU)."""


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A tiny bird collection (16 train, 4 test at 80 px) with its SfM and mean shape, for the
    training tests (one per test module)."""
    return synth_training_folder(tmp_path_factory.mktemp("coll") / "birds", n_train=16, n_test=4, image_size=80,
                                 seed=5, subdivisions=2)
