"""benchmarks/turntable_sheet.py: one row per held-out image, the input and six views."""

import sys
from pathlib import Path

import numpy as np
from PIL import Image

from cmr_cli.cli import main
from conftest import SMALL

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import turntable_sheet  # noqa: E402


def test_sheet_has_a_row_per_image_and_a_shape_in_every_view(folder, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", str(folder), "--out", str(run), "--max-steps", "1"] + SMALL) == 0
    out = tmp_path / "sheet.png"
    # 4 test images: 8 asked for, 4 distinct picks
    assert turntable_sheet.main([str(run / "latest.pt"), str(folder), "-o", str(out), "--size", "64"]) == 0
    assert "4 held-out images" in capsys.readouterr().out
    im = np.asarray(Image.open(out).convert("RGB"))
    P, gap, top = 64, 4, 20 + 16
    cols = 1 + len(turntable_sheet.ANGLES)
    assert im.shape == (top + 4 * (P + gap), cols * (P + gap) - gap, 3)
    for row in range(4):
        y = top + row * (P + gap)
        for c in range(1, cols):  # every view draws the (grey) shape over white
            panel = im[y + 14:y + P, c * (P + gap):c * (P + gap) + P]
            assert (panel.min(axis=2) < 200).mean() > 0.02, (row, c)
    assert turntable_sheet.main([str(run / "latest.pt"), str(tmp_path), "-o", str(tmp_path / "x.png")]) == 1
    assert "no test split" in capsys.readouterr().err
    # an annotation file and its images, each prediction fitted to its image first
    fitted = tmp_path / "fitted.png"
    assert turntable_sheet.main([str(run / "latest.pt"), "--annotations", str(folder / "test.mat"), "--images",
                                 str(folder / "images"), "-o", str(fitted), "--size", "64", "--n", "2",
                                 "--refine"]) == 0
    assert "2 held-out images" in capsys.readouterr().out
    assert np.asarray(Image.open(fitted)).shape[:2] == (top + 2 * (P + gap), cols * (P + gap) - gap)
