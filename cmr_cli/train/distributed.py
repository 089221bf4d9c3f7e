"""Data-parallel training under ``torchrun``: process group, synchronised batch norm.

``torchrun --nproc_per_node N -m cmr_cli train ...`` starts N processes with ``RANK``,
``LOCAL_RANK`` and ``WORLD_SIZE`` set; :func:`init` joins them (NCCL on CUDA, gloo on
CPU). Each global batch of ``batch_size`` images is cut into N equal contiguous parts, one
per rank, and DistributedDataParallel averages the gradients, which equals the gradient of
the batch mean because every loss term is a mean over equal-sized parts.

Batch norm must see the whole batch too, or the result would depend on N: CUDA has
``SyncBatchNorm``, which does not run on CPU, so :func:`sync_batchnorm` switches every
BatchNorm layer to :class:`DistBatchNorm`, which all-reduces the per-channel sum, sum of
squares and count (differentiably) and normalises with the global statistics; running
statistics are updated the same way on every rank. State-dict keys and values are
unchanged, so checkpoints load with or without it.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DistInfo", "env_info", "init", "sync_batchnorm", "DistBatchNorm", "all_mean", "all_true", "barrier"]


class DistInfo(NamedTuple):
    rank: int
    world: int
    local_rank: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def env_info() -> DistInfo:
    """Rank, world size and local rank from torchrun's environment (1 process if unset)."""
    w = int(os.environ.get("WORLD_SIZE", "1") or 1)
    return DistInfo(int(os.environ.get("RANK", "0") or 0), w, int(os.environ.get("LOCAL_RANK", "0") or 0))


def init(info: DistInfo, device: torch.device) -> None:
    """Join the process group (NCCL on CUDA, gloo on CPU) if there are several processes."""
    if not info.active or (dist.is_available() and dist.is_initialized()):
        return
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, rank=info.rank, world_size=info.world)


def _on() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def all_mean(values: Tensor) -> Tensor:
    """Mean over ranks of a tensor (no gradient); identity with one process."""
    if not _on():
        return values
    v = values.detach().clone()
    dist.all_reduce(v, op=dist.ReduceOp.SUM)
    return v / dist.get_world_size()


def all_true(flag: bool, device) -> bool:
    """Whether ``flag`` holds on every rank."""
    if not _on():
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item() > 0.5)


def barrier() -> None:
    if _on():
        dist.barrier()


class _AllReduceSum(torch.autograd.Function):
    """``y = sum over ranks of x`` (every rank gets y); the gradient is summed the same way
    (each rank's loss depends on the shared y)."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        y = x.clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM)
        return y

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        g = g.clone()
        dist.all_reduce(g, op=dist.ReduceOp.SUM)
        return g


class DistBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm over the batch of all ranks (see the module doc); the same parameters
    and buffers as ``nn.BatchNorm1d`` / ``nn.BatchNorm2d``. Falls back to the ordinary
    computation in eval mode or with one process."""

    def _check_input_dim(self, x: Tensor) -> None:
        if x.dim() not in (2, 3, 4, 5):
            raise ValueError(f"expected 2D-5D input, got {x.dim()}D")

    def forward(self, x: Tensor) -> Tensor:
        if not (self.training and _on()):
            return super().forward(x)
        dims = [0] + list(range(2, x.dim()))
        n_local = torch.tensor([x.numel() / x.shape[1]], device=x.device, dtype=x.dtype)
        stats = torch.cat([x.sum(dims), (x * x).sum(dims), n_local])
        stats = _AllReduceSum.apply(stats)  # differentiable sum over ranks
        C = x.shape[1]
        n = stats[2 * C]
        mean = stats[:C] / n
        var = (stats[C:2 * C] / n - mean * mean).clamp_min(0)
        with torch.no_grad():
            if self.track_running_stats:
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                unbiased = var * n / (n - 1).clamp_min(1)
                self.running_mean.mul_(1 - m).add_(m * mean.detach())
                self.running_var.mul_(1 - m).add_(m * unbiased.detach())
        shape = [1, C] + [1] * (x.dim() - 2)
        y = (x - mean.view(shape)) / torch.sqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y


def sync_batchnorm(module: nn.Module) -> nn.Module:
    """Switch every ``BatchNorm1d`` / ``BatchNorm2d`` in ``module`` to :class:`DistBatchNorm`
    in place (same parameters and buffers) and return it."""
    for m in module.modules():
        if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)) and not isinstance(m, DistBatchNorm):
            m.__class__ = DistBatchNorm
    return module
