"""The training loop of ``cmr train``.

One run lives in ``RUN_DIR``::

    RUN_DIR/options.json      the resolved options and input files
    RUN_DIR/latest.pt         the newest checkpoint (end of each epoch, and every
                              ``checkpoint_minutes`` / ``checkpoint_every_steps`` mid-epoch)
    RUN_DIR/epoch_NNNN.pt     every ``save_every`` epochs, and the last one
    RUN_DIR/metrics.jsonl     one JSON object per line: ``{"type": "step" | "epoch" | "val", ...}``
    RUN_DIR/vis/epoch_NNNN.png  every ``vis_every`` epochs (see :mod:`cmr_cli.train.vis`)

Data order: epoch ``e`` visits the training crops in ``randperm(n)`` drawn from a generator
seeded with ``(seed, e)``, in batches of ``batch_size`` (the last partial batch is
dropped); augmentations come from the dataset's ``(seed, epoch, index)`` generator. A
checkpoint stores the epoch and the next batch, so ``--resume`` replays exactly the
batches a killed run had left, with the same optimiser state.

NaN guard: a step whose loss or gradients are not finite is not applied (and reported);
``max_nan_steps`` such steps in a row stop the run with a :class:`CmrError`, leaving the
last good checkpoint in place.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

from .. import __version__
from ..checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from ..errors import CmrError
from ..model import CMRNet, MeshTopology, ModelConfig, ModelOutput, load_backbone_weights
from ..ui import styled
from ..utils import atomic_write_text, resolve_device
from .files import RunFiles
from ..render import RasterRenderer, Renderer
from .objective import Objective
from .options import TrainOptions, lr_factor

__all__ = ["TrainData", "load_training_data", "load_meanshape_topology", "build_model", "make_optimizer",
           "StepOutcome",
           "train_step", "epoch_batches", "TrainResult", "run_training", "RUN_FILES", "check_run_dir"]

RUN_FILES = ("latest.pt", "metrics.jsonl", "options.json")
RESUME_OVERRIDABLE = ("epochs", "max_steps", "max_minutes", "max_nan_steps", "checkpoint_minutes", "checkpoint_every_steps",
                      "log_every", "vis_every",
                      "save_every", "val_every", "val_max_images", "num_workers")
"""Options that ``--resume`` may change; every other option is the run's own."""


# --------------------------------------------------------------------------- inputs

def load_meanshape_topology(path: str | os.PathLike) -> tuple[MeshTopology, np.ndarray | None]:
    """``(topology, kp_shape (K, 3) or None)`` from a ``cmr init-meanshape`` npz."""
    p = Path(path)
    try:
        from ..sfm.meanshape import load_meanshape  # the SfM engineer's reader, when present
    except ImportError:
        load_meanshape = None
    try:
        if load_meanshape is not None:
            ms = load_meanshape(p)
        else:
            with np.load(p, allow_pickle=False) as z:
                ms = {k: z[k] for k in z.files}
    except CmrError:
        raise
    except Exception as e:
        raise CmrError(f"cannot read the mean shape ({type(e).__name__}: {e})", p) from e
    try:
        if hasattr(ms, "mesh"):  # cmr_cli.sfm.meanshape.MeanShape
            topo = MeshTopology.from_any(ms.mesh, int(ms.subdivisions))
        else:
            topo = MeshTopology.from_any(ms)
    except CmrError as e:
        raise CmrError(e.message, p) from e
    kp = ms.get("kp_shape") if isinstance(ms, dict) else getattr(ms, "kp_shape", None)
    V = topo.num_verts
    if not np.array_equal(topo.mirror[topo.mirror], np.arange(V)):
        raise CmrError("mean shape's mirror indices are not an involution", p)
    return topo, (None if kp is None else np.asarray(kp, np.float64))


@dataclass
class TrainData:
    """What :func:`load_training_data` read and checked."""

    records: list
    spec: object
    sfm: object
    indices: np.ndarray
    skipped: dict = field(default_factory=dict)
    summary: str = ""


