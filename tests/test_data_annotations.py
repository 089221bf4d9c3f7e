"""Both .mat layouts round trip: ours -> the release's reader -> ours, and release-made files -> ours."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from cmr_cli.data.annotations import (ImageAnnotation, SfmAnnotations, read_annotations, read_sfm,
                                      write_annotations, write_sfm)
from cmr_cli.data.category import category_for_keypoints, load_category
from cmr_cli.errors import CmrError, DataError


def _release_loadmat(p):
    return scipy.io.loadmat(str(p), struct_as_record=False, squeeze_me=True)


def _records(n=3, K=15, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        W, H = 30 + i, 20 + 2 * i
        parts = np.zeros((3, K))
        parts[0, :-2] = rng.uniform(1, W, K - 2)
        parts[1, :-2] = rng.uniform(1, H, K - 2)
        parts[2, :-2] = 1
        mask = (rng.random((H, W)) > 0.5).astype(np.uint8)
        out.append(ImageAnnotation(f"001.Bird/img_{i}.jpg", np.array([2.0, 3.0, W - 1.0, H - 2.0]), parts, mask,
                                   width=W, height=H, id=i + 1, class_id=1, train=1, test=0))
    return out


def test_images_ours_to_release_reader_to_ours(tmp_path):
    recs = _records()
    p = tmp_path / "train_cub_cleaned.mat"
    write_annotations(p, recs)
    images = _release_loadmat(p)["images"]  # exactly the release's call
    assert len(images) == 3
    for r, el in zip(recs, images):
        assert el.rel_path == r.rel_path
        assert [el.bbox.x1, el.bbox.y1, el.bbox.x2, el.bbox.y2] == r.bbox.tolist()
        assert el.parts.shape == (3, 15)
        np.testing.assert_array_equal(el.parts, r.parts)
        np.testing.assert_array_equal(el.mask, r.mask)
        assert el.mask.shape == (r.height, r.width)
        assert (el.width, el.height, el.id, el.class_id, el.train, el.test) == (r.width, r.height, r.id, 1, 1, 0)
    back = read_annotations(p, num_keypoints=15)
    for r, b in zip(recs, back):
        assert b.rel_path == r.rel_path and b.width == r.width and b.id == r.id
        np.testing.assert_array_equal(b.bbox, r.bbox)
        np.testing.assert_array_equal(b.parts, r.parts)
        np.testing.assert_array_equal(b.mask, r.mask)
        assert b.mask_shape == r.mask.shape
    # Reading without masks keeps their shapes.
    nm = read_annotations(p, with_masks=False)
    assert nm[1].mask is None and nm[1].mask_shape == recs[1].mask.shape


def _release_style_images(n=2, K=15):
    """A struct array built the way MATLAB writes the release's files (nested bbox struct,
    char rel_path, double scalars, full-image uint8 mask)."""
    rng = np.random.default_rng(3)
    bbox_dt = [("x1", "O"), ("y1", "O"), ("x2", "O"), ("y2", "O")]
    dt = [("id", "O"), ("rel_path", "O"), ("train", "O"), ("test", "O"), ("bbox", "O"), ("width", "O"),
          ("height", "O"), ("parts", "O"), ("mask", "O"), ("class_id", "O")]
    arr = np.zeros((1, n), dtype=dt)
    truth = []
    for i in range(n):
        W, H = 40, 30
        bb = np.zeros((1, 1), dtype=bbox_dt)
        bb[0, 0]["x1"], bb[0, 0]["y1"], bb[0, 0]["x2"], bb[0, 0]["y2"] = (np.array([[v]]) for v in (3., 4., 35., 27.))
        parts = np.zeros((3, K))
        parts[:, :7] = np.vstack([rng.integers(4, 35, 7), rng.integers(5, 27, 7), np.ones(7)])
        mask = (rng.random((H, W)) > 0.5).astype(np.uint8)
        e = arr[0, i]
        e["id"] = np.array([[float(i + 10)]])
        e["rel_path"] = f"002.Laysan_Albatross/Laysan_Albatross_{i:04d}.jpg"
        e["train"], e["test"] = np.array([[1.0]]), np.array([[0.0]])
        e["bbox"] = bb
        e["width"], e["height"] = np.array([[float(W)]]), np.array([[float(H)]])
        e["parts"], e["mask"], e["class_id"] = parts, mask, np.array([[2.0]])
        truth.append((e["rel_path"], parts, mask))
    return arr, truth


def test_release_made_images_file_reads_in_ours(tmp_path):
    arr, truth = _release_style_images()
    p = tmp_path / "val_cub_cleaned.mat"
    scipy.io.savemat(str(p), {"images": arr})
    recs = read_annotations(p, num_keypoints=15)
    assert len(recs) == 2
    for r, (rel, parts, mask) in zip(recs, truth):
        assert r.rel_path == rel
        assert r.bbox.tolist() == [3.0, 4.0, 35.0, 27.0]
        np.testing.assert_array_equal(r.parts, parts)
        np.testing.assert_array_equal(r.mask, mask)
        assert (r.width, r.height, r.class_id) == (40, 30, 2)
        assert r.keypoints0()[0, :2].tolist() == (parts[:2, 0] - 1).tolist()
        assert r.bbox0().tolist() == [2.0, 3.0, 34.0, 26.0]
    # A single-element struct array (squeeze_me gives a bare struct) reads too.
    scipy.io.savemat(str(tmp_path / "one.mat"), {"images": arr[:, :1]})
    assert len(read_annotations(tmp_path / "one.mat")) == 1


def test_sfm_round_trips(tmp_path):
    rng = np.random.default_rng(4)
    n, K = 4, 15
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    from cmr_cli.camera import quat_to_rotmat
    import torch
    rot = quat_to_rotmat(torch.from_numpy(q)).numpy()
    S = rng.normal(size=(3, K))
    tri = rng.integers(0, K, (20, 3))
    sfm = SfmAnnotations(rot, rng.uniform(10, 50, n), rng.uniform(0, 100, (n, 2)), S, tri,
                         rng.uniform(0, 0.1, n), np.array([True, True, False, True]))
    p = tmp_path / "anno_train.mat"
    write_sfm(p, sfm)
    d = _release_loadmat(p)
    assert len(d["sfm_anno"]) == n
    for i, el in enumerate(d["sfm_anno"]):
        np.testing.assert_allclose(el.rot, rot[i])
        assert el.scale == pytest.approx(sfm.scale[i])
        np.testing.assert_allclose(np.ravel(el.trans), sfm.trans[i])
    np.testing.assert_allclose(d["S"], S)
    np.testing.assert_array_equal(d["conv_tri"], tri + 1)  # 1-based on disk
    back = read_sfm(p, num_images=n)
    np.testing.assert_allclose(back.rot, rot)
    np.testing.assert_allclose(back.trans, sfm.trans)
    np.testing.assert_array_equal(back.conv_tri, tri)
    assert back.valid.tolist() == [True, True, False, True]

    # Built the release's way (no error / valid fields; trans 2 x 1; conv_tri doubles).
    dt = [("rot", "O"), ("scale", "O"), ("trans", "O")]
    arr = np.zeros((1, n), dtype=dt)
    for i in range(n):
        arr[0, i]["rot"], arr[0, i]["scale"] = rot[i], np.array([[sfm.scale[i]]])
        arr[0, i]["trans"] = sfm.trans[i].reshape(2, 1)
    p2 = tmp_path / "anno_testval.mat"
    scipy.io.savemat(str(p2), {"sfm_anno": arr, "S": S, "conv_tri": (tri + 1).astype(np.float64)})
    rel = read_sfm(p2, num_images=n)
    np.testing.assert_allclose(rel.rot, rot)
    np.testing.assert_allclose(rel.scale, sfm.scale)
    np.testing.assert_allclose(rel.trans, sfm.trans)
    np.testing.assert_array_equal(rel.conv_tri, tri)
    assert rel.valid.all() and np.isnan(rel.error).all()
    with pytest.raises(CmrError, match="has 4 cameras but the annotation file has 5"):
        read_sfm(p2, num_images=5)


@pytest.mark.parametrize("field", ["bbox", "parts", "rel_path"])
def test_mat_missing_a_field(tmp_path, field):
    arr, _ = _release_style_images()
    names = [n for n in arr.dtype.names if n != field]
    cut = np.zeros(arr.shape, dtype=[(n, "O") for n in names])
    for n in names:
        for i in range(arr.shape[1]):
            cut[0, i][n] = arr[0, i][n]
    p = tmp_path / "cut.mat"
    scipy.io.savemat(str(p), {"images": cut})
    with pytest.raises(DataError) as e:
        read_annotations(p)
    msg = str(e.value)
    assert f"missing field '{field}'" in msg and "cut.mat" in msg and "image 0" in msg
    if field != "rel_path":
        assert "002.Laysan_Albatross/Laysan_Albatross_0000.jpg" in msg


def test_keypoint_count_mismatch_on_read(tmp_path):
    p = tmp_path / "a.mat"
    write_annotations(p, _records(2, K=12))
    with pytest.raises(DataError, match=r"image 0 \(001.Bird/img_0.jpg\): has 12 keypoints but the category has 15"):
        read_annotations(p, num_keypoints=15)
    with pytest.raises(CmrError, match="not CUB's 15; say which category"):
        category_for_keypoints(12, str(p))
    assert category_for_keypoints(15).name == "bird"
    assert load_category("car").num_keypoints == 12


def test_not_a_mat_file(tmp_path):
    p = tmp_path / "x.mat"
    p.write_text("hello")
    with pytest.raises(CmrError, match="cannot read annotation file"):
        read_annotations(p)
    scipy.io.savemat(str(p), {"other": np.zeros(3)})
    with pytest.raises(CmrError, match="no 'images' struct array"):
        read_annotations(p)


def test_example_custom_category_loads():
    from pathlib import Path

    from cmr_cli.data import load_category

    spec = load_category(Path(__file__).parents[1] / "examples" / "quadruped.json")
    assert spec.num_keypoints == 11
    perm = spec.flip_permutation()
    assert sorted(perm.tolist()) == list(range(11)) and (perm[perm] == range(11)).all()
    assert spec.keypoints[perm[spec.index("LEar")]] == "REar"
