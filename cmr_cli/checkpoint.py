"""Checkpoints: tensors and plain metadata, written atomically, read with
``torch.load(..., weights_only=True)``.

A checkpoint file is a ``torch.save`` of one dict holding only tensors, str, int, float,
bool, None, lists, tuples and dicts (so loading executes no pickled code)::

    {"format": "cmr-checkpoint", "format_version": 1,
     "versions": {"cmr": ..., "torch": ...},
     "model_config": {...},          # ModelConfig fields
     "options": {...},               # the training options (plain values)
     "category": {...},              # the category spec JSON
     "mesh": {...},                  # MeshTopology.to_dict(): verts, faces, face_uvs, ...
     "model": {name: tensor},        # CMRNet.state_dict()
     "optimizer": {...} | None,      # torch optimiser state_dict
     "train_state": {...},           # epoch, step, RNG states, ...
     "digest": "sha256 hex"}         # over everything above, in a canonical order

The digest catches edited or mixed-up files; a truncated file fails to unzip; a file of
another format version is refused. All of these raise :class:`CmrError` with one line.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from . import __version__
from .errors import CmrError
from .utils import atomic_path

__all__ = ["CHECKPOINT_FORMAT", "FORMAT_VERSION", "Checkpoint", "save_checkpoint", "load_checkpoint",
           "payload_digest", "keep_copy"]

CHECKPOINT_FORMAT = "cmr-checkpoint"
FORMAT_VERSION = 1
_KEYS = ("format", "format_version", "versions", "model_config", "options", "category", "mesh", "model",
         "optimizer", "train_state")


@dataclass
class Checkpoint:
    """The content of a checkpoint file (see the module doc for the layout).

    Attributes:
        model_config: :class:`cmr_cli.model.ModelConfig` fields.
        mesh: :meth:`cmr_cli.model.MeshTopology.to_dict` of the model's topology.
        category: the category spec JSON (:meth:`CategorySpec.to_json`).
        options: the options the run was started with (plain values; includes the
            texture loss choice and the loss weights).
        model: the model ``state_dict``.
        optimizer: the optimiser ``state_dict`` or None.
        train_state: epoch, global step, RNG states and such (plain values / tensors).
        versions: ``{"cmr": ..., "torch": ...}`` of the writer.
    """

    model_config: dict
    mesh: dict
    category: dict
    options: dict
    model: dict
    optimizer: dict | None = None
    train_state: dict = field(default_factory=dict)
    versions: dict = field(default_factory=lambda: {"cmr": str(__version__), "torch": str(torch.__version__)})


def _feed(h, obj: Any, where: str = "") -> None:
    """Hash ``obj`` in a canonical order; refuse types outside the plain set."""
    if isinstance(obj, Tensor):
        t = obj.detach().cpu().contiguous()
        if t.is_sparse:
            raise CmrError(f"checkpoint field {where} is a sparse tensor, which is not supported")
        h.update(f"T{t.dtype}{tuple(t.shape)};".encode())
        if t.numel():
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.dtype != torch.bool
                     else t.to(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)};".encode())
        for k in sorted(obj, key=lambda x: (type(x).__name__, str(x))):
            if not isinstance(k, (str, int)):
                raise CmrError(f"checkpoint field {where} has a key of type {type(k).__name__}")
            h.update(f"K{type(k).__name__}:{k!s};".encode())
            _feed(h, obj[k], f"{where}.{k}")
    elif isinstance(obj, (list, tuple)):
        h.update(f"{'L' if isinstance(obj, list) else 'U'}{len(obj)};".encode())
        for i, v in enumerate(obj):
            _feed(h, v, f"{where}[{i}]")
    elif obj is None or isinstance(obj, (bool, int, float, str)):
        h.update(f"P{type(obj).__name__}:{obj!r};".encode())
    else:
        raise CmrError(f"checkpoint field {where} has a value of type {type(obj).__name__}, "
                       "which a checkpoint cannot hold (tensors and plain values only)")


def payload_digest(payload: dict) -> str:
    """SHA-256 over the fields of ``payload`` named in the format (not ``digest``)."""
    h = hashlib.sha256()
    for k in _KEYS:
        h.update(f"F{k};".encode())
        _feed(h, payload.get(k), k)
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, ckpt: Checkpoint) -> None:
    """Write ``ckpt`` to ``path`` atomically (a temp file beside it, then a rename), so a
    kill mid-write leaves any previous file intact."""
    payload = {"format": CHECKPOINT_FORMAT, "format_version": FORMAT_VERSION, "versions": {str(k): str(v) for k, v in ckpt.versions.items()},
               "model_config": dict(ckpt.model_config), "options": dict(ckpt.options),
               "category": dict(ckpt.category), "mesh": dict(ckpt.mesh),
               "model": {k: v.detach().cpu() for k, v in ckpt.model.items()},
               "optimizer": ckpt.optimizer, "train_state": dict(ckpt.train_state)}
    json.dumps(payload["options"])  # plain values only (raises TypeError on a bug)
    payload["digest"] = payload_digest(payload)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())


def keep_copy(src: str | os.PathLike, dst: str | os.PathLike) -> bool:
    """Make ``dst`` hold what ``src`` holds, atomically: a hard link to ``src`` where the file
    system allows one, else a copy. Returns True for a link.

    Safe with :func:`save_checkpoint`, which never writes into an existing file but renames
    a new one over it: the next ``latest.pt`` gets a new inode and ``dst`` keeps the old
    content (and from then on its own disk space).
    """
    import shutil

    src, dst = Path(src), Path(dst)
    tmp = dst.with_name(f".{dst.name}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    try:
        os.link(src, tmp)
        linked = True
    except OSError:  # no hard links here (some network and FAT file systems): copy
        shutil.copyfile(src, tmp)
        linked = False
    try:
        os.replace(tmp, dst)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return linked


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CmrError: missing, truncated or corrupt file; not a cmr checkpoint; another format
            version; content that does not match its digest (edited or damaged).
    """
    p = Path(path)
    if not p.is_file():
        raise CmrError("no such checkpoint file", p)
    try:
        with warnings.catch_warnings():  # torch warns about odd pickle protocols: noise, the error says it
            warnings.simplefilter("ignore")
            payload = torch.load(p, map_location=map_location, weights_only=True)
    except (zipfile.BadZipFile, EOFError) as e:
        raise CmrError(f"checkpoint is truncated or corrupt ({type(e).__name__})", p) from e
    except pickle.UnpicklingError as e:
        msg = str(e).splitlines()[0] if str(e) else ""
        if "weights_only" in str(e) or "Unsupported" in str(e):
            raise CmrError("not a cmr checkpoint: it holds objects other than tensors and plain values, "
                           "which are not loaded", p) from e
        raise CmrError(f"checkpoint is truncated or corrupt ({msg[:120]})", p) from e
    except RuntimeError as e:
        raise CmrError(f"checkpoint is truncated or corrupt ({str(e).splitlines()[0][:120]})", p) from e
    except Exception as e:
        raise CmrError(f"cannot read checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:120]})", p) from e
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CmrError("not a cmr checkpoint", p)
    ver = payload.get("format_version")
    if ver != FORMAT_VERSION:
        writer = (payload.get("versions") or {}).get("cmr", "?") if isinstance(payload.get("versions"), dict) else "?"
        raise CmrError(f"checkpoint has format version {ver!r} (written by cmr {writer}); this cmr "
                       f"{__version__} reads version {FORMAT_VERSION}", p)
    missing = [k for k in _KEYS if k not in payload] + ([] if "digest" in payload else ["digest"])
    if missing:
        raise CmrError(f"checkpoint lacks {', '.join(missing)}", p)
    try:
        ok = payload_digest(payload) == payload["digest"]
    except CmrError:
        ok = False
    if not ok:
        raise CmrError("checkpoint content does not match its digest: the file was edited or damaged", p)
    if not isinstance(payload["model"], dict) or not all(isinstance(v, Tensor) for v in payload["model"].values()):
        raise CmrError("checkpoint model state is not a dict of tensors", p)
    from .compact import expand_state_dict

    try:  # a shipped model may hold float16 / 8-bit weights (cmr_cli.compact): widen them
        model = expand_state_dict(payload["model"])
    except ValueError as e:
        raise CmrError(f"checkpoint model state is inconsistent: {e}", p) from e
    return Checkpoint(model_config=payload["model_config"], mesh=payload["mesh"], category=payload["category"],
                      options=payload["options"], model=model, optimizer=payload["optimizer"],
                      train_state=payload["train_state"], versions=payload["versions"])
