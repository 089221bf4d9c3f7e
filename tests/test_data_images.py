"""Image decoding (every mode, EXIF), bad files, the pixel bound and safe paths."""

from __future__ import annotations

import os

import numpy as np
import pytest
from PIL import Image

from cmr_cli.data.images import (ImageDecodeError, ImageTooLargeError, MissingImageError, check_image,
                                 image_size, load_image, load_mask, resolve_image_path, to_rgb_array)
from cmr_cli.errors import DataError


def _rgb(h=12, w=16, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_rgb_png_exact(tmp_path):
    a = _rgb()
    Image.fromarray(a).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (12, 16, 3)
    np.testing.assert_array_equal(out, a)


def test_grayscale_and_bilevel(tmp_path):
    g = _rgb()[..., 0]
    Image.fromarray(g).save(tmp_path / "g.png")
    out = load_image(tmp_path / "g.png")
    assert out.shape == (12, 16, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], g)
    Image.fromarray(g > 127).save(tmp_path / "b.png")  # mode "1"
    out = load_image(tmp_path / "b.png")
    np.testing.assert_array_equal(out[..., 1], np.where(g > 127, 255, 0))


def test_rgba_composited_on_white(tmp_path):
    a = np.zeros((4, 4, 4), np.uint8)
    a[0, 0] = (255, 0, 0, 0)      # transparent red -> white
    a[0, 1] = (0, 0, 255, 255)    # opaque blue
    a[0, 2] = (0, 0, 0, 128)      # half-transparent black -> mid gray
    Image.fromarray(a, "RGBA").save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert out.shape == (4, 4, 3)
    assert out[0, 0].tolist() == [255, 255, 255]
    assert out[0, 1].tolist() == [0, 0, 255]
    assert np.all(np.abs(out[0, 2].astype(int) - 127) <= 1)
    la = np.zeros((2, 2, 2), np.uint8)
    la[0, 0] = (0, 0)
    la[0, 1] = (10, 255)
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    out = load_image(tmp_path / "la.png")
    assert out[0, 0].tolist() == [255, 255, 255] and out[0, 1].tolist() == [10, 10, 10]


def test_palette_and_palette_transparency(tmp_path):
    colours = np.array([[200, 10, 10], [10, 200, 10], [10, 10, 200], [0, 0, 0]], np.uint8)
    idx = np.random.default_rng(1).integers(0, 4, (6, 8))
    a = colours[idx]
    p = Image.fromarray(a).quantize(colors=4, method=Image.Quantize.MEDIANCUT)
    assert p.mode == "P"
    p.save(tmp_path / "p.png")
    np.testing.assert_array_equal(load_image(tmp_path / "p.png"), a)
    # Index of black made transparent -> white.
    black = [i for i, c in enumerate(np.asarray(p.getpalette()).reshape(-1, 3)[:4].tolist()) if c == [0, 0, 0]][0]
    p.save(tmp_path / "pt.png", transparency=black)
    out = load_image(tmp_path / "pt.png")
    want = a.copy()
    want[idx == 3] = 255
    np.testing.assert_array_equal(out, want)
    pa = p.convert("PA")  # PA cannot be written to PNG: decode in memory
    assert pa.mode == "PA"
    np.testing.assert_array_equal(to_rgb_array(pa), a)


def test_16bit(tmp_path):
    v = np.random.default_rng(2).integers(0, 256, (5, 7)).astype(np.uint16)
    im = Image.fromarray(v * 257)  # full 16-bit range
    assert im.mode.startswith("I;16")
    for name in ("a.png", "a.tif"):
        im.save(tmp_path / name)
        out = load_image(tmp_path / name)
        assert out.dtype == np.uint8 and out.shape == (5, 7, 3)
        np.testing.assert_array_equal(out[..., 0], v)
    im32 = Image.fromarray((v.astype(np.int32) * 257))
    assert im32.mode == "I"
    im32.save(tmp_path / "i.tif")
    np.testing.assert_array_equal(load_image(tmp_path / "i.tif")[..., 2], v)


def test_cmyk_jpeg(tmp_path):
    a = np.zeros((16, 16, 3), np.uint8)
    a[:, :8] = (220, 30, 30)
    a[:, 8:] = (30, 30, 220)
    Image.fromarray(a).convert("CMYK").save(tmp_path / "c.jpg", quality=95)
    with Image.open(tmp_path / "c.jpg") as im:
        assert im.mode == "CMYK"
    out = load_image(tmp_path / "c.jpg")
    assert out.shape == (16, 16, 3)
    assert np.abs(out.astype(int) - a.astype(int)).mean() < 12


