"""Masks from boxes and keypoints (`cmr_cli.data.masks`, `cmr masks`) on images made here:
a disc of one colour on a textured background, its box and a few keypoints inside it."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cmr_cli.cli import main
from cmr_cli.data.annotations import ImageAnnotation, read_annotations, write_annotations
from cmr_cli.data.masks import (MaskSettings, box_problem, contact_sheet, draw_tile, make_mask, make_masks_for_file,
                                preview_indices)
from cmr_cli.errors import DataError

from conftest import save_rgb

PARAMETER_NAMES = ("annotation_path", "images_dir", "bbox0", "keypoints0", "skip_bad", "overwrite_masks",
                   "overwrite", "tile_indices", "num_threads", "settings")


def _disc_image(W: int, H: int, cx: float, cy: float, r: float, background: str = "noise", seed: int = 0):
    """``(image, true mask, 0-indexed box, (K, 3) 0-indexed keypoints)``: a red disc on noise or
    a checkerboard, with 6 keypoints inside the disc (two of them invisible)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    if background == "noise":
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    else:
        sq = max(4, W // 20)
        chk = ((xx // sq + yy // sq) % 2).astype(bool)
        img = np.where(chk[..., None], np.uint8(230), np.uint8(30)).repeat(3, axis=2).astype(np.uint8)
    disc = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    img[disc] = (200, 40, 40)
    ys, xs = np.nonzero(disc)
    box = np.array([xs.min(), ys.min(), xs.max(), ys.max()], dtype=np.float64)
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    kp = np.stack([cx + 0.6 * r * np.cos(ang), cy + 0.6 * r * np.sin(ang), np.ones(6)], axis=1)
    kp[[1, 4]] = 0.0
    return img, disc.astype(np.uint8), box, kp


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0, b > 0
    return float((a & b).sum() / max(1, (a | b).sum()))


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _one_error(capsys, *words) -> str:
    cap = capsys.readouterr()
    err = _lines(cap.err)
    assert len(err) == 1 and err[0].startswith("error:"), cap.err
    for w in words:
        assert w in err[0], (w, err[0])
    assert "Traceback" not in cap.err + cap.out
    for name in PARAMETER_NAMES:
        assert name not in err[0], (name, err[0])
    return err[0]


# --------------------------------------------------------------------------- one image

@pytest.mark.parametrize("background", ["noise", "checker"])
def test_a_disc_on_a_textured_background(background):
    img, truth, box, kp = _disc_image(160, 120, 78.0, 63.0, 34.0, background)
    res = make_mask(img, box, kp)
    assert res.mask.shape == (120, 160) and res.mask.dtype == np.uint8 and set(np.unique(res.mask)) <= {0, 1}
    assert _iou(res.mask, truth) >= 0.9
    assert res.keypoints_inside == 1.0 and not res.fallback
    assert 0.7 < res.box_fraction < 0.85  # a disc fills pi/4 of its box


def test_a_large_image_is_segmented_on_a_smaller_copy():
    img, truth, box, kp = _disc_image(1200, 900, 640.0, 420.0, 260.0, "noise", seed=1)
    res = make_mask(img, box, kp)
    assert res.scale < 0.5
    assert res.mask.shape == (900, 1200)
    assert _iou(res.mask, truth) >= 0.9


def test_without_keypoints_the_box_centre_decides():
    img, truth, box, _ = _disc_image(160, 120, 80.0, 60.0, 34.0, "noise", seed=2)
    assert _iou(make_mask(img, box, None).mask, truth) >= 0.85


def test_masks_are_deterministic():
    img, _, box, kp = _disc_image(160, 120, 78.0, 63.0, 34.0, "noise", seed=3)
    a = make_mask(img, box, kp).mask
    b = make_mask(img, box, kp).mask
    assert np.array_equal(a, b)
    c = make_mask(img, box, kp, MaskSettings(seed=1)).mask
    assert _iou(a, c) > 0.95


def test_box_problems():
    assert box_problem(np.array([10.0, 10.0, 50.0, 40.0]), 64, 48) is None
    assert box_problem(np.array([-1.0, -1.0, 64.0, 48.0]), 64, 48) is None  # within the border tolerance
    assert "wholly outside the 64 x 48 image" in box_problem(np.array([100.0, 10.0, 120.0, 20.0]), 64, 48)
    assert "beyond the 64 x 48 image" in box_problem(np.array([-20.0, 10.0, 30.0, 20.0]), 64, 48)
    msg = box_problem(np.array([20.0, 20.0, 20.0, 20.0]), 64, 48)
    assert "bbox [21, 21, 21, 21] (1-indexed) has no area" in msg
    assert "is 3 x 30 pixels" in box_problem(np.array([20.0, 10.0, 22.0, 39.0]), 64, 48)
    img, _, _, _ = _disc_image(64, 48, 30.0, 24.0, 10.0)
    with pytest.raises(DataError, match="has no area"):
        make_mask(img, np.array([20.0, 20.0, 20.0, 20.0]), None)


def test_preview_tiles_and_sheet():
    img, truth, box, kp = _disc_image(160, 120, 78.0, 63.0, 34.0)
    t = draw_tile(img, truth, box, kp, size=96, label="7  0.78")
    assert t.shape == (96, 96, 3) and t.dtype == np.uint8
    sheet = contact_sheet([t] * 6, columns=4, gap=2)
    assert sheet.shape == (2 * 96 + 3 * 2, 4 * 96 + 5 * 2, 3)
    assert preview_indices(5, 16) == [0, 1, 2, 3, 4]
    idx = preview_indices(300, 16)
    assert len(idx) == 16 and idx[0] == 0 and idx[-1] == 299


# --------------------------------------------------------------------------- whole files

N_IMAGES = 4
SIZE = (96, 72)


def _collection(root: Path, n: int = N_IMAGES) -> tuple[Path, Path, list[np.ndarray]]:
    """``n`` disc images (PNG) under ``root/images/birds/`` and ``root/train.mat`` without masks;
    returns the annotation file, the images folder and the true masks."""
    images = root / "images"
    recs, truths = [], []
    W, H = SIZE
    for i in range(n):
        img, truth, box, kp = _disc_image(W, H, 44.0 + 3 * i, 36.0 - i, 22.0 + i, "noise", seed=10 + i)
        rel = f"birds/img_{i:03d}.png"
        save_rgb(images / rel, img)
        parts = np.zeros((3, 15))
        parts[:, :6] = kp.T
        parts[0, :6] += np.where(kp[:, 2] > 0, 1.0, 0.0)
        parts[1, :6] += np.where(kp[:, 2] > 0, 1.0, 0.0)
        recs.append(ImageAnnotation(rel_path=rel, bbox=box + 1.0, parts=parts, mask=None, width=W, height=H,
                                    id=i + 1, class_id=1))
        truths.append(truth)
    ann = root / "train.mat"
    write_annotations(ann, recs)
    return ann, images, truths


def test_cmr_masks_end_to_end(tmp_path, capsys):
    ann, images, truths = _collection(tmp_path)
    out, png = tmp_path / "out" / "train_masks.mat", tmp_path / "out" / "preview.png"
    assert main(["masks", str(ann), "--images", str(images), "-o", str(out), "--preview", str(png)]) == 0
    cap = capsys.readouterr()
    assert cap.err.strip() == ""
    said = _lines(cap.out)
    assert re.match(rf"{N_IMAGES} images, {N_IMAGES} masks made in \d+ s; median mask area / box area 0\.\d\d$",
                    said[0]), said
    assert said[1:] == [f"wrote {out}", f"wrote {png}"]
    recs = read_annotations(out)
    before = read_annotations(ann)
    assert len(recs) == N_IMAGES
    for r, b, truth in zip(recs, before, truths):
        assert r.mask is not None and r.mask.shape == (SIZE[1], SIZE[0])
        assert _iou(r.mask, truth) >= 0.85
        assert r.rel_path == b.rel_path and np.array_equal(r.bbox, b.bbox) and np.array_equal(r.parts, b.parts)
        assert (r.id, r.class_id, r.width, r.height) == (b.id, b.class_id, b.width, b.height)
    assert all(b.mask is None for b in before)  # the input is untouched
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The output passes the check, with every mask there.
    assert main(["check", str(out), "--images", str(images), "--min-visible", "4"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"without a mask\s*│\s*0\s", text) and "cmr masks" not in text


def test_masks_do_not_depend_on_the_threads(tmp_path):
    ann, images, _ = _collection(tmp_path, n=3)
    done = []
    a = make_masks_for_file(ann, images, num_threads=1, progress=done.append)
    b = make_masks_for_file(ann, images, num_threads=3, tile_indices=[0, 2])
    assert sum(done) == 3 and a.made == [0, 1, 2] and sorted(b.tiles) == [0, 2]
    for ra, rb in zip(a.records, b.records):
        assert np.array_equal(ra.mask, rb.mask)


def test_existing_masks_are_kept_unless_overwritten(tmp_path, capsys):
    ann, images, truths = _collection(tmp_path)
    recs = read_annotations(ann)
    own = np.ones((SIZE[1], SIZE[0]), np.uint8)
    recs[1].mask = own
    write_annotations(ann, recs)
    out = tmp_path / "m.mat"
    assert main(["masks", str(ann), "--images", str(images), "-o", str(out)]) == 0
    assert f"{N_IMAGES} images, {N_IMAGES - 1} masks made, 1 kept in" in capsys.readouterr().out
    assert np.array_equal(read_annotations(out)[1].mask, own)
    assert main(["masks", str(ann), "--images", str(images), "-o", str(out), "--overwrite-masks"]) == 0
    assert f"{N_IMAGES} images, {N_IMAGES} masks made in" in capsys.readouterr().out
    assert _iou(read_annotations(out)[1].mask, truths[1]) >= 0.85


def _break(ann: Path, images: Path, how: str) -> str:
    """Break image 2 of the collection; returns what the error line must say."""
    recs = read_annotations(ann)
    r = recs[2]
    if how == "outside":
        r.bbox = np.array([200.0, 150.0, 260.0, 190.0])
        said = "lies wholly outside the 96 x 72 image"
    elif how == "zero_area":
        r.bbox = np.array([30.0, 30.0, 30.0, 30.0])
        said = "has no area"
    elif how == "unreadable":
        (images / r.rel_path).write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
        said = "cannot decode image"
    elif how == "truncated":
        p = images / r.rel_path
        p.write_bytes(p.read_bytes()[:200])
        said = "cannot decode image"
    else:
        (images / r.rel_path).unlink()
        said = "no such image file"
    write_annotations(ann, recs)
    return said


@pytest.mark.parametrize("how", ["outside", "zero_area", "unreadable", "truncated", "missing"])
def test_a_bad_image_is_one_line_and_nothing_is_written(tmp_path, capsys, how):
    ann, images, _ = _collection(tmp_path)
    said = _break(ann, images, how)
    rel = read_annotations(ann)[2].rel_path
    out, png = tmp_path / "out.mat", tmp_path / "p.png"
    assert main(["masks", str(ann), "--images", str(images), "-o", str(out), "--preview", str(png)]) == 1
    _one_error(capsys, str(ann), f"image 2 ({rel})", said)
    assert not out.exists() and not png.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images", "train.mat"]  # no temporary file either


def test_skip_bad_lists_the_bad_images_and_masks_the_rest(tmp_path, capsys):
    ann, images, _ = _collection(tmp_path)
    _break(ann, images, "zero_area")
    out = tmp_path / "out.mat"
    assert main(["masks", str(ann), "--images", str(images), "-o", str(out), "--skip-bad"]) == 0
    said = _lines(capsys.readouterr().out)
    assert said[0].startswith(f"bad {ann}: image 2 (") and "has no area" in said[0]
    assert said[1].startswith(f"{N_IMAGES} images, {N_IMAGES - 1} masks made, 1 bad, skipped in ")
    recs = read_annotations(out)
    assert [r.mask is None for r in recs] == [False, False, True, False]


def test_bad_outputs_and_options_are_refused(tmp_path, capsys):
    ann, images, _ = _collection(tmp_path, n=2)
    base = ["masks", str(ann), "--images", str(images)]
    assert main(base + ["-o", str(ann)]) == 1
    _one_error(capsys, str(ann), "-o names the input file")
    assert main(base + ["-o", str(tmp_path / "." / "train.mat")]) == 1
    _one_error(capsys, "-o names the input file")
    assert main(base + ["-o", str(tmp_path / "masks.npz")]) == 1
    _one_error(capsys, "masks.npz", "not .npz", "-o NAME.mat")
    assert main(base + ["-o", str(tmp_path / "m.mat"), "--preview", str(tmp_path / "p.gif")]) == 1
    _one_error(capsys, "p.gif", "--preview")
    assert main(["masks", str(ann), "--images", str(tmp_path / "nope"), "-o", str(tmp_path / "m.mat")]) == 1
    _one_error(capsys, "nope", "--images")
    assert main(["masks", str(tmp_path / "none.mat"), "--images", str(images), "-o", str(tmp_path / "m.mat")]) == 1
    _one_error(capsys, "none.mat", "no such annotation file")
    assert not (tmp_path / "m.mat").exists() and not (tmp_path / "masks.npz").exists()


# --------------------------------------------------------------------------- cmr check

def test_check_reports_the_images_without_a_mask(tmp_path, capsys):
    ann, images, _ = _collection(tmp_path)
    assert main(["check", str(ann), "--images", str(images), "--min-visible", "4"]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"without a mask\s*│\s*{N_IMAGES}\s", out)
    hint = [ln for ln in _lines(out) if "cmr masks" in ln]
    assert hint == [f"none of the {N_IMAGES} images has a mask (`cmr train` needs one per image, or --allow-missing-masks): make them with "
                    f"`cmr masks {ann} --images {images} -o {tmp_path / 'train_masks.mat'}`"]
    recs = read_annotations(ann)
    recs[0].mask = np.ones((SIZE[1], SIZE[0]), np.uint8)
    write_annotations(ann, recs)
    assert main(["check", str(ann), "--images", str(images), "--min-visible", "4"]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"without a mask\s*│\s*{N_IMAGES - 1}\s", out)
    assert f"{N_IMAGES - 1} of {N_IMAGES} images have no mask" in out


def test_help(capsys):
    assert main(["masks", "--help"]) == 0
    out = capsys.readouterr().out
    for leak in ("<bool>", "<str>", "<float>", "[[", "{", "(default"):
        assert leak not in out, leak
    flat = " ".join(out.replace("│", " ").split())
    assert "--overwrite-masks" in flat and "--skip-bad" in flat and "--preview" in flat
