"""One optimisation step of ``cmr train`` and what it needs: the network, the optimiser,
the data order of an epoch.

NaN guard: a step whose loss or gradients are not finite is not applied (and reported
in its :class:`StepOutcome`); the loop (:mod:`cmr_cli.train.loop`) counts them.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..model import CMRNet, MeshTopology, ModelOutput
from .objective import Objective
from .options import TrainOptions

__all__ = ["build_model", "StepOutcome", "train_step", "make_optimizer", "epoch_batches"]


def build_model(opts: TrainOptions, topo: MeshTopology, num_keypoints: int) -> CMRNet:
    return CMRNet(opts.model_config(num_keypoints), topo)


class StepOutcome(NamedTuple):
    """One optimisation step: ``applied`` False when the loss or a gradient was not finite."""

    applied: bool
    total: float
    terms: dict
    bad_terms: tuple


def _float_output(out: ModelOutput) -> ModelOutput:
    return ModelOutput(*(t.float() if torch.is_tensor(t) and t.is_floating_point() else t for t in out))


def _cut_outputs(out: ModelOutput) -> tuple[ModelOutput, list, list]:
    """``(leaves, outputs, leaf_list)``: ``out`` with every differentiable tensor (the
    camera head's too) replaced by a detached leaf that requires grad, the original
    tensors and their leaves in the same order. The objective's gradients with respect to
    the leaves, sent back through the outputs, are its gradients through the network
    (each leaf stands for one output's direct uses; a tensor that appears twice has one
    leaf)."""
    leaves: dict[int, Tensor] = {}
    orig: list = []

    def cut(t):
        if not (torch.is_tensor(t) and t.requires_grad):
            return t
        if id(t) not in leaves:
            leaves[id(t)] = t.detach().requires_grad_(True)
            orig.append(t)
        return leaves[id(t)]

    head = out.cam_head
    cut_head = None if head is None else head.__class__(*(cut(t) for t in head))
    cut_out = out._replace(**{k: cut(v) for k, v in out._asdict().items() if k != "cam_head"}, cam_head=cut_head)
    return cut_out, orig, [leaves[id(t)] for t in orig]


def split_objective(opts: TrainOptions, device: torch.device) -> bool:
    """Whether :func:`train_step` runs the objective on one intra-op thread (see there)."""
    return opts.objective_threads == 1 and device.type == "cpu" and torch.get_num_threads() > 1


def train_step(net: CMRNet, objective: Objective, optimizer: torch.optim.Optimizer, batch, opts: TrainOptions,
               scaler=None, dt=None, timings: dict | None = None, forward=None) -> StepOutcome:
    """Forward, loss, backward and (if everything is finite on every rank) the optimiser
    step. ``forward`` is the module to call (a DistributedDataParallel wrapper of ``net``);
    ``terms`` and ``total`` are averaged over ranks.

    On a CPU with several threads and ``opts.objective_threads == 1`` (default 0: off) the
    objective (its forward and its part of the backward pass, down to the network's
    outputs) runs on one intra-op thread, the rasterisers sharing their chunks between the
    step's threads (:func:`cmr_cli.render.threads.one_thread_ops`), and then the network's
    backward pass runs on all of them: the same gradients by the chain rule, in two calls
    of autograd. On a quiet 2-core machine it is no faster (27-28 against 29-30 img/s);
    with the cores busy with other work it was (3.7 against 5.4 s a step), because
    OpenMP's second thread then waits for a core on every small op (benchmarks/README.md).
    """
    from ..render.threads import one_thread_ops
    from .distributed import all_mean, all_true

    fwd = forward or net
    def tick(name, t0):
        if timings is not None:
            if batch.image.is_cuda:
                torch.cuda.synchronize()
            timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        return time.perf_counter()

    t = time.perf_counter()
    net.train()
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        with torch.autocast(device_type="cuda", dtype=torch.float16):
            out = fwd(batch.image, texture=opts.texture)
        out = _float_output(out)
    else:
        out = fwd(batch.image, texture=opts.texture)
    t = tick("encoder", t)
    split = scaler is None and split_objective(opts, batch.image.device)
    if split:
        cut_out, outputs, leaves = _cut_outputs(out)
        with one_thread_ops():
            res = objective(cut_out, batch.image, batch.mask, batch.keypoints, batch.camera, dt, batch.has_mask)
    else:
        res = objective(out, batch.image, batch.mask, batch.keypoints, batch.camera, dt, batch.has_mask)
    t = tick("losses", t)
    names = list(res.terms)
    vals = all_mean(torch.stack([res.terms[k].detach() for k in names] + [res.total.detach()]).float()).tolist()
    terms = dict(zip(names, vals[:-1]))
    total = vals[-1]
    bad = tuple(k for k, v in terms.items() if not math.isfinite(v))
    if not all_true(math.isfinite(float(res.total.detach())), res.total.device) or not math.isfinite(total):
        optimizer.zero_grad(set_to_none=True)
        return StepOutcome(False, total, terms, bad or ("total",))
    if scaler is not None:
        scaler.scale(res.total).backward()
        scaler.unscale_(optimizer)
    elif split:
        with one_thread_ops():
            g_out = torch.autograd.grad(res.total, leaves, allow_unused=True)
        used = [(t, g) for t, g in zip(outputs, g_out) if g is not None]
        torch.autograd.backward([t for t, _ in used], [g for _, g in used])
    else:
        res.total.backward()
    t = tick("backward", t)
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    finite = _all_finite(grads)
    if not finite:
        optimizer.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.update()
        return StepOutcome(False, total, terms, ("gradient",))
    if opts.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(net.parameters(), opts.grad_clip)
    mean_before = net.mean_free.detach().clone() if net.smoother is not None else None
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    if mean_before is not None:
        net.smooth_mean_update(mean_before)
    tick("optimiser", t)
    return StepOutcome(True, total, terms, ())


def _all_finite(tensors: list) -> bool:
    """True when no tensor holds a NaN or an Inf.

    Uses the fused check GradScaler uses (one pass per device and dtype; it multiplies by
    an unscale factor of exactly 1, which changes nothing), much faster than
    ``isfinite(t).all()`` per tensor for the model's ~90 gradients (benchmarks/README.md);
    where this torch lacks it, the tensors' max-abs norms (which keep NaN and Inf and
    cannot overflow).
    """
    groups: dict = {}
    for t in tensors:
        if t.numel():
            groups.setdefault((t.device, t.dtype), []).append(t)
    for (device, _), ts in groups.items():
        found = torch.zeros(1, device=device, dtype=torch.float32)  # the dtypes the kernel takes
        try:
            torch._amp_foreach_non_finite_check_and_unscale_(
                ts, found, torch.ones(1, device=device, dtype=torch.float32))
        except (AttributeError, NotImplementedError, RuntimeError):
            found = (~torch.isfinite(torch.stack(torch._foreach_norm(ts, math.inf)))).any().float()
        if bool(found.item()):
            return False
    return True


def fit_camera_anchors(net: CMRNet, sfm_rot, seed: int = 0):
    """Fit an ``anchors`` camera head's anchors to training rotations ``sfm_rot (N, 3, 3)``
    (the SfM cameras of the training images; their mirror images are added) and install
    them (:func:`cmr_cli.model.camera_head.fit_anchors`). Returns the
    :class:`~cmr_cli.model.camera_head.AnchorSet`."""
    from ..camera import rotmat_to_quat
    from ..model import fit_anchors

    head = net.cam_predictor
    anchors = fit_anchors(rotmat_to_quat(torch.as_tensor(np.asarray(sfm_rot, np.float64))), head.num_anchors,
                          seed=seed)
    head.set_anchors(anchors)
    return anchors


def make_optimizer(net: CMRNet, opts: TrainOptions, fused: bool | None = None) -> torch.optim.Optimizer:
    """Adam over the network; the keypoint-assignment logits at ``lr * vert2kp_lr_mult``,
    and, when ``trunk_lr_mult`` is not 1, the ResNet trunk (``encoder.resnet``) in a group of
    its own at ``lr * trunk_lr_mult`` (0: the trunk is left out, frozen).

    ``weight_decay`` above 0 is decoupled (AdamW's: each step multiplies a weight by
    ``1 - lr * weight_decay``), and only on the layers' weights (the ``.weight`` of each
    convolution and linear layer); the mean shape, the keypoint assignment, biases and
    normalisation parameters keep their values, since shrinking them towards 0 means
    nothing (a mean shape shrunk to a point, keypoints spread over the whole mesh). Each
    group is then split into the weights that decay and the rest.

    ``fused`` None: the fused implementation where the parameters and this torch allow it
    (CPU or CUDA floating point; torch >= 2.4 on the CPU), several times faster than the
    per-tensor loop (benchmarks/README.md). A resumed run passes its checkpoint's choice, so that it equals an uninterrupted
    run and its state (and a GradScaler) matches the implementation.
    """
    mult = float(getattr(opts, "trunk_lr_mult", 1.0))
    own_trunk = mult != 1.0
    named = list(net.named_parameters())
    trunk = [(n, p) for n, p in named if own_trunk and n.startswith("encoder.resnet.")]
    rest = [(n, p) for n, p in named if n != "vert2kp_logits" and not (own_trunk and n.startswith("encoder.resnet."))]
    v2k = [("vert2kp_logits", net.vert2kp_logits)]
    wd = float(opts.weight_decay)
    if fused is None:
        fused = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for _, p in rest + v2k + trunk)
    parts = [(rest, {}), (v2k, {"lr": opts.lr * opts.vert2kp_lr_mult})]
    if own_trunk and mult > 0:
        parts.append((trunk, {"lr": opts.lr * mult}))
    groups = []
    for params, extra in parts:
        decays = [p for n, p in params if wd > 0 and n.endswith(".weight") and p.dim() >= 2]
        keep = {id(p) for p in decays}
        groups.append({"params": [p for _, p in params if id(p) not in keep], "weight_decay": 0.0, **extra})
        if decays:
            groups.append({"params": decays, "weight_decay": wd, **extra})
    kw = dict(lr=opts.lr, betas=(opts.beta1, 0.999), decoupled_weight_decay=True)
    if fused:
        try:
            return torch.optim.Adam(groups, fused=True, **kw)
        except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device / torch
            pass
    return torch.optim.Adam(groups, **kw)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The positions of each batch of epoch ``epoch`` (full batches only)."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
    perm = torch.randperm(n, generator=g).tolist()
    nb = n // batch_size
    return [perm[i * batch_size:(i + 1) * batch_size] for i in range(nb)]
