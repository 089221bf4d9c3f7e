"""SfM on small `cmr synth` collections, scored against their ground truth (gt/<split>.npz).

The targets are asserted absolutely: median camera rotation error at most 5
degrees, under 8 degrees with 20% of the visible keypoints dropped and 5% of the images
given a grossly wrong keypoint, the mean shape within 3% of the true one, the right
handedness on every seed. The true camera of an image is the camera of the category's
mean (template) shape: `cmr synth` turns each bird's canonical frame about X to match the
template, so a bird's posture is part of its camera (see :mod:`cmr_cli.synth.bird`).
Beside each figure the *oracle* (cameras fitted to the true template shape, the best any
rigid-mean-shape method can do on these birds) is printed in the assertion messages.
"""

from __future__ import annotations

import numpy as np
import pytest

from cmr_cli.data.annotations import read_annotations, read_sfm
from cmr_cli.data.category import load_category
from cmr_cli.sfm import fit_cameras, run_sfm, score_sfm

pytest.importorskip("cmr_cli.synth")

CUB = load_category("cub")
ROT_MEDIAN_DEG = 5.0          # clean keypoints
ROT_MEDIAN_CORRUPT_DEG = 8.0  # 20% dropped + 5% gross outliers (strictly under)
SHAPE_ERROR = 0.03            # mean shape within 3% of the true one


def _load(out, split):
    anns = read_annotations(out / f"{split}.mat", 15, with_masks=False)
    kp = np.stack([a.keypoints0() for a in anns])
    bb = np.stack([a.bbox0() for a in anns])
    return kp, bb, dict(np.load(out / "gt" / f"{split}.npz"))


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from cmr_cli.synth import generate

    out = tmp_path_factory.mktemp("synth_sfm") / "birds"
    generate(out, n_train=105, n_test=30, image_size=64, seed=5, workers=2)
    return out, {split: _load(out, split) for split in ("train", "test")}


def _oracle(kp, bb, gt):
    o = fit_cameras(kp, bb, gt["mean_keypoints3d"])
    return score_sfm(o.rot, o.S, gt["rot"], gt["mean_keypoints3d"], o.valid)


def test_train_split(synth):
    _, data = synth
    kp, bb, gt = data["train"]
    res = run_sfm(kp, bb, CUB)
    sc = score_sfm(res.rot, res.S, gt["rot"], gt["mean_keypoints3d"], res.valid, res.scale, gt["scale"])
    orc = _oracle(kp, bb, gt)
    assert sc.rot_median <= ROT_MEDIAN_DEG, (sc, orc)
    assert sc.shape_error <= SHAPE_ERROR, sc
    assert sc.handedness_ok and res.handedness > 0.3
    assert sc.align_angle < 3.0, sc  # our canonical frame is synth's
    assert sc.rot_median <= orc.rot_median + 1.0, (sc, orc)  # close to the best a rigid shape can do
    assert sc.scale_rel_median < 0.08, sc


def test_handedness_on_disjoint_subsets(synth):
    _, data = synth
    kp, bb, gt = data["train"]
    for part in np.array_split(np.arange(len(kp)), 3):  # three independent 35-image collections
        res = run_sfm(kp[part], bb[part], CUB)
        sc = score_sfm(res.rot, res.S, gt["rot"][part], gt["mean_keypoints3d"], res.valid)
        assert sc.handedness_ok, sc
        assert sc.shape_error <= SHAPE_ERROR, sc


@pytest.mark.parametrize("seed", [11, 12])
def test_other_seeds(tmp_path, seed):
    """Handedness, shape and rotations on collections of other seeds (60 images each)."""
    from cmr_cli.synth import generate

    generate(tmp_path / "birds", n_train=60, n_test=1, image_size=64, seed=seed, workers=2)
    kp, bb, gt = _load(tmp_path / "birds", "train")
    res = run_sfm(kp, bb, CUB)
    sc = score_sfm(res.rot, res.S, gt["rot"], gt["mean_keypoints3d"], res.valid)
    assert sc.handedness_ok and res.handedness > 0.3, sc
    assert sc.shape_error <= SHAPE_ERROR, sc
    assert sc.rot_median <= ROT_MEDIAN_DEG, (sc, _oracle(kp, bb, gt))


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
    assert sc.handedness_ok and sc.shape_error <= SHAPE_ERROR, sc
    assert sc.rot_median < ROT_MEDIAN_CORRUPT_DEG, (sc, _oracle(kp, bb, gt))


def test_cli_train_then_test_with_shape(synth):
    from cmr_cli.cli import main

    out, data = synth
    assert main(["sfm", str(out / "train.mat"), "--category", str(out / "category.json")]) == 0
    assert main(["sfm", str(out / "test.mat"), "--shape", str(out / "sfm_train.mat")]) == 0
    kp, bb, gt = data["test"]
    t = read_sfm(out / "sfm_test.mat", num_images=len(kp))
    sc = score_sfm(t.rot, t.S.T, gt["rot"], gt["mean_keypoints3d"], t.valid)
    assert sc.handedness_ok
    assert sc.rot_median <= ROT_MEDIAN_DEG, (sc, _oracle(kp, bb, gt))
