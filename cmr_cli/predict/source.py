"""Finding a saved prediction: a ``.npz`` written by ``cmr predict -o PRED.npz``, or the
``cmr predict --json`` file that names one (for ``cmr export``).

A JSON names its mesh under ``files.mesh`` as ``cmr predict`` was given it; a relative
name is looked up from the JSON's folder first, and the ``.npz`` found must be the
prediction the JSON describes (same source, camera within 1e-6, vertex count).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from ..errors import CmrError
from .result import Prediction, load_prediction

__all__ = ["PredictionSource", "load_prediction_source", "source_images"]


class PredictionSource(NamedTuple):
    """A loaded prediction and where it came from.

    Attributes:
        npz: the prediction file.
        prediction: its contents (:class:`~cmr_cli.predict.result.Prediction`).
        doc: the ``cmr predict --json`` file's contents when that named it, else None.
    """

    npz: Path
    prediction: Prediction
    doc: Optional[dict]


def _prediction_json(source: Path) -> tuple[dict, list[Path]]:
    """A ``cmr predict --json`` file's contents and where the prediction ``.npz`` it
    names under ``files.mesh`` may be, in order: relative to the JSON's folder, then the
    name alone beside the JSON, then (``cmr predict`` writes the path as it was given)
    relative to the current folder; an absolute path as it is, then its name beside the
    JSON. Only existing files are listed."""
    try:
        doc = json.loads(source.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CmrError(f"cannot read the JSON file ({type(e).__name__}: {str(e)[:120]})", source) from e
    if not isinstance(doc, dict) or doc.get("format") != "cmr-prediction-json":
        raise CmrError("not a cmr prediction JSON (cmr predict --json writes one)", source)
    mesh = (doc.get("files") or {}).get("mesh") if isinstance(doc.get("files"), dict) else None
    if not isinstance(mesh, str) or not mesh.lower().endswith(".npz"):
        raise CmrError("the JSON holds the camera and keypoints, not the mesh"
                       + (f" (its mesh went to {mesh})" if isinstance(mesh, str) else "")
                       + ": save the prediction itself with `cmr predict IMAGE -o PRED.npz` and export that", source)
    m = Path(mesh)
    cands = [m, source.parent / m.name] if m.is_absolute() else [source.parent / m, source.parent / m.name, m]
    out, seen = [], set()
    for c in cands:
        key = os.path.abspath(c)
        if key not in seen and c.is_file():
            seen.add(key)
            out.append(c)
    if not out:
        raise CmrError(f"the prediction it names ({mesh}) is not there (looked in the JSON's folder"
                       + ("" if m.is_absolute() else " and the current folder") + ")", source)
    return doc, out


def _json_mismatch(doc: dict, pred) -> Optional[str]:
    """Why ``pred`` is not the prediction the JSON ``doc`` describes (its source, its
    camera within 1e-6, its vertex count), or None when it is."""
    if doc.get("source") != pred.source:
        return f"its source is {pred.source!r}, the JSON's {doc.get('source')!r}"
    try:
        cam = doc["camera"]
        want = np.array([cam["scale"], *cam["translation"], *cam["quaternion_wxyz"]], np.float64)
    except (KeyError, TypeError, ValueError):
        return "the JSON has no camera to check it against"
    if want.shape != (7,) or not np.all(np.abs(want - np.asarray(pred.cam, np.float64)) <= 1e-6):
        return "its camera differs from the JSON's"
    if "num_verts" in doc and doc["num_verts"] != pred.num_verts:
        return f"it has {pred.num_verts} vertices, the JSON {doc['num_verts']}"
    return None


def load_prediction_source(source: str | os.PathLike) -> PredictionSource:
    """The prediction a ``.npz`` holds, or that a ``cmr predict --json`` file names (the
    first of :func:`_prediction_json`'s candidates that is the prediction the JSON
    describes).

    Raises:
        CmrError: an unreadable file, a JSON that is not a prediction's or names no
            ``.npz``, or no candidate that is the prediction it describes.
    """
    source = Path(source)
    if source.suffix.lower() != ".json":
        return PredictionSource(source, load_prediction(source), None)
    doc, cands = _prediction_json(source)
    first = None
    for c in cands:
        try:
            pred = load_prediction(c)
        except CmrError as e:
            first = first or str(e)
            continue
        why = _json_mismatch(doc, pred)
        if why is None:
            return PredictionSource(c, pred, doc)
        first = first or f"{c} is not the prediction this JSON describes ({why})"
    raise CmrError(first + (f" (nor is any other of {', '.join(map(str, cands[1:]))})" if len(cands) > 1 else ""),
                   source)


def source_images(src: PredictionSource) -> list[Path]:
    """Where the image a prediction came from may be: its ``source`` as written, beside
    the prediction file, and the JSON's ``files.image`` (e.g. to refuse overwriting it)."""
    npz, pred, doc = src
    names = [pred.source] if pred.source else []
    files = doc.get("files") if isinstance(doc, dict) else None
    if isinstance(files, dict) and isinstance(files.get("image"), str):
        names.append(files["image"])
    out = []
    for n in names:
        p = Path(n)
        out += [p] if p.is_absolute() else [p, npz.parent / p, npz.parent / p.name]
    return out
