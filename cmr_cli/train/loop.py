"""The training loop of ``cmr train``: :class:`Trainer` (one optimisation step is
:func:`cmr_cli.train.step.train_step`; the run folder's housekeeping is in
:mod:`cmr_cli.train.rundir`).

(Over 500 lines: the trainer's steps share one run's state, and splitting the class across
files would scatter it; the step, the run folder and the inputs are already modules of
their own.)

One run lives in ``RUN_DIR``::

    RUN_DIR/options.json      the resolved options and input files
    RUN_DIR/latest.pt         the newest checkpoint (end of each epoch, and every
                              ``checkpoint_minutes`` / ``checkpoint_every_steps`` mid-epoch)
    RUN_DIR/epoch_NNNN.pt     every ``save_every`` epochs, and the last one (none for 0): a hard
                              link to latest.pt, which the next save replaces by a new file
    RUN_DIR/metrics.jsonl     one JSON object per line: ``{"type": "step" | "epoch" | "val", ...}``
    RUN_DIR/vis/epoch_NNNN.png  every ``vis_every`` epochs (see :mod:`cmr_cli.train.vis`), and
                              vis/step_NNNNNNN.png at a --max-steps / --max-minutes stop
                              that drew no epoch grid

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
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

from ..checkpoint import Checkpoint, keep_copy, load_checkpoint, save_checkpoint
from ..errors import CmrError
from ..model import MeshTopology, load_backbone_weights
from ..ui import plural, styled
from ..utils import atomic_write_text, make_folder, resolve_device
from .data import TrainData, load_meanshape_topology, load_training_data  # noqa: F401 (re-exported)
from .evaluation import predict, score
from .files import RunFiles
from ..render import RasterRenderer, Renderer
from .objective import Objective
from .options import TrainOptions, lr_factor
from .rundir import RUN_FILES, MetricsLog, check_run_dir, clear_run, remove_stale_temp_files, truncate_metrics
from .step import StepOutcome, build_model, epoch_batches, fit_camera_anchors, make_optimizer, train_step  # noqa: F401 (re-exported)

__all__ = ["TrainData", "load_training_data", "load_meanshape_topology", "build_model", "make_optimizer",
           "StepOutcome",
           "train_step", "epoch_batches", "TrainResult", "Trainer", "run_training", "RUN_FILES", "check_run_dir"]

RESUME_OVERRIDABLE = ("epochs", "max_steps", "max_minutes", "max_nan_steps", "checkpoint_minutes", "checkpoint_every_steps",
                      "log_every", "vis_every",
                      "save_every", "val_every", "val_max_images", "num_workers")
"""Options that ``--resume`` may change; every other option is the run's own."""


def resume_flags() -> str:
    """:data:`RESUME_OVERRIDABLE` as the flags of ``cmr train`` (``--epochs, --max-steps, ...``)."""
    return ", ".join(f"--{k.replace('_', '-')}" for k in RESUME_OVERRIDABLE if k not in ("log_every", "max_nan_steps"))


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
    new_steps: int = 0
    """Steps this call took (0: a resumed run that had already finished)."""


def _rng_state() -> dict:
    st = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = [s for s in torch.cuda.get_rng_state_all()]
    return st


class _EpochPart(NamedTuple):
    """What :meth:`Trainer.train_epoch` did: the sums of the applied steps' terms, their
    count, and whether the run stopped inside the epoch (its position saved)."""

    sums: dict
    count: int
    stopped: bool


