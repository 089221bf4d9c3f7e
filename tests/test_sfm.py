"""SfM on the keypoint-only toy bird collection (cmr_cli.sfm.toy): accuracy, handedness,
robustness, the output's frame and conventions, and the API's errors."""

from __future__ import annotations

import numpy as np
import pytest

from cmr_cli.data.category import load_category, spec_from_dict
from cmr_cli.errors import CmrError
from cmr_cli.sfm import fit_cameras, handedness_score, run_sfm, score_sfm
from cmr_cli.sfm.geometry import D_Z, max_pairwise
from cmr_cli.sfm.toy import make_toy_collection

CUB = load_category("cub")


@pytest.fixture(scope="module")
def clean():
    col = make_toy_collection(300, seed=0)
    return col, run_sfm(col.keypoints, col.bbox, CUB)


@pytest.fixture(scope="module")
def corrupted():
    # 20% of the visible keypoints dropped, 5% of the images with one grossly wrong keypoint
    col = make_toy_collection(300, seed=1, drop=0.2, outlier_frac=0.05)
    return col, run_sfm(col.keypoints, col.bbox, CUB)


def _score(col, res):
    return score_sfm(res.rot, res.S, col.rot, col.mean_keypoints3d, res.valid, res.scale, col.scale)


def test_accuracy_on_clean_collection(clean):
    col, res = clean
    sc = _score(col, res)
    assert sc.rot_median <= 5.0, sc
    assert sc.shape_error <= 0.03, sc
    assert sc.handedness_ok
    assert sc.align_angle < 2.0, sc  # our canonical frame is the true one
    assert sc.scale_rel_median < 0.05, sc
    assert res.valid.all()
    # the rigid fit cannot explain the per-instance deformation, but comes close
    assert np.median(res.error) < 0.03


def test_robust_to_dropped_keypoints_and_outliers(corrupted):
    col, res = corrupted
    sc = _score(col, res)
    assert sc.rot_median < 8.0, sc
    assert sc.shape_error <= 0.03, sc
    assert sc.handedness_ok
    # the images with a wrong keypoint are the worst-fitted ones
    worst = np.argsort(-res.error)[: int(col.outlier.sum())]
    assert col.outlier[worst].mean() > 0.7


@pytest.mark.parametrize("seed", [2, 3, 4, 5, 6])
def test_handedness_on_several_seeds(seed):
    col = make_toy_collection(80, seed=seed, drop=0.1, outlier_frac=0.03)
    res = run_sfm(col.keypoints, col.bbox, CUB)
    sc = _score(col, res)
    assert sc.handedness_ok, (seed, sc)
    assert res.handedness > 0.3  # a clear vote
    assert sc.shape_error <= 0.03, (seed, sc)


def test_vote_negates_under_the_mirror():
    col = make_toy_collection(200, seed=8)
    S = col.mean_keypoints3d
    s, _ = handedness_score(col.rot, S, col.visible)
    sm, _ = handedness_score(D_Z @ col.rot @ D_Z, S @ D_Z, col.visible)
    assert s > 0.5
    assert sm == pytest.approx(-s)


def test_shape_frame_and_symmetry(clean):
    _, res = clean
    S = res.S
    perm = CUB.flip_permutation()
    np.testing.assert_array_equal(S[perm] * np.array([-1.0, 1.0, 1.0]), S)  # exact mirror pairs
    assert np.all(S[perm == np.arange(15), 0] == 0.0)
    assert max_pairwise(S) == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(S.mean(0), 0.0, atol=1e-12)
    for a, b in CUB.axis_pairs("x"):
        assert S[b, 0] > S[a, 0]  # right -> left along +X
    crown, tail = CUB.index("Crown"), CUB.index("Tail")
    d = S[tail] - S[crown]
    assert d[1] > 0 and abs(d[2]) < 1e-12  # Crown -> Tail exactly along +Y
    back, belly = CUB.index("Back"), CUB.index("Belly")
    assert S[back, 2] > S[belly, 2]  # +Z dorsal: right-handed frame, right mirror choice


def test_cameras_follow_the_release_convention(clean):
    col, res = clean
    R = res.rot
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    assert np.all(res.scale > 0)
    # x_pix0 = scale * (rot @ X)[:2] + trans reproduces the 0-indexed keypoints
    proj = res.scale[:, None, None] * np.einsum("nij,kj->nki", R, res.S)[..., :2] + res.trans[:, None]
    vis = col.keypoints[..., 2] > 0
    d = np.linalg.norm(proj - col.keypoints[..., :2], axis=-1)
    size = np.maximum(col.bbox[:, 2] - col.bbox[:, 0] + 1, col.bbox[:, 3] - col.bbox[:, 1] + 1)
    err = (d * vis).sum(1) / vis.sum(1) / size
    np.testing.assert_allclose(err, res.error, rtol=1e-9)
    # the scale is in pixels: the projected shape spans the bird
    assert np.median(res.scale / col.scale) == pytest.approx(1.0, rel=0.05)
    assert len(res.conv_tri) and res.conv_tri.min() >= 0 and res.conv_tri.max() < 15