def test_exif_rotated_jpeg_comes_out_displayed(tmp_path):
    a = np.full((20, 40, 3), 255, np.uint8)  # stored 40 wide, 20 high
    a[:6, :6] = (255, 0, 0)  # red block at the stored top-left
    exif = Image.Exif()
    exif[0x0112] = 6  # display = stored rotated 90 degrees clockwise
    Image.fromarray(a).save(tmp_path / "r.jpg", exif=exif.tobytes(), quality=95)
    out = load_image(tmp_path / "r.jpg")
    assert out.shape == (40, 20, 3)
    want = np.rot90(a, k=-1)
    assert np.abs(out.astype(int) - want.astype(int)).mean() < 8
    assert out[2, -3, 0] > 200 and out[2, -3, 1] < 60  # red now at the top-right
    assert image_size(tmp_path / "r.jpg") == (20, 40)
    info = check_image(tmp_path / "r.jpg")
    assert (info.width, info.height, info.orientation) == (20, 40, 6)


def test_missing_file_names_image(tmp_path):
    with pytest.raises(MissingImageError) as e:
        load_image(tmp_path / "nope.jpg", 7, "sub/nope.jpg")
    msg = str(e.value)
    assert "nope.jpg" in msg and "image 7 (sub/nope.jpg)" in msg and "no such image file" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("kind", ["text", "truncated_jpeg", "truncated_png", "empty"])
def test_undecodable(tmp_path, kind):
    p = tmp_path / ("x.png" if kind == "truncated_png" else "x.jpg")
    if kind == "text":
        p.write_text("this is not an image\n")
    elif kind == "empty":
        p.write_bytes(b"")
    else:
        Image.fromarray(_rgb(64, 64)).save(p)
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageDecodeError) as e:
        load_image(p, 3, "a/x")
    assert "cannot decode image" in str(e.value) and "image 3 (a/x)" in str(e.value)
    with pytest.raises(ImageDecodeError):
        check_image(p, 3, "a/x", decode="fast")


def test_pixel_bound(tmp_path, monkeypatch):
    Image.fromarray(_rgb(48, 64)).save(tmp_path / "a.png")
    with pytest.raises(ImageTooLargeError, match="megapixel limit"):
        load_image(tmp_path / "a.png", max_pixels=1000)
    with pytest.raises(ImageTooLargeError, match="megapixel limit"):
        check_image(tmp_path / "a.png", max_pixels=1000)
    # Pillow's own bomb check (far larger images) is a clear error too.
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100)
    with pytest.raises(ImageTooLargeError, match="too large"):
        load_image(tmp_path / "a.png", max_pixels=0)


def test_load_mask(tmp_path):
    m = np.zeros((6, 9), np.uint8)
    m[2:4, 3:7] = 1
    Image.fromarray(m).save(tmp_path / "m01.png")
    Image.fromarray(m * 255).save(tmp_path / "m255.png")
    a = np.zeros((6, 9, 4), np.uint8)
    a[..., 3] = m * 255
    Image.fromarray(a, "RGBA").save(tmp_path / "ma.png")
    for n in ("m01.png", "m255.png", "ma.png"):
        out = load_mask(tmp_path / n)
        assert out.dtype == np.uint8
        np.testing.assert_array_equal(out, m)


def test_resolve_image_path(tmp_path):
    images = tmp_path / "images"
    (images / "a").mkdir(parents=True)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.jpg").write_bytes(b"")
    assert resolve_image_path(images, "a/b.jpg") == images / "a" / "b.jpg"
    assert resolve_image_path(images, "a/../b.jpg") == images / "a/../b.jpg"  # stays inside
    os.symlink(outside, images / "link")
    os.symlink(images / "a", images / "inner")
    assert resolve_image_path(images, "inner/b.jpg")  # a symlink inside the folder is fine
    cases = {
        "/etc/passwd": "absolute",
        "C:/x.jpg": "absolute",
        "../outside/x.jpg": "escapes the images folder through '..'",
        "a/../../outside/x.jpg": "escapes",
        "..\\outside\\x.jpg": "escapes",
        "link/x.jpg": "escapes the images folder through a symlink",
        "": "empty",
    }
    for rel, what in cases.items():
        with pytest.raises(DataError) as e:
            resolve_image_path(images, rel, 5, tmp_path / "train.mat")
        msg = str(e.value)
        assert what in msg, msg
        assert "train.mat" in msg and "image 5" in msg


def test_rgba_blend_in_bands_equals_one_pass():
    """A tall RGBA image is blended onto white in bands of rows; the result is the same as
    blending it in one pass."""
    import numpy as np
    from PIL import Image

    from cmr_cli.data.images import to_rgb_array

    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, size=(4000, 300, 4), dtype=np.uint8)  # 1 MiB / 300 px -> 2 bands
    f = a.astype(np.float32)
    alpha = f[..., 3:4] / 255.0
    want = np.clip(f[..., :3] * alpha + 255.0 * (1.0 - alpha) + 0.5, 0, 255).astype(np.uint8)
    assert np.array_equal(to_rgb_array(Image.fromarray(a, "RGBA")), want)
