"""Untrusted collections: paths in annotation files never reach outside the images
folder, image sizes are bounded before decoding (decompression bombs), and a huge .mat or
JSON is refused before it is read into memory. (The path resolver itself is unit-tested
in ``test_data_images.py``; these go through the readers the commands use.)
"""

from __future__ import annotations

import io
import json
import os
import struct
import tracemalloc
import zlib

import numpy as np
import pytest
import scipy.io
from PIL import Image

from cmr_cli.data import annotations as A
from cmr_cli.data import category as C
from cmr_cli.data.dataset import CropDataset
from cmr_cli.data.images import ImageTooLargeError, check_image, load_image, load_mask
from cmr_cli.data.validate import validate_file
from cmr_cli.errors import CmrError, DataError

from conftest import build_collection, save_rgb


def test_annotation_paths_stay_inside_the_images_folder(tmp_path):
    c = build_collection(tmp_path / "coll", n=5)
    secret = tmp_path / "secret.jpg"
    save_rgb(secret, np.zeros((48, 64, 3), np.uint8))
    os.symlink(tmp_path, c.images_dir / "up")
    recs = c.records
    recs[1].rel_path = "../../secret.jpg"
    recs[2].rel_path = str(secret)  # absolute
    recs[3].rel_path = "up/secret.jpg"  # a symlink out of the folder
    c.write(recs)
    _, res = validate_file(c.ann_path, c.images_dir, "cub", skip_bad=True)
    assert res.good == [0, 4]
    assert {b.index: b.reason for b in res.bad} == {1: "bad_path", 2: "bad_path", 3: "bad_path"}
    # The training data loader refuses them too (if a caller skipped validation).
    ds = CropDataset(recs, c.images_dir, C.load_category("cub"), crop_size=48)
    assert ds[0].image.shape[-1] == 48
    for i in (1, 2, 3):
        with pytest.raises(DataError, match="rel_path"):
            ds[i]


def _png_header_only(w: int, h: int) -> bytes:
    """A PNG claiming ``w x h`` pixels with almost no data (a decompression bomb's header)."""
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def test_image_bomb_refused_before_decoding(tmp_path):
    p, q = tmp_path / "bomb.png", tmp_path / "bomb2.png"
    p.write_bytes(_png_header_only(12_000, 12_000))  # 144 megapixels: above our 100 MP bound
    q.write_bytes(_png_header_only(40_000, 40_000))  # 1.6 gigapixels: Pillow's own bound too
    tracemalloc.start()
    try:
        for f in (load_image, check_image, load_mask):
            with pytest.raises(ImageTooLargeError, match="144 megapixels, more than the 100 megapixel limit"):
                f(p)
            with pytest.raises(ImageTooLargeError, match="too large"):
                f(q)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 << 20, peak
    # Through the validator: the image is reported, the others are fine.
    c = build_collection(tmp_path / "coll", n=3)
    (c.images_dir / c.records[1].rel_path).write_bytes(_png_header_only(40_000, 40_000))
    _, res = validate_file(c.ann_path, c.images_dir, "cub", skip_bad=True)
    assert res.good == [0, 2] and [b.reason for b in res.bad] == ["too_large"]


def test_huge_mat_file_refused_by_size(tmp_path, monkeypatch):
    c = build_collection(tmp_path, n=2)
    monkeypatch.setattr(A, "MAX_MAT_BYTES", c.ann_path.stat().st_size - 1)
    called = []
    monkeypatch.setattr(scipy.io, "loadmat", lambda *a, **k: called.append(1))
    with pytest.raises(CmrError, match="larger than"):
        A.read_annotations(c.ann_path)
    assert not called


def test_mat_zlib_bomb_refused_before_it_expands(tmp_path, monkeypatch):
    """16 MB of zeros compress to ~16 kB; with a 4 MB bound the file is refused while it is
    scanned, in bounded chunks: nothing near 16 MB is ever allocated."""
    p = tmp_path / "bomb.mat"
    scipy.io.savemat(str(p), {"images": np.zeros((4096, 4096), np.uint8)}, do_compression=True)
    assert p.stat().st_size < 1 << 20
    monkeypatch.setattr(A, "MAX_MAT_BYTES", 4 << 20)
    tracemalloc.start()
    try:
        with pytest.raises(CmrError, match="expands to more than"):
            A.read_annotations(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 3 << 20, peak
    # Under the default bound the same file is read (the scan is not a false alarm).
    monkeypatch.setattr(A, "MAX_MAT_BYTES", 4 << 30)
    with pytest.raises(CmrError, match="is not a struct|images"):
        A.read_annotations(p)


def test_other_mat_versions_refused_clearly(tmp_path):
    v4 = tmp_path / "v4.mat"
    scipy.io.savemat(str(v4), {"images": np.eye(3)}, format="4")
    with pytest.raises(CmrError, match="not a MATLAB v5/v7 file"):
        A.read_annotations(v4)
    h5 = tmp_path / "v73.mat"
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    h5.write_bytes(head.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM" + b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    with pytest.raises(CmrError, match=r"v7\.3 \(HDF5\).*-v7"):
        A.read_annotations(h5)


def test_huge_or_hostile_category_json(tmp_path):
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(C.MAX_SPEC_BYTES + 1)  # sparse: nothing is written
    with pytest.raises(CmrError, match="larger than"):
        C.load_category(big)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(CmrError, match="nested too deeply"):
        C.load_category(deep)
    digits = tmp_path / "digits.json"
    digits.write_text(json.dumps({"keypoints": ["a"]})[:-1] + ', "n": ' + "9" * 5000 + "}")
    with pytest.raises(CmrError, match="not valid JSON"):
        C.load_category(digits)


def test_a_folder_given_for_a_file_says_so(tmp_path, capsys):
    from cmr_cli.cli import main

    d = tmp_path / "birds"
    d.mkdir()
    assert main(["sfm", str(d)]) == 1
    assert capsys.readouterr().err.strip() == (f"error: {d}: is a folder, not an annotation file: give the file, "
                                               f"e.g. {d / 'train.mat'}")
    assert main(["init-meanshape", str(d)]) == 1
    assert capsys.readouterr().err.strip() == (f"error: {d}: is a folder, not an SfM file: give the file `cmr sfm` "
                                               f"wrote, e.g. {d / 'sfm_train.mat'}")
    with pytest.raises(CmrError, match="is a folder, not a SfM file"):
        A.read_sfm(d)
