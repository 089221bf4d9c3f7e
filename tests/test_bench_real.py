"""``benchmarks/bench_real.py``: it skips cleanly without a photo sample, and, given the
CUB sample of the photo model's card (a folder in the release's layout, named by
``$CMR_CUB_SAMPLE``), the shipped photo model scores on its val photos what its card says."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_real  # noqa: E402

SAMPLE = Path(os.environ.get("CMR_CUB_SAMPLE", "/nonexistent"))


def test_skips_without_a_sample(tmp_path, capsys):
    assert bench_real.main([str(tmp_path / "nowhere"), "--model", str(ROOT / "models" / "cub-photos-cpu.pt")]) == 0
    assert "skipped" in capsys.readouterr().out


@pytest.mark.skipif(not (SAMPLE / "val_cub_cleaned.mat").is_file(), reason="no CUB sample: set CMR_CUB_SAMPLE to its folder")
def test_the_photo_model_scores_its_card_on_the_val_photos(tmp_path):
    js = tmp_path / "row.json"
    assert bench_real.main([str(SAMPLE), "--model", str(ROOT / "models" / "cub-photos-cpu.pt"),
                            "--work", str(tmp_path), "--json", str(js)]) == 0
    row = json.loads(js.read_text())
    assert row["images"] == 114
    # The shipped model trained on the val photos too (its card): these are training scores.
    assert row["pck@0.1"] == pytest.approx(0.880, abs=0.005)
    assert row["rot_median_deg"] == pytest.approx(3.7, abs=0.5)


def test_train_and_val_merge_in_order_in_one_frame(folder, tmp_path):
    """``--train-on train+val``: one annotation file of the train records then the val
    records, and one SfM file of their cameras in the same order and the shared mean shape;
    SfM files of other mean shapes (other frames) are refused."""
    import shutil

    import numpy as np

    from cmr_cli.cli import main
    from cmr_cli.data.annotations import read_annotations, read_sfm, write_sfm

    sample = tmp_path / "sample"
    sample.mkdir()
    shutil.copy(folder / "train.mat", sample / "train_cub_cleaned.mat")
    shutil.copy(folder / "test.mat", sample / "val_cub_cleaned.mat")
    shutil.copy(folder / "sfm_train.mat", sample / "release_sfm_train.mat")
    assert main(["sfm", str(folder / "test.mat"), "--shape", str(folder / "sfm_train.mat"),
                 "-o", str(sample / "release_sfm_val.mat")]) == 0
    ann, sfm = bench_real.merged_split(sample, tmp_path / "work")
    t, v = read_annotations(sample / "train_cub_cleaned.mat"), read_annotations(sample / "val_cub_cleaned.mat")
    both = read_annotations(ann)
    assert [r.rel_path for r in both] == [r.rel_path for r in t] + [r.rel_path for r in v]
    st, sv, sb = read_sfm(sample / "release_sfm_train.mat"), read_sfm(sample / "release_sfm_val.mat"), read_sfm(sfm)
    assert np.array_equal(sb.rot, np.concatenate([st.rot, sv.rot])) and np.array_equal(sb.S, st.S)
    assert np.array_equal(sb.trans, np.concatenate([st.trans, sv.trans]))
    other = read_sfm(sample / "release_sfm_val.mat")
    other.S = other.S * 1.1
    write_sfm(sample / "release_sfm_val.mat", other)
    with pytest.raises(SystemExit, match="different mean shapes"):
        bench_real.merged_split(sample, tmp_path / "work2")