def test_images_without_enough_keypoints_are_kept_invalid():
    col = make_toy_collection(120, seed=9)
    kp = col.keypoints.copy()
    kp[5, 2:] = 0.0       # 2 visible left
    kp[17] = 0.0          # none
    vis3 = np.flatnonzero(kp[40, :, 2] > 0)[3:]
    kp[40, vis3] = 0.0    # exactly 3: still fits a camera
    res = run_sfm(kp, col.bbox, CUB)
    assert len(res) == 120
    assert not res.valid[5] and not res.valid[17] and res.valid[40]
    assert res.valid.sum() == 118
    np.testing.assert_array_equal(res.rot[5], np.eye(3))
    assert np.isnan(res.error[5]) and res.reason[5] == "fewer than 3 visible keypoints"
    assert res.reason[40] == ""
    assert res.error[40] < 0.03  # 3 points fix a camera (up to a Necker flip): it fits them

    res5 = run_sfm(kp, col.bbox, CUB, min_visible=9)
    assert res5.valid.sum() == int((kp[..., 2] > 0).sum(1).__ge__(9).sum())


def test_fit_cameras_against_a_known_shape(clean):
    _, train = clean
    test = make_toy_collection(150, seed=10)
    res = fit_cameras(test.keypoints, test.bbox, train.S)
    sc = score_sfm(res.rot, res.S, test.rot, test.mean_keypoints3d, res.valid)
    assert sc.rot_median <= 5.0, sc
    np.testing.assert_array_equal(res.S, train.S)
    assert res.valid.all()
    with pytest.raises(CmrError, match="keypoints"):
        fit_cameras(test.keypoints[:, :12], test.bbox[:], train.S)


def test_deterministic():
    col = make_toy_collection(80, seed=11, drop=0.2, outlier_frac=0.05)
    a = run_sfm(col.keypoints, col.bbox, CUB)
    b = run_sfm(col.keypoints, col.bbox, CUB)
    np.testing.assert_array_equal(a.rot, b.rot)
    np.testing.assert_array_equal(a.S, b.S)


def test_category_without_flip_pairs():
    """A spec with no mirror pairs: no symmetry is imposed, the axes still come from it."""
    spec = spec_from_dict({"name": "thing", "keypoints": list(CUB.keypoints),
                           "x_axis": [["RLeg", "LLeg"], ["RWing", "LWing"]], "y_axis": [["Crown", "Tail"]]})
    col = make_toy_collection(200, seed=12)
    res = run_sfm(col.keypoints, col.bbox, spec)
    sc = _score(col, res)
    assert sc.shape_error < 0.03 and sc.handedness_ok and sc.rot_median < 5.0, sc


def test_errors():
    col = make_toy_collection(20, seed=13)
    with pytest.raises(CmrError, match="category 'aeroplane' has 8"):
        run_sfm(col.keypoints, col.bbox, load_category("aeroplane"))
    with pytest.raises(CmrError, match="every keypoint is invisible"):
        run_sfm(np.zeros_like(col.keypoints), col.bbox, CUB)
    with pytest.raises(CmrError, match="at least 3 images"):
        run_sfm(col.keypoints[:2], col.bbox[:2], CUB)
    kp = col.keypoints.copy()
    kp[:, [CUB.index("Tail")]] = 0.0
    with pytest.raises(CmrError, match="Tail is never visible"):
        run_sfm(kp, col.bbox, CUB)
    with pytest.raises(CmrError, match="--min-visible must be at least 3"):
        run_sfm(col.keypoints, col.bbox, CUB, min_visible=2)


def test_mirrored_images_give_mirrored_cameras():
    """SfM of the horizontally flipped collection (x -> W - 1 - x, keypoints permuted) is
    the flip of SfM: the same S, R -> D R D, tx -> W - 1 - tx (the release's augmentation)."""
    perm = CUB.flip_permutation()
    col = make_toy_collection(100, seed=30, drop=0.1)
    width = col.image_size[:, 0]
    kp = col.keypoints[:, perm].copy()
    vis = kp[..., 2] > 0
    kp[..., 0] = np.where(vis, width[:, None] - 1 - kp[..., 0], 0.0)
    bb = col.bbox.copy()
    bb[:, 0], bb[:, 2] = width - 1 - col.bbox[:, 2], width - 1 - col.bbox[:, 0]
    a = run_sfm(col.keypoints, col.bbox, CUB)
    b = run_sfm(kp, bb, CUB)
    D = np.diag([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(b.S, a.S, atol=1e-9)
    np.testing.assert_allclose(b.rot, D @ a.rot @ D, atol=1e-6)
    np.testing.assert_allclose(b.trans[:, 0], width - 1 - a.trans[:, 0], atol=1e-6)
    np.testing.assert_allclose(b.scale, a.scale, rtol=1e-9)