class Trainer:
    """One call of ``cmr train``: a new run, or the continuation of one (see the module doc).

    :meth:`run` takes the named steps in order: :meth:`set_up` (processes, device, the
    checks of every input), :meth:`build` (network, optimiser, objective),
    :meth:`resume` (the checkpoint's state), :meth:`make_datasets`,
    :meth:`prepare_run_dir`, then per epoch :meth:`train_epoch` and :meth:`end_epoch`
    (:meth:`validate`, :meth:`visualise`, :meth:`save`). The arguments are those of
    :func:`run_training`.
    """

    def __init__(self, files: RunFiles, opts: TrainOptions | None, run_dir: str | os.PathLike, *,
                 resume: bool = False, resume_overrides: dict | None = None, overwrite: bool = False,
                 device: str = "auto", val_files: RunFiles | None = None, renderer: Renderer | None = None,
                 show_progress: bool = True, log: Callable[[str], None] | None = None,
                 stop_after_steps: int | None = None):
        self.files, self.opts, self.run_dir = files, opts, Path(run_dir)
        self.resuming, self.resume_overrides, self.overwrite = resume, resume_overrides, overwrite
        self.device_name, self.val_files, self.renderer = device, val_files, renderer
        self.show_progress, self.log, self.stop_after_steps = show_progress, log, stop_after_steps
        # Where the run is; restored by resume(), written into every checkpoint.
        self.start_epoch = self.start_batch = self.step = self.nan_total = 0
        self.elapsed0 = 0.0  # training seconds of the earlier calls of a resumed run
        self.horizon = 0
        self.backbone = "random"

    # ------------------------------------------------------------------ set-up

    def set_up(self) -> None:
        """Processes and device; then every input checked before anything is written."""
        from ..ui import console

        from . import distributed as D

        run_dir = self.run_dir
        self.info = info = D.env_info()
        check_run_dir(run_dir, self.resuming, self.overwrite)
        self.main_rank = info.is_main
        self.say = (self.log or (lambda s: console.print(s, highlight=False))) if self.main_rank else (lambda s: None)
        dev = resolve_device(self.device_name)
        if info.active and dev.type == "cuda":
            dev = torch.device(f"cuda:{info.local_rank}")
            torch.cuda.set_device(dev)
        self.dev = dev
        D.init(info, dev)
        D.barrier()  # every rank has checked the folder before rank 0 writes to it

        files = self.files
        self.ckpt = ckpt = None
        if self.resuming:
            self.ckpt = ckpt = load_checkpoint(run_dir / "latest.pt")
            saved = ckpt.options.get("train", {})
            over = dict(self.resume_overrides or {})
            bad = [k for k, v in over.items() if k not in RESUME_OVERRIDABLE and saved.get(k) != v]
            if bad:
                raise CmrError(f"--resume continues the run with its own options; --{bad[0].replace('_', '-')} "
                               f"cannot be changed (only {resume_flags()})", run_dir)
            self.opts = TrainOptions.from_dict({**saved, **over}).validate()
        elif self.opts is None:
            raise ValueError("opts are needed unless resuming")
        opts = self.opts
        self.data = load_training_data(files, need_sfm=True)
        spec = self.spec = self.data.spec
        if files.meanshape is None:
            raise CmrError("training needs a mean shape (--meanshape)")
        topo, kp_shape = load_meanshape_topology(files.meanshape)
        if kp_shape is not None and kp_shape.shape[0] != spec.num_keypoints:
            raise CmrError(f"mean shape has {kp_shape.shape[0]} keypoints but the category {spec.name!r} has "
                           f"{spec.num_keypoints}", files.meanshape)
        if ckpt is not None:
            old = MeshTopology.from_dict(ckpt.mesh)
            if old.subdivisions != topo.subdivisions or not np.array_equal(old.faces, topo.faces):
                raise CmrError(f"the mean shape (subdivision {topo.subdivisions}, {topo.num_faces} faces) is not "
                               f"the one the run was started with (subdivision {old.subdivisions}, "
                               f"{old.num_faces} faces)", files.meanshape)
            topo = old
            if ckpt.category.get("keypoints") != list(spec.keypoints):
                raise CmrError(f"the category ({spec.name}) does not match the run's ({ckpt.category.get('name')})",
                               run_dir / "latest.pt")
        self.init_ckpt = None
        if ckpt is None and opts.init:
            self.init_ckpt = self.check_init(opts.init, topo)
        self.topo = topo
        if kp_shape is None and getattr(self.data.sfm, "S", None) is not None:
            kp_shape = np.asarray(self.data.sfm.S).T
        self.kp_shape = kp_shape  # the SfM mean shape: it fixes the model's frame (cmr evaluate aligns on it)
        if opts.mask_size > 4 * opts.image_size or opts.tex_render_size > 4 * opts.image_size:
            raise CmrError("render sizes above 4x the crop size make no sense")
        self.val_data = None
        if self.val_files is not None:
            self.val_data = load_training_data(self.val_files, need_sfm=False, require_camera=False)
            if list(self.val_data.spec.keypoints) != list(spec.keypoints):
                raise CmrError("the validation split's category differs from the training one",
                               self.val_files.annotations)
        if info.active and opts.batch_size % info.world:
            raise CmrError(f"--batch-size {opts.batch_size} (the total over all processes) is not a multiple of "
                           f"the {info.world} processes")

    def check_init(self, path: str, topo: MeshTopology):
        """The checkpoint ``--init`` names, checked against this run before anything is
        written: the same category (keypoint names), the same mesh topology and a network of
        the same shape (the options that size it: crop size, camera head, texture head)."""
        from ..model.load import checkpoint_file

        src = checkpoint_file(path)
        ck = load_checkpoint(src)
        spec = self.spec
        if ck.category.get("keypoints") != list(spec.keypoints):
            raise CmrError(f"--init: the checkpoint is a model of another category ({ck.category.get('name')}, "
                           f"{len(ck.category.get('keypoints') or [])} keypoints; this run's is {spec.name}, "
                           f"{spec.num_keypoints})", src)
        old = MeshTopology.from_dict(ck.mesh)
        if old.subdivisions != topo.subdivisions or not np.array_equal(old.faces, topo.faces):
            raise CmrError(f"--init: the checkpoint's mesh (subdivision {old.subdivisions}, {old.num_faces} faces) "
                           f"is not this run's (subdivision {topo.subdivisions}, {topo.num_faces} faces)", src)
        want = self.opts.model_config(spec.num_keypoints).to_dict()
        have = dict(ck.model_config)
        # The smooth shape basis and the latent dropout have no weights, and a 2D keypoint head
        # the checkpoint lacks starts fresh: a run may start from a model with other values.
        diff = [k for k in want if k in have and want[k] != have[k]
                and k not in ("shape_smoothing", "latent_dropout", "kp2d_head", "kp2d_top")]
        if diff:
            k = diff[0]
            raise CmrError(f"--init: the checkpoint's network differs from this run's ({k} {have[k]!r} there, "
                           f"{want[k]!r} here; give the run the checkpoint's options)", src)
        return ck

    def fit_camera_anchors(self) -> None:
        """A new run's ``anchors`` camera head: anchors fitted to the training images' SfM
        rotations and their mirror images (:func:`cmr_cli.train.step.fit_camera_anchors`)."""
        opts = self.opts
        anchors = fit_camera_anchors(self.net, np.asarray(self.data.sfm.rot)[self.data.indices], seed=opts.seed)
        self.say(f"camera: {opts.num_anchors} anchor rotations from the training SfM cameras and their mirror "
                 f"images (spacing {math.degrees(anchors.sigma):.0f} deg)")

    def build(self) -> None:
        """The network (seeded; the encoder from ``backbone_weights`` on a new run), its
        data-parallel wrapper, the optimiser, the AMP scaler, the renderer and the objective."""
        from . import distributed as D

        opts, dev, info, say = self.opts, self.dev, self.info, self.say
        torch.manual_seed(opts.seed)
        self.net = net = build_model(opts, self.topo, self.spec.num_keypoints).to(dev)
        if self.init_ckpt is not None:
            # Every weight and buffer of the checkpoint (its mean shape and camera anchors too);
            # the optimiser and the schedule are this run's own.
            res = net.load_state_dict({k: v.to(dev) for k, v in self.init_ckpt.model.items()}, strict=False)
            # A head the checkpoint lacks (the 2D keypoint head) starts fresh; nothing else may.
            bad = [k for k in res.missing_keys if not k.startswith("kp2d_predictor.")] + list(res.unexpected_keys)
            if bad:
                raise CmrError(f"--init: the checkpoint's weights do not fit this network ({bad[0]})", opts.init)
            self.backbone = f"init:{opts.init}"
            say(f"weights: from {opts.init} ({self.init_ckpt.train_state.get('step', 0)} steps there); "
                "fresh optimiser, this run's schedule")
        elif self.ckpt is None:
            if opts.camera_head == "anchors":
                self.fit_camera_anchors()
            if opts.backbone_weights:
                rep = load_backbone_weights(net.encoder.resnet, opts.backbone_weights)
                self.backbone = str(opts.backbone_weights)
                say(f"encoder: ResNet-18 from {self.backbone} ({rep.loaded} tensors)")
            else:
                say("encoder: ResNet-18 from random weights (no --backbone-weights given)")
        self.forward = None
        if info.active:
            from torch.nn.parallel import DistributedDataParallel

            D.sync_batchnorm(net)
            self.forward = DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None,
                                                   broadcast_buffers=False)
            say(f"data parallel: {info.world} processes ({'nccl' if dev.type == 'cuda' else 'gloo'}), "
                f"{opts.batch_size // info.world} images each per step")
        self.optimizer = make_optimizer(net, opts, None if self.ckpt is None else
                                        bool(self.ckpt.optimizer.get("param_groups", [{}])[0].get("fused")))
        self.scaler = torch.amp.GradScaler("cuda") if (opts.amp and dev.type == "cuda") else None
        self.rend = self.renderer or RasterRenderer(opts.faces_per_pixel, opts.sigma)
        self.objective = Objective(self.topo, opts.loss_weights, opts.texture_loss, opts.render_camera,
                                   opts.mask_size, opts.tex_render_size, self.rend,
                                   anchor_target_width=opts.anchor_target_width).to(dev)
        say(f"texture loss: {opts.texture_loss}; render camera: {opts.render_camera}; preset {opts.preset}: "
            f"{opts.image_size} px, batch {opts.batch_size}, lr {opts.lr:g}, {opts.epochs} epochs")

    def resume(self) -> None:
        """Weights, optimiser, scaler, torch's generator and the position of the checkpoint
        (nothing on a new run)."""
        ckpt = self.ckpt
        if ckpt is None:
            return
        self.net.load_state_dict(ckpt.model)
        self.optimizer.load_state_dict(ckpt.optimizer)
        ts = ckpt.train_state
        self.start_epoch, self.start_batch, self.step = int(ts["epoch"]), int(ts["batch"]), int(ts["step"])
        self.nan_total = int(ts.get("nan_skipped", 0))
        self.elapsed0 = float(ts.get("seconds", 0.0))
        if self.scaler is not None and "scaler" in ts:
            self.scaler.load_state_dict(ts["scaler"])
        torch.set_rng_state(ts["rng"]["torch"])
        self.backbone = ckpt.options.get("backbone", "random")
        self.say(f"resuming {self.run_dir} at epoch {self.start_epoch + 1}, batch {self.start_batch}, "
                 f"step {self.step}")

    def resumed_horizon(self) -> int:
        """The schedule's horizon on entry (``self.total_steps`` set).

        A new run: its last step. A resumed run keeps its saved horizon while its budget is
        the one it was saved under (the same run, continued bit for bit until the next
        epoch's estimate). A resumed run whose ``--max-minutes`` changed re-estimates it at
        once from the saved pace (steps over training seconds), as every epoch does later:
        otherwise a larger budget would start past the old horizon, with the schedule (the
        learning rate, the outline chamfer's ramp) already at its end for a whole epoch. A
        run resumed without a budget ends its schedule at its last step.
        """
        ckpt, opts = self.ckpt, self.opts
        if ckpt is None or opts.max_minutes is None:
            return self.total_steps
        ts = ckpt.train_state
        saved = ts.get("horizon")
        saved_budget = (ckpt.options.get("train") or {}).get("max_minutes")
        if saved and saved_budget == opts.max_minutes:
            return min(self.total_steps, int(saved))
        if self.step <= 0 or self.elapsed0 <= 0:
            return self.total_steps
        left = opts.max_minutes * 60 - self.elapsed0
        return max(self.step + 1, min(self.total_steps, self.step + int(left * self.step / self.elapsed0)))

    def make_datasets(self) -> None:
        """The training crops, the validation crops and the (at most 4) crops of the vis grid:
        from the validation split when there is one."""
        from ..data.dataset import CropSettings

        opts, data = self.opts, self.data
        train_crop = CropSettings(opts.image_size, train=True, padding=opts.padding, jitter=opts.jitter,
                                  flip_prob=opts.flip_prob, seed=opts.seed, roll=opts.roll,
                                  color=opts.color, occlude=opts.occlude)
        # seed None: each evaluation-mode dataset draws one from torch's generator, in this order.
        view_crop = CropSettings(opts.image_size, padding=opts.padding)
        need = not opts.allow_missing_masks
        self.ds = ds = data.crops(self.files.images, train_crop, require_masks=need)
        n = len(ds)
        if n < opts.batch_size:
            raise CmrError(f"only {n} usable training images, fewer than the batch size {opts.batch_size}")
        self.vis_ds = data.crops(self.files.images, view_crop, data.indices[:4], require_masks=need)
        self.val_ds = None
        if self.val_data is not None:
            vi = self.val_data.indices[:opts.val_max_images]
            self.val_ds = self.val_data.crops(self.val_files.images, view_crop, vi, spec=self.spec,
                                              require_masks=False)
            self.vis_ds = self.val_data.crops(self.val_files.images, view_crop, vi[:4], spec=self.spec,
                                              require_masks=False)
        if data.skipped:
            self.say(f"training on {n} images ({', '.join(f'{v} {k}' for k, v in data.skipped.items())} skipped)")
        else:
            self.say(f"training on {n} images")

    def prepare_run_dir(self) -> None:
        """The run folder: stale temporary files removed, a replaced (or never checkpointed)
        run cleared, ``options.json`` written (new run) or ``metrics.jsonl`` cut back to
        the checkpoint (resumed run); then the crop cache filled."""
        from . import distributed as D

        run_dir, ckpt = self.run_dir, self.ckpt
        if self.main_rank:
            make_folder(run_dir)
            remove_stale_temp_files(run_dir)
            stopped_early = (ckpt is None and any((run_dir / n).exists() for n in RUN_FILES)
                             and not (run_dir / "latest.pt").exists() and not any(run_dir.glob("epoch_*.pt")))
            if self.overwrite or stopped_early:
                clear_run(run_dir)  # a run stopped before its first checkpoint is started again
            (run_dir / "vis").mkdir(exist_ok=True)
        self.meta_opts = {"train": self.opts.to_dict(), "texture_loss": self.opts.texture_loss,
                          "backbone": self.backbone,
                          "files": {k: (str(v) if v is not None else None) for k, v in vars(self.files).items()},
                          "device": str(self.dev),
                          "kp_shape": None if self.kp_shape is None else np.asarray(self.kp_shape, float).tolist()}
        if self.main_rank:
            if ckpt is None:
                atomic_write_text(run_dir / "options.json", json.dumps(self.meta_opts, indent=2) + "\n")
            else:
                truncate_metrics(run_dir / "metrics.jsonl", self.step, self.start_epoch)
        self.metrics = MetricsLog(run_dir / "metrics.jsonl", enabled=self.main_rank)
        self.ds.build_cache()
        D.barrier()

    # ------------------------------------------------------------------ the outputs

    def elapsed(self) -> float:
        """Training seconds of the whole run so far (earlier calls included)."""
        return self.elapsed0 + time.perf_counter() - self.t_run

    def save(self, epoch: int, batch: int) -> None:
        """``latest.pt`` at position (``epoch``, next ``batch``) (rank 0 only)."""
        if not self.main_rank:
            return
        ts = {"epoch": epoch, "batch": batch, "step": self.step, "horizon": self.horizon,
              "nan_skipped": self.nan_total, "seconds": self.elapsed(), "rng": _rng_state()}
        if self.scaler is not None:
            ts["scaler"] = self.scaler.state_dict()
        net = self.net
        save_checkpoint(self.run_dir / "latest.pt",
                        Checkpoint(model_config=net.cfg.to_dict(), mesh=net.checkpoint_mesh(),
                                   category=self.spec.to_json(), options=self.meta_opts, model=net.state_dict(),
                                   optimizer=self.optimizer.state_dict(), train_state=ts))
        self.last_save = time.monotonic()

    def visualise(self, name: str) -> None:
        """``vis/NAME``: the grid of :mod:`cmr_cli.train.vis` for the vis crops."""
        from ..data.dataset import collate_crops
        from .vis import render_grid, save_grid

        vb = collate_crops([self.vis_ds[i] for i in range(len(self.vis_ds))]).to(self.dev)
        save_grid(self.run_dir / "vis" / name, render_grid(self.net, vb.image, vb.mask, self.rend))
        self.vis_step = self.step

    def validate(self, done: int) -> None:
        """Mask IoU and PCK on the validation crops after epoch ``done`` (a ``val`` record)."""
        pr = predict(self.net, self.val_ds, self.rend, self.dev, batch_size=self.opts.batch_size)
        sc = score(pr)
        self.val_scores = {k: {m: v[m] for m in ("mean_iou", "pck@0.1", "pck@0.15")} for k, v in sc["grid"].items()}
        self.metrics.write({"type": "val", "step": self.step, "epoch": done, **{
            f"{k}/{m}": v for k, d in self.val_scores.items() for m, v in d.items()}})
        vp = self.val_scores.get("full/pred", {})
        self.out_say(f"  validation: mask IoU {vp.get('mean_iou', float('nan')):.3f}, PCK@0.1 "
                     f"{vp.get('pck@0.1', float('nan')):.3f} (predicted camera)")

    # ------------------------------------------------------------------ the epochs

    def train_epoch(self, epoch: int) -> _EpochPart:
        """The batches of ``epoch`` left to do: learning rate, step, NaN guard, logging, the
        time budget and the mid-epoch checkpoints."""
        opts, info, run_dir = self.opts, self.info, self.run_dir
        from ..data.dataset import collate_crops

        self.ds.set_epoch(epoch)
        batches = epoch_batches(len(self.ds), opts.batch_size, opts.seed, epoch)
        if info.active:  # this rank's contiguous part of every global batch
            per = opts.batch_size // info.world
            batches = [b[info.rank * per:(info.rank + 1) * per] for b in batches]
        first = self.start_batch if epoch == self.start_epoch else 0
        loader = torch.utils.data.DataLoader(self.ds, batch_sampler=batches[first:], collate_fn=collate_crops,
                                             num_workers=opts.num_workers)
        sums: dict = {}
        count = 0
        for bi, batch in enumerate(loader, start=first):
            batch = batch.to(self.dev, non_blocking=True)
            t0 = time.perf_counter()
            progress = self.step / max(self.horizon, 1)
            lr_f = lr_factor(opts, progress)
            self.objective.weights = opts.loss_weights_at(progress)
            for g, base in zip(self.optimizer.param_groups, self.base_lrs):
                g["lr"] = base * lr_f
            res = train_step(self.net, self.objective, self.optimizer, batch, opts, self.scaler, forward=self.forward)
            dt_step = time.perf_counter() - t0
            self.step += 1
            step = self.step
            self.steps_this_call += 1
            self.images_seen += batch.image.shape[0] * info.world
            if not res.applied:
                self.nan_total += 1
                self.consecutive_nan += 1
                self.out_say(styled((f"step {step}: non-finite {', '.join(res.bad_terms)}; step not applied",
                                     "yellow")))
                self.metrics.write({"type": "nan", "step": step, "epoch": epoch + 1, "bad": list(res.bad_terms)})
                if self.consecutive_nan >= opts.max_nan_steps:
                    raise CmrError(f"training diverged: {plural(self.consecutive_nan, 'step')} in a row had a NaN or "
                                   f"infinite loss ({', '.join(res.bad_terms)}); the last good checkpoint is "
                                   f"{run_dir / 'latest.pt'} (try a lower --lr)")
            else:
                self.consecutive_nan = 0
                for k, v in res.terms.items():
                    sums[k] = sums.get(k, 0.0) + v
                sums["total"] = sums.get("total", 0.0) + res.total
                count += 1
            ips = batch.image.shape[0] * info.world / max(dt_step, 1e-9)
            if self.bar:  # the loss terms are in the epoch's summary line: this fits 80 columns
                self.bar.update(self.task, completed=step, description=f"epoch {epoch + 1}/{opts.epochs} step "
                                f"{bi + 1}/{self.nb}", info=f"{ips:5.1f} img/s loss {res.total:.3g}")
            if step % opts.log_every == 0:
                self.metrics.write({"type": "step", "step": step, "epoch": epoch + 1, "batch": bi + 1,
                                    "loss": res.total, **res.terms, "images_per_s": ips, "lr": opts.lr * lr_f,
                                    "time": self.elapsed(),
                                    "images": batch.index.tolist() if not info.active else None})
            over_time = opts.max_minutes is not None and self.elapsed() >= opts.max_minutes * 60
            if over_time and not self.budget_hit:
                self.budget_hit = True
                self.out_say(f"--max-minutes {opts.max_minutes:g} reached at step {step}: stopping")
            if (step >= self.total_steps or self.budget_hit) and bi + 1 < self.nb:
                # --max-steps / --max-minutes reached inside the epoch: keep the position and stop.
                self.save(epoch, bi + 1)
                return _EpochPart(sums, count, True)
            every = opts.checkpoint_every_steps
            if time.monotonic() - self.last_save > opts.checkpoint_minutes * 60 or (every and step % every == 0):
                self.save(epoch, bi + 1)
            if self.stop_after_steps is not None and self.steps_this_call >= self.stop_after_steps:
                raise KeyboardInterrupt
        return _EpochPart(sums, count, False)

    def end_epoch(self, epoch: int, secs: float, count: int) -> None:
        """After a whole epoch: validation, the ``epoch`` record, the vis grid, the
        time-budget horizon, ``latest.pt`` and the kept ``epoch_NNNN.pt``."""
        opts, run_dir = self.opts, self.run_dir
        rec = {"type": "epoch", "step": self.step, "epoch": epoch + 1, **self.epoch_terms,
               "images_per_s": count * opts.batch_size / max(secs, 1e-9), "seconds": secs, "time": self.elapsed()}
        done = epoch + 1
        terms = self.epoch_terms
        # The summary first, then this epoch's validation line under it.
        self.out_say(f"epoch {done}/{opts.epochs}: loss {terms.get('total', float('nan')):.4g} "
                     f"({rec['images_per_s']:.1f} img/s); "
                     + " ".join(f"{k} {v:.3g}" for k, v in terms.items() if k != "total"))
        if self.val_ds is not None and self.main_rank and (done % opts.val_every == 0 or done == opts.epochs):
            self.validate(done)
        self.metrics.write(rec)
        if self.main_rank and (done % opts.vis_every == 0 or done == opts.epochs or done == 1):
            self.visualise(f"epoch_{done:04d}.png")
        if opts.max_minutes is not None and self.steps_this_call > 0:
            spent = time.perf_counter() - self.t_run
            left = opts.max_minutes * 60 - (self.elapsed0 + spent)
            self.horizon = max(self.step + 1, min(self.total_steps,
                                                  self.step + int(left * self.steps_this_call / max(spent, 1e-9))))
            if self.bar:
                self.bar.update(self.task, total=self.horizon)
        self.save(done, 0)
        if self.main_rank and opts.save_every and (done % opts.save_every == 0 or done == opts.epochs):
            keep_copy(run_dir / "latest.pt", run_dir / f"epoch_{done:04d}.pt")  # a hard link where it can

    def run(self) -> TrainResult:
        """All the steps (see the class doc)."""
        from ..ui import train_progress

        from . import distributed as D

        self.set_up()
        self.build()
        self.resume()
        self.make_datasets()
        self.prepare_run_dir()

        opts = self.opts
        self.nb = len(self.ds) // opts.batch_size
        self.total_steps = opts.epochs * self.nb
        if opts.max_steps is not None:
            self.total_steps = min(self.total_steps, opts.max_steps)
        self.t_run = time.perf_counter()
        self.last_save = time.monotonic()
        self.consecutive_nan = 0
        self.base_lrs = [opts.lr, opts.lr * opts.vert2kp_lr_mult]  # make_optimizer's two groups
        # The step the learning-rate schedule ends at: the run's last step, or with a time budget
        # (--max-minutes) the step the budget is expected to end at, re-estimated after every
        # epoch from this call's pace (validation and vis included).
        self.horizon = self.resumed_horizon()
        self.budget_hit = False
        self.vis_step = -1  # the step of the last vis grid
        self.steps_this_call = 0
        self.images_seen = 0
        self.epoch_terms: dict = {}
        self.val_scores = None
        left = self.step < self.total_steps and self.start_epoch < opts.epochs  # a finished run: no bar
        self.bar = bar = train_progress() if (self.show_progress and self.main_rank and left) else None
        # With a time budget the bar ends at the horizon (re-estimated every epoch) and its
        # ETA at the budget's end, not at the epoch cap (1,000 epochs for the cpu preset).
        deadline = (time.monotonic() + opts.max_minutes * 60 - self.elapsed0) if opts.max_minutes else None
        self.task = (bar.add_task(f"epoch {min(self.start_epoch + 1, opts.epochs)}/{opts.epochs}",
                                  total=self.horizon if deadline else self.total_steps,
                                  completed=min(self.step, self.total_steps), info="", deadline=deadline)
                     if bar else None)
        self.out_say = (lambda s: bar.console.print(s, highlight=False)) if bar else self.say
        try:
            if bar:
                bar.start()
            for epoch in range(self.start_epoch, opts.epochs):
                if self.step >= self.total_steps:
                    break
                t_ep = time.perf_counter()
                part = self.train_epoch(epoch)
                self.epoch_terms = {k: v / max(part.count, 1) for k, v in part.sums.items()}
                if part.stopped:
                    break
                self.end_epoch(epoch, time.perf_counter() - t_ep, part.count)
                if self.budget_hit:
                    break
            # The loop ends only at the run's last step or at a --max-minutes stop (an error
            # or an interrupt skips this): where that drew no epoch grid, the final model's
            # grid as vis/step_NNNNNNN.png.
            if self.main_rank and self.steps_this_call > 0 and self.vis_step != self.step:
                self.visualise(f"step_{self.step:07d}.png")
        finally:
            if bar:
                bar.stop()
        D.barrier()
        secs = time.perf_counter() - self.t_run
        return TrainResult(self.run_dir, self.step // self.nb, self.step, self.epoch_terms, self.val_scores,
                           self.elapsed0 + secs, self.images_seen / max(secs, 1e-9), self.nan_total,
                           self.steps_this_call)


def run_training(files: RunFiles, opts: TrainOptions | None, run_dir: str | os.PathLike, *, resume: bool = False,
                 resume_overrides: dict | None = None,
                 overwrite: bool = False, device: str = "auto", val_files: RunFiles | None = None,
                 renderer: Renderer | None = None, show_progress: bool = True,
                 log: Callable[[str], None] | None = None,
                 stop_after_steps: int | None = None) -> TrainResult:
    """Train a CMR model (see the module doc for the run folder): ``Trainer(...).run()``.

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
    return Trainer(files, opts, run_dir, resume=resume, resume_overrides=resume_overrides, overwrite=overwrite,
                   device=device, val_files=val_files, renderer=renderer, show_progress=show_progress, log=log,
                   stop_after_steps=stop_after_steps).run()
