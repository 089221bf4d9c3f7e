"""A trained network from a ``cmr train`` checkpoint, for inference (``cmr predict``,
``cmr evaluate``, ``cmr export``).

The network is built on the ``meta`` device (no memory, no random initialisation) and the
checkpoint's tensors are then assigned to it (``load_state_dict(..., assign=True)``), so
every weight is the checkpoint's and nothing about ``torch.nn.init`` changes. The model's
own initialisers skip meta modules (:func:`cmr_cli.model.resnet.is_meta_module`): an
in-place op on a meta tensor imports PyTorch's decompositions and sympy, 1-2.8 s of a
``cmr predict`` start-up (a CPU build takes 0.2-0.3 s, the meta build about 0.01 s).

Before a file is read, :func:`checkpoint_file` says plainly what it is when it is not a
checkpoint (a text file, an image, a prediction ``.npz``, a torch file of something
else), and takes a ``cmr train`` run folder's ``latest.pt``.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from ..checkpoint import Checkpoint, load_checkpoint
from ..errors import CmrError
from .net import CMRNet, MeshTopology, ModelConfig, check_free_smoothing_operators

__all__ = ["LoadedModel", "load_model", "first_non_finite", "checkpoint_file", "not_a_checkpoint"]

EXPECTED = "a checkpoint written by `cmr train` (RUN/latest.pt, or the run folder RUN)"
"""What a checkpoint argument takes, for the error messages."""

_IMAGE_MAGIC = ((b"\xff\xd8\xff", "JPEG"), (b"\x89PNG\r\n\x1a\n", "PNG"), (b"GIF8", "GIF"), (b"BM", "BMP"),
                (b"II*\0", "TIFF"), (b"MM\0*", "TIFF"))
_MAX_PICKLE = 64 << 20  # a torch file's data.pkl read to look for the cmr format tag (tensors are stored apart)


def not_a_checkpoint(path: str | os.PathLike) -> str | None:
    """What ``path`` is when it is plainly not a cmr checkpoint (e.g. ``a text file``,
    ``an image (JPEG)``, ``a torch file of something else``), from its first
    bytes and, for a torch zip file, its pickled structure (a cmr checkpoint's names its
    format, ``cmr-checkpoint``; the tensors are not read). None when it may be one (a
    truncated or damaged file is left to :func:`~cmr_cli.checkpoint.load_checkpoint` to
    name)."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if not head:
        return "an empty file"
    for magic, name in _IMAGE_MAGIC:
        if head.startswith(magic):
            return f"an image ({name})"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "an image (WebP)"
    if head.startswith(b"MATLAB"):
        return "a MATLAB .mat file"
    if head.startswith(b"glTF"):
        return "a glTF mesh (.glb)"
    if head.startswith(b"PK\x03\x04"):
        try:
            with zipfile.ZipFile(p) as z:
                names = z.namelist()
                pkl = [n for n in names if n == "data.pkl" or n.endswith("/data.pkl")]
                if not pkl:
                    if names and all(n.endswith(".npy") for n in names):
                        return "a NumPy .npz archive (a saved prediction is one: `cmr export` reads it)"
                    return "a zip archive"
                info = z.getinfo(pkl[0])
                if info.file_size > _MAX_PICKLE:
                    return None
                data = z.read(pkl[0])
        except (zipfile.BadZipFile, OSError, RuntimeError, ValueError):
            return None  # truncated: load_checkpoint says so
        if b"cmr-checkpoint" not in data:
            return "a torch file of something else (its content has no 'format': 'cmr-checkpoint')"
        return None
    if head[:1] == b"\x80":  # a legacy (non-zip) torch pickle: load_checkpoint reads it
        return None
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return None
    if "\0" not in text:
        return "a text file"
    return None


def checkpoint_file(path: str | os.PathLike, flag: str | None = None) -> Path:
    """The checkpoint file that ``path`` names: the file itself, or in a ``cmr train`` run
    folder its ``latest.pt``. ``flag`` (e.g. ``--model``, ``$CMR_MODEL``) is named in the
    errors.

    Raises:
        CmrError: ``path`` is missing, a folder without ``latest.pt``, or a file that is
            plainly not a checkpoint (:func:`not_a_checkpoint`: said what it is and what
            was expected).
    """
    p = Path(path)
    via = f" ({flag})" if flag else ""
    if p.is_dir():
        latest = p / "latest.pt"
        if latest.is_file():
            return latest
        raise CmrError(f"is a folder without latest.pt{via}; expected {EXPECTED}", p)
    if not p.exists():
        raise CmrError(f"no such checkpoint file{via}; expected {EXPECTED}", p)
    what = not_a_checkpoint(p)
    if what is not None:
        raise CmrError(f"is {what}, not a cmr checkpoint{via}; expected {EXPECTED}", p)
    return p


