"""A trained network from a ``cmr train`` checkpoint, for inference (``cmr predict``,
``cmr evaluate``, ``cmr export``).

The network is built on the ``meta`` device (no memory, no random initialisation) and the
checkpoint's tensors are then assigned to it (``load_state_dict(..., assign=True)``), so
every weight is the checkpoint's and nothing about ``torch.nn.init`` changes.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import torch
from torch import Tensor

from ..checkpoint import Checkpoint, load_checkpoint
from ..errors import CmrError
from .net import CMRNet, MeshTopology, ModelConfig

__all__ = ["LoadedModel", "load_model", "first_non_finite"]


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


def load_model(path: str | os.PathLike, device: torch.device | str = "auto") -> LoadedModel:
    """The network of the checkpoint ``path`` on ``device`` (a ``torch.device``, or
    ``auto`` | ``cpu`` | ``cuda``). Floating-point weights of any precision are cast to
    float32; the optimiser state is not needed.

    Raises:
        CmrError: missing / corrupt / foreign checkpoint, one this cmr cannot build, or one
            holding a NaN or infinite weight or mesh value (named).
    """
    if not isinstance(device, torch.device):
        from ..utils import resolve_device

        device = resolve_device(device)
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
        with torch.device("meta"):
            net = CMRNet(cfg, MeshTopology.from_dict(mesh))
        net.load_state_dict(state, strict=True, assign=True)
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        raise CmrError(f"checkpoint does not describe a model this cmr can build ({type(e).__name__}: "
                       f"{str(e).splitlines()[0][:160]})", path) from e
    left = [n for n, t in [*net.named_parameters(), *net.named_buffers()] if t.is_meta]
    if left:  # a tensor CMRNet makes that neither the state dict nor the CPU holds
        raise RuntimeError(f"CMRNet left {left[0]} on the meta device")
    ck.model, ck.optimizer = {}, None  # keep the metadata only
    return LoadedModel(net.to(device).float().eval(), ck)

