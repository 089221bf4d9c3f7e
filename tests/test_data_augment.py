"""Augmentations beyond the release's. The in-plane turn of training crops
(``CropSettings.roll``): the SfM camera follows the image exactly, the keypoints and the
image agree, the turned corners come from the image (not the white fill), and roll 0
leaves the release's pipeline and its random draws as they were. The colour jitter
(``CropSettings.color``): known factors by hand, only the image changes. The occluder
(``CropSettings.occlude``): one rectangle of one colour within its size bounds, at its
probability; keypoints, mask and camera stay, and still project onto each other."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image

from cmr_cli.camera import project, quat_to_rotmat, rotmat_to_quat
from cmr_cli.data.annotations import ImageAnnotation, SfmAnnotations
from cmr_cli.data.category import load_category
from cmr_cli.data.dataset import CropDataset, _color_jitter, _occluder_box, _roll_quat
from cmr_cli.errors import CmrError

PERM = load_category("cub").flip_permutation()
MIRROR = np.array([-1.0, 1.0, 1.0])


def _scene(tmp_path, W=200, H=160, image=None):
    """15 random 3D keypoints seen by a random camera near the middle of a W x H image."""
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (15, 3))
    q = rng.normal(size=4)
    R = quat_to_rotmat(torch.from_numpy(q / np.linalg.norm(q))).numpy()
    s, t = 22.0, np.array([W / 2 + 3.0, H / 2 - 2.0])
    pix0 = s * (X @ R.T)[:, :2] + t
    parts = np.vstack([pix0.T + 1, np.ones(15)])
    lo, hi = pix0.min(0) + 1 - 2, pix0.max(0) + 1 + 2
    mask = np.zeros((H, W), np.uint8)
    mask[int(lo[1]):int(hi[1]), int(lo[0]):int(hi[0])] = 1
    images = tmp_path / "images"
    images.mkdir(exist_ok=True)
    Image.fromarray(np.full((H, W, 3), 90, np.uint8) if image is None else image).save(images / "a.png")
    rec = ImageAnnotation("a.png", np.array([lo[0], lo[1], hi[0], hi[1]]), parts, mask, width=W, height=H)
    return X, R, rec, SfmAnnotations(R[None], np.array([s]), t[None]), images


def test_roll_quaternion_is_a_turn_about_the_view_axis():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        a = rng.uniform(-math.pi / 4, math.pi / 4)
        c, s = math.cos(a), math.sin(a)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R = quat_to_rotmat(torch.from_numpy(q))[None].numpy()[0]
        got = quat_to_rotmat(torch.from_numpy(_roll_quat(q, a)))[None].numpy()[0]
        np.testing.assert_allclose(got, Rz @ R, atol=1e-12)
        # and back: the rotation's own quaternion, up to sign
        ref = rotmat_to_quat(torch.from_numpy(Rz @ R)).numpy()
        assert min(np.abs(ref - _roll_quat(q, a)).max(), np.abs(ref + _roll_quat(q, a)).max()) < 1e-9


@pytest.mark.parametrize("crop", [64, 129])
def test_sfm_camera_reprojects_onto_turned_keypoints(tmp_path, crop):
    X, R, rec, sfm, images = _scene(tmp_path)
    ds = CropDataset([rec], images, "cub", sfm=sfm, crop_size=crop, train=True, seed=0, roll=45.0)
    for flip in (False, True):
        for roll in (0.0, 10.0, -30.0, 45.0):
            for u in (np.zeros(4), np.array([1.0, -0.5, 0.3, -1.0])):
                smp = ds.sample(0, flip=flip, jitter=u, roll=roll)
                Xs = (X * MIRROR)[PERM] if flip else X
                p = project(torch.from_numpy(Xs)[None].float(), smp.camera[None])[0]
                torch.testing.assert_close(p, smp.keypoints[:, :2], atol=1e-4, rtol=0)
                assert abs(float(smp.camera[3:].norm()) - 1) < 1e-5
                # the turn moves keypoints about the crop's centre pixel by exactly roll
                ref = ds.sample(0, flip=flip, jitter=u, roll=0.0).keypoints[:, :2].double().numpy()
                c = -1.0 / crop  # pixel (S - 1) / 2 in normalised coordinates
                a = math.radians(roll)
                Q = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
                np.testing.assert_allclose(smp.keypoints[:, :2].numpy(), (ref - c) @ Q.T + c, atol=1e-5)


def test_image_and_mask_turn_with_the_keypoints(tmp_path):
    """A red dot drawn at keypoint 0 lands where the turned keypoint says; the mask's
    centroid turns about the centre pixel; and the turned corners show the image."""
    W, H = 200, 160
    img = np.full((H, W, 3), 90, np.uint8)
    X, R, rec, sfm, images = _scene(tmp_path, W, H)
    x, y = (int(round(v)) for v in rec.parts[:2, 0] - 1)
    img[y - 1:y + 2, x - 1:x + 2] = (255, 0, 0)
    disc = np.zeros((H, W), np.uint8)  # off-centre and well inside the box at any turn
    cy, cx = np.mean(rec.bbox[[1, 3]]) - 1 + 6, np.mean(rec.bbox[[0, 2]]) - 1 - 9
    disc[np.hypot(*np.mgrid[:H, :W] - np.array([cy, cx])[:, None, None]) < 12] = 1
    rec = ImageAnnotation("a.png", rec.bbox, rec.parts.copy(), disc, width=W, height=H)
    rec.parts[:2, 0] = (x + 1, y + 1)
    Image.fromarray(img).save(images / "a.png")
    S = 96
    ds = CropDataset([rec], images, "cub", crop_size=S, train=True, seed=0, roll=45.0)
    decodes = []
    plain_decode = ds._decode
    ds._decode = lambda *a: decodes.append(a) or plain_decode(*a)
    ys, xs = np.mgrid[:S, :S]
    base = ds.sample(0, flip=False, jitter=np.zeros(4), roll=0.0)
    m0 = base.mask.numpy()
    c0 = np.array([(m0 * xs).sum(), (m0 * ys).sum()]) / m0.sum()
    ctr = (S - 1) / 2
    for roll in (-40.0, 25.0):
        smp = ds.sample(0, flip=False, jitter=np.zeros(4), roll=roll)
        im = smp.image.numpy() * 255
        w = np.clip(im[0] - im[1:].max(0), 0, None)
        dot = np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()
        np.testing.assert_allclose(dot, (smp.keypoints[0, :2].numpy() + 1) * S / 2, atol=0.6)
        a = math.radians(roll)
        Q = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        m = smp.mask.numpy()
        np.testing.assert_allclose(np.array([(m * xs).sum(), (m * ys).sum()]) / m.sum(),
                                   Q @ (c0 - ctr) + ctr, atol=0.3)
        assert m.sum() == pytest.approx(m0.sum(), rel=0.02)
        # the image covers the turned box: no white fill in the corners
        assert im.max(0).max() == 255 and (im.min(0) > 200).sum() == 0
    # ... from the cached region, cut wide enough for any turn up to ``roll``
    assert len(decodes) == 1


def test_roll_zero_is_the_release_pipeline_and_keeps_the_draws(tmp_path):
    X, R, rec, sfm, images = _scene(tmp_path)
    kw = dict(sfm=sfm, crop_size=64, train=True, seed=3)
    plain = CropDataset([rec], images, "cub", **kw)
    zero = CropDataset([rec], images, "cub", roll=0.0, **kw)
    turned = CropDataset([rec], images, "cub", roll=20.0, **kw)
    rolls = []
    for e in range(30):
        for d in (plain, zero, turned):
            d.set_epoch(e)
        a, b, c = plain[0], zero[0], turned[0]
        assert torch.equal(a.image, b.image) and torch.equal(a.camera, b.camera)
        # the turn is drawn after the jitter and the mirror: those stay as they were
        assert torch.equal(a.box, c.box) and a.flipped == c.flipped
        # recover the drawn angle from the camera: R_c = Rz(roll) R_a
        Ra = quat_to_rotmat(a.camera[None, 3:].double())[0].numpy()
        Rc = quat_to_rotmat(c.camera[None, 3:].double())[0].numpy()
        Rz = Rc @ Ra.T
        np.testing.assert_allclose(Rz[2], [0, 0, 1], atol=1e-5)
        rolls.append(math.degrees(math.atan2(Rz[1, 0], Rz[0, 0])))
    assert max(np.abs(rolls)) <= 20.0 + 1e-4 and np.std(rolls) > 5.0
    # evaluation crops are never turned
    ev = CropDataset([rec], images, "cub", sfm=sfm, crop_size=64, train=False, roll=20.0)
    assert torch.equal(ev[0].camera, CropDataset([rec], images, "cub", sfm=sfm, crop_size=64)[0].camera)


def test_bad_roll_is_an_error(tmp_path):
    X, R, rec, sfm, images = _scene(tmp_path)
    for bad in (-1.0, 46.0, float("nan")):
        with pytest.raises(CmrError, match="roll"):
            CropDataset([rec], images, "cub", crop_size=32, roll=bad)
    ds = CropDataset([rec], images, "cub", crop_size=32)
    with pytest.raises(CmrError, match="roll"):
        ds.sample(0, roll=50.0)


def test_color_jitter_by_hand():
    img = np.empty((3, 4, 4), np.float32)
    img[0], img[1], img[2] = 0.2, 0.4, 0.6
    img[:, 0, 0] = 0.0
    a = img.copy()
    _color_jitter(a, np.array([1.5, 1.0, 1.0]))  # brightness only
    np.testing.assert_allclose(a, np.clip(img * 1.5, 0, 1), atol=1e-6)
    a = img.copy()
    _color_jitter(a, np.array([1.0, 0.5, 1.0]))  # contrast about the mean
    np.testing.assert_allclose(a, (img - img.mean()) * 0.5 + img.mean(), atol=1e-6)
    a = img.copy()
    _color_jitter(a, np.array([1.0, 1.0, 0.0]))  # no saturation: every channel its grey
    grey = 0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]
    np.testing.assert_allclose(a, np.broadcast_to(grey, img.shape), atol=1e-6)
    a = img.copy()
    _color_jitter(a, np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(a, img, atol=1e-6)


def test_color_jitter_changes_only_the_image(tmp_path):
    rng = np.random.default_rng(0)
    X, R, rec, sfm, images = _scene(tmp_path, image=rng.integers(0, 255, (160, 200, 3), dtype=np.uint8))
    kw = dict(sfm=sfm, crop_size=48, train=True, seed=5, roll=10.0)
    plain, col = CropDataset([rec], images, "cub", **kw), CropDataset([rec], images, "cub", color=0.4, **kw)
    ratios = []
    for e in range(20):
        plain.set_epoch(e)
        col.set_epoch(e)
        a, b = plain[0], col[0]
        for f in ("mask", "keypoints", "camera", "box"):
            assert torch.equal(getattr(a, f), getattr(b, f)), f
        assert not torch.equal(a.image, b.image) and 0 <= float(b.image.min()) and float(b.image.max()) <= 1
        ratios.append(float(b.image.mean() / a.image.mean()))
    assert 0.5 < min(ratios) < 0.95 and 1.05 < max(ratios) < 1.5
    ev = CropDataset([rec], images, "cub", sfm=sfm, crop_size=48, color=0.4)  # evaluation: no jitter
    assert torch.equal(ev[0].image, CropDataset([rec], images, "cub", sfm=sfm, crop_size=48)[0].image)
    with pytest.raises(CmrError, match="color"):
        CropDataset([rec], images, "cub", crop_size=32, color=1.0)


def test_occluder_box_bounds():
    S = 50
    assert _occluder_box(S, np.array([0.5, 0.5, 0.0, 1.0])) == (22, 15, 28, 35)  # 5 x 20 px about (25, 25)
    assert _occluder_box(S, np.array([0.0, 0.999, 1.0, 0.0])) == (0, 47, 10, 50)  # cut by the border
    rng = np.random.default_rng(1)
    for u in rng.random((200, 4)):
        x1, y1, x2, y2 = _occluder_box(S, u)
        assert 0 <= x1 < x2 <= S and 0 <= y1 < y2 <= S
        assert x2 - x1 <= round(0.4 * S) + 1 and y2 - y1 <= round(0.4 * S) + 1


def test_occluder_changes_only_a_rectangle_of_the_image(tmp_path):
    rng = np.random.default_rng(0)
    X, R, rec, sfm, images = _scene(tmp_path, image=rng.integers(0, 255, (160, 200, 3), dtype=np.uint8))
    S = 48
    kw = dict(sfm=sfm, crop_size=S, train=True, seed=5, roll=10.0, color=0.2)
    plain, occ = CropDataset([rec], images, "cub", **kw), CropDataset([rec], images, "cub", occlude=0.5, **kw)
    hit = 0
    for e in range(40):
        plain.set_epoch(e)
        occ.set_epoch(e)
        a, b = plain[0], occ[0]
        for f in ("mask", "keypoints", "camera", "box"):
            assert torch.equal(getattr(a, f), getattr(b, f)), f  # the draws before the occluder's are the same
        Xs = (X * MIRROR)[PERM] if b.flipped else X
        p = project(torch.from_numpy(Xs)[None].float(), b.camera[None])[0]
        torch.testing.assert_close(p, b.keypoints[:, :2], atol=1e-4, rtol=0)
        changed = (a.image != b.image).any(0).numpy()
        if not changed.any():
            continue
        hit += 1
        ys, xs = np.nonzero(changed)
        y1, y2, x1, x2 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        patch = b.image[:, y1:y2, x1:x2].reshape(3, -1)
        assert torch.equal(patch, patch[:, :1].expand_as(patch))  # one colour over the whole rectangle
        assert max(y2 - y1, x2 - x1) <= round(0.4 * S) + 1
        assert torch.equal(a.image[:, changed == 0], b.image[:, changed == 0])
    assert 10 <= hit <= 30  # probability 0.5 over 40 draws
    always = CropDataset([rec], images, "cub", occlude=1.0, **kw)
    for e in range(5):
        always.set_epoch(e)
        plain.set_epoch(e)
        assert not torch.equal(always[0].image, plain[0].image)
    ev = CropDataset([rec], images, "cub", sfm=sfm, crop_size=S, occlude=1.0)  # evaluation: none
    assert torch.equal(ev[0].image, CropDataset([rec], images, "cub", sfm=sfm, crop_size=S)[0].image)
    with pytest.raises(CmrError, match="occlude"):
        CropDataset([rec], images, "cub", crop_size=32, occlude=1.5)
