"""Every bad input: a clear one-line error naming the image, or skipped and counted with --skip-bad."""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.io
from PIL import Image

from cmr_cli.cli import main
from cmr_cli.data.annotations import read_annotations
from cmr_cli.data.validate import REASONS, validate_annotations, validate_file
from cmr_cli.errors import CmrError, DataError

from conftest import build_collection, make_record, save_rgb

BAD = 2  # the image each case breaks


def _missing(c):
    (c.images_dir / c.records[BAD].rel_path).unlink()


def _undecodable(c):
    p = c.images_dir / c.records[BAD].rel_path
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])


def _not_an_image(c):
    (c.images_dir / c.records[BAD].rel_path).write_text("<html>not found</html>")


def _keypoints(c):
    r = c.records[BAD]
    r.parts = r.parts[:, :12]


def _bbox_outside(c):
    c.records[BAD].bbox = np.array([10.0, 10.0, 64.0 + 20.0, 40.0])


def _bbox_wholly_outside(c):
    c.records[BAD].bbox = np.array([70.0, 50.0, 90.0, 60.0])


def _kp_outside(c):
    r = c.records[BAD]
    r.parts[:, 1] = [-500.0, 20.0, 1.0]  # visible, far left of the 64 x 48 image


def _mask_size(c):
    c.records[BAD].mask = np.zeros((47, 64), np.uint8)


def _escaping(c):
    outside = c.root / "elsewhere.jpg"
    save_rgb(outside, np.zeros((48, 64, 3), np.uint8))
    c.records[BAD].rel_path = "../elsewhere.jpg"


def _absolute(c):
    c.records[BAD].rel_path = str(c.images_dir / c.records[0].rel_path)


def _symlink_out(c):
    outside = c.root / "elsewhere"
    save_rgb(outside / "x.jpg", np.zeros((48, 64, 3), np.uint8))
    os.symlink(outside, c.images_dir / "link")
    c.records[BAD].rel_path = "link/x.jpg"


def _few_visible(c):
    r = c.records[BAD]
    r.parts[:, 3:] = 0  # 3 visible left


CASES = {
    "missing": (_missing, "missing", "no such image file"),
    "truncated": (_undecodable, "undecodable", "cannot decode image"),
    "not_an_image": (_not_an_image, "undecodable", "cannot decode image"),
    "keypoints": (_keypoints, "keypoints", "has 12 keypoints but the category 'bird' has 15"),
    "bbox_outside": (_bbox_outside, "bbox", "reaches beyond the 64 x 48 image"),
    "bbox_wholly_outside": (_bbox_wholly_outside, "bbox", "lies wholly outside the 64 x 48 image"),
    "kp_outside": (_kp_outside, "kp_outside", "visible keypoint Beak at (-500, 20) (1-indexed) lies outside"),
    "mask_size": (_mask_size, "mask_size", "mask is 64 x 47 (W x H) but the image is 64 x 48"),
    "escaping": (_escaping, "bad_path", "escapes the images folder through '..'"),
    "absolute": (_absolute, "bad_path", "rel_path is absolute"),
    "symlink": (_symlink_out, "bad_path", "escapes the images folder through a symlink"),
    "few_visible": (_few_visible, "few_visible", "has 3 visible keypoints, fewer than the 4 needed"),
}


@pytest.fixture(params=sorted(CASES))
def broken(request, tmp_path):
    c = build_collection(tmp_path, n=4)
    breaker, reason, text = CASES[request.param]
    breaker(c)
    c.write()
    return c, reason, text


def test_bad_input_raises_naming_the_image(broken):
    c, reason, text = broken
    rel = c.records[BAD].rel_path
    with pytest.raises(DataError) as e:
        validate_file(c.ann_path, c.images_dir, "cub")
    msg = str(e.value)
    assert text in msg
    assert f"image {BAD} ({rel})" in msg
    assert ("train.mat" in msg) or (str(c.images_dir) in msg)
    assert "\n" not in msg


