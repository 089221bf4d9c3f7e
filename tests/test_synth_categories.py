"""`cmr synth --category aeroplane|car`: the collections, checked against independent computations
(trimesh's pure-Python ray casting, projections of the stored meshes), and the pipeline on them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.io

from cmr_cli.cli import main
from cmr_cli.data import load_category, read_annotations
from cmr_cli.synth import generate
from cmr_cli.synth import render as R
from cmr_cli.synth.categories import get

CATS = ("aeroplane", "car")
N_TRAIN, N_TEST, SIZE, SEED = 8, 4, 112, 11


@pytest.fixture(scope="module", params=CATS)
def coll(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"synth_{request.param}") / "out"
    generate(out, N_TRAIN, N_TEST, image_size=SIZE, seed=SEED, workers=1, category=request.param)
    return request.param, out


def _splits(coll):
    name, out = coll
    k = len(load_category(name).keypoints)
    for split, n in (("train", N_TRAIN), ("test", N_TEST)):
        recs = read_annotations(out / f"{split}.mat", num_keypoints=k)
        gt = dict(np.load(out / "gt" / f"{split}.npz"))
        meshes = dict(np.load(out / "gt" / f"meshes_{split}.npz"))
        assert len(recs) == n
        yield split, recs, gt, meshes


def _project(verts, rot, scale, trans):
    P = np.asarray(verts, np.float64) @ rot.T
    return np.concatenate([scale * P[:, :2] + trans, P[:, 2:]], axis=1)


# ------------------------------------------------------------------ files, spec, readers

def test_files_and_spec(coll):
    name, out = coll
    for p in ("train.mat", "test.mat", "category.json", "README.txt", "preview.png", "gt/README.txt",
              "gt/train.npz", "gt/test.npz", "gt/meshes_train.npz", "gt/meshes_test.npz", "gt/mean_mesh.ply"):
        assert (out / p).is_file(), p
    spec = load_category(name)
    assert json.loads((out / "category.json").read_text()) == spec.to_json()
    for _, _, gt, meshes in _splits(coll):
        assert list(gt["keypoint_names"]) == list(spec.keypoints)
        assert list(meshes["part_names"]) == list(get(name).part_names)
    text = (out / "gt" / "README.txt").read_text()
    assert "azimuth U(0, 360)" in text and "elevation" in text
    assert f"--category {name}" in (out / "README.txt").read_text()


def test_release_reader_and_cmr_check(coll, capsys):
    name, out = coll
    k = len(load_category(name).keypoints)
    for split, n in (("train", N_TRAIN), ("test", N_TEST)):
        d = scipy.io.loadmat(str(out / f"{split}.mat"), struct_as_record=False, squeeze_me=True)
        ims = d["images"]
        assert len(ims) == n
        for i, el in enumerate(ims):
            assert el.rel_path == f"{split}/{i:05d}.jpg"
            assert el.parts.shape == (3, k) and el.mask.shape == (el.height, el.width)
            assert max(el.width, el.height) == SIZE
        assert main(["check", str(out / f"{split}.mat"), "--images", str(out / "images"), "--category", name]) == 0
    assert "Traceback" not in capsys.readouterr().err


# ------------------------------------------------------------------ annotations vs the truth

def test_visible_keypoints_on_mask_and_tight_boxes(coll):
    """Visible keypoints land on the mask (95% within 1 px), or, on thin wings and tails seen
    edge-on (thinner than a pixel, which the pixel-centre rays can miss), close to it."""
    from scipy.ndimage import distance_transform_edt

    name, _ = coll
    on = total = sides_ok = sides = 0
    for _, recs, gt, meshes in _splits(coll):
        for i, r in enumerate(recs):
            vis = r.parts[2] > 0
            assert np.array_equal(vis, gt["visible"][i])
            assert np.all(r.parts[:, ~vis] == 0)
            assert vis.sum() >= get(name).min_visible
            m = r.mask > 0
            kp = np.round(gt["keypoints2d"][i][vis]).astype(int)
            dist = distance_transform_edt(~m)[kp[:, 1], kp[:, 0]]
            assert dist.max() <= 4.0, (i, dist)
            on += int((dist <= 1.0).sum())
            total += len(dist)
            ys, xs = np.nonzero(m)
            assert r.bbox.tolist() == [xs.min() + 1, ys.min() + 1, xs.max() + 1, ys.max() + 1]
            v2 = _project(meshes["verts"][i], gt["rot"][i], gt["scale"][i], gt["trans"][i])
            lo = np.maximum(np.ceil(v2[:, :2].min(0)), 0) + 1
            hi = np.minimum(np.floor(v2[:, :2].max(0)), [r.width - 1, r.height - 1]) + 1
            dev = np.abs(np.r_[lo, hi] - r.bbox)
            assert dev.max() <= 8, (np.r_[lo, hi], r.bbox)
            sides_ok += int((dev <= 1.5).sum())
            sides += 4
    assert on >= 0.95 * total, (on, total)
    # the box is the mesh's extent too, but for a wing or tail tip thinner than a pixel
    # (seen edge-on) that the pixel-centre rays miss
    assert sides_ok >= 0.9 * sides, (sides_ok, sides)


def test_visibility_matches_trimesh_ray_casting(coll):
    """Visible = inside the image and no surface nearer than the keypoint by more than
    VIS_EPS, re-computed with trimesh's own (non-embree) intersector on the stored meshes."""
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector

    hidden_inside = agree = total = 0
    for _, recs, gt, meshes in _splits(coll):
        for i, r in enumerate(recs):
            rot, s, t = gt["rot"][i], gt["scale"][i], gt["trans"][i]
            mesh = trimesh.Trimesh(meshes["verts"][i].astype(np.float64), meshes["faces"], process=False)
            kp3 = gt["keypoints3d"][i]
            cam = kp3 @ rot.T
            x, y = s * cam[:, 0] + t[0], s * cam[:, 1] + t[1]
            inside = (x >= 0) & (x <= r.width - 1) & (y >= 0) & (y <= r.height - 1)
            origins = kp3 - 5.0 * rot[2]
            dirs = np.tile(rot[2], (len(kp3), 1))
            loc, ray, _ = RayMeshIntersector(mesh).intersects_location(origins, dirs, multiple_hits=True)
            near = np.full(len(kp3), np.inf)
            for p, k in zip(loc, ray):
                near[k] = min(near[k], p @ rot[2])
            mine = inside & (near >= cam[:, 2] - R.VIS_EPS)
            # a hit within 1e-6 of the threshold may go either way
            border = np.abs(near - (cam[:, 2] - R.VIS_EPS)) < 1e-6
            ok = (mine == r.visible) | border
            assert ok.all(), (i, np.nonzero(~ok))
            agree += ok.sum()
            total += len(ok)
            hidden_inside += int((inside & ~r.visible).sum())
    assert hidden_inside > 0          # self-occlusion happens and is caught
    assert agree == total