def load_training_data(files: RunFiles, need_sfm: bool = True, with_masks: bool = True,
                       require_camera: bool = True) -> TrainData:
    """Read and check annotations (skipping bad images), the category and the SfM file;
    with ``require_camera`` images whose SfM camera is not valid are skipped too.

    Raises:
        CmrError: mismatched files (SfM length, category keypoints) or no usable image.
    """
    from ..data import read_sfm
    from ..data.validate import validate_file

    records, result = validate_file(files.annotations, files.images, files.category, with_masks=with_masks,
                                    skip_bad=True)
    spec = result.category
    sfm = None
    good = np.asarray(result.good, dtype=np.int64)
    skipped = dict(result.counts())
    if files.sfm is not None:
        sfm = read_sfm(files.sfm, num_images=len(records))
        if sfm.S is not None and sfm.S.shape[1] != spec.num_keypoints:
            raise CmrError(f"SfM shape has {sfm.S.shape[1]} keypoints but the category {spec.name!r} has "
                           f"{spec.num_keypoints}", files.sfm)
        if sfm.valid is not None and require_camera:
            ok = np.asarray(sfm.valid, dtype=bool)[good]
            if (~ok).any():
                skipped["no_sfm_camera"] = int((~ok).sum())
            good = good[ok]
    elif need_sfm:
        raise CmrError("training needs SfM cameras (--sfm)")
    if good.size == 0:
        raise CmrError(f"no usable image: {result.summary()}", files.annotations)
    return TrainData(records, spec, sfm, good, skipped, result.summary())


def build_model(opts: TrainOptions, topo: MeshTopology, num_keypoints: int) -> CMRNet:
    return CMRNet(opts.model_config(num_keypoints), topo)


# --------------------------------------------------------------------------- steps

class StepOutcome(NamedTuple):
    """One optimisation step: ``applied`` False when the loss or a gradient was not finite."""

    applied: bool
    total: float
    terms: dict
    bad_terms: tuple


def _float_output(out: ModelOutput) -> ModelOutput:
    return ModelOutput(*(t.float() if torch.is_tensor(t) and t.is_floating_point() else t for t in out))


def train_step(net: CMRNet, objective: Objective, optimizer: torch.optim.Optimizer, batch, opts: TrainOptions,
               scaler=None, dt=None, timings: dict | None = None, forward=None) -> StepOutcome:
    """Forward, loss, backward and (if everything is finite on every rank) the optimiser
    step. ``forward`` is the module to call (a DistributedDataParallel wrapper of ``net``);
    ``terms`` and ``total`` are averaged over ranks."""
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
    res = objective(out, batch.image, batch.mask, batch.keypoints, batch.camera, dt)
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
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    tick("optimiser", t)
    return StepOutcome(True, total, terms, ())


