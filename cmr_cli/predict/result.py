"""One image's prediction as plain numpy arrays: :class:`Prediction`, its ``.npz`` file and
its exportable mesh.

This module imports neither torch nor xatlas at import time (``cmr export PRED.npz``
converts a saved prediction without loading a model).

Conventions (see :class:`Prediction`):

- 3D quantities (``verts``, ``mean_verts``, ``kp3d``) are in the model's **canonical**
  object frame (+X the object's right -> left, +Y crown -> tail, +Z dorsal); the mesh
  writers turn them into the glTF frame (:func:`cmr_cli.export.canonical_to_gltf`).
- ``cam`` is the model's camera ``[s, tx, ty, qw, qx, qy, qz]`` in **normalised crop
  coordinates** (x right, y down, [-1, 1] over the crop, the release's ``x_n = 2 x' / S - 1``
  of a crop pixel *index* ``x'``): ``project(X, cam) = s (R(q) X)[:2] + t``.
- ``crop = (x0, y0, L)``: the square crop box in **0-indexed original-image pixels**
  (after the EXIF orientation): its top-left pixel ``(x0, y0)`` (fractional, may be
  negative: pixels outside the image are white) and its side ``L``. An original pixel
  ``x`` lands on crop pixel ``x' = (x - x0) * S / L``; so a normalised crop coordinate
  ``x_n`` is the original pixel ``x = x0 + (x_n + 1) * L / 2`` (:func:`crop_to_image`).
- ``kp2d`` is in **0-indexed original-image pixels** (pixel ``(0, 0)`` is the top-left
  pixel; the release's annotation files are 1-indexed: add 1 to compare).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CmrError
from ..utils import atomic_path, atomic_write_text

__all__ = ["Prediction", "PREDICTION_FORMAT", "PREDICTION_FORMAT_VERSION", "TEXTURE_MODES", "save_prediction",
           "load_prediction", "prediction_mesh", "prediction_json", "crop_to_image", "image_to_crop"]

PREDICTION_FORMAT = "cmr-prediction"
PREDICTION_FORMAT_VERSION = 1
TEXTURE_MODES = ("predicted", "sampled", "transferred")
"""How :attr:`Prediction.uv_image` was made: the model's texture flow (``predicted``), the
paper's appendix baseline of painting visible pixels (``sampled``), or another image's
predicted texture (``transferred``, ``cmr texture-transfer``)."""


def crop_to_image(xy_n: np.ndarray, crop) -> np.ndarray:
    """Normalised crop coordinates ``(..., 2)`` -> 0-indexed original pixels ``(..., 2)``
    for ``crop = (x0, y0, L)`` (see the module doc)."""
    x0, y0, L = (float(v) for v in np.asarray(crop, np.float64).reshape(3))
    p = np.asarray(xy_n, dtype=np.float64)
    return np.stack([x0 + (p[..., 0] + 1.0) * L / 2.0, y0 + (p[..., 1] + 1.0) * L / 2.0], axis=-1)


def image_to_crop(xy: np.ndarray, crop) -> np.ndarray:
    """The inverse of :func:`crop_to_image`."""
    x0, y0, L = (float(v) for v in np.asarray(crop, np.float64).reshape(3))
    p = np.asarray(xy, dtype=np.float64)
    return np.stack([2.0 * (p[..., 0] - x0) / L - 1.0, 2.0 * (p[..., 1] - y0) / L - 1.0], axis=-1)


_FLOAT_ARRAYS = ("verts", "face_uvs", "cam", "crop", "uv_image", "kp3d", "kp2d", "mean_verts")
"""The float arrays of a :class:`Prediction`; all must be finite."""


@dataclass
class Prediction:
    """What the model predicts for one image (V vertices, F faces, K keypoints).

    Attributes:
        source: the input image (path as given, or a name).
        verts: ``(V, 3)`` float32 predicted vertices, canonical frame.
        faces: ``(F, 3)`` int64 faces, outward (counter-clockwise seen from outside).
        face_uvs: ``(F, 3, 2)`` float32 per-corner spherical UVs in [-1, 1] (``u`` may pass
            1 on faces across the seam), the UV map of ``uv_image``.
        cam: ``(7,)`` float32 ``[s, tx, ty, qw, qx, qy, qz]`` in normalised crop coordinates
            (the model's camera; see the module doc).
        crop: ``(3,)`` float64 ``[x0, y0, L]`` square crop box, 0-indexed original pixels.
        uv_image: ``(3, Huv, Wuv)`` float32 RGB texture in [0, 1] in the spherical map.
        kp3d: ``(K, 3)`` float32 3D keypoints (canonical frame).
        kp2d: ``(K, 2)`` float32 projected keypoints in 0-indexed original-image pixels.
        keypoint_names: the K names.
        category: the model's category name (e.g. ``cub``).
        mean_verts: ``(V, 3)`` float32 the model's learned mean shape.
        texture_mode: one of :data:`TEXTURE_MODES`.
        image_size: ``(2,)`` int64 ``[W, H]`` of the original image (displayed orientation).
        crop_size: the network's input side ``S`` in pixels.
        crop_from: how the box was chosen: ``bbox``, ``mask`` or ``image`` (whole image).
        model: the checkpoint the prediction came from.
        texture_source: for ``transferred`` textures, the image the texture came from.
        refine: what ``--refine`` did (:meth:`~cmr_cli.predict.predictor.Predictor.predict`:
            ``steps``, ``iou_before``, ``iou_after``, ``hypothesis``, ``network_hypothesis``,
            ``keypoints``, ``seconds``, and the target's ``mask_source``), or empty: a one-pass
            prediction.
    """

    source: str
    verts: np.ndarray
    faces: np.ndarray
    face_uvs: np.ndarray
    cam: np.ndarray
    crop: np.ndarray
    uv_image: np.ndarray
    kp3d: np.ndarray
    kp2d: np.ndarray
    keypoint_names: list[str]
    category: str
    mean_verts: np.ndarray
    texture_mode: str = "predicted"
    image_size: np.ndarray = field(default_factory=lambda: np.zeros(2, np.int64))
    crop_size: int = 0
    crop_from: str = "image"
    model: str = ""
    texture_source: str = ""
    refine: dict = field(default_factory=dict)

    def __post_init__(self):
        """Coerce the arrays and check them (raises ValueError naming the field: shapes
        consistent and non-empty, faces whole numbers inside the mesh, every float array
        finite, the crop side positive). :func:`load_prediction` and
        :meth:`~cmr_cli.predict.predictor.Predictor.predict` turn it into a CmrError naming
        the file / image."""
        raw_faces = np.asarray(self.faces)
        if raw_faces.dtype.kind == "f" and raw_faces.size and not (
                np.all(np.isfinite(raw_faces)) and np.all(raw_faces == np.round(raw_faces))):
            raise ValueError("faces must be whole vertex indices")
        if raw_faces.dtype.kind not in "iuf" and raw_faces.size:
            raise ValueError(f"faces must be integer vertex indices, got dtype {raw_faces.dtype}")
        self.verts = np.asarray(self.verts, np.float32)
        self.faces = np.asarray(raw_faces, np.int64)
        self.face_uvs = np.asarray(self.face_uvs, np.float32)
        self.cam = np.asarray(self.cam, np.float32).reshape(-1)
        self.crop = np.asarray(self.crop, np.float64).reshape(-1)
        self.uv_image = np.asarray(self.uv_image, np.float32)
        self.kp3d = np.asarray(self.kp3d, np.float32)
        self.kp2d = np.asarray(self.kp2d, np.float32)
        self.mean_verts = np.asarray(self.mean_verts, np.float32)
        self.image_size = np.asarray(self.image_size, np.int64).reshape(-1)
        self.keypoint_names = [str(n) for n in self.keypoint_names]
        self.refine = dict(self.refine or {})
        V, F, K = (a.shape[0] if a.ndim else 0 for a in (self.verts, self.faces, self.kp3d))
        # Lazy checks, in order: a later one may assume the earlier ones hold.
        checks = [
            (lambda: self.verts.ndim == 2 and self.verts.shape[1] == 3 and V > 0,
             lambda: f"verts must be (V, 3) with V >= 1, got {self.verts.shape}"),
            (lambda: self.faces.ndim == 2 and self.faces.shape[1] == 3 and F > 0,
             lambda: f"faces must be (F, 3) with F >= 1, got {self.faces.shape}"),
            (lambda: self.faces.min() >= 0 and self.faces.max() < V,
             lambda: "faces index vertices outside the mesh"),
            (lambda: self.face_uvs.shape == (F, 3, 2),
             lambda: f"face_uvs must be ({F}, 3, 2), got {self.face_uvs.shape}"),
            (lambda: self.cam.shape == (7,), lambda: f"cam must have 7 numbers, got {self.cam.shape}"),
            (lambda: self.crop.shape == (3,), lambda: f"crop must be [x0, y0, L], got shape {self.crop.shape}"),
            (lambda: self.uv_image.ndim == 3 and self.uv_image.shape[0] == 3 and min(self.uv_image.shape[1:]) >= 1,
             lambda: f"uv_image must be (3, H, W) with H, W >= 1, got {self.uv_image.shape}"),
            (lambda: self.kp3d.ndim == 2 and self.kp3d.shape[1] == 3,
             lambda: f"kp3d must be (K, 3), got {self.kp3d.shape}"),
            (lambda: self.kp2d.shape == (K, 2), lambda: f"kp2d must be ({K}, 2), got {self.kp2d.shape}"),
            (lambda: len(self.keypoint_names) == K,
             lambda: f"{len(self.keypoint_names)} keypoint names for {K} keypoints"),
            (lambda: self.mean_verts.shape == self.verts.shape,
             lambda: f"mean_verts must be {self.verts.shape}, got {self.mean_verts.shape}"),
            (lambda: self.texture_mode in TEXTURE_MODES, lambda: f"unknown texture mode {self.texture_mode!r}"),
            (lambda: self.image_size.shape == (2,),
             lambda: f"image_size must be [W, H], got shape {self.image_size.shape}"),
        ]
        for name in _FLOAT_ARRAYS:
            a = getattr(self, name)
            checks.append((lambda a=a: bool(np.all(np.isfinite(a))),
                           lambda name=name: f"{name} holds NaN or infinite values"))
        checks.append((lambda: self.crop[2] > 0, lambda: f"crop side L must be positive, got {self.crop[2]:g}"))
        for ok, msg in checks:
            if not ok():
                raise ValueError(msg())

    @property
    def num_verts(self) -> int:
        return int(len(self.verts))

    @property
    def num_keypoints(self) -> int:
        return int(len(self.kp3d))


_ARRAYS = ("verts", "faces", "face_uvs", "cam", "crop", "uv_image", "kp3d", "kp2d", "mean_verts", "image_size")
_STRINGS = ("source", "category", "texture_mode", "crop_from", "model", "texture_source")


def save_prediction(pred: Prediction, path: str | os.PathLike) -> Path:
    """Write ``pred`` to ``path`` (``.npz``, atomically; no pickled objects: strings are
    stored as numpy unicode arrays, so ``np.load(path, allow_pickle=False)`` reads it).

    Keys: the array attributes of :class:`Prediction` under their names, the string
    attributes, ``keypoint_names`` ``(K,)`` unicode, ``crop_size``, ``refine_json`` (only for
    a refined prediction: :attr:`Prediction.refine` as a JSON string) and ``format`` /
    ``format_version`` (``cmr-prediction`` / 1).

    Raises:
        CmrError: the path does not end in ``.npz`` or cannot be written (any previous
            file is left intact).
    """
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise CmrError("a prediction file must end in .npz", path)
    data = {k: np.asarray(getattr(pred, k)) for k in _ARRAYS}
    for k in _STRINGS:
        data[k] = np.array(str(getattr(pred, k)))
    data["keypoint_names"] = np.array(pred.keypoint_names, dtype=np.str_).reshape(-1)
    data["crop_size"] = np.array(int(pred.crop_size), np.int64)
    if pred.refine:
        data["refine_json"] = np.array(json.dumps(pred.refine))
    data["format"] = np.array(PREDICTION_FORMAT)
    data["format_version"] = np.array(PREDICTION_FORMAT_VERSION, np.int64)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **data)
            f.flush()
            os.fsync(f.fileno())
    return path


def load_prediction(path: str | os.PathLike) -> Prediction:
    """Read a file written by :func:`save_prediction`.

    Raises:
        CmrError (one line naming the file): missing, truncated or not an npz; an npz that
        is not a cmr prediction (another program's arrays, or objects needing pickle);
        another format version; missing or malformed fields.
    """
    p = Path(path)
    if not p.is_file():
        raise CmrError("no such prediction file" if not p.is_dir() else "is a folder, not a prediction file", p)
    try:
        with np.load(p, allow_pickle=False) as z:
            files = set(z.files)
            if "format" not in files:
                raise CmrError("not a cmr prediction file (no 'format' entry; write one with cmr predict -o X.npz)", p)
            fmt = str(z["format"][()])
            if fmt != PREDICTION_FORMAT:
                raise CmrError(f"not a cmr prediction file (format {fmt[:40]!r})", p)
            ver = int(z["format_version"][()]) if "format_version" in files else None
            if ver != PREDICTION_FORMAT_VERSION:
                raise CmrError(f"prediction file has format version {ver}; this cmr reads version "
                               f"{PREDICTION_FORMAT_VERSION}", p)
            need = set(_ARRAYS) | set(_STRINGS) | {"keypoint_names", "crop_size"}
            missing = sorted(need - files)
            if missing:
                raise CmrError(f"prediction file lacks {', '.join(missing)}", p)
            kw = {k: np.array(z[k]) for k in _ARRAYS}
            kw.update({k: str(z[k][()]) for k in _STRINGS})
            kw["keypoint_names"] = [str(s) for s in np.atleast_1d(z["keypoint_names"]).tolist()]
            kw["crop_size"] = int(z["crop_size"][()])
            if "refine_json" in files:
                try:
                    kw["refine"] = json.loads(str(z["refine_json"][()]))
                except ValueError:
                    raise CmrError("prediction file's refine_json entry is not JSON", p) from None
                if not isinstance(kw["refine"], dict):
                    raise CmrError("prediction file's refine_json entry is not a JSON object", p)
    except CmrError:
        raise
    except (zipfile.BadZipFile, EOFError) as e:
        raise CmrError(f"prediction file is truncated or corrupt ({type(e).__name__})", p) from e
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise CmrError("not a cmr prediction file: it holds pickled objects, which are not loaded", p) from e
        raise CmrError(f"cannot read prediction file ({str(e).splitlines()[0][:160]})", p) from e
    except Exception as e:
        raise CmrError(f"cannot read prediction file ({type(e).__name__}: {str(e).splitlines()[0][:160]})", p) from e
    try:
        return Prediction(**kw)
    except (ValueError, TypeError) as e:
        raise CmrError(f"malformed prediction file: {e}", p) from e


def prediction_mesh(pred: Prediction, atlas_size: int = 1024, texture: str = "predicted", *,
                    atlas=None, name: str | None = None):
    """The exportable :class:`cmr_cli.export.TexturedMesh` of a prediction.

    Args:
        pred: the prediction.
        atlas_size: side of the square baked texture, texels.
        texture: ``"predicted"`` -- bake ``pred.uv_image`` (whatever
            :attr:`Prediction.texture_mode` made it) into an xatlas atlas of the
            predicted mesh (:func:`cmr_cli.export.bake_atlas`), so viewers show no seam
            smear; ``"none"`` -- the untextured mesh.
        atlas: a :func:`cmr_cli.export.compute_atlas` of this topology to reuse (skips
            xatlas, e.g. one atlas for a whole batch); None computes it on ``pred.verts``.
        name: mesh / material name (default: the source file's stem).

    Returns:
        a TexturedMesh in the canonical frame with the keypoints attached as named
        points (``keypoints=kp3d``, ``keypoint_names``); the GLB writer turns them into
        named nodes (``markers=True`` adds visible markers).
    """
    from ..export import TexturedMesh, bake_atlas

    nm = name or (Path(pred.source).stem if pred.source else "cmr_mesh") or "cmr_mesh"
    kp = np.asarray(pred.kp3d, np.float64)
    if texture == "none":
        return TexturedMesh(pred.verts, pred.faces, keypoints=kp, keypoint_names=list(pred.keypoint_names), name=nm)
    if texture != "predicted":
        raise CmrError(f"unknown texture {texture!r}: use predicted or none")
    return bake_atlas(pred.verts, pred.faces, pred.face_uvs, pred.uv_image, int(atlas_size), atlas=atlas,
                      keypoints=kp, keypoint_names=list(pred.keypoint_names), name=nm)


def prediction_json(pred: Prediction, files: dict | None = None) -> dict:
    """A JSON-ready summary (what ``cmr predict --json`` writes): the camera (the 7
    numbers and the rotation matrix), the crop box, the 2D keypoints (0-indexed original
    pixels) and 3D keypoints (canonical frame) by name, and ``files`` (output paths)."""
    q = pred.cam[3:7].astype(np.float64)
    q = q / max(np.linalg.norm(q), 1e-12)
    w, x, y, z = q
    R = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return {
        "format": "cmr-prediction-json", "format_version": PREDICTION_FORMAT_VERSION,
        "source": pred.source, "model": pred.model, "category": pred.category,
        "texture_mode": pred.texture_mode, "texture_source": pred.texture_source or None,
        "image_size": [int(v) for v in pred.image_size],
        "crop": {"x0": float(pred.crop[0]), "y0": float(pred.crop[1]), "size": float(pred.crop[2]),
                 "from": pred.crop_from, "pixels": "0-indexed original-image pixels", "crop_size": int(pred.crop_size)},
        "camera": {"scale": float(pred.cam[0]), "translation": [float(pred.cam[1]), float(pred.cam[2])],
                   "quaternion_wxyz": [float(v) for v in pred.cam[3:7]],
                   "rotation": [[float(v) for v in r] for r in R],
                   "convention": "x2d = scale * (R X)[:2] + translation, normalised crop coordinates "
                                 "in [-1, 1], x right, y down; X in the canonical frame"},
        "keypoints_2d": {n: [float(v) for v in p] for n, p in zip(pred.keypoint_names, pred.kp2d)},
        "keypoints_2d_pixels": "0-indexed original-image pixels (x right, y down)",
        "keypoints_3d": {n: [float(v) for v in p] for n, p in zip(pred.keypoint_names, pred.kp3d)},
        "keypoints_3d_frame": "canonical (+X right->left, +Y crown->tail, +Z dorsal)",
        "num_verts": pred.num_verts, "num_faces": int(len(pred.faces)),
        "refine": dict(pred.refine) if pred.refine else None,
        "files": dict(files or {}),
    }


def write_prediction_json(pred: Prediction, path: str | os.PathLike, files: dict | None = None) -> Path:
    """Write :func:`prediction_json` to ``path`` atomically."""
    atomic_write_text(path, json.dumps(prediction_json(pred, files), indent=2) + "\n")
    return Path(path)


__all__.append("write_prediction_json")
