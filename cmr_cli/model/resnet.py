"""ResNet-18 through ``layer4`` in plain torch, with torchvision's parameter names.

The module tree (``conv1``, ``bn1``, ``layer1.0.conv1``, ..., ``layer4.1.bn2``, with
``downsample.0`` / ``downsample.1`` on the first block of layers 2-4) is the one of
``torchvision.models.resnet18`` minus ``fc``, so a torchvision ResNet-18 ``state_dict``
file (for example the ImageNet weights a user already has) loads into it with
:func:`load_backbone_weights`, strictly on every ResNet parameter and buffer. Nothing is
downloaded and torchvision is not needed.

Input ``(B, 3, H, W)`` normalised with :data:`IMAGENET_MEAN` / :data:`IMAGENET_STD`;
output ``(B, 512, H/32, W/32)`` (rounded up per stride-2 stage).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ..errors import CmrError
from .conv import Conv2d

__all__ = ["BasicBlock", "ResNet18Trunk", "is_meta_module", "IMAGENET_MEAN", "IMAGENET_STD", "BackboneLoad",
           "load_backbone_weights", "trunk_output_size"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """torchvision's ResNet ``BasicBlock`` (two 3x3 convs, identity or 1x1 shortcut)."""

    expansion = 1

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv3x3(cin, cout, stride)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(cout, cout)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(Conv2d(cin, cout, kernel_size=1, stride=stride, bias=False),
                                            nn.BatchNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """ResNet-18 ``conv1 .. layer4`` (no pooling head, no ``fc``); torchvision names.

    ``forward(x (B, 3, H, W)) -> (B, 512, h, w)`` with ``h, w`` from
    :func:`trunk_output_size`. Weights start with torchvision's initialisation
    (Kaiming-normal convs, BN weight 1 / bias 0).
    """

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        for m in self.modules():
            if is_meta_module(m):
                continue  # a shell for a checkpoint's weights (cmr_cli.model.load): nothing to draw
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def is_meta_module(module: nn.Module) -> bool:
    """Whether ``module``'s own parameters are on the ``meta`` device, as when
    :func:`cmr_cli.model.load.load_model` builds a shell for a checkpoint's weights.

    The model's own initialisers skip such modules: their values are replaced anyway, and
    ``normal_`` or an in-place op on a meta tensor runs PyTorch's Python meta kernels,
    whose first use imports its decompositions and sympy (1-2.8 s of a ``cmr predict``
    start-up). ``nn.Conv2d`` and ``nn.Linear``'s own ``uniform_`` are cheap there.
    """
    p = next(module.parameters(recurse=False), None)
    return p is not None and p.is_meta


def _down(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


def trunk_output_size(size: int) -> int:
    """Spatial size of :class:`ResNet18Trunk`'s output for an input of side ``size``."""
    n = _down(size, 7, 2, 3)   # conv1
    n = _down(n, 3, 2, 1)      # maxpool
    for _ in range(3):         # layer2..4
        n = _down(n, 3, 2, 1)
    return n


class BackboneLoad(NamedTuple):
    """What :func:`load_backbone_weights` did.

    Attributes:
        loaded: number of trunk tensors set from the file.
        ignored: keys of the file outside the trunk (``fc.weight``, ``fc.bias``).
        defaulted: trunk keys absent from the file but optional (``num_batches_tracked``,
            missing from older torchvision files); they keep their value.
    """

    loaded: int
    ignored: tuple[str, ...]
    defaulted: tuple[str, ...]


def load_backbone_weights(trunk: ResNet18Trunk, path: str | os.PathLike) -> BackboneLoad:
    """Load a torchvision ``resnet18`` ``state_dict`` file into ``trunk`` (in place).

    The file is read with ``torch.load(..., weights_only=True)``. It may be a bare
    ``state_dict`` or a dict holding one under ``state_dict`` / ``model``; a ``module.``
    prefix (DataParallel) is stripped. Every trunk parameter and running statistic must be
    present with the right shape (``num_batches_tracked`` may be missing); ``fc.*`` is
    ignored; any other key is an error.

    Raises:
        CmrError: unreadable file, missing or unexpected keys, wrong shapes.
    """
    p = str(path)
    if not os.path.isfile(p):
        raise CmrError("no such backbone weights file", p)
    try:
        sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle / zip errors of many kinds
        raise CmrError(f"cannot read backbone weights (not a torch state_dict file: {type(e).__name__})", p) from e
    if isinstance(sd, dict) and not any(isinstance(v, Tensor) for v in sd.values()):
        for key in ("state_dict", "model"):
            if isinstance(sd.get(key), dict):
                sd = sd[key]
                break
    if not isinstance(sd, dict) or not sd or not all(isinstance(v, Tensor) for v in sd.values()):
        raise CmrError("backbone weights file does not hold a state_dict of tensors", p)
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}
    own = trunk.state_dict()
    ignored = tuple(sorted(k for k in sd if k.startswith("fc.")))
    unexpected = sorted(k for k in sd if k not in own and not k.startswith("fc."))
    if unexpected:
        raise CmrError(f"backbone weights are not a torchvision resnet18 state_dict: unexpected key "
                       f"{unexpected[0]!r} (and {len(unexpected) - 1} more)", p)
    missing = [k for k in own if k not in sd and not k.endswith("num_batches_tracked")]
    if missing:
        raise CmrError(f"backbone weights are not a complete resnet18 state_dict: missing {missing[0]!r} "
                       f"(and {len(missing) - 1} more)", p)
    for k, v in sd.items():
        if k in own and tuple(v.shape) != tuple(own[k].shape):
            raise CmrError(f"backbone weights: {k!r} has shape {tuple(v.shape)}, resnet18 needs "
                           f"{tuple(own[k].shape)}", p)
    defaulted = tuple(k for k in own if k not in sd)
    new = {k: (sd[k].to(own[k].dtype) if k in sd else own[k]) for k in own}
    trunk.load_state_dict(new, strict=True)
    return BackboneLoad(len(own) - len(defaulted), ignored, defaulted)