def test_bad_input_skipped_and_counted(broken):
    c, reason, text = broken
    records, res = validate_file(c.ann_path, c.images_dir, "cub", skip_bad=True)
    assert res.good == [0, 1, 3]
    assert [(b.index, b.reason) for b in res.bad] == [(BAD, reason)]
    assert text in res.bad[0].message
    assert res.counts() == {reason: 1}
    assert f"1 {REASONS[reason]}" in res.summary()


def test_bad_input_cli(broken, capsys):
    c, reason, text = broken
    rel = c.records[BAD].rel_path
    code = main(["check", str(c.ann_path), "--images", str(c.images_dir)])
    cap = capsys.readouterr()
    assert code == 1
    lines = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("error:") and text in lines[0] and f"image {BAD} ({rel})" in lines[0]
    assert "Traceback" not in cap.err + cap.out

    # --skip-bad reports every bad image but does not pass them: exit 1, one error line.
    code = main(["check", str(c.ann_path), "--images", str(c.images_dir), "--skip-bad"])
    cap = capsys.readouterr()
    assert code == 1, cap.err
    assert REASONS[reason] in cap.out
    assert "3 of 4 images good" in cap.out
    assert f"image {BAD} ({rel})" in cap.out
    err = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert err == [f"error: {c.ann_path}: 1 of 4 images are bad (listed above)"], cap.err


def test_first_problem_wins_and_all_counted(tmp_path):
    c = build_collection(tmp_path, n=6)
    (c.images_dir / c.records[4].rel_path).unlink()
    c.records[1].parts[:, 2:] = 0
    c.records[5].bbox = np.array([200.0, 200.0, 300.0, 300.0])
    c.write()
    with pytest.raises(DataError, match=r"image 1 \(sub/img_001.jpg\): has 2 visible keypoints"):
        validate_file(c.ann_path, c.images_dir)
    _, res = validate_file(c.ann_path, c.images_dir, skip_bad=True, num_threads=2)
    assert res.good == [0, 2, 3]
    assert res.counts() == {"few_visible": 1, "missing": 1, "bbox": 1}
    assert res.num_visible[0] == 15 and res.sizes[0].tolist() == [64, 48]
    # min_visible is a parameter: 2 visible passes with --min-visible 2.
    _, res = validate_file(c.ann_path, c.images_dir, skip_bad=True, min_visible=2)
    assert 1 in res.good


def test_bbox_tolerance(tmp_path):
    c = build_collection(tmp_path, n=3)
    c.records[0].bbox = np.array([1.0, 1.0, 64.0, 48.0])      # touches every border: fine
    c.records[1].bbox = np.array([0.0, -0.5, 65.5, 49.0])     # overshoots by < 2 px: fine
    c.records[2].bbox = np.array([-4.0, 1.0, 30.0, 30.0])     # 5 px beyond: bad
    c.write()
    _, res = validate_file(c.ann_path, c.images_dir, skip_bad=True)
    assert res.good == [0, 1] and res.bad[0].reason == "bbox"


def test_mat_missing_field_cli(tmp_path, capsys):
    c = build_collection(tmp_path, n=2)
    d = scipy.io.loadmat(str(c.ann_path))
    arr = d["images"]
    names = [n for n in arr.dtype.names if n != "bbox"]
    cut = np.zeros(arr.shape, dtype=[(n, "O") for n in names])
    for n in names:
        for i in range(arr.shape[1]):
            cut[0, i][n] = arr[0, i][n]
    scipy.io.savemat(str(c.ann_path), {"images": cut})
    code = main(["check", str(c.ann_path), "--images", str(c.images_dir)])
    err = capsys.readouterr().err
    assert code == 1
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "missing field 'bbox'" in lines[0]
    assert "image 0 (sub/img_000.jpg)" in lines[0] and "Traceback" not in err
    # With --skip-bad every image is malformed: still one clear line and exit 1.
    code = main(["check", str(c.ann_path), "--images", str(c.images_dir), "--skip-bad"])
    err = capsys.readouterr().err
    assert code == 1 and "none of the 2 images is well formed" in err and "Traceback" not in err


