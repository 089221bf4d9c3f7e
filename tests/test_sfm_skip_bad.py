"""`cmr sfm --skip-bad`: malformed entries and wrong keypoint counts keep their place with valid = 0."""

import numpy as np
import scipy.io

from cmr_cli.cli import main
from cmr_cli.data import read_sfm, write_annotations
from cmr_cli.sfm.toy import make_toy_collection, toy_to_annotations


def _broken_file(tmp_path):
    recs = toy_to_annotations(make_toy_collection(80, seed=31))
    recs[5].parts = recs[5].parts[:, :12]           # wrong keypoint count
    p = tmp_path / "train.mat"
    write_annotations(p, recs)
    # Drop the bbox of image 9 by rewriting the struct array without it for that element.
    data = scipy.io.loadmat(p, struct_as_record=False, squeeze_me=True)
    els = list(data["images"])
    fields = [f for f in els[0]._fieldnames]
    arr = np.empty((1, len(els)), dtype=[(f, object) for f in fields])
    for i, el in enumerate(els):
        for f in fields:
            v = getattr(el, f)
            if f == "bbox":
                v = {k: getattr(v, k) for k in ("x1", "y1", "x2", "y2")}
                if i == 9:
                    v = {"x1": v["x1"]}                # malformed: bbox without x2, y1, y2
            arr[0, i][f] = v
    scipy.io.savemat(p, {"images": arr})
    return p


def test_without_skip_bad_the_first_bad_entry_stops(tmp_path, capsys):
    p = _broken_file(tmp_path)
    assert main(["sfm", str(p), "-o", str(tmp_path / "s.mat")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "image 9" in err and "bbox" in err
    assert not (tmp_path / "s.mat").exists()


def test_skip_bad_keeps_order_and_marks_them_invalid(tmp_path, capsys):
    p = _broken_file(tmp_path)
    out = tmp_path / "s.mat"
    assert main(["sfm", str(p), "-o", str(out), "--skip-bad", "--json", str(tmp_path / "s.json")]) == 0
    sfm = read_sfm(out, num_images=80)
    assert not sfm.valid[5] and not sfm.valid[9]
    assert sfm.valid.sum() >= 75
    import json

    d = json.loads((tmp_path / "s.json").read_text())
    assert d["skipped"].get("malformed annotation") == 1
    assert d["skipped"].get("wrong number of keypoints") == 1