def test_gt_cameras_reproduce_annotations(coll):
    errs = []
    for _, recs, gt, _ in _splits(coll):
        rot = gt["rot"]
        assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-12)
        assert np.allclose(np.linalg.det(rot), 1.0)
        for i, r in enumerate(recs):
            proj = gt["scale"][i] * (gt["keypoints3d"][i] @ rot[i].T)[:, :2] + gt["trans"][i]
            assert np.allclose(proj, gt["keypoints2d"][i], atol=1e-9)
            vis = r.visible
            size = max(r.bbox[2] - r.bbox[0] + 1, r.bbox[3] - r.bbox[1] + 1)
            err = np.linalg.norm(r.parts[:2, vis].T - 1.0 - proj[vis], axis=1)
            assert err.max() <= 5 * R.NOISE_FRAC * size * 1.5 + 0.5
            errs += list(err / (R.NOISE_FRAC * size))
    # the noise is there and is about NOISE_FRAC of the box (Rayleigh: median 1.18 sigma)
    assert 0.7 < np.median(errs) < 1.7


def test_meshes_watertight_symmetric_and_keypoints_on_surface(coll):
    import trimesh
    from scipy.spatial import cKDTree

    name, _ = coll
    perm = load_category(name).flip_permutation()
    for _, _, gt, meshes in _splits(coll):
        faces, part = meshes["faces"], meshes["face_part"]
        for v in list(meshes["verts"][:3]) + [meshes["mean_verts"]]:
            d, _ = cKDTree(v).query(v * np.array([-1, 1, 1], np.float32))
            assert d.max() == 0.0
            m = trimesh.Trimesh(v.astype(np.float64), faces, process=False)
            for pid in np.unique(part):
                for piece in trimesh.Trimesh(v.astype(np.float64), faces[part == pid], process=False).split(
                        only_watertight=False):
                    assert piece.is_watertight
                    assert piece.volume >= 0            # outward winding (hidden parts: a speck)
            assert m.volume > 0
        kp = gt["keypoints3d"]
        assert np.allclose(kp[:, perm] * [-1, 1, 1], kp, atol=1e-9)
        for i in range(len(kp)):
            m = trimesh.Trimesh(meshes["verts"][i], faces, process=False)
            _, dist, _ = trimesh.proximity.closest_point(m, kp[i])
            assert dist.max() < 1e-4