def test_one_malformed_element_skipped(tmp_path):
    c = build_collection(tmp_path, n=3)
    d = scipy.io.loadmat(str(c.ann_path))
    d["images"][0, 1]["parts"] = np.zeros((2, 15))  # not 3 x K
    scipy.io.savemat(str(c.ann_path), {"images": d["images"]})
    with pytest.raises(DataError, match=r"image 1 \(sub/img_001.jpg\): field 'parts' must be 3 x K"):
        validate_file(c.ann_path, c.images_dir)
    _, res = validate_file(c.ann_path, c.images_dir, skip_bad=True)
    assert res.good == [0, 2] and res.counts() == {"malformed": 1}


def test_category_inference(tmp_path, capsys):
    c = build_collection(tmp_path, n=2, K=12)
    with pytest.raises(CmrError, match="not CUB's 15; say which category"):
        validate_file(c.ann_path, c.images_dir)
    assert main(["check", str(c.ann_path), "--images", str(c.images_dir)]) == 1
    assert "--category" in capsys.readouterr().err
    assert main(["check", str(c.ann_path), "--images", str(c.images_dir), "--category", "car"]) == 0
    out = capsys.readouterr().out
    assert "2 of 2 images good" in out and "car" in out
    spec = tmp_path / "thing.json"
    spec.write_text('{"name": "thing", "keypoints": ["a","b","c","d","e","f","g","h","i","j","k","l"],'
                    ' "flip_pairs": [["a","b"]], "y_axis": [["c","d"]]}')
    assert main(["check", str(c.ann_path), "--images", str(c.images_dir), "--category", str(spec)]) == 0
    assert main(["check", str(c.ann_path), "--images", str(c.images_dir), "--category", "aeroplane"]) == 1
    err = capsys.readouterr().err
    assert "has 12 keypoints but the category 'aeroplane' has 8" in err


def test_every_image_mode_passes(tmp_path):
    """Grayscale, RGBA, palette, 16-bit, CMYK and EXIF-rotated images all validate (and their
    sizes are the displayed ones)."""
    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    images.mkdir()
    W, H = 40, 30
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    files = {
        "gray.png": Image.fromarray(rgb[..., 0]),
        "rgba.png": Image.fromarray(np.dstack([rgb, np.full((H, W), 128, np.uint8)]), "RGBA"),
        "pal.png": Image.fromarray(rgb).quantize(16),
        "i16.png": Image.fromarray(rgb[..., 1].astype(np.uint16) * 257),
        "cmyk.jpg": Image.fromarray(rgb).convert("CMYK"),
        "la.png": Image.fromarray(np.dstack([rgb[..., 0], rgb[..., 1]]), "LA"),
    }
    recs = []
    for name, im in files.items():
        im.save(images / name)
        recs.append(make_record(name, W, H, rng))
    exif = Image.Exif()
    exif[0x0112] = 8
    Image.fromarray(rgb[:, :, ::-1].copy()).save(images / "exif.jpg", exif=exif.tobytes())  # displayed 30 x 40
    recs.append(make_record("exif.jpg", H, W, rng))
    res = validate_annotations(recs, images, "cub")
    assert res.num_good == len(recs)
    assert res.sizes[-1].tolist() == [30, 40]
    # A mask in the stored (not displayed) orientation is caught, with a hint.
    recs[-1].mask = np.zeros((H, W), np.uint8)
    with pytest.raises(DataError, match="EXIF orientation 8"):
        validate_annotations(recs, images, "cub")


def test_no_such_folder_and_file(tmp_path, capsys):
    c = build_collection(tmp_path, n=1)
    assert main(["check", str(c.ann_path), "--images", str(tmp_path / "nope")]) == 1
    assert "no such images folder" in capsys.readouterr().err
    assert main(["check", str(tmp_path / "none.mat"), "--images", str(c.images_dir)]) == 1
    assert "no such annotation file" in capsys.readouterr().err
    assert read_annotations(c.ann_path)[0].rel_path == "sub/img_000.jpg"
