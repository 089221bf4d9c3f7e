"""Compact model state for shipping: half precision and 8-bit weights.

A ``cmr train`` checkpoint holds float32 tensors (53 MB for the paper's ResNet-18
model). :func:`compact_state_dict` stores every floating-point tensor in float16 and, for
the big convolution / linear weights (at least ``int8_min_numel`` elements), 8-bit
integers with one float32 scale per output channel (symmetric, ``w ~= q * scale``,
``q`` in [-127, 127]), which brings the model to about 15 MB. :func:`expand_state_dict`
turns such a state back into float32 tensors with the original names; it leaves an
ordinary state unchanged, so loaders call it on every checkpoint.

Layout of a compacted entry ``name`` (all plain tensors, ``weights_only``-loadable):
``name + INT8_SUFFIX`` (int8, the weight's shape) and ``name + SCALE_SUFFIX`` (float32,
``(out_channels,)``).
"""

from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor

__all__ = ["INT8_SUFFIX", "SCALE_SUFFIX", "compact_state_dict", "expand_state_dict", "is_compact"]

INT8_SUFFIX = "::int8"
SCALE_SUFFIX = "::scale"


def compact_state_dict(state: Mapping[str, Tensor], int8_min_numel: int | None = 1_000_000) -> dict[str, Tensor]:
    """The state with float tensors in float16 and weights of at least
    ``int8_min_numel`` elements (and at least 2 dimensions) in per-output-channel int8
    (``None``: no int8). Non-float tensors (e.g. batch-norm counters) are kept as they are."""
    out: dict[str, Tensor] = {}
    for k, v in state.items():
        v = v.detach().cpu()
        if not v.is_floating_point():
            out[k] = v
        elif int8_min_numel is not None and v.dim() >= 2 and v.numel() >= int8_min_numel:
            w = v.float().reshape(v.shape[0], -1)
            scale = w.abs().amax(dim=1).clamp_min(1e-12) / 127.0
            q = torch.round(w / scale[:, None]).clamp_(-127, 127).to(torch.int8)
            out[k + INT8_SUFFIX] = q.reshape(v.shape)
            out[k + SCALE_SUFFIX] = scale
        else:
            out[k] = v.half()
    return out


def is_compact(state: Mapping[str, Tensor]) -> bool:
    """Whether ``state`` holds int8 entries or float16 tensors."""
    return any(k.endswith(INT8_SUFFIX) or (torch.is_tensor(v) and v.dtype == torch.float16) for k, v in state.items())


def expand_state_dict(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """float32 tensors under the original names from a :func:`compact_state_dict` state
    (an ordinary state comes back with float16 tensors widened and nothing else changed).

    Raises:
        ValueError: an int8 entry without its scale, or a scale of the wrong size.
    """
    out: dict[str, Tensor] = {}
    for k, v in state.items():
        if k.endswith(SCALE_SUFFIX):
            continue
        if k.endswith(INT8_SUFFIX):
            name = k[: -len(INT8_SUFFIX)]
            scale = state.get(name + SCALE_SUFFIX)
            if scale is None or scale.dim() != 1 or scale.shape[0] != v.shape[0]:
                raise ValueError(f"8-bit weight {name!r} has no matching per-channel scale")
            out[name] = v.float() * scale.float().reshape(-1, *([1] * (v.dim() - 1)))
        elif v.dtype == torch.float16:
            out[k] = v.float()
        else:
            out[k] = v
    orphans = [k for k in state if k.endswith(SCALE_SUFFIX) and k[: -len(SCALE_SUFFIX)] + INT8_SUFFIX not in state]
    if orphans:
        raise ValueError(f"scale {orphans[0]!r} has no 8-bit weight")
    return out
