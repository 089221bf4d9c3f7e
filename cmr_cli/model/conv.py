"""A ``Conv2d`` that is faster on CPU for tiny output maps.

oneDNN (PyTorch's CPU convolution) is slow on outputs of a few pixels: at the cpu
preset's 64 px crops ResNet-18's ``layer4`` works on 2 x 2 maps, and there its
512 x 512 x 3 x 3 convolutions take about twice as long as the same product written as
``unfold`` + one matrix multiply (figures in benchmarks/README.md). :class:`Conv2d` takes that route for
CPU tensors whose output has at most :data:`SMALL_OUTPUT` positions and keeps
``torch.nn.functional.conv2d`` everywhere else (CUDA included). It is a plain
``nn.Conv2d`` otherwise: same parameters, names and state dict.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Conv2d", "SMALL_OUTPUT", "conv2d_unfold"]

SMALL_OUTPUT = 4
"""Largest output ``H x W`` for which the CPU path uses :func:`conv2d_unfold`."""


def conv2d_unfold(x: Tensor, weight: Tensor, bias: Tensor | None, stride: tuple[int, int],
                  padding: tuple[int, int]) -> Tensor:
    """``F.conv2d(x, weight, bias, stride, padding)`` (dilation 1, one group) as ``unfold``
    and a batched matrix product.

    Args:
        x: ``(B, C, H, W)``.
        weight: ``(O, C, kh, kw)``.
        bias: ``(O,)`` or None.
    Returns:
        ``(B, O, Ho, Wo)``.
    """
    B, _, H, W = x.shape
    O, C, kh, kw = weight.shape
    Ho = (H + 2 * padding[0] - kh) // stride[0] + 1
    Wo = (W + 2 * padding[1] - kw) // stride[1] + 1
    cols = F.unfold(x, (kh, kw), padding=padding, stride=stride)  # (B, C kh kw, Ho Wo)
    y = weight.reshape(O, C * kh * kw) @ cols                     # (B, O, Ho Wo)
    if bias is not None:
        y = y + bias[:, None]
    return y.reshape(B, O, Ho, Wo)


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` with the :func:`conv2d_unfold` route for tiny CPU outputs."""

    def _small(self, x: Tensor) -> bool:
        if x.device.type != "cpu" or x.dim() != 4 or self.groups != 1 or self.padding_mode != "zeros":
            return False
        if self.dilation != (1, 1) or isinstance(self.padding, str):
            return False
        ho = (x.shape[2] + 2 * self.padding[0] - self.kernel_size[0]) // self.stride[0] + 1
        wo = (x.shape[3] + 2 * self.padding[1] - self.kernel_size[1]) // self.stride[1] + 1
        return 0 < ho and 0 < wo and ho * wo <= SMALL_OUTPUT

    def forward(self, x: Tensor) -> Tensor:
        if self._small(x):
            return conv2d_unfold(x, self.weight, self.bias, self.stride, self.padding)
        return super().forward(x)
