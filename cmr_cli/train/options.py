"""Training options and the two presets.

``paper`` is the release's set-up: 256 px crops, batch 16, Adam (lr 1e-4, beta1 0.9),
500 epochs, a 128 x 256 UV texture from 5 upsampling blocks, silhouettes and textures
rendered at 256 px, the release's loss weights.

``cpu`` is sized for a 2-core machine to train on a few thousand images in under an
hour: 64 px crops (the ResNet-18 trunk then ends at 2 x 2), batch 16, Adam lr 1e-3 with a
short warm-up and a cosine decay (:func:`lr_factor`; the release keeps its rate constant),
a 32 x 64 UV texture from 3 small upsampling blocks, masks and textures rendered at
64 px (silhouettes over every face within the blur radius, textures from the front face,
so ``faces_per_pixel`` no longer changes what the built-in renderer draws); same loss
weights and mesh (subdivision 3). Its keypoint assignment logits learn 30 times faster than the rest (``vert2kp_lr_mult``): Adam moves a
logit by about the learning rate per step, and a row must gain ~log(V) = 6.5 on one vertex
to become peaked, which takes the release ~10^4 steps; the cpu preset runs only a few
thousand steps in all.

The cpu preset is bounded by time, not epochs: it trains for 55 minutes (``max_minutes``;
1,000 epochs at most), whatever the collection's size, and its cosine schedule is timed to
end there. Because the number of epochs then follows the collection's size, it keeps only
``latest.pt`` (``save_every`` 0; refreshed every epoch and every ``checkpoint_minutes``) and
validates and draws its grid every 10 epochs.

Its camera head is ``anchors`` (:mod:`cmr_cli.model.camera_head`): scores over rotations
fitted to the SfM cameras plus a residual each. With the camera term alone on synthetic
birds it fitted the SfM cameras to a 19 degree median after 1,000 steps where the paper's
quaternion head stayed at 38-52 degrees (docs/learning.md). Its keypoint, mask and
texture terms see the *predicted* camera (``render_camera="pred"``), and its loss weights
are :data:`CPU_WEIGHTS`: the release's with the deformation and smoothness terms weaker
(1 and 10 instead of 10 and 30). On birds, from scratch over the whole budget, that alone
(without the outline chamfer below) gave
mask IoU 0.767 against 0.749 (both scored the soft way, as evaluation did before commit 4e1c3a4) and PCK@0.1 0.964 against 0.944, and a full model 5.5% better
than its mean shape in Chamfer distance (1% with the release's weights), at an absolute
Chamfer 6% higher (docs/learning.md, "The objective and its weights"). The outline chamfer
``mask_chamfer`` (weight 10) is off for the first half of the run and ramps in over the
next tenth (``mask_chamfer_from`` 0.5, :meth:`TrainOptions.loss_weights_at`): from a
random start it grows spikes, and once the predicted camera frames the mesh it sharpens
the shape (docs/learning.md, "The outline chamfer": on birds, aeroplanes and cars). Its mask
loss's soft silhouette is 10 times sharper than the release's renderer setting (``sigma``
1e-5 against 1e-4): the blurrier one spreads past the outline, so the mesh learnt to fall
short of its masks (docs/learning.md, "The silhouette's sigma"; a step takes as long with
either). Its shapes are kept from spikes by two things the release has not
(docs/learning.md, "Shapes without spikes"): the smooth shape basis
(``shape_smoothing`` 2: the deformation and the mean shape's steps through ``(I + 2 L)^-1``,
:class:`cmr_cli.model.ModelConfig`) and the normal consistency of neighbouring faces
(weight 3). The paper preset keeps the paper's quaternion head, the SfM camera, the
release's weights and ``sigma`` 1e-4, with no outline chamfer, no smooth basis and no
normal consistency.

Every field can be overridden on the command line; the resolved options are stored in
the checkpoint and in ``RUN_DIR/options.json``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Mapping

from ..errors import CmrError
from ..losses import TEXTURE_LOSSES, LossWeights

__all__ = ["TrainOptions", "PRESETS", "preset_options", "LR_SCHEDULES", "lr_factor", "CPU_WEIGHTS"]

CPU_WEIGHTS = LossWeights(deform=1.0, smooth=10.0, mask_chamfer=10.0, normal=3.0).to_dict()
"""The cpu preset's loss weights: the release's, with the deformation term 10 and the
smoothness term 3 times weaker (docs/learning.md, "The objective and its weights"), plus the outline chamfer
(weight 10, ramped in from half-way: ``TrainOptions.mask_chamfer_from``, "The outline chamfer")
and the normal consistency (weight 3: docs/learning.md, "Shapes without spikes" and "The whole
budget at normal consistency 3"; 10 until 2026-12-25)."""


@dataclass
class TrainOptions:
    """Everything that shapes a run (plain values only)."""

    preset: str = "cpu"
    image_size: int = 64
    batch_size: int = 16
    epochs: int = 1000
    lr: float = 1e-3
    lr_schedule: str = "cosine"
    warmup: float = 0.03
    lr_final: float = 0.02
    vert2kp_lr_mult: float = 30.0
    trunk_lr_mult: float = 1.0
    beta1: float = 0.9
    weight_decay: float = 0.0
    uv_height: int = 32
    uv_width: int = 64
    nz_feat: int = 200
    tex_upconv: int = 3
    tex_channels: int = 64
    tex_min_channels: int = 8
    tex_fc_layers: int = 1
    tex_convs: int = 1
    mask_size: int = 64
    tex_render_size: int = 64
    faces_per_pixel: int = 4
    sigma: float = 1e-5
    render_camera: str = "pred"
    camera_head: str = "anchors"
    num_anchors: int = 32
    anchor_target_width: float = 1.0
    latent_dropout: float = 0.0
    kp2d_head: bool = False
    shape_smoothing: float = 2.0
    texture_loss: str = "l1-ssim"
    texture: bool = True
    weights: dict = field(default_factory=lambda: dict(CPU_WEIGHTS))
    mask_chamfer_from: float = 0.5
    seed: int = 0
    padding: float = 0.05
    jitter: float = 0.05
    flip_prob: float = 0.5
    roll: float = 0.0
    color: float = 0.0
    occlude: float = 0.0
    num_workers: int = 0
    save_every: int = 0
    vis_every: int = 10
    val_every: int = 10
    val_max_images: int = 200
    log_every: int = 10
    checkpoint_minutes: float = 10.0
    checkpoint_every_steps: int | None = None
    max_nan_steps: int = 5
    grad_clip: float = 0.0
    amp: bool = False
    allow_missing_masks: bool = False  # images without a mask train on keypoints, camera and priors only
    objective_threads: int = 0
    backbone_weights: str | None = None
    init: str | None = None  # a checkpoint whose weights a new run starts from (cmr train --init)
    max_steps: int | None = None
    max_minutes: float | None = 55.0

    def validate(self) -> "TrainOptions":
        def need(cond, msg):
            if not cond:
                raise CmrError(msg)

        need(self.image_size >= 48, f"--image-size must be at least 48, got {self.image_size}")
        need(self.batch_size >= 2, f"--batch-size must be at least 2 (batch norm), got {self.batch_size}")
        need(self.epochs >= 1, f"--epochs must be at least 1, got {self.epochs}")
        need(math.isfinite(self.lr) and self.lr > 0, f"--lr must be positive, got {self.lr}")
        need(self.lr_schedule in LR_SCHEDULES,
             f"--lr-schedule must be {' or '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        need(0 <= self.warmup < 1 and 0 <= self.lr_final <= 1, "warmup must be in [0, 1) and lr_final in [0, 1]")
        need(math.isfinite(self.vert2kp_lr_mult) and self.vert2kp_lr_mult > 0, "vert2kp_lr_mult must be positive")
        need(math.isfinite(self.anchor_target_width) and self.anchor_target_width > 0,
             f"--anchor-target-width must be positive, got {self.anchor_target_width}")
        need(math.isfinite(self.latent_dropout) and 0 <= self.latent_dropout < 1,
             f"--latent-dropout must be in [0, 1), got {self.latent_dropout}")
        need(math.isfinite(self.trunk_lr_mult) and self.trunk_lr_mult >= 0,
             f"--trunk-lr-mult must be 0 or more, got {self.trunk_lr_mult}")
        need(math.isfinite(self.weight_decay) and self.weight_decay >= 0,
             f"--weight-decay must be 0 or more, got {self.weight_decay}")
        need(self.render_camera in ("sfm", "pred", "both"),
             f"--render-camera must be sfm, pred or both, got {self.render_camera!r}")
        from ..model.camera_head import CAMERA_HEADS

        need(self.camera_head in CAMERA_HEADS,
             f"--camera-head must be {', '.join(CAMERA_HEADS)}, got {self.camera_head!r}")
        need(self.num_anchors >= 2 and self.num_anchors % 2 == 0,
             f"--num-anchors must be even and at least 2, got {self.num_anchors}")
        need(self.texture_loss in TEXTURE_LOSSES,
             f"--texture-loss must be {' or '.join(TEXTURE_LOSSES)}, got {self.texture_loss!r}")
        need(self.mask_size >= 8 and self.tex_render_size >= 8, "render sizes must be at least 8 pixels")
        need(self.faces_per_pixel >= 1, "--faces-per-pixel must be at least 1")
        need(math.isfinite(self.sigma) and 0 < self.sigma <= 0.01, f"--sigma must be above 0 and at most 0.01, got {self.sigma}")
        need(self.max_nan_steps >= 1, "max_nan_steps must be at least 1")
        need(self.save_every >= 0, f"--save-every must be 0 (no epoch files) or more, got {self.save_every}")
        for flag, v in (("--vis-every", self.vis_every), ("--val-every", self.val_every),
                        ("--val-max-images", self.val_max_images)):
            need(v >= 1, f"{flag} must be at least 1, got {v}")
        need(math.isfinite(self.jitter) and 0 <= self.jitter < 0.5,
             f"--jitter must be 0 to below 0.5, got {self.jitter}")
        need(math.isfinite(self.roll) and 0 <= self.roll <= 45,
             f"--roll must be 0 to 45 degrees, got {self.roll}")
        need(math.isfinite(self.color) and 0 <= self.color < 1, f"--color must be 0 to below 1, got {self.color}")
        need(math.isfinite(self.occlude) and 0 <= self.occlude <= 1,
             f"--occlude must be a probability, 0 to 1, got {self.occlude}")
        need(self.objective_threads in (0, 1), f"objective_threads must be 0 (all) or 1, got {self.objective_threads}")
        need(self.num_workers >= 0, f"--num-workers must be 0 or more, got {self.num_workers}")
        need(self.max_minutes is None or (math.isfinite(self.max_minutes) and self.max_minutes > 0),
             f"--max-minutes must be positive, got {self.max_minutes}")
        need(math.isfinite(self.mask_chamfer_from) and 0 <= self.mask_chamfer_from < 1,
             f"--mask-chamfer-from must be in [0, 1), got {self.mask_chamfer_from}")
        LossWeights.from_dict(self.weights)
        return self

    @property
    def loss_weights(self) -> LossWeights:
        return LossWeights.from_dict(self.weights)

    def loss_weights_at(self, progress: float) -> LossWeights:
        """The loss weights at ``progress`` in [0, 1] of the run (as :func:`lr_factor`'s).

        ``mask_chamfer`` is 0 before ``mask_chamfer_from``, then grows linearly to its
        weight over the next tenth of the run (so it starts once the predicted camera
        frames the mesh: from a random start it grows spikes, docs/learning.md, "The outline chamfer").
        Every other weight is constant.
        """
        w = self.loss_weights
        start = self.mask_chamfer_from
        if start <= 0 or w.mask_chamfer == 0:
            return w
        ramp = min(max((float(progress) - start) / 0.1, 0.0), 1.0)
        return replace(w, mask_chamfer=w.mask_chamfer * ramp)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "TrainOptions":
        names = {f.name for f in fields(TrainOptions)}
        d = dict(d)
        d.setdefault("lr_schedule", "constant")  # runs written before schedules existed
        d.setdefault("max_minutes", None)
        d.setdefault("camera_head", "quat")  # runs written before the camera heads existed
        d.setdefault("mask_chamfer_from", 0.0)  # runs written before the ramp existed
        d.setdefault("shape_smoothing", 0.0)  # runs written before the smooth shape basis existed
        d.setdefault("sigma", 1e-4)  # every run stores it; the default of runs from before commit a3e2938, 2026-12-18
        return TrainOptions(**{k: v for k, v in d.items() if k in names})

    def model_config(self, num_keypoints: int):
        from ..model import ModelConfig

        return ModelConfig(image_size=self.image_size, uv_height=self.uv_height, uv_width=self.uv_width,
                           nz_feat=self.nz_feat, num_keypoints=num_keypoints, texture=self.texture,
                           tex_upconv=self.tex_upconv, tex_channels=self.tex_channels,
                           tex_min_channels=self.tex_min_channels, tex_fc_layers=self.tex_fc_layers,
                           tex_convs=self.tex_convs, camera_head=self.camera_head,
                           num_anchors=self.num_anchors, shape_smoothing=self.shape_smoothing,
                           latent_dropout=self.latent_dropout, kp2d_head=self.kp2d_head).validate()


LR_SCHEDULES = ("constant", "cosine")


def lr_factor(opts: TrainOptions, progress: float) -> float:
    """The learning-rate multiplier at ``progress`` in [0, 1] of the run.

    ``constant``: 1 (the release). ``cosine``: a linear warm-up from 0.1 to 1 over the
    first ``warmup`` of the run, then a cosine from 1 down to ``lr_final`` at the end.
    Progress is the step over the run's horizon: its last step, or with ``max_minutes``
    the step the budget is expected to end at, re-estimated after every epoch from the
    run's pace (:mod:`cmr_cli.train.loop`), so the schedule ends when the run does.
    """
    if opts.lr_schedule == "constant":
        return 1.0
    p = min(max(float(progress), 0.0), 1.0)
    if opts.warmup > 0 and p < opts.warmup:
        return 0.1 + 0.9 * p / opts.warmup
    q = (p - opts.warmup) / max(1.0 - opts.warmup, 1e-12)
    return opts.lr_final + (1.0 - opts.lr_final) * 0.5 * (1.0 + math.cos(math.pi * q))


PRESETS: dict[str, dict] = {
    "cpu": {},
    "paper": dict(image_size=256, batch_size=16, epochs=500, max_minutes=None, lr=1e-4, lr_schedule="constant", vert2kp_lr_mult=1.0, uv_height=128, uv_width=256, tex_upconv=5,
                  tex_channels=256, tex_fc_layers=2, tex_convs=2, mask_size=256, tex_render_size=256,
                  faces_per_pixel=8, save_every=20, vis_every=10, val_every=10, camera_head="quat",
                  render_camera="sfm", weights=LossWeights().to_dict(), mask_chamfer_from=0.0, sigma=1e-4,
                  shape_smoothing=0.0),
}


def preset_options(name: str, **overrides) -> TrainOptions:
    """The preset ``name`` (``cpu`` | ``paper``) with ``overrides`` (None values ignored)."""
    if name not in PRESETS:
        raise CmrError(f"unknown preset {name!r}: use {' or '.join(PRESETS)}")
    base = replace(TrainOptions(), preset=name, **PRESETS[name])
    over = {k: v for k, v in overrides.items() if v is not None}
    names = {f.name for f in fields(TrainOptions)}
    bad = [k for k in over if k not in names]
    if bad:
        raise ValueError(f"unknown training option {bad[0]!r}")
    if "weights" in over:
        over["weights"] = {**base.weights, **over["weights"]}
    return replace(base, **over).validate()
