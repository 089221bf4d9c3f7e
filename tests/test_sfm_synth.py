"""SfM on a small `cmr synth` collection, scored against its ground truth (gt/<split>.npz).

The synthetic birds vary a lot in posture (body tilt, spread wings, tail and head), which
no single rigid shape can follow: even the *true* template shape with a perfect camera fit
("oracle") is ~9 degrees from the rendering rotations. So rotations are asserted relative
to that oracle on the same images; shape and handedness are asserted absolutely.
"""

from __future__ import annotations

import numpy as np
import pytest

from cmr_cli.data.annotations import read_annotations, read_sfm
from cmr_cli.data.category import load_category
from cmr_cli.sfm import fit_cameras, run_sfm, score_sfm

pytest.importorskip("cmr_cli.synth")

CUB = load_category("cub")


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from cmr_cli.synth import generate

    out = tmp_path_factory.mktemp("synth_sfm") / "birds"
    generate(out, n_train=105, n_test=30, image_size=64, seed=5, workers=2)
    data = {}
    for split in ("train", "test"):
        anns = read_annotations(out / f"{split}.mat", 15, with_masks=False)
        kp = np.stack([a.keypoints0() for a in anns])
        bb = np.stack([a.bbox0() for a in anns])
        data[split] = (kp, bb, dict(np.load(out / "gt" / f"{split}.npz")))
    return out, data


def _oracle(kp, bb, gt):
    o = fit_cameras(kp, bb, gt["mean_keypoints3d"])
    return score_sfm(o.rot, o.S, gt["rot"], gt["mean_keypoints3d"], o.valid)


def test_train_split(synth):
    _, data = synth
    kp, bb, gt = data["train"]
    res = run_sfm(kp, bb, CUB)
    sc = score_sfm(res.rot, res.S, gt["rot"], gt["mean_keypoints3d"], res.valid, res.scale, gt["scale"])
    orc = _oracle(kp, bb, gt)
    assert sc.shape_error <= 0.03, sc
    assert sc.handedness_ok and res.handedness > 0.3
    assert sc.align_angle < 3.0, sc  # our canonical frame is synth's
    assert sc.rot_median <= orc.rot_median + 1.5, (sc, orc)
    assert sc.rot_median <= 12.0
    assert sc.scale_rel_median < 0.08, sc


def test_handedness_on_disjoint_subsets(synth):
    _, data = synth
    kp, bb, gt = data["train"]
    for part in np.array_split(np.arange(len(kp)), 3):  # three independent 35-image collections
        res = run_sfm(kp[part], bb[part], CUB)
        sc = score_sfm(res.rot, res.S, gt["rot"][part], gt["mean_keypoints3d"], res.valid)
        assert sc.handedness_ok, sc
        assert sc.shape_error <= 0.03, sc


def test_dropped_keypoints_and_outliers(synth):
    _, data = synth
    kp, bb, gt = data["train"]
    rng = np.random.default_rng(0)
    bad = kp.copy()
    vis = bad[..., 2] > 0
    drop = vis & (rng.random(vis.shape) < 0.2)
    bad[drop] = 0.0
    size = np.maximum(bb[:, 2] - bb[:, 0] + 1, bb[:, 3] - bb[:, 1] + 1)
    for i in rng.choice(len(bad), size=max(1, len(bad) // 20), replace=False):
        k = rng.choice(np.flatnonzero(bad[i, :, 2] > 0))
        bad[i, k, :2] = bad[i, k, :2] + rng.choice([-1, 1], 2) * 0.4 * size[i]  # grossly wrong
    res = run_sfm(bad, bb, CUB)
    sc = score_sfm(res.rot, res.S, gt["rot"], gt["mean_keypoints3d"], res.valid)
    orc = _oracle(kp, bb, gt)  # clean data, true shape
    assert sc.handedness_ok and sc.shape_error <= 0.04, sc
    assert sc.rot_median <= orc.rot_median + 3.0, (sc, orc)


def test_cli_train_then_test_with_shape(synth):
    from cmr_cli.cli import main

    out, data = synth
    assert main(["sfm", str(out / "train.mat"), "--category", str(out / "category.json")]) == 0
    assert main(["sfm", str(out / "test.mat"), "--shape", str(out / "sfm_train.mat")]) == 0
    kp, bb, gt = data["test"]
    t = read_sfm(out / "sfm_test.mat", num_images=len(kp))
    sc = score_sfm(t.rot, t.S.T, gt["rot"], gt["mean_keypoints3d"], t.valid)
    orc = _oracle(kp, bb, gt)
    assert sc.handedness_ok
    assert sc.rot_median <= orc.rot_median + 2.0, (sc, orc)
