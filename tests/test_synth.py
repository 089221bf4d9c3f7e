"""`cmr synth`: files, determinism, and ground truth checked against independent computations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.io
from PIL import Image

from cmr_cli.cli import main
from cmr_cli.data import load_category, read_annotations
from cmr_cli.synth import bird as B
from cmr_cli.synth import generate
from cmr_cli.synth import render as R

N_TRAIN, N_TEST, SIZE, SEED = 6, 3, 96, 3
K = 15


@pytest.fixture(scope="module")
def coll(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "out"
    generate(out, N_TRAIN, N_TEST, image_size=SIZE, seed=SEED, workers=1)
    return out


def _splits(coll):
    for split, n in (("train", N_TRAIN), ("test", N_TEST)):
        recs = read_annotations(coll / f"{split}.mat", num_keypoints=K)
        gt = dict(np.load(coll / "gt" / f"{split}.npz"))
        meshes = dict(np.load(coll / "gt" / f"meshes_{split}.npz"))
        assert len(recs) == n
        yield split, recs, gt, meshes


# ------------------------------------------------------------------ files and layout

def test_files_exist(coll):
    for p in ("train.mat", "test.mat", "category.json", "README.txt", "preview.png", "gt/README.txt",
              "gt/train.npz", "gt/test.npz", "gt/meshes_train.npz", "gt/meshes_test.npz", "gt/mean_mesh.ply"):
        assert (coll / p).is_file(), p
    assert len(list((coll / "images" / "train").glob("*.jpg"))) == N_TRAIN
    assert len(list((coll / "images" / "test").glob("*.jpg"))) == N_TEST
    assert not [p for p in coll.rglob(".*")], "temporary files left behind"
    prev = Image.open(coll / "preview.png")
    assert prev.size[0] >= 512
    assert json.loads((coll / "category.json").read_text()) == load_category("cub").to_json()


def test_release_style_loadmat(coll):
    for split, n in (("train", N_TRAIN), ("test", N_TEST)):
        d = scipy.io.loadmat(str(coll / f"{split}.mat"), struct_as_record=False, squeeze_me=True)
        ims = d["images"]
        assert len(ims) == n
        for i, el in enumerate(ims):
            for f in ("rel_path", "bbox", "parts", "mask", "id", "class_id", "width", "height", "train", "test"):
                assert hasattr(el, f), f
            assert el.rel_path == f"{split}/{i:05d}.jpg"
            assert el.parts.shape == (3, K)
            assert el.mask.shape == (el.height, el.width)
            assert set(np.unique(el.mask)) <= {0, 1}
            assert (el.train, el.test) == ((1, 0) if split == "train" else (0, 1))
            for k in ("x1", "y1", "x2", "y2"):
                assert np.isscalar(getattr(el.bbox, k)) or np.ndim(getattr(el.bbox, k)) == 0
            img = Image.open(coll / "images" / el.rel_path)
            assert img.size == (el.width, el.height) and img.mode == "RGB"
            assert max(img.size) == SIZE
    ids = [r.id for s in ("train", "test") for r in read_annotations(coll / f"{s}.mat")]
    assert ids == list(range(1, N_TRAIN + N_TEST + 1))


def test_parts_layout_and_bbox_is_mask_extent(coll):
    for split, recs, gt, _ in _splits(coll):
        for i, r in enumerate(recs):
            vis = r.parts[2] > 0
            assert np.array_equal(vis, gt["visible"][i])
            assert np.all(r.parts[:, ~vis] == 0), "invisible keypoints must be 0 0 0"
            assert np.all(r.parts[0, vis] >= 1) and np.all(r.parts[0, vis] <= r.width)
            assert np.all(r.parts[1, vis] >= 1) and np.all(r.parts[1, vis] <= r.height)
            ys, xs = np.nonzero(r.mask)
            assert r.bbox.tolist() == [xs.min() + 1, ys.min() + 1, xs.max() + 1, ys.max() + 1]
            assert vis.sum() >= R.MIN_VISIBLE


def test_cameras_are_rotations(coll):
    for _, _, gt, _ in _splits(coll):
        rot = gt["rot"]
        assert rot.shape[1:] == (3, 3)
        assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-12)
        assert np.allclose(np.linalg.det(rot), 1.0)
        assert np.all(gt["scale"] > 0)
        assert gt["trans"].shape[1:] == (2,)


# ------------------------------------------------------------------ determinism

def _contents(out):
    res = {}
    for s in ("train", "test"):
        d = scipy.io.loadmat(str(out / f"{s}.mat"), struct_as_record=False, squeeze_me=True)
        for i, el in enumerate(d["images"]):
            res[(s, i, "mat")] = (el.rel_path, [getattr(el.bbox, k) for k in ("x1", "y1", "x2", "y2")],
                                  el.parts.tolist(), el.mask.tobytes(), el.width, el.height)
        for name in (f"{s}.npz", f"meshes_{s}.npz"):
            for k, v in np.load(out / "gt" / name).items():
                res[(name, k)] = v.tobytes()
    for p in sorted((out / "images").rglob("*.jpg")):
        res[p.relative_to(out).as_posix()] = p.read_bytes()
    return res


def test_deterministic_and_independent_of_workers(coll, tmp_path):
    again = tmp_path / "again"
    generate(again, N_TRAIN, N_TEST, image_size=SIZE, seed=SEED, workers=2)
    a, b = _contents(coll), _contents(again)
    assert a.keys() == b.keys()
    diff = [k for k in a if a[k] != b[k]]
    assert not diff, diff[:5]
    # every file but the .mat (whose MATLAB header holds scipy's creation time) is byte-identical
    files = sorted(p.relative_to(coll) for p in coll.rglob("*") if p.is_file() and p.suffix != ".mat")
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file() and p.suffix != ".mat")
    assert [f for f in files if (coll / f).read_bytes() != (again / f).read_bytes()] == []


def test_different_seed_differs(coll, tmp_path):
    other = tmp_path / "other"
    generate(other, 2, 1, image_size=SIZE, seed=SEED + 1, workers=1)
    for rel in ("train/00000.jpg", "train/00001.jpg", "test/00000.jpg"):
        assert (coll / "images" / rel).read_bytes() != (other / "images" / rel).read_bytes()
    # the first images do not depend on how many images are made
    small = tmp_path / "small"
    generate(small, 2, 1, image_size=SIZE, seed=SEED, workers=1)
    for rel in ("train/00000.jpg", "train/00001.jpg", "test/00000.jpg"):
        assert (coll / "images" / rel).read_bytes() == (small / "images" / rel).read_bytes()


# ------------------------------------------------------------------ ground truth

def test_keypoints_project_onto_annotations(coll):
    for _, recs, gt, _ in _splits(coll):
        for i, r in enumerate(recs):
            X = gt["keypoints3d"][i]
            proj = gt["scale"][i] * (X @ gt["rot"][i].T)[:, :2] + gt["trans"][i]
            assert np.allclose(proj, gt["keypoints2d"][i], atol=1e-9)
            vis = r.visible
            ann = r.parts[:2, vis].T - 1.0
            size = max(r.bbox[2] - r.bbox[0] + 1, r.bbox[3] - r.bbox[1] + 1)
            err = np.linalg.norm(ann - proj[vis], axis=1)
            assert err.max() <= 5 * R.NOISE_FRAC * size + 0.5
            assert err.max() > 0          # there is annotation noise


def _project(verts, rot, scale, trans):
    P = verts @ rot.T
    return np.concatenate([scale * P[:, :2] + trans, P[:, 2:]], axis=1)


def _raster(verts2d, faces, h, w):
    """Independent silhouette + depth: per pixel centre, is it inside any projected
    triangle, and the nearest interpolated depth."""
    depth = np.full((h, w), np.inf)
    tri = verts2d[faces]
    for t in tri:
        x0, x1 = int(np.ceil(t[:, 0].min())), int(np.floor(t[:, 0].max()))
        y0, y1 = int(np.ceil(t[:, 1].min())), int(np.floor(t[:, 1].max()))
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
        if x1 < x0 or y1 < y0:
            continue
        gy, gx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        z = _bary_depth(t, gx.ravel().astype(float), gy.ravel().astype(float))
        if z is None:
            continue
        zz, ok = z
        cur = depth[gy.ravel()[ok], gx.ravel()[ok]]
        depth[gy.ravel()[ok], gx.ravel()[ok]] = np.minimum(cur, zz[ok])
    return depth


def _bary_depth(t, px, py):
    (xa, ya, za), (xb, yb, zb), (xc, yc, zc) = t
    den = (yb - yc) * (xa - xc) + (xc - xb) * (ya - yc)
    if abs(den) < 1e-12:
        return None
    l1 = ((yb - yc) * (px - xc) + (xc - xb) * (py - yc)) / den
    l2 = ((yc - ya) * (px - xc) + (xa - xc) * (py - yc)) / den
    l3 = 1 - l1 - l2
    ok = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
    return l1 * za + l2 * zb + l3 * zc, ok


def test_masks_match_projected_mesh(coll):
    for _, recs, gt, meshes in _splits(coll):
        faces = meshes["faces"]
        for i, r in enumerate(recs):
            v2 = _project(meshes["verts"][i].astype(np.float64), gt["rot"][i], gt["scale"][i], gt["trans"][i])
            mine = np.isfinite(_raster(v2, faces, r.height, r.width))
            m = r.mask > 0
            bad = mine != m
            assert bad.sum() <= max(2, 0.01 * m.sum()), (bad.sum(), m.sum())
            # any disagreement is on the silhouette
            pad = np.pad(m, 1, mode="edge")
            border = np.zeros_like(m)
            for dy, dx in ((0, 1), (1, 0), (1, 2), (2, 1)):
                border |= pad[dy:dy + m.shape[0], dx:dx + m.shape[1]] != m
            assert np.all(border[bad])
            # bbox from the projected mesh (clipped to the image) matches the annotated one
            lo = np.maximum(np.ceil(v2[:, :2].min(0)), 0) + 1
            hi = np.minimum(np.floor(v2[:, :2].max(0)), [r.width - 1, r.height - 1]) + 1
            assert np.all(np.abs(np.r_[lo, hi] - r.bbox) <= 1), (np.r_[lo, hi], r.bbox)


def test_visibility_is_occlusion_or_bounds(coll):
    for _, recs, gt, meshes in _splits(coll):
        faces = meshes["faces"]
        for i, r in enumerate(recs):
            rot, s, t = gt["rot"][i], gt["scale"][i], gt["trans"][i]
            v2 = _project(meshes["verts"][i].astype(np.float64), rot, s, t)
            kp = _project(gt["keypoints3d"][i], rot, s, t)
            tri = v2[faces]
            for k in range(K):
                x, y, z = kp[k]
                inside = 0 <= x <= r.width - 1 and 0 <= y <= r.height - 1
                near = _depth_at(tri, x, y)     # nearest surface at the keypoint's position
                if r.visible[k]:
                    assert inside and near >= z - R.VIS_EPS - 1e-6, (i, B.KEYPOINTS[k])
                else:
                    assert (not inside) or near < z - R.VIS_EPS + 1e-6, (i, B.KEYPOINTS[k])


def _depth_at(tri, x, y):
    (xa, ya, za), (xb, yb, zb), (xc, yc, zc) = (tri[:, j].T for j in range(3))
    den = (yb - yc) * (xa - xc) + (xc - xb) * (ya - yc)
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    l1 = ((yb - yc) * (x - xc) + (xc - xb) * (y - yc)) / den
    l2 = ((yc - ya) * (x - xc) + (xa - xc) * (y - yc)) / den
    l3 = 1 - l1 - l2
    ok &= (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
    z = l1 * za + l2 * zb + l3 * zc
    return z[ok].min() if ok.any() else np.inf


def test_keypoints_on_surface(coll):
    import trimesh

    for _, _, gt, meshes in _splits(coll):
        for i in range(len(gt["rot"])):
            m = trimesh.Trimesh(meshes["verts"][i], meshes["faces"], process=False)
            _, dist, _ = trimesh.proximity.closest_point(m, gt["keypoints3d"][i])
            assert dist.max() < 1e-4, dist.max()


def test_meshes_symmetric(coll):
    from scipy.spatial import cKDTree

    for _, _, gt, meshes in _splits(coll):
        for v in list(meshes["verts"]) + [meshes["mean_verts"]]:
            d, _ = cKDTree(v).query(v * np.array([-1, 1, 1], np.float32))
            assert d.max() == 0.0
        kp = gt["keypoints3d"]
        perm = load_category("cub").flip_permutation()
        assert np.allclose(kp[:, perm] * [-1, 1, 1], kp, atol=1e-9)


def test_canonical_frame():
    spec = load_category("cub")
    kp = B.template_bird().keypoints
    idx = spec.index
    for a, b in spec.x_axis:
        d = kp[idx(b)] - kp[idx(a)]
        assert d[0] > 0 and abs(d[1]) < 1e-9 and abs(d[2]) < 1e-9
    for a, b in spec.y_axis:
        d = kp[idx(b)] - kp[idx(a)]
        assert d[1] > 0 and abs(d[0]) < 1e-12 and abs(d[2]) < 1e-9
    assert kp[idx("Back")][2] > kp[idx("Belly")][2]          # +Z is dorsal
    assert kp[idx("Beak")][1] < kp[idx("Tail")][1]
    dist = np.linalg.norm(kp[:, None] - kp[None], axis=-1)
    assert abs(dist.max() - 2.0) < 1e-9
    assert np.allclose(kp.mean(0), 0, atol=1e-9)


def test_posture_is_part_of_the_camera(coll):
    """Each bird is turned about X so that its keypoints best match the template's; the
    rendering camera is the view in the design frame composed with that turn."""
    from scipy.spatial.transform import Rotation

    mean = B.template_bird().keypoints
    angles = []
    for _, _, gt, _ in _splits(coll):
        for i in range(len(gt["rot"])):
            P = gt["posture"][i]
            assert np.allclose(P @ P.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(P), 1.0)
            assert np.array_equal(P[0], [1.0, 0, 0]) and np.array_equal(P[:, 0], [1.0, 0, 0])  # about X
            view = R.view_rotation(gt["azimuth"][i], gt["elevation"][i], gt["roll"][i])
            assert np.allclose(gt["rot"][i], view @ P.T, atol=1e-12)
            # no rotation (about any axis) brings the centred keypoints closer to the template's
            kp = gt["keypoints3d"][i]
            best, _ = Rotation.align_vectors(mean - mean.mean(0), kp - kp.mean(0))
            assert best.magnitude() < 1e-6, np.degrees(best.magnitude())
            angles.append(np.degrees(np.arctan2(P[2, 1], P[1, 1])))
    assert np.ptp(angles) > 1.0          # postures differ, and the camera absorbs them
    assert np.array_equal(B.template_bird().posture, np.eye(3))


def test_gt_npz_fields(coll):
    tmpl = B.template_bird().keypoints
    for split, recs, gt, meshes in _splits(coll):
        n = len(recs)
        assert gt["rot"].shape == (n, 3, 3) and gt["scale"].shape == (n,) and gt["trans"].shape == (n, 2)
        assert gt["keypoints3d"].shape == (n, K, 3) and gt["visible"].shape == (n, K)
        assert gt["posture"].shape == (n, 3, 3)
        assert np.allclose(gt["mean_keypoints3d"], tmpl)
        assert list(gt["rel_path"]) == [r.rel_path for r in recs]
        assert list(gt["keypoint_names"]) == list(load_category("cub").keypoints)
        assert meshes["verts"].shape[0] == n and meshes["faces"].shape[1] == 3
        assert meshes["face_part"].shape == (meshes["faces"].shape[0],)
        assert np.all((gt["elevation"] >= -20) & (gt["elevation"] <= 45))


def test_truncated_birds():
    import dataclasses

    from cmr_cli.synth.categories import get

    cut = dataclasses.replace(get("bird"), trunc_p=1.0)
    for i in range(3):
        r = R.render(np.random.default_rng(100 + i), 80, cut)
        h, w = r.mask.shape
        x1, y1, x2, y2 = r.bbox
        assert x1 == 1 or y1 == 1 or x2 == w or y2 == h
        kp = r.keypoints2d
        out = (kp[:, 0] < 0) | (kp[:, 0] > w - 1) | (kp[:, 1] < 0) | (kp[:, 1] > h - 1)
        assert not np.any(r.visible & out)


def test_views_vary():
    az, el, roll = zip(*(R.sample_view(np.random.default_rng(i)) for i in range(300)))
    az = np.array(az)
    assert np.histogram(az, bins=8, range=(0, 360))[0].min() > 0
    assert min(el) >= -20 and max(el) <= 45 and np.ptp(el) > 40
    assert np.ptp(roll) > 4 and max(np.abs(roll)) <= 10
    sizes = [R.sample_image_size(np.random.default_rng(i), 256) for i in range(50)]
    assert all(max(s) == 256 for s in sizes) and any(s[0] != s[1] for s in sizes)
    assert any(s[0] < s[1] for s in sizes) and any(s[0] > s[1] for s in sizes)


def test_shapes_vary():
    a = B.build_bird(B.BirdShape.sample(np.random.default_rng(1)))
    b = B.build_bird(B.BirdShape.sample(np.random.default_rng(2)))
    assert a.verts.shape == b.verts.shape and np.array_equal(a.faces, b.faces)
    assert np.abs(a.verts - b.verts).max() > 0.05


def test_raycaster_fallback_matches_embree():
    from cmr_cli.synth import raycast

    if not raycast.HAVE_EMBREE:
        pytest.skip("embree not installed")
    b = B.template_bird()
    rng = np.random.default_rng(0)
    o = rng.uniform(-1.2, 1.2, (1500, 3))
    o[:, 2] = -4
    d = np.tile(R._unit(np.array([0.1, 0.2, 1.0])), (1500, 1))
    r1 = raycast.RayCaster(b.verts, b.faces, use_embree=True).first_hits(o, d)
    r2 = raycast.RayCaster(b.verts, b.faces, use_embree=False).first_hits(o, d)
    assert len(r1[0]) > 100
    common, i1, i2 = np.intersect1d(r1[0], r2[0], return_indices=True)
    assert len(common) >= 0.99 * max(len(r1[0]), len(r2[0]))     # rays grazing an edge may differ
    assert np.allclose(r1[2][i1], r2[2][i2], atol=1e-9)


# ------------------------------------------------------------------ CLI

def test_cli(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["synth", str(out), "--n-train", "2", "--n-test", "1", "--image-size", "64",
                 "--seed", "5", "--workers", "1"]) == 0
    cap = capsys.readouterr()
    assert "wrote 2 train + 1 test bird images" in cap.out
    assert (out / "train.mat").is_file()
    # not empty -> one clear error line, exit 1
    assert main(["synth", str(out), "--n-train", "2", "--n-test", "1", "--image-size", "64"]) == 1
    err = capsys.readouterr().err
    assert "not empty" in err and "--force" in err and "Traceback" not in err
    (out / "keep.txt").write_text("mine")
    assert main(["synth", str(out), "--n-train", "1", "--n-test", "1", "--image-size", "64",
                 "--workers", "1", "--force"]) == 0
    assert len(read_annotations(out / "train.mat")) == 1
    assert len(list((out / "images" / "train").iterdir())) == 1
    assert (out / "keep.txt").read_text() == "mine"


@pytest.mark.parametrize("args,msg", [
    (["--n-train", "0"], "--n-train"),
    (["--n-test", "-1"], "--n-test"),
    (["--image-size", "16"], "--image-size"),
    (["--image-size", "100000"], "--image-size"),
    (["--workers", "0"], "--workers"),
    (["--format", "gif"], "--format"),
    (["--seed", "-1"], "--seed"),
])
def test_cli_bad_input(tmp_path, capsys, args, msg):
    code = main(["synth", str(tmp_path / "x"), "--n-train", "1", "--n-test", "1", "--image-size", "64"] + args)
    assert code == 1
    err = capsys.readouterr().err.strip()
    assert msg in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_output_is_a_file(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    assert main(["synth", str(f), "--n-train", "1", "--n-test", "1", "--image-size", "64"]) == 1
    assert "not a folder" in capsys.readouterr().err
