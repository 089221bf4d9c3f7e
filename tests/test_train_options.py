"""Training presets and the learning-rate schedule."""

import math

import numpy as np
import pytest

from cmr_cli.errors import CmrError
from cmr_cli.train.options import TrainOptions, lr_factor, preset_options


def test_cosine_schedule_shape():
    o = preset_options("cpu")
    assert o.lr_schedule == "cosine" and o.max_minutes == 55.0
    p = np.linspace(0, 1, 2001)
    f = np.array([lr_factor(o, x) for x in p])
    assert f[0] == pytest.approx(0.1) and lr_factor(o, o.warmup) == pytest.approx(1.0)
    assert f[-1] == pytest.approx(o.lr_final)
    w = p <= o.warmup
    assert np.all(np.diff(f[w]) > 0) and np.all(np.diff(f[~w]) <= 1e-12)
    # halfway through the decay the factor is halfway between 1 and the final value
    assert lr_factor(o, o.warmup + (1 - o.warmup) / 2) == pytest.approx((1 + o.lr_final) / 2)
    assert lr_factor(o, 2.0) == pytest.approx(o.lr_final) and lr_factor(o, -1.0) == pytest.approx(0.1)


def test_paper_preset_is_the_release_constant_rate():
    o = preset_options("paper")
    assert o.lr == 1e-4 and o.lr_schedule == "constant" and o.max_minutes is None
    assert all(lr_factor(o, x) == 1.0 for x in (0.0, 0.5, 1.0))


def test_old_runs_keep_a_constant_rate_and_no_budget():
    d = TrainOptions().to_dict()
    del d["lr_schedule"], d["max_minutes"]
    o = TrainOptions.from_dict(d)
    assert o.lr_schedule == "constant" and o.max_minutes is None


@pytest.mark.parametrize("kw", [dict(lr_schedule="step"), dict(warmup=1.0), dict(lr_final=-0.1),
                                dict(max_minutes=0.0), dict(max_minutes=math.nan)])
def test_bad_schedule_options(kw):
    with pytest.raises(CmrError):
        preset_options("cpu", **kw)


def test_mask_chamfer_ramp():
    o = preset_options("cpu", weights={"mask_chamfer": 10.0}, mask_chamfer_from=0.5)
    at = lambda p: o.loss_weights_at(p)
    assert at(0.0).mask_chamfer == 0.0 and at(0.5).mask_chamfer == 0.0
    assert at(0.55).mask_chamfer == pytest.approx(5.0) and at(0.6).mask_chamfer == pytest.approx(10.0)
    assert at(1.0).mask_chamfer == pytest.approx(10.0)
    # every other weight is the run's at any point
    for p in (0.0, 0.55, 1.0):
        assert {k: v for k, v in at(p).to_dict().items() if k != "mask_chamfer"} == \
            {k: v for k, v in o.loss_weights.to_dict().items() if k != "mask_chamfer"}
    # no ramp: the weights as given, from the first step
    plain = preset_options("cpu", weights={"mask_chamfer": 10.0}, mask_chamfer_from=0.0)
    assert plain.loss_weights_at(0.0).mask_chamfer == 10.0
    # off by weight: off throughout, whatever the ramp
    assert preset_options("cpu", weights={"mask_chamfer": 0.0}).loss_weights_at(0.9).mask_chamfer == 0.0


def test_cpu_preset_ramps_the_outline_chamfer_in_from_half_way():
    o = preset_options("cpu")
    assert o.weights["mask_chamfer"] == 10.0 and o.mask_chamfer_from == 0.5
    assert o.loss_weights_at(0.0).mask_chamfer == 0.0 and o.loss_weights_at(0.49).mask_chamfer == 0.0
    assert o.loss_weights_at(0.6).mask_chamfer == pytest.approx(10.0)
    # the paper preset: the release's weights, no outline chamfer at any point
    p = preset_options("paper")
    assert p.mask_chamfer_from == 0.0 and p.loss_weights_at(1.0).mask_chamfer == 0.0


def test_old_runs_keep_no_ramp():
    d = preset_options("cpu", weights={"mask_chamfer": 10.0}).to_dict()
    del d["mask_chamfer_from"]  # a run written before the ramp existed
    assert TrainOptions.from_dict(d).loss_weights_at(0.0).mask_chamfer == 10.0


def test_cpu_preset_has_the_sharper_silhouette_and_old_runs_keep_theirs():
    assert preset_options("cpu").sigma == 1e-5 and preset_options("paper").sigma == 1e-4
    assert preset_options("cpu", sigma=3e-5).sigma == 3e-5
    d = preset_options("cpu").to_dict()
    del d["sigma"]  # a run that did not store it had the old default
    assert TrainOptions.from_dict(d).sigma == 1e-4
    assert TrainOptions.from_dict(preset_options("cpu").to_dict()).sigma == 1e-5


@pytest.mark.parametrize("kw", [dict(mask_chamfer_from=1.0), dict(mask_chamfer_from=-0.1),
                                dict(roll=46.0), dict(roll=-1.0), dict(roll=math.nan),
                                dict(color=1.0), dict(color=-0.1), dict(jitter=0.5),
                                dict(occlude=1.5), dict(occlude=-0.1), dict(occlude=math.nan),
                                dict(objective_threads=2), dict(sigma=0.0), dict(sigma=-1e-5),
                                dict(sigma=math.nan), dict(sigma=0.05)])
def test_bad_augmentation_and_ramp_options(kw):
    with pytest.raises(CmrError):
        preset_options("cpu", **kw)
