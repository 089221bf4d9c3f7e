"""The crop pipeline: geometry by hand, SfM reprojection with and without the mirror,
image/keypoint/mask agreement, the cache, determinism and the collate."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from cmr_cli.camera import project, quat_to_rotmat
from cmr_cli.data.annotations import ImageAnnotation, SfmAnnotations
from cmr_cli.data.category import load_category
from cmr_cli.data.dataset import CropBatch, CropDataset, collate_crops, crop_geometry
from cmr_cli.errors import CmrError, DataError

from conftest import build_collection

CUB = load_category("cub")
PERM = CUB.flip_permutation()
MIRROR = np.array([-1.0, 1.0, 1.0])


def _scene(tmp_path, W=160, H=120, seed=0, image=None):
    """3D keypoints X, a camera (R, s, t in 0-indexed pixels), and the image annotation
    made by projecting X with the SfM convention ``x_pix0 = s (R X)[:2] + t``."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (15, 3))
    q = rng.normal(size=4)
    R = quat_to_rotmat(torch.from_numpy(q / np.linalg.norm(q))).numpy()
    s, t = 28.0, np.array([78.0, 57.0])
    pix0 = s * (X @ R.T)[:, :2] + t
    vis = np.ones(15, dtype=bool)
    vis[[3, 9]] = False
    parts = np.zeros((3, 15))
    parts[:2, vis] = pix0[vis].T + 1  # 1-indexed on file
    parts[2, vis] = 1
    lo, hi = pix0[vis].min(0) + 1 - 2, pix0[vis].max(0) + 1 + 2
    bbox = np.array([lo[0], lo[1], hi[0], hi[1]])
    mask = np.zeros((H, W), np.uint8)
    mask[int(lo[1]):int(hi[1]), int(lo[0]):int(hi[0])] = 1
    images = tmp_path / "images"
    images.mkdir(exist_ok=True)
    img = np.full((H, W, 3), 128, np.uint8) if image is None else image
    Image.fromarray(img).save(images / "a.png")
    rec = ImageAnnotation("a.png", bbox, parts, mask, width=W, height=H)
    sfm = SfmAnnotations(R[None], np.array([s]), t[None])
    return X, R, s, t, pix0, vis, rec, sfm, images


@pytest.mark.parametrize("crop", [64, 128, 257])
def test_sfm_camera_reprojects_onto_keypoints_with_and_without_flip(tmp_path, crop):
    X, R, s, t, pix0, vis, rec, sfm, images = _scene(tmp_path)
    ds = CropDataset([rec], images, "cub", sfm=sfm, crop_size=crop, train=True, seed=0)
    rng = np.random.default_rng(1)
    for flip in (False, True):
        for u in (np.zeros(4), np.ones(4), -np.ones(4), rng.uniform(-1, 1, 4)):
            smp = ds.sample(0, flip=flip, jitter=u)
            assert smp.flipped == flip and smp.has_camera
            Xs = (X * MIRROR)[PERM] if flip else X
            p = project(torch.from_numpy(Xs)[None].float(), smp.camera[None])[0]
            kp = smp.keypoints
            v = kp[:, 2] > 0
            assert v.numpy().tolist() == (vis[PERM] if flip else vis).tolist()
            torch.testing.assert_close(p[v], kp[v, :2], atol=1e-4, rtol=0)
            assert torch.all(kp[~v] == 0)
            q = smp.camera[3:]
            assert q[0] >= 0 and abs(float(q.norm()) - 1) < 1e-5