def test_masks_match_projected_mesh(coll):
    """The mask against an independent point-in-triangle test of the stored mesh at every
    pixel centre of the box (1% or a few pixels may differ, all on the silhouette)."""
    for _, recs, gt, meshes in _splits(coll):
        for i, r in enumerate(recs[:4]):
            v2 = _project(meshes["verts"][i], gt["rot"][i], gt["scale"][i], gt["trans"][i])
            tri = v2[meshes["faces"]][:, :, :2]
            mine = np.zeros((r.height, r.width), bool)
            for t in tri:
                x0, x1 = max(int(np.ceil(t[:, 0].min())), 0), min(int(np.floor(t[:, 0].max())), r.width - 1)
                y0, y1 = max(int(np.ceil(t[:, 1].min())), 0), min(int(np.floor(t[:, 1].max())), r.height - 1)
                if x1 < x0 or y1 < y0:
                    continue
                gy, gx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
                (xa, ya), (xb, yb), (xc, yc) = t
                den = (yb - yc) * (xa - xc) + (xc - xb) * (ya - yc)
                if abs(den) < 1e-12:
                    continue
                l1 = ((yb - yc) * (gx - xc) + (xc - xb) * (gy - yc)) / den
                l2 = ((yc - ya) * (gx - xc) + (xa - xc) * (gy - yc)) / den
                mine[gy, gx] |= (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
            m = r.mask > 0
            bad = mine != m
            assert bad.sum() <= max(3, 0.01 * m.sum()), (bad.sum(), m.sum())


def test_canonical_frame_follows_the_spec(coll):
    name, _ = coll
    spec = load_category(name)
    kp = get(name).template().keypoints
    idx = spec.index
    for a, b in spec.x_axis:
        d = kp[idx(b)] - kp[idx(a)]
        assert d[0] > 0 and abs(d[1]) < 1e-9 and abs(d[2]) < 1e-9
    d = sum(kp[idx(b)] - kp[idx(a)] for a, b in spec.y_axis)
    assert d[1] > 0 and abs(d[0]) < 1e-12 and abs(d[2]) < 1e-9
    top, bottom = (("rudder_upper", "noselanding") if name == "aeroplane"
                   else ("upper_left_windshield", "left_front_wheel"))
    assert kp[idx(top)][2] > kp[idx(bottom)][2] + 0.2        # +Z is up
    dist = np.linalg.norm(kp[:, None] - kp[None], axis=-1)
    assert abs(dist.max() - 2.0) < 1e-9
    assert np.allclose(kp.mean(0), 0, atol=1e-9)
    assert np.array_equal(get(name).template().posture, np.eye(3))


def test_deterministic_and_independent_of_workers(coll, tmp_path):
    name, out = coll
    again = tmp_path / "again"
    generate(again, N_TRAIN, N_TEST, image_size=SIZE, seed=SEED, workers=2, category=name)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file() and p.suffix != ".mat")
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file() and p.suffix != ".mat")
    assert [f for f in files if (out / f).read_bytes() != (again / f).read_bytes()] == []
    for s in ("train", "test"):
        a = read_annotations(out / f"{s}.mat")
        b = read_annotations(again / f"{s}.mat")
        assert all(np.array_equal(x.parts, y.parts) and np.array_equal(x.mask, y.mask) for x, y in zip(a, b))
    other = tmp_path / "other"
    generate(other, 1, 1, image_size=SIZE, seed=SEED + 1, workers=1, category=name)
    assert (other / "images/train/00000.jpg").read_bytes() != (out / "images/train/00000.jpg").read_bytes()


# ------------------------------------------------------------------ variety