def _all_finite(tensors: list) -> bool:
    """True when no tensor holds a NaN or an Inf.

    Uses the fused check GradScaler uses (one pass per device and dtype; it multiplies by
    an unscale factor of exactly 1, which changes nothing), about 8x faster than
    ``isfinite(t).all()`` per tensor for the model's ~90 gradients; where this torch
    lacks it, the tensors' max-abs norms (which keep NaN and Inf and cannot overflow).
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


def make_optimizer(net: CMRNet, opts: TrainOptions, fused: bool | None = None) -> torch.optim.Optimizer:
    """Adam over the network; the keypoint-assignment logits at ``lr * vert2kp_lr_mult``.

    ``fused`` None: the fused implementation where the parameters and this torch allow it
    (CPU or CUDA floating point; torch >= 2.4 on the CPU): on the project's 2-core machine
    it steps the cpu preset's 13.8 M parameters in 14 ms against 50 ms for the per-tensor
    loop. A resumed run passes its checkpoint's choice, so that it equals an uninterrupted
    run and its state (and a GradScaler) matches the implementation.
    """
    v2k = [net.vert2kp_logits]
    rest = [p for n, p in net.named_parameters() if n != "vert2kp_logits"]
    if fused is None:
        fused = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in rest + v2k)
    groups = [{"params": rest}, {"params": v2k, "lr": opts.lr * opts.vert2kp_lr_mult}]
    kw = dict(lr=opts.lr, betas=(opts.beta1, 0.999), weight_decay=opts.weight_decay)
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


# --------------------------------------------------------------------------- run folder

def check_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> bool:
    """Whether ``run_dir`` holds a run; refuses one unless ``resume`` or ``overwrite``."""
    if run_dir.exists() and not run_dir.is_dir():
        raise CmrError("--out exists and is not a folder", run_dir)
    has_run = run_dir.is_dir() and any((run_dir / n).exists() for n in RUN_FILES)
    if resume and overwrite:
        raise CmrError("--resume and --overwrite exclude each other")
    started_only = has_run and not (run_dir / "latest.pt").exists() and not any(run_dir.glob("epoch_*.pt"))
    if has_run and not (resume or overwrite) and not started_only:
        raise CmrError("the output folder holds another run: use --resume to continue it or --overwrite to "
                       "replace it", run_dir)
    if resume and not (run_dir / "latest.pt").is_file():
        if started_only:
            raise CmrError("--resume: the run in the output folder was stopped before its first checkpoint; "
                           "start it again without --resume", run_dir)
        raise CmrError("--resume: no latest.pt in the output folder to resume from", run_dir)
    return has_run


def _remove_stale_temp_files(run_dir: Path) -> None:
    """Temporary files that a killed run left behind (``atomic_path``'s ``.NAME.*.tmp*`` and
    the epoch copies' ``.epoch_NNNN.pt.tmp``); they never hold a finished file."""
    for d in (run_dir, run_dir / "vis"):
        if d.is_dir():
            for p in d.glob(".*.tmp*"):
                if p.is_file():
                    p.unlink(missing_ok=True)


def _clear_run(run_dir: Path) -> None:
    for n in RUN_FILES:
        (run_dir / n).unlink(missing_ok=True)
    for p in run_dir.glob("epoch_*.pt"):
        p.unlink()
    if (run_dir / "vis").is_dir():
        shutil.rmtree(run_dir / "vis")


def _truncate_metrics(path: Path, step: int, epochs_done: int | None = None) -> None:
    """Keep the records a checkpoint at ``step`` (``epochs_done`` whole epochs) covers: a run
    killed after writing an epoch's record but before its end-of-epoch checkpoint resumes
    inside that epoch and writes the record again. Cut lines (a kill mid-write) go."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
            if int(rec.get("step", 0)) > step:
                continue
            if (epochs_done is not None and rec.get("type") in ("epoch", "val")
                    and int(rec.get("epoch", 0)) > epochs_done):
                continue
            keep.append(line)
        except (ValueError, TypeError, AttributeError, json.JSONDecodeError):
            continue
    atomic_write_text(path, "".join(k + "\n" for k in keep))


class _Metrics:
    def __init__(self, path: Path, enabled: bool = True):
        self.path = path
        self.enabled = enabled

    def write(self, obj: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(obj, allow_nan=True) + "\n")


# --------------------------------------------------------------------------- run

class TrainResult(NamedTuple):
    """The end of a run: where, how far, the last epoch's mean terms, the last
    validation scores (or None), wall time and training throughput."""

    run_dir: Path
    epochs: int
    steps: int
    terms: dict
    val: dict | None
    seconds: float
    images_per_s: float
    nan_skipped: int


def _rng_state() -> dict:
    st = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = [s for s in torch.cuda.get_rng_state_all()]
    return st


def run_training(files: RunFiles, opts: TrainOptions | None, run_dir: str | os.PathLike, *, resume: bool = False,
                 resume_overrides: dict | None = None,
                 overwrite: bool = False, device: str = "auto", val_files: RunFiles | None = None,
                 renderer: Renderer | None = None, show_progress: bool = True,
                 log: Callable[[str], None] | None = None,
                 stop_after_steps: int | None = None) -> TrainResult:
    """Train a CMR model (see the module doc for the run folder).

    Args:
        files: training inputs (annotations, images, SfM, mean shape, category).
        opts: resolved options (ignored on ``resume``).
        run_dir: output folder.
        resume: continue the run in ``run_dir`` from ``latest.pt`` with its own options.
        resume_overrides: on resume, new values for options in :data:`RESUME_OVERRIDABLE`
            (e.g. more ``epochs``); any other key is an error.
        overwrite: replace a run in ``run_dir``.
        device: ``auto`` | ``cpu`` | ``cuda``.
        val_files: a validation split (mask IoU and PCK every ``val_every`` epochs).
        renderer: a :class:`Renderer` (default :class:`RasterRenderer`).
        log: where to print lines (default: the rich console).
        stop_after_steps: raise ``KeyboardInterrupt`` after this many steps of this call
            (tests: a simulated kill).

    Raises:
        CmrError: bad or mismatched inputs, an output folder holding another run, a
            diverged run.
    """
    from ..data.dataset import CropDataset, collate_crops
    from ..ui import console, progress

    from . import distributed as D

    run_dir = Path(run_dir)
    info = D.env_info()
    check_run_dir(run_dir, resume, overwrite)
    main_rank = info.is_main
    say = (log or (lambda s: console.print(s, highlight=False))) if main_rank else (lambda s: None)
    dev = resolve_device(device)
    if info.active and dev.type == "cuda":
        dev = torch.device(f"cuda:{info.local_rank}")
        torch.cuda.set_device(dev)
    D.init(info, dev)
    D.barrier()  # every rank has checked the folder before rank 0 writes to it

    # ---------------------------------------------------------------- everything checked first
    ckpt = None
    if resume:
        ckpt = load_checkpoint(run_dir / "latest.pt")
        saved = ckpt.options.get("train", {})
        over = dict(resume_overrides or {})
        bad = [k for k, v in over.items() if k not in RESUME_OVERRIDABLE and saved.get(k) != v]
        if bad:
            raise CmrError(f"--resume continues the run with its own options; {bad[0]} cannot be changed "
                           f"(only {', '.join(RESUME_OVERRIDABLE)})", run_dir)
        opts = TrainOptions.from_dict({**saved, **over}).validate()
    elif opts is None:
        raise ValueError("opts are needed unless resuming")
    data = load_training_data(files, need_sfm=True)
    spec = data.spec
    if files.meanshape is None:
        raise CmrError("training needs a mean shape (--meanshape)")
    topo, kp_shape = load_meanshape_topology(files.meanshape)
    if kp_shape is not None and kp_shape.shape[0] != spec.num_keypoints:
        raise CmrError(f"mean shape has {kp_shape.shape[0]} keypoints but the category {spec.name!r} has "
                       f"{spec.num_keypoints}", files.meanshape)
    if ckpt is not None:
        old = MeshTopology.from_dict(ckpt.mesh)
        if old.subdivisions != topo.subdivisions or not np.array_equal(old.faces, topo.faces):
            raise CmrError(f"the mean shape (subdivision {topo.subdivisions}, {topo.num_faces} faces) is not the "
                           f"one the run was started with (subdivision {old.subdivisions}, {old.num_faces} faces)",
                           files.meanshape)
        topo = old
        if ckpt.category.get("keypoints") != list(spec.keypoints):
            raise CmrError(f"the category ({spec.name}) does not match the run's ({ckpt.category.get('name')})",
                           run_dir / "latest.pt")
    if opts.mask_size > 4 * opts.image_size or opts.tex_render_size > 4 * opts.image_size:
        raise CmrError("render sizes above 4x the crop size make no sense")
    val_data = None
    if val_files is not None:
        val_data = load_training_data(val_files, need_sfm=False, require_camera=False)
        if list(val_data.spec.keypoints) != list(spec.keypoints):
            raise CmrError("the validation split's category differs from the training one", val_files.annotations)

    if info.active and opts.batch_size % info.world:
        raise CmrError(f"--batch-size {opts.batch_size} (the total over all processes) is not a multiple of the "
                       f"{info.world} processes")
    torch.manual_seed(opts.seed)
    net = build_model(opts, topo, spec.num_keypoints).to(dev)
    backbone = "random"
    if ckpt is None and opts.backbone_weights:
        rep = load_backbone_weights(net.encoder.resnet, opts.backbone_weights)
        backbone = str(opts.backbone_weights)
        say(f"encoder: ResNet-18 from {backbone} ({rep.loaded} tensors)")
    elif ckpt is None:
        say("encoder: ResNet-18 from random weights (no --backbone-weights given)")
    forward = None
    if info.active:
        from torch.nn.parallel import DistributedDataParallel

        D.sync_batchnorm(net)
        forward = DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None,
                                          broadcast_buffers=False)
        say(f"data parallel: {info.world} processes ({'nccl' if dev.type == 'cuda' else 'gloo'}), "
            f"{opts.batch_size // info.world} images each per step")
    optimizer = make_optimizer(net, opts, None if ckpt is None else
                               bool(ckpt.optimizer.get("param_groups", [{}])[0].get("fused")))
    scaler = torch.amp.GradScaler("cuda") if (opts.amp and dev.type == "cuda") else None
    rend = renderer or RasterRenderer(opts.faces_per_pixel, opts.sigma)
    objective = Objective(topo, opts.loss_weights, opts.texture_loss, opts.render_camera, opts.mask_size,
                          opts.tex_render_size, rend).to(dev)
    say(f"texture loss: {opts.texture_loss}; render camera: {opts.render_camera}; preset {opts.preset}: "
        f"{opts.image_size} px, batch {opts.batch_size}, lr {opts.lr:g}, {opts.epochs} epochs")

    start_epoch, start_batch, step, nan_total = 0, 0, 0, 0
    elapsed0 = 0.0
    if ckpt is not None:
        net.load_state_dict(ckpt.model)
        optimizer.load_state_dict(ckpt.optimizer)
        ts = ckpt.train_state
        start_epoch, start_batch, step = int(ts["epoch"]), int(ts["batch"]), int(ts["step"])
        nan_total = int(ts.get("nan_skipped", 0))
        elapsed0 = float(ts.get("seconds", 0.0))
        if scaler is not None and "scaler" in ts:
            scaler.load_state_dict(ts["scaler"])
        torch.set_rng_state(ts["rng"]["torch"])
        backbone = ckpt.options.get("backbone", "random")
        say(f"resuming {run_dir} at epoch {start_epoch + 1}, batch {start_batch}, step {step}")

    ds = CropDataset(data.records, files.images, spec, indices=data.indices, sfm=data.sfm, crop_size=opts.image_size,
                     train=True, padding=opts.padding, jitter=opts.jitter, flip_prob=opts.flip_prob, seed=opts.seed)
    n = len(ds)
    if n < opts.batch_size:
        raise CmrError(f"only {n} usable training images, fewer than the batch size {opts.batch_size}")
    vis_ds = CropDataset(data.records, files.images, spec, indices=data.indices[:4], sfm=data.sfm,
                         crop_size=opts.image_size, train=False, padding=opts.padding)
    val_ds = None
    if val_data is not None:
        vi = val_data.indices[:opts.val_max_images]
        val_ds = CropDataset(val_data.records, val_files.images, spec, indices=vi, sfm=val_data.sfm,
                             crop_size=opts.image_size, train=False, padding=opts.padding)
        vis_ds = CropDataset(val_data.records, val_files.images, spec, indices=vi[:4], sfm=val_data.sfm,
                             crop_size=opts.image_size, train=False, padding=opts.padding)
    if data.skipped:
        say(f"training on {n} images ({', '.join(f'{v} {k}' for k, v in data.skipped.items())} skipped)")
    else:
        say(f"training on {n} images")

    # ---------------------------------------------------------------- the folder
    if main_rank:
        run_dir.mkdir(parents=True, exist_ok=True)
        _remove_stale_temp_files(run_dir)
        stopped_early = (ckpt is None and any((run_dir / n).exists() for n in RUN_FILES)
                         and not (run_dir / "latest.pt").exists() and not any(run_dir.glob("epoch_*.pt")))
        if overwrite or stopped_early:
            _clear_run(run_dir)  # a run stopped before its first checkpoint is started again
        (run_dir / "vis").mkdir(exist_ok=True)
    meta_opts = {"train": opts.to_dict(), "texture_loss": opts.texture_loss, "backbone": backbone,
                 "files": {k: (str(v) if v is not None else None) for k, v in vars(files).items()},
                 "device": str(dev)}
    if main_rank:
        if ckpt is None:
            atomic_write_text(run_dir / "options.json", json.dumps(meta_opts, indent=2) + "\n")
        else:
            _truncate_metrics(run_dir / "metrics.jsonl", step, start_epoch)
    metrics = _Metrics(run_dir / "metrics.jsonl", enabled=main_rank)
    ds.build_cache()
    D.barrier()

    def save(path: Path, epoch: int, batch: int, seconds: float):
        if not main_rank:
            return
        ts = {"epoch": epoch, "batch": batch, "step": step, "horizon": horizon, "nan_skipped": nan_total,
              "seconds": seconds,
              "rng": _rng_state()}
        if scaler is not None:
            ts["scaler"] = scaler.state_dict()
        save_checkpoint(path, Checkpoint(model_config=net.cfg.to_dict(), mesh=topo.to_dict(),
                                         category=spec.to_json(), options=meta_opts, model=net.state_dict(),
                                         optimizer=optimizer.state_dict(), train_state=ts))

    nb = n // opts.batch_size
    total_steps = opts.epochs * nb
    if opts.max_steps is not None:
        total_steps = min(total_steps, opts.max_steps)
    t_run = time.perf_counter()
    last_save = time.monotonic()
    consecutive_nan = 0
    base_lrs = [opts.lr, opts.lr * opts.vert2kp_lr_mult]  # make_optimizer's two groups
    # The step the learning-rate schedule ends at: the run's last step, or with a time budget
    # (--max-minutes) the step the budget is expected to end at, re-estimated after every
    # epoch from this call's pace (validation and vis included).
    horizon = min(total_steps, int((ckpt.train_state.get("horizon") if ckpt is not None else None) or total_steps))
    budget_hit = False
    steps_this_call = 0
    images_seen = 0
    epoch_terms: dict = {}
    val_scores = None
    epoch = start_epoch
    bar = progress() if (show_progress and main_rank) else None
    task = bar.add_task("train", total=total_steps, completed=min(step, total_steps), info="") if bar else None
    out_say = (lambda s: bar.console.print(s, highlight=False)) if bar else say
    try:
        if bar:
            bar.start()
        stopped = False
        for epoch in range(start_epoch, opts.epochs):
            if step >= total_steps:
                break
            ds.set_epoch(epoch)
            batches = epoch_batches(n, opts.batch_size, opts.seed, epoch)
            if info.active:  # this rank's contiguous part of every global batch
                per = opts.batch_size // info.world
                batches = [b[info.rank * per:(info.rank + 1) * per] for b in batches]
            first = start_batch if epoch == start_epoch else 0
            loader = torch.utils.data.DataLoader(ds, batch_sampler=batches[first:], collate_fn=collate_crops,
                                                 num_workers=opts.num_workers)
            sums: dict = {}
            count = 0
            t_ep = time.perf_counter()
            for bi, batch in enumerate(loader, start=first):
                batch = batch.to(dev, non_blocking=True)
                t0 = time.perf_counter()
                lr_f = lr_factor(opts, step / max(horizon, 1))
                for g, base in zip(optimizer.param_groups, base_lrs):
                    g["lr"] = base * lr_f
                res = train_step(net, objective, optimizer, batch, opts, scaler, forward=forward)
                dt_step = time.perf_counter() - t0
                step += 1
                steps_this_call += 1
                images_seen += batch.image.shape[0] * info.world
                if not res.applied:
                    nan_total += 1
                    consecutive_nan += 1
                    out_say(styled((f"step {step}: non-finite {', '.join(res.bad_terms)}; step not applied",
                                    "yellow")))
                    metrics.write({"type": "nan", "step": step, "epoch": epoch + 1, "bad": list(res.bad_terms)})
                    if consecutive_nan >= opts.max_nan_steps:
                        raise CmrError(f"training diverged: {consecutive_nan} steps in a row had a NaN or infinite "
                                       f"loss ({', '.join(res.bad_terms)}); the last good checkpoint is "
                                       f"{run_dir / 'latest.pt'} (try a lower --lr)")
                else:
                    consecutive_nan = 0
                    for k, v in res.terms.items():
                        sums[k] = sums.get(k, 0.0) + v
                    sums["total"] = sums.get("total", 0.0) + res.total
                    count += 1
                ips = batch.image.shape[0] * info.world / max(dt_step, 1e-9)
                if bar:
                    line = (f"epoch {epoch + 1}/{opts.epochs} step {bi + 1}/{nb} {ips:5.1f} img/s "
                            f"loss {res.total:.3f} " + " ".join(f"{k} {v:.3g}" for k, v in res.terms.items()))
                    bar.update(task, completed=step, info=line)
                if step % opts.log_every == 0:
                    metrics.write({"type": "step", "step": step, "epoch": epoch + 1, "batch": bi + 1,
                                   "loss": res.total, **res.terms, "images_per_s": ips, "lr": opts.lr * lr_f,
                                   "time": elapsed0 + time.perf_counter() - t_run,
                                   "images": batch.index.tolist() if not info.active else None})
                over_time = (opts.max_minutes is not None
                             and elapsed0 + time.perf_counter() - t_run >= opts.max_minutes * 60)
                if over_time and not budget_hit:
                    budget_hit = True
                    out_say(f"--max-minutes {opts.max_minutes:g} reached at step {step}: stopping")
                if (step >= total_steps or budget_hit) and bi + 1 < nb:
                    # --max-steps / --max-minutes reached inside the epoch: keep the position and stop.
                    save(run_dir / "latest.pt", epoch, bi + 1, elapsed0 + time.perf_counter() - t_run)
                    stopped = True
                    break
                every = opts.checkpoint_every_steps
                if time.monotonic() - last_save > opts.checkpoint_minutes * 60 or (every and step % every == 0):
                    save(run_dir / "latest.pt", epoch, bi + 1, elapsed0 + time.perf_counter() - t_run)
                    last_save = time.monotonic()
                if stop_after_steps is not None and steps_this_call >= stop_after_steps:
                    raise KeyboardInterrupt
            if stopped:
                epoch_terms = {k: v / max(count, 1) for k, v in sums.items()}
                if main_rank and budget_hit:
                    from ..data.dataset import collate_crops as _c
                    from .vis import render_grid, save_grid

                    vb = _c([vis_ds[i] for i in range(len(vis_ds))]).to(dev)
                    save_grid(run_dir / "vis" / f"step_{step:07d}.png", render_grid(net, vb.image, vb.mask, rend))
                break
            epoch_terms = {k: v / max(count, 1) for k, v in sums.items()}
            secs = time.perf_counter() - t_ep
            rec = {"type": "epoch", "step": step, "epoch": epoch + 1, **epoch_terms,
                   "images_per_s": count * opts.batch_size / max(secs, 1e-9), "seconds": secs,
                   "time": elapsed0 + time.perf_counter() - t_run}
            done = epoch + 1
            if val_ds is not None and main_rank and (done % opts.val_every == 0 or done == opts.epochs):
                from .evaluation import predict, score

                pr = predict(net, val_ds, rend, dev, batch_size=opts.batch_size)
                sc = score(pr)
                val_scores = {k: {m: v[m] for m in ("mean_iou", "pck@0.1", "pck@0.15")} for k, v in sc["grid"].items()}
                metrics.write({"type": "val", "step": step, "epoch": done, **{
                    f"{k}/{m}": v for k, d in val_scores.items() for m, v in d.items()}})
                vp = val_scores.get("full/pred", {})
                out_say(f"  validation: mask IoU {vp.get('mean_iou', float('nan')):.3f}, PCK@0.1 "
                        f"{vp.get('pck@0.1', float('nan')):.3f} (predicted camera)")
            metrics.write(rec)
            if main_rank and (done % opts.vis_every == 0 or done == opts.epochs or done == 1):
                from ..data.dataset import collate_crops as _c
                from .vis import render_grid, save_grid

                vb = _c([vis_ds[i] for i in range(len(vis_ds))]).to(dev)
                save_grid(run_dir / "vis" / f"epoch_{done:04d}.png", render_grid(net, vb.image, vb.mask, rend))
            if opts.max_minutes is not None and steps_this_call > 0:
                spent = time.perf_counter() - t_run
                left = opts.max_minutes * 60 - (elapsed0 + spent)
                horizon = max(step + 1, min(total_steps, step + int(left * steps_this_call / max(spent, 1e-9))))
            save(run_dir / "latest.pt", done, 0, elapsed0 + time.perf_counter() - t_run)
            last_save = time.monotonic()
            if main_rank and (done % opts.save_every == 0 or done == opts.epochs):
                shutil.copyfile(run_dir / "latest.pt", run_dir / f".epoch_{done:04d}.pt.tmp")
                os.replace(run_dir / f".epoch_{done:04d}.pt.tmp", run_dir / f"epoch_{done:04d}.pt")
            out_say(f"epoch {done}/{opts.epochs}: loss {epoch_terms.get('total', float('nan')):.4f} "
                    + " ".join(f"{k} {v:.4g}" for k, v in epoch_terms.items() if k != "total")
                    + f" ({rec['images_per_s']:.1f} img/s)")
            if budget_hit:
                break
    finally:
        if bar:
            bar.stop()
    D.barrier()
    secs = time.perf_counter() - t_run
    epochs_done = step // nb
    return TrainResult(run_dir, epochs_done, step, epoch_terms, val_scores, elapsed0 + secs,
                       images_seen / max(secs, 1e-9), nan_total)