def test_geometry_by_hand(tmp_path):
    X, R, s, t, pix0, vis, rec, sfm, images = _scene(tmp_path)
    S = 100
    ds = CropDataset([rec], images, "cub", sfm=sfm, crop_size=S, train=False)
    smp = ds[0]
    assert not smp.flipped
    x1, y1, x2, y2 = rec.bbox - 1
    bw, bh = x2 - x1 + 1, y2 - y1 + 1
    x1, x2, y1, y2 = x1 - 0.05 * bw, x2 + 0.05 * bw, y1 - 0.05 * bh, y2 + 0.05 * bh
    L = max(x2 - x1 + 1, y2 - y1 + 1)
    x0, y0 = (x1 + x2) / 2 - (L - 1) / 2, (y1 + y2) / 2 - (L - 1) / 2
    np.testing.assert_allclose(smp.box.numpy(), [x0, y0, L], rtol=1e-5)
    assert crop_geometry(rec.bbox - 1, 0.05, 0.05) == pytest.approx((x0, y0, L))
    k = S / L
    want = 2 * ((pix0 - [x0, y0]) * k) / S - 1
    np.testing.assert_allclose(smp.keypoints[vis, :2].numpy(), want[vis], atol=1e-5)
    np.testing.assert_allclose(smp.camera[0].item(), s * k * (2 / S), rtol=1e-5)
    np.testing.assert_allclose(smp.camera[1:3].numpy(), 2 * (t - [x0, y0]) * k / S - 1, atol=1e-5)
    # Mirror by hand: x -> S - x - 1 in pixels, then permute; tx likewise.
    f = ds.sample(0, flip=True)
    xf = S - (pix0[:, 0] - x0) * k - 1
    want_f = np.stack([2 * xf / S - 1, want[:, 1]], 1)[PERM]
    vf = vis[PERM]
    np.testing.assert_allclose(f.keypoints[vf, :2].numpy(), want_f[vf], atol=1e-5)
    np.testing.assert_allclose(f.camera[1].item(), 2 * (S - (t[0] - x0) * k - 1) / S - 1, atol=1e-5)
    Rf = quat_to_rotmat(f.camera[None, 3:].double())[0].numpy()
    np.testing.assert_allclose(Rf, np.diag(MIRROR) @ R @ np.diag(MIRROR), atol=1e-5)
    assert PERM.tolist() == [v - 1 for v in [1, 2, 3, 4, 5, 6, 11, 12, 13, 10, 7, 8, 9, 14, 15]]


def _blob_centroid(img: np.ndarray, colour: int) -> np.ndarray:
    """Centroid (x, y) in crop pixels of where channel ``colour`` dominates."""
    a = img.astype(np.float64)
    w = np.clip(a[colour] - a[[c for c in range(3) if c != colour]].max(0), 0, None)
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


@pytest.mark.parametrize("crop", [48, 96, 240])
def test_image_keypoints_and_mask_agree(tmp_path, crop):
    """Coloured dots drawn at two keypoints land where the sample's keypoints say, the
    mask lands where its rectangle maps, with and without the mirror, from the cache."""
    W, H = 160, 120
    img = np.full((H, W, 3), 255, np.uint8)
    red, green = (50, 40), (95, 70)  # 0-indexed pixel centres of keypoints 0 (Back) and 7 (LLeg)
    img[red[1] - 1:red[1] + 2, red[0] - 1:red[0] + 2] = (255, 0, 0)
    img[green[1] - 1:green[1] + 2, green[0] - 1:green[0] + 2] = (0, 255, 0)
    rng = np.random.default_rng(0)
    parts = np.vstack([rng.uniform(31, 111, 15), rng.uniform(26, 86, 15), np.ones(15)])
    parts[:2, 0] = np.add(red, 1)
    parts[:2, 7] = np.add(green, 1)
    mask = np.zeros((H, W), np.uint8)
    mask[30:60, 40:100] = 1  # rows 30..59, cols 40..99
    images = tmp_path / "images"
    images.mkdir()
    Image.fromarray(img).save(images / "dots.png")
    rec = ImageAnnotation("dots.png", np.array([31.0, 26.0, 111.0, 86.0]), parts, mask)
    ds = CropDataset([rec], images, "cub", crop_size=crop, train=True, seed=0)
    S = crop
    for flip in (False, True):
        for u in (np.zeros(4), np.array([1.0, -1, 0.5, -0.3])):
            smp = ds.sample(0, flip=flip, jitter=u)
            im = smp.image.numpy() * 255
            kp_px = (smp.keypoints[:, :2].numpy() + 1) * S / 2
            j_green = int(np.flatnonzero(PERM == 7)[0]) if flip else 7
            tol = 0.35 + 0.25 * S / 160  # centroids of small sampled blobs
            np.testing.assert_allclose(_blob_centroid(im, 0), kp_px[0], atol=tol)
            np.testing.assert_allclose(_blob_centroid(im, 1), kp_px[j_green], atol=tol)
            x0, y0, L = smp.box.numpy().astype(np.float64)
            k = S / L
            cx, cy = (np.mean([40, 99]) - x0) * k, (np.mean([30, 59]) - y0) * k
            if flip:
                cx = S - cx - 1
            m = smp.mask.numpy()
            assert 0 <= m.min() and m.max() <= 1
            ys, xs = np.mgrid[:S, :S]
            np.testing.assert_allclose([(m * xs).sum() / m.sum(), (m * ys).sum() / m.sum()], [cx, cy], atol=0.3)
            assert m.sum() == pytest.approx(60 * 30 * k * k, rel=0.04)


