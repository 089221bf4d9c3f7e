"""The inputs of a training or evaluation run, read and checked: annotations, category,
SfM cameras (:func:`load_training_data`) and the mean shape (:func:`load_meanshape_topology`).

Used by the training loop, by ``cmr evaluate`` and by ``cmr export``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CmrError
from ..model import MeshTopology
from .files import RunFiles

__all__ = ["TrainData", "load_training_data", "load_meanshape_topology"]


def load_meanshape_topology(path: str | os.PathLike) -> tuple[MeshTopology, np.ndarray | None]:
    """``(topology, kp_shape (K, 3))`` from a ``cmr init-meanshape`` npz.

    Raises:
        CmrError: an unreadable or inconsistent file (named).
    """
    from ..sfm.meanshape import load_meanshape

    p = Path(path)
    try:
        ms = load_meanshape(p)
    except CmrError:
        raise
    except Exception as e:
        raise CmrError(f"cannot read the mean shape ({type(e).__name__}: {e})", p) from e
    try:
        topo = MeshTopology.from_symmetric_mesh(ms.mesh, int(ms.subdivisions))
    except CmrError as e:
        raise CmrError(e.message, p) from e
    V = topo.num_verts
    if not np.array_equal(topo.mirror[topo.mirror], np.arange(V)):
        raise CmrError("mean shape's mirror indices are not an involution", p)
    return topo, np.asarray(ms.kp_shape, np.float64)


@dataclass
class TrainData:
    """What :func:`load_training_data` read and checked.

    Attributes:
        records: the annotations in file order (``None`` for unusable entries).
        spec: the :class:`~cmr_cli.data.category.CategorySpec`.
        sfm: the :class:`~cmr_cli.data.annotations.SfmAnnotations` of all records, or None.
        indices: ``(N,)`` int64 file indices of the usable images.
        skipped: ``{reason: count}`` of the images left out.
        summary: the validation's one-line summary.
    """

    records: list
    spec: object
    sfm: object
    indices: np.ndarray
    skipped: dict = field(default_factory=dict)
    summary: str = ""

    def crops(self, images_dir: str | os.PathLike, crop, indices=None, spec=None, **kwargs):
        """A :class:`~cmr_cli.data.dataset.CropDataset` of these images with the
        :class:`~cmr_cli.data.dataset.CropSettings` ``crop``.

        Args:
            images_dir: the images folder.
            indices: a subset of :attr:`indices` (default all of them).
            spec: the category to cut them for (default :attr:`spec`).
            kwargs: passed to the dataset (``cache``, ``require_masks``, ...).
        """
        from ..data.dataset import CropDataset

        return CropDataset(self.records, images_dir, self.spec if spec is None else spec,
                           indices=self.indices if indices is None else indices, sfm=self.sfm, crop=crop, **kwargs)


def load_training_data(files: RunFiles, need_sfm: bool = True, with_masks: bool = True,
                       require_camera: bool = True) -> TrainData:
    """Read and check annotations (skipping bad images), the category and the SfM file;
    with ``require_camera`` images whose SfM camera is not valid are skipped too.

    Raises:
        CmrError: mismatched files (SfM length, category keypoints) or no usable image.
    """
    from ..data import read_sfm
    from ..data.validate import validate_file

    records, result = validate_file(files.annotations, files.images, files.category, with_masks=with_masks,
                                    skip_bad=True)
    spec = result.category
    sfm = None
    good = np.asarray(result.good, dtype=np.int64)
    skipped = dict(result.counts())
    if files.sfm is not None:
        sfm = read_sfm(files.sfm, num_images=len(records))
        if sfm.S is not None and sfm.S.shape[1] != spec.num_keypoints:
            raise CmrError(f"SfM shape has {sfm.S.shape[1]} keypoints but the category {spec.name!r} has "
                           f"{spec.num_keypoints}", files.sfm)
        if sfm.valid is not None and require_camera:
            ok = np.asarray(sfm.valid, dtype=bool)[good]
            if (~ok).any():
                skipped["no_sfm_camera"] = int((~ok).sum())
            good = good[ok]
    elif need_sfm:
        raise CmrError("training needs SfM cameras (--sfm)")
    if good.size == 0:
        raise CmrError(f"no usable image: {result.summary()}", files.annotations)
    return TrainData(records, spec, sfm, good, skipped, result.summary())