@pytest.mark.parametrize("name", CATS)
def test_kinds_and_views_vary(name):
    cat = get(name)
    from cmr_cli.synth import aeroplane, car

    names = (aeroplane if name == "aeroplane" else car).KINDS
    kinds = {cat.shape.sample(np.random.default_rng(i)).kind_name for i in range(150)}
    assert kinds == set(names)                                               # every kind is drawn
    az, el, roll = np.array([cat.sample_view(np.random.default_rng(i)) for i in range(600)]).T
    assert np.histogram(az, bins=12, range=(0, 360))[0].min() > 20          # the full circle
    assert np.mean((el >= -10) & (el <= 40)) > 0.75                          # mostly -10..40
    assert el.min() >= cat.elevation_range[0] and el.max() <= cat.elevation_range[1]
    assert np.abs(roll).max() <= cat.roll_max and np.std(roll) < 6
    a = cat.build(cat.shape.sample(np.random.default_rng(1)))
    b = cat.build(cat.shape.sample(np.random.default_rng(2)))
    assert np.array_equal(a.faces, b.faces) and np.abs(a.verts - b.verts).max() > 0.05


@pytest.mark.parametrize("name", CATS)
def test_truncated(name):
    import dataclasses

    cut = dataclasses.replace(get(name), trunc_p=1.0)
    for i in range(3):
        r = R.render(np.random.default_rng(200 + i), 80, cut)
        h, w = r.mask.shape
        x1, y1, x2, y2 = r.bbox
        assert x1 == 1 or y1 == 1 or x2 == w or y2 == h
        kp = r.keypoints2d
        out = (kp[:, 0] < 0) | (kp[:, 0] > w - 1) | (kp[:, 1] < 0) | (kp[:, 1] > h - 1)
        assert not np.any(r.visible & out)


# ------------------------------------------------------------------ the pipeline, unchanged

@pytest.mark.parametrize("name", CATS)
def test_sfm_and_init_meanshape_run(name, tmp_path, capsys):
    from scipy.spatial.transform import Rotation

    out = tmp_path / name
    assert main(["synth", str(out), "--n-train", "40", "--n-test", "2", "--image-size", "64", "--seed", "2",
                 "--workers", "1", "--category", name]) == 0
    assert f"test {name} images" in capsys.readouterr().out
    assert main(["sfm", str(out / "train.mat"), "--category", name]) == 0
    assert main(["init-meanshape", str(out / "sfm_train.mat")]) == 0
    assert (out / "meanshape_train.npz").is_file()
    sfm = scipy.io.loadmat(str(out / "sfm_train.mat"), struct_as_record=False, squeeze_me=True)
    gt = np.load(out / "gt" / "train.npz")
    rots = np.stack([np.asarray(a.rot, np.float64) for a in sfm["sfm_anno"]])
    err = np.degrees((Rotation.from_matrix(rots) * Rotation.from_matrix(gt["rot"]).inv()).magnitude())
    assert np.median(err) < 30, np.median(err)     # the SfM frame is the spec's frame


# ------------------------------------------------------------------ bad input

@pytest.mark.parametrize("args,msg", [
    (["--category", "boat"], "bird, aeroplane, car"),
    (["--category", "car", "--n-train", "0"], "--n-train"),
    (["--category", "aeroplane", "--n-test", "0"], "--n-test"),
])
def test_cli_bad_input(tmp_path, capsys, args, msg):
    code = main(["synth", str(tmp_path / "x"), "--n-train", "1", "--n-test", "1", "--image-size", "64"] + args)
    assert code == 1
    err = capsys.readouterr().err.strip()
    assert msg in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_cli_unwritable_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = main(["synth", str(blocker / "sub"), "--n-train", "1", "--n-test", "1", "--image-size", "64",
                 "--category", "car", "--workers", "1"])
    assert code == 1
    err = capsys.readouterr().err.strip()
    assert "cannot create the output folder" in err and "not a folder" in err
    assert "Traceback" not in err and len(err.splitlines()) == 1
    assert not blocker.is_dir()


def test_cli_read_only_folder(tmp_path, capsys):
    import os

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as a user who can write anywhere (root)")
        code = main(["synth", str(ro / "out"), "--n-train", "1", "--n-test", "1", "--image-size", "64",
                     "--category", "aeroplane"])
        assert code == 1
        err = capsys.readouterr().err.strip()
        assert "not writable" in err and "Traceback" not in err and len(err.splitlines()) == 1
    finally:
        ro.chmod(0o700)
