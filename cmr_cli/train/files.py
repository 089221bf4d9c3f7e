"""Finding a run's input files, in a collection folder or from explicit paths.

A collection folder as ``cmr synth`` writes it, after ``cmr sfm`` and ``cmr
init-meanshape`` with their default output names::

    DIR/train.mat  DIR/test.mat  DIR/images/  DIR/category.json  DIR/gt/
    DIR/sfm_train.mat  DIR/sfm_test.mat         (cmr sfm DIR/train.mat, --shape for test)
    DIR/meanshape_train.npz                     (cmr init-meanshape DIR/sfm_train.mat)

Explicit flags override what the folder gives.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import CmrError

__all__ = ["RunFiles", "resolve_files", "find_meanshape"]


@dataclass
class RunFiles:
    """Input files of a training or evaluation run (``None``: not given / not found)."""

    annotations: Path
    images: Path
    sfm: Path | None
    meanshape: Path | None
    category: str
    gt_dir: Path | None = None
    split: str = "train"


def find_meanshape(folder: Path, sfm: Path | None = None) -> Path | None:
    """The mean-shape npz of a collection folder: ``meanshape_<x>.npz`` for ``sfm_<x>.mat``
    (``cmr init-meanshape``'s default), ``<sfm stem>_meanshape.npz``, ``meanshape.npz``, else
    the one ``*meanshape*.npz`` there."""
    names = []
    if sfm is not None:
        st = Path(sfm).stem
        if st.startswith("sfm_") and len(st) > 4:
            names.append(f"meanshape_{st[4:]}.npz")  # cmr init-meanshape's default for sfm_<x>.mat
        names += [f"{st}_meanshape.npz", f"meanshape_{st}.npz"]
    names += ["meanshape.npz", "mean_shape.npz"]
    for n in names:
        if (folder / n).is_file():
            return folder / n
    found = sorted(folder.glob("*meanshape*.npz")) + sorted(folder.glob("*mean_shape*.npz"))
    found = list(dict.fromkeys(found))
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        raise CmrError(f"several mean-shape files ({', '.join(p.name for p in found)}); say which with --meanshape",
                       folder)
    return None


def resolve_files(folder: Path | None, split: str, annotations: Path | None, images: Path | None,
                  sfm: Path | None, meanshape: Path | None, category: str | None, need_sfm: bool,
                  need_meanshape: bool) -> RunFiles:
    """Fill in what the explicit paths leave out from ``folder`` (a collection).

    Raises:
        CmrError: a required file is neither given nor found, naming what to pass.
    """
    f = Path(folder) if folder is not None else None
    if f is not None and not f.is_dir():
        raise CmrError("no such collection folder", f)
    if annotations is None:
        if f is None:
            raise CmrError("give a collection folder or --annotations FILE.mat")
        annotations = f / f"{split}.mat"
        if not annotations.is_file():
            raise CmrError(f"no {split}.mat in the collection folder (or pass --annotations)", f)
    annotations = Path(annotations)
    if not annotations.is_file():
        raise CmrError("no such annotation file", annotations)
    base = f if f is not None else annotations.parent
    if images is None:
        images = base / "images"
        if not images.is_dir():
            raise CmrError("no images/ folder beside the annotations (pass --images DIR)", base)
    images = Path(images)
    if not images.is_dir():
        raise CmrError("no such images folder", images)
    if sfm is None:
        cand = base / f"sfm_{annotations.stem}.mat"
        sfm = cand if cand.is_file() else None
        if sfm is None and need_sfm:
            raise CmrError(f"no SfM cameras: run `cmr sfm {annotations}` (writes {cand.name}) or pass --sfm FILE",
                           base)
    elif not Path(sfm).is_file():
        raise CmrError("no such SfM file", sfm)
    if meanshape is None and need_meanshape:
        meanshape = find_meanshape(base, sfm)
        if meanshape is None:
            raise CmrError("no mean shape: run `cmr init-meanshape SFM.mat` or pass --meanshape FILE.npz", base)
    if meanshape is not None and not Path(meanshape).is_file():
        raise CmrError("no such mean-shape file", meanshape)
    if category is None:
        cj = base / "category.json"
        category = str(cj) if cj.is_file() else None
    gt = base / "gt"
    return RunFiles(annotations, images, Path(sfm) if sfm else None, Path(meanshape) if meanshape else None,
                    category, gt if (gt / f"{annotations.stem}.npz").is_file() else None, annotations.stem)