def test_outside_is_white_and_mask_zero(tmp_path):
    W, H = 80, 60
    images = tmp_path / "images"
    images.mkdir()
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(images / "black.png")
    mask = np.ones((H, W), np.uint8)
    parts = np.vstack([np.full(15, 10.0), np.full(15, 10.0), np.ones(15)])
    rec = ImageAnnotation("black.png", np.array([1.0, 1.0, 40.0, 20.0]), parts, mask)
    smp = CropDataset([rec], images, "cub", crop_size=64)[0]
    assert torch.all(smp.image[:, 0, 0] == 1.0) and smp.mask[0, 0] == 0  # above the image: white, mask 0
    assert torch.all(smp.image[:, 40, 32] == 0.0) and smp.mask[40, 32] == 1


def _smooth_image(W, H):
    ys, xs = np.mgrid[:H, :W].astype(np.float64)
    r = 128 + 100 * np.sin(xs / 7.0) * np.cos(ys / 9.0)
    g = 128 + 100 * np.sin((xs + ys) / 11.0)
    b = 128 + 100 * np.cos(xs / 13.0 - ys / 5.0)
    return np.clip(np.dstack([r, g, b]), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("crop", [40, 200])
def test_cached_crop_matches_direct_warp_of_full_image(tmp_path, crop):
    """The cached region (area-downsampled when the crop is small) reproduces a direct
    bilinear crop of the full image, even at the extreme jitters (the region covers them)."""
    W, H = 150, 110
    full = _smooth_image(W, H)
    images = tmp_path / "images"
    images.mkdir()
    Image.fromarray(full).save(images / "s.png")
    parts = np.vstack([np.full(15, 70.0), np.full(15, 50.0), np.ones(15)])
    rec = ImageAnnotation("s.png", np.array([20.0, 15.0, 130.0, 95.0]), parts, np.ones((H, W), np.uint8))
    ds = CropDataset([rec], images, "cub", crop_size=crop, train=True, seed=0)
    # An evaluation dataset caches a tighter region; an explicit jitter beyond it is decoded
    # on the side and must come out the same.
    ev = CropDataset([rec], images, "cub", crop_size=crop, train=False)
    for u in (np.ones(4), -np.ones(4), np.array([1.0, -1, -1, 1])):
        for flip, d in ((False, ds), (True, ds), (False, ev)):
            smp = d.sample(0, flip=flip, jitter=u)
            x0, y0, L = (float(v) for v in smp.box)
            k = crop / L
            M = np.array([[k, 0, -k * x0], [0, k, -k * y0]])
            if flip:
                M = np.array([[-k, 0, crop - 1 + k * x0], [0, k, -k * y0]])
            ref = cv2.warpAffine(full, M, (crop, crop), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=(255, 255, 255))
            got = smp.image.numpy().transpose(1, 2, 0) * 255
            diff = np.abs(got - ref.astype(np.float64))
            # Leave out pixels next to the image's border, where area averaging in the cache
            # blends image and white fill over a source pixel or two.
            xs = np.arange(crop, dtype=np.float64)
            sx = x0 + ((crop - 1 - xs) if flip else xs) / k
            sy = y0 + xs / k
            near = lambda c, n: np.minimum(np.abs(c + 0.5), np.abs(c - n + 0.5)) < 2.0 / min(k, 1.0) + 1
            keep = ~(near(sy, H)[:, None] | near(sx, W)[None, :])
            diff = diff[keep]
            if crop >= L:  # no downsampling in the cache: the same bilinear samples
                assert diff.max() <= 2.0
            else:          # area-averaged cache: agrees on smooth content, no shift
                assert diff.mean() < 4.0, diff.mean()
    n, nbytes = ds.cache_info()
    assert n == 1 and nbytes > 0
    assert ev.cache_info()[1] < nbytes  # the evaluation region is smaller


def test_pickles_for_spawned_workers(tmp_path):
    import pickle

    c = build_collection(tmp_path, n=2)
    ds = CropDataset(c.records, c.images_dir, "cub", crop_size=16, train=True, seed=2)
    ds.build_cache()
    ds2 = pickle.loads(pickle.dumps(ds))
    assert ds2.cache_info() == ds.cache_info()
    assert torch.equal(ds2[1].image, ds[1].image)


def test_no_cache_same_samples(tmp_path):
    c = build_collection(tmp_path, n=3)
    a = CropDataset(c.records, c.images_dir, "cub", crop_size=32, train=True, seed=5)
    b = CropDataset(c.records, c.images_dir, "cub", crop_size=32, train=True, seed=5, cache=False)
    z = CropDataset(c.records, c.images_dir, "cub", crop_size=32, train=True, seed=5, cache_bytes=0)
    for i in range(3):
        for other in (b, z):
            x, y = a[i], other[i]
            assert torch.equal(x.image, y.image) and torch.equal(x.keypoints, y.keypoints)
    assert b.cache_info() == (0, 0) and z.cache_info() == (0, 0) and a.cache_info()[0] == 3


def test_determinism_epochs_and_flip_rate(tmp_path):
    c = build_collection(tmp_path, n=2)
    mk = lambda seed: CropDataset(c.records, c.images_dir, "cub", crop_size=32, train=True, seed=seed)
    a, b = mk(7), mk(7)
    for i in range(2):
        assert torch.equal(a[i].image, b[i].image) and torch.equal(a[i].box, b[i].box)
    # Order does not matter.
    assert torch.equal(mk(7)[1].box, a[1].box)
    assert not torch.equal(mk(8)[0].box, a[0].box)
    box0 = a[0].box.clone()
    a.set_epoch(1)
    assert not torch.equal(a[0].box, box0)
    flips = 0
    for e in range(200):
        a.set_epoch(e)
        flips += a[0].flipped
    assert 70 < flips < 130
    # Evaluation mode: never mirrored, never jittered.
    ev = CropDataset(c.records, c.images_dir, "cub", crop_size=32, train=False, seed=1)
    for e in range(5):
        ev.set_epoch(e)
        s = ev[0]
        assert not s.flipped
        assert s.box.numpy() == pytest.approx(crop_geometry(c.records[0].bbox - 1, 0.05, 0.0), rel=1e-6)
    # seed=None follows torch's seed.
    torch.manual_seed(3)
    d1 = CropDataset(c.records, c.images_dir, "cub", crop_size=32, train=True)
    torch.manual_seed(3)
    d2 = CropDataset(c.records, c.images_dir, "cub", crop_size=32, train=True)
    assert d1.seed == d2.seed


def test_collate_dataloader_and_indices(tmp_path):
    c = build_collection(tmp_path, n=5)
    ds = CropDataset(c.records, c.images_dir, "cub", indices=[4, 0, 2], crop_size=24, train=True, seed=0)
    assert len(ds) == 3 and ds[0].index == 4 and ds[-1].index == 2
    ds.build_cache(num_threads=2)
    assert ds.cache_info()[0] == 3
    dl = torch.utils.data.DataLoader(ds, batch_size=2, shuffle=False, collate_fn=collate_crops)
    batches = list(dl)
    b = batches[0]
    assert isinstance(b, CropBatch)
    assert b.image.shape == (2, 3, 24, 24) and b.image.dtype == torch.float32
    assert b.mask.shape == (2, 24, 24) and b.keypoints.shape == (2, 15, 3) and b.camera.shape == (2, 7)
    assert b.index.tolist() == [4, 0] and b.has_camera.dtype == torch.bool and not b.has_camera.any()
    assert torch.all(b.camera == 0) and b.has_mask.all()
    assert 0 <= b.image.min() and b.image.max() <= 1
    assert b.to("cpu").image.shape == b.image.shape
    with pytest.raises(IndexError):
        ds[3]


def test_masks_absent(tmp_path):
    c = build_collection(tmp_path, n=2)
    c.records[1].mask = None
    with pytest.raises(DataError, match=r"image 1 \(sub/img_001.jpg\): has no mask"):
        CropDataset(c.records, c.images_dir, "cub", crop_size=16)
    ds = CropDataset(c.records, c.images_dir, "cub", crop_size=16, require_masks=False)
    assert ds[0].has_mask and ds[0].mask.sum() > 0
    assert not ds[1].has_mask and ds[1].mask.sum() == 0


def test_dataset_errors_name_the_image(tmp_path):
    c = build_collection(tmp_path, n=3)
    (c.images_dir / c.records[1].rel_path).unlink()
    c.records[2].mask = np.zeros((10, 10), np.uint8)
    ds = CropDataset(c.records, c.images_dir, "cub", crop_size=16)
    with pytest.raises(DataError, match=r"image 1 \(sub/img_001.jpg\): no such image file"):
        ds[1]
    with pytest.raises(DataError, match=r"image 2 \(sub/img_002.jpg\): mask is 10 x 10"):
        ds[2]
    c.records[0].parts = c.records[0].parts[:, :8]
    with pytest.raises(DataError, match=r"image 0 \(sub/img_000.jpg\): has 8 keypoints"):
        CropDataset(c.records, c.images_dir, "cub")
    c.records[0].parts = np.zeros((3, 15))
    ok = [c.records[0]]
    bad_rot = SfmAnnotations(np.eye(3)[None] * 2, np.ones(1), np.zeros((1, 2)))
    with pytest.raises(DataError, match="not a rotation matrix"):
        CropDataset(ok, c.images_dir, "cub", sfm=bad_rot)
    with pytest.raises(CmrError, match="has 1 cameras but there are 3"):
        CropDataset(c.records, c.images_dir, "cub", sfm=bad_rot, indices=[0])
    invalid = SfmAnnotations(np.eye(3)[None] * 2, np.ones(1), np.zeros((1, 2)), valid=np.array([False]))
    s = CropDataset(ok, c.images_dir, "cub", sfm=invalid, crop_size=16)[0]
    assert not s.has_camera and torch.all(s.camera == 0)
    with pytest.raises(CmrError, match="out of range"):
        CropDataset(c.records, c.images_dir, "cub", indices=[5])


def test_grayscale_and_rgba_sources(tmp_path):
    c = build_collection(tmp_path, n=2)
    rng = np.random.default_rng(0)
    g = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    Image.fromarray(g).save(c.images_dir / "g.png")
    a = np.zeros((48, 64, 4), np.uint8)
    Image.fromarray(a, "RGBA").save(c.images_dir / "t.png")
    c.records[0].rel_path, c.records[1].rel_path = "g.png", "t.png"
    ds = CropDataset(c.records, c.images_dir, "cub", crop_size=20)
    im = ds[0].image
    assert torch.equal(im[0], im[1]) and torch.equal(im[1], im[2])
    assert torch.all(ds[1].image == 1.0)  # fully transparent -> white