class LoadedModel(NamedTuple):
    """``net``: the :class:`CMRNet` in eval mode, float32, on the device asked for (its
    parameters still require gradients, as a built network's do: turning that off changes
    which CPU convolution kernels run, and so the last bits of the outputs);
    ``checkpoint``: the :class:`Checkpoint` with its
    weights and optimiser state dropped (``model == {}``, ``optimizer is None``)."""

    net: CMRNet
    checkpoint: Checkpoint


def first_non_finite(tensors: dict) -> str | None:
    """The name of the first floating-point tensor of ``tensors`` holding a NaN or an
    infinity (None when all are finite).

    A tensor's sum is finite when all its values are (a NaN or an infinity makes it NaN or
    infinite), and summing allocates nothing, unlike ``isfinite(v).all()``; a non-finite
    sum of finite values (an overflow) is told apart by the exact check."""
    for k, v in tensors.items():
        if (isinstance(v, Tensor) and v.is_floating_point() and v.numel()
                and not bool(torch.isfinite(v.sum())) and not bool(torch.isfinite(v).all())):
            return str(k)
    return None


def _float32(tensors: dict) -> dict:
    return {k: (v.float() if isinstance(v, Tensor) and v.is_floating_point() else v) for k, v in tensors.items()}


def _stored_smoother(cfg: ModelConfig, topo: MeshTopology, mesh: dict, path: Path) -> Tensor | None:
    """The smooth shape basis's operators a checkpoint's ``mesh`` stores
    (:meth:`CMRNet.checkpoint_mesh`), checked against its mesh and ``shape_smoothing``;
    None when it stores none (older checkpoints: :class:`CMRNet` builds them).

    Raises:
        CmrError: operators that are not the mesh's at the model's ``shape_smoothing`` (one
            line saying how), or operators in a model without a smooth basis.
    """
    ops = mesh.get("smoothing_operators")
    if ops is None:
        return None
    lam = float(cfg.shape_smoothing)
    if lam <= 0:
        raise CmrError("checkpoint stores smoothing operators for a model without a smooth shape basis "
                       "(shape_smoothing 0)", path)
    stored = mesh.get("smoothing_lam")
    if not isinstance(stored, (int, float)) or float(stored) != lam:
        raise CmrError(f"checkpoint's smoothing operators are for shape_smoothing {stored!r}, its model's is "
                       f"{lam:g}", path)
    if not isinstance(ops, Tensor):
        raise CmrError(f"checkpoint's smoothing operators are a {type(ops).__name__}, not a tensor", path)
    why = check_free_smoothing_operators(topo, lam, ops)
    if why is not None:
        raise CmrError(f"checkpoint's smoothing operators do not match its mesh ({topo.num_verts} vertices, "
                       f"shape_smoothing {lam:g}): {why}", path)
    return ops


def load_model(path: str | os.PathLike, device: torch.device | str = "auto") -> LoadedModel:
    """The network of the checkpoint ``path`` on ``device`` (a ``torch.device``, or
    ``auto`` | ``cpu`` | ``cuda``). Floating-point weights of any precision are cast to
    float32; the optimiser state is not needed.

    Raises:
        CmrError: missing / corrupt / foreign checkpoint (:func:`checkpoint_file`: a run
            folder gives its ``latest.pt``), one this cmr cannot build, or one holding a
            NaN or infinite weight or mesh value (named).
    """
    if not isinstance(device, torch.device):
        from ..utils import resolve_device

        device = resolve_device(device)
    path = checkpoint_file(path)
    ck = load_checkpoint(path)
    state = _float32(ck.model)
    # After the cast: a float64 weight past float32's range is infinite too.
    bad = first_non_finite(state)
    if bad is not None:
        raise CmrError(f"checkpoint holds NaN/inf weights: {bad}", path)
    try:
        cfg = ModelConfig.from_dict(ck.model_config)
        mesh = _float32(ck.mesh)
        bad = first_non_finite(mesh)
        if bad is not None:
            raise CmrError(f"checkpoint's mesh holds NaN/inf values: {bad}", path)
        topo = MeshTopology.from_dict(mesh)
        smoother = _stored_smoother(cfg, topo, mesh, path)
        with torch.device("meta"):
            net = CMRNet(cfg, topo, smoother=smoother)
        net.load_state_dict(state, strict=True, assign=True)
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        raise CmrError(f"checkpoint does not describe a model this cmr can build ({type(e).__name__}: "
                       f"{str(e).splitlines()[0][:160]})", path) from e
    left = [n for n, t in [*net.named_parameters(), *net.named_buffers()] if t.is_meta]
    if left:  # a tensor CMRNet makes that neither the state dict nor the CPU holds
        raise RuntimeError(f"CMRNet left {left[0]} on the meta device")
    ck.model, ck.optimizer = {}, None  # keep the metadata only
    return LoadedModel(net.to(device).float().eval(), ck)

