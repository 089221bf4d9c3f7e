"""`cmr sfm` and `cmr init-meanshape` end to end: files, the release's reader, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from cmr_cli.cli import main
from cmr_cli.data.annotations import read_sfm, write_annotations, write_sfm, SfmAnnotations
from cmr_cli.sfm.toy import make_toy_collection, toy_to_annotations


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sfm_cli")
    train = make_toy_collection(160, seed=20)
    test = make_toy_collection(40, seed=21)
    write_annotations(d / "train.mat", toy_to_annotations(train))
    write_annotations(d / "test.mat", toy_to_annotations(test))
    return d, train, test


@pytest.fixture(scope="module")
def train_sfm(files):
    d, _, _ = files
    rc = main(["sfm", str(d / "train.mat"), "--json", str(d / "train.json"), "--preview", str(d / "train.png")])
    assert rc == 0
    return d / "sfm_train.mat"


def _one_error_line(capsys, *needles):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error:"), err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_default_output_and_release_reader(files, train_sfm):
    d, train, _ = files
    assert train_sfm.is_file()  # sfm_<stem>.mat beside the input
    m = scipy.io.loadmat(str(train_sfm), struct_as_record=False, squeeze_me=True)
    anno = m["sfm_anno"]
    assert len(anno) == len(train)
    for i in (0, 7, len(train) - 1):
        a = anno[i]
        assert a.rot.shape == (3, 3) and a.rot.dtype == np.float64
        assert np.isscalar(a.scale) or np.asarray(a.scale).shape == ()
        assert np.asarray(a.trans).shape == (2,)
        # what the release's loader builds from it: [scale, tx, ty] + quaternion of rot
        cam = np.concatenate([[float(a.scale)], a.trans])
        assert cam.shape == (3,) and np.all(np.isfinite(cam))
        assert np.linalg.det(a.rot) == pytest.approx(1.0)
    S, tri = m["S"], m["conv_tri"]
    assert S.shape == (3, 15)
    assert tri.ndim == 2 and tri.shape[1] == 3
    assert tri.min() >= 1 and tri.max() <= 15  # 1-indexed
    back = read_sfm(train_sfm, num_images=len(train))
    assert back.valid.all() and np.all(back.error < 0.1)
    np.testing.assert_allclose(back.S, S)


def test_json_and_preview(files, train_sfm):
    d, train, _ = files
    j = json.loads((d / "train.json").read_text())
    assert j["num_images"] == len(train) and j["num_valid"] == len(train)
    assert 0 < j["error_median"] <= j["error_p90"] < 0.1
    assert j["handedness_vote"] > 0.3
    assert len(j["worst"]) == 5 and j["worst"][0]["error"] >= j["worst"][-1]["error"]
    from PIL import Image

    im = Image.open(d / "train.png")
    assert im.size[0] > 800 and im.size[1] > 300


def test_shape_option_fits_cameras_only(files, train_sfm, capsys):
    d, _, test = files
    out = d / "sfm_test_given.mat"
    assert main(["sfm", str(d / "test.mat"), "--shape", str(train_sfm), "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    a, b = read_sfm(out, num_images=len(test)), read_sfm(train_sfm)
    np.testing.assert_array_equal(a.S, b.S)
    np.testing.assert_array_equal(a.conv_tri, b.conv_tri)
    from cmr_cli.sfm import score_sfm

    sc = score_sfm(a.rot, a.S.T, test.rot, test.mean_keypoints3d, a.valid)
    assert sc.rot_median <= 5.0 and sc.handedness_ok


def test_init_meanshape_cli(files, train_sfm, capsys):
    d, _, _ = files
    assert main(["init-meanshape", str(train_sfm), "--obj", str(d / "mean.obj"),
                 "--preview", str(d / "mean.png")]) == 0
    out = d / "meanshape_train.npz"  # derived from sfm_train.mat
    assert out.is_file() and (d / "mean.obj").stat().st_size > 0 and (d / "mean.png").is_file()
    z = np.load(out)
    assert z["verts"].shape == (642, 3) and z["verts"].dtype == np.float64
    assert z["faces"].shape == (1280, 3) and z["faces"].dtype == np.int64
    assert int(z["num_indep"]) == 32 and int(z["num_sym"]) == 305 and int(z["subdivisions"]) == 3
    assert z["face_uvs"].shape == (1280, 3, 2) and z["mirror"].shape == (642,)
    np.testing.assert_array_equal(z["kp_shape"], read_sfm(train_sfm).S.T)
    assert z["conv_tri"].shape[1] == 3 and z["conv_tri"].min() >= 0
    import trimesh

    m = trimesh.load(d / "mean.obj", process=False)
    assert len(m.vertices) == 642 and m.is_watertight
    assert main(["init-meanshape", str(train_sfm), "--subdivisions", "2", "-o", str(d / "m2.npz")]) == 0
    assert np.load(d / "m2.npz")["verts"].shape == (162, 3)


# ------------------------------------------------------------------------- bad input

def test_spec_keypoint_count_mismatch(files, capsys):
    d, _, _ = files
    assert main(["sfm", str(d / "train.mat"), "--category", "car"]) == 1
    _one_error_line(capsys, "12 keypoints", "15")


def test_spec_with_unknown_keypoint(files, tmp_path, capsys):
    d, _, _ = files
    spec = {"name": "bird", "keypoints": ["Back", "Beak", "Belly", "Breast", "Crown", "FHead", "LEye", "LLeg",
                                          "LWing", "Nape", "REye", "RLeg", "RWing", "Tail", "Throat"],
            "flip_pairs": [["LEye", "REye"]], "x_axis": [["RLeg", "LLeg"]], "y_axis": [["Crown", "Toe"]]}
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(spec))
    assert main(["sfm", str(d / "train.mat"), "--category", str(p)]) == 1
    _one_error_line(capsys, "unknown keypoint 'Toe'")


def test_other_keypoint_count_asks_for_category(tmp_path, capsys):
    col = make_toy_collection(10, seed=22)
    recs = toy_to_annotations(col)
    for r in recs:
        r.parts = r.parts[:, :12]
    write_annotations(tmp_path / "k12.mat", recs)
    assert main(["sfm", str(tmp_path / "k12.mat")]) == 1
    _one_error_line(capsys, "--category")


def test_category_json_beside_the_file_is_used_and_said(tmp_path, capsys):
    """``cmr synth`` writes ``category.json`` beside ``train.mat``: ``cmr sfm`` and
    ``cmr init-meanshape`` take it (one line says so), and ``--category`` overrides it."""
    col = make_toy_collection(60, seed=23)
    recs = toy_to_annotations(col)
    for r in recs:
        r.parts = r.parts[:, :12]
    write_annotations(tmp_path / "train.mat", recs)
    cub = json.loads((Path(__file__).resolve().parents[1] / "cmr_cli" / "data" / "categories" / "cub.json").read_text())
    names = cub["keypoints"][:12]
    keep = lambda pairs: [p for p in pairs if p[0] in names and p[1] in names]  # noqa: E731
    spec = {"name": "toy12", "keypoints": names, "flip_pairs": keep(cub.get("flip_pairs", [])),
            "x_axis": keep(cub["x_axis"]), "y_axis": [["Back", "Beak"]]}
    (tmp_path / "category.json").write_text(json.dumps(spec))
    capsys.readouterr()
    assert main(["sfm", str(tmp_path / "train.mat")]) == 0
    out = capsys.readouterr().out
    note = [line for line in out.splitlines() if line.startswith("category:")]
    assert len(note) == 1 and "category.json" in note[0] and "--category overrides" in note[0], out
    assert "category toy12" in out
    assert read_sfm(tmp_path / "sfm_train.mat").S.shape == (3, 12)
    assert main(["init-meanshape", str(tmp_path / "sfm_train.mat"), "--preview", str(tmp_path / "ms.png")]) == 0
    assert "category.json" in capsys.readouterr().out and (tmp_path / "ms.png").is_file()
    # --category overrides the file beside: cub has 15 keypoints, the file 12
    assert main(["sfm", str(tmp_path / "train.mat"), "--category", "cub", "-o", str(tmp_path / "x.mat")]) == 1
    _one_error_line(capsys, "15 keypoints", "--category")
    assert not (tmp_path / "x.mat").exists()
    assert main(["init-meanshape", str(tmp_path / "sfm_train.mat"), "--category", "cub",
                 "-o", str(tmp_path / "y.npz"), "--preview", str(tmp_path / "y.png")]) == 1
    _one_error_line(capsys, "S has 12", "--category")
    assert not (tmp_path / "y.npz").exists() and not (tmp_path / "y.png").exists()


def test_too_few_images(tmp_path, capsys):
    col = make_toy_collection(2, seed=23)
    write_annotations(tmp_path / "two.mat", toy_to_annotations(col))
    assert main(["sfm", str(tmp_path / "two.mat")]) == 1
    _one_error_line(capsys, "at least 3 images")


def test_every_keypoint_invisible(tmp_path, capsys):
    col = make_toy_collection(10, seed=24)
    recs = toy_to_annotations(col)
    for r in recs:
        r.parts[:] = 0.0
    write_annotations(tmp_path / "blind.mat", recs)
    assert main(["sfm", str(tmp_path / "blind.mat")]) == 1
    _one_error_line(capsys, "every keypoint is invisible")


def test_corrupt_mat(tmp_path, capsys):
    p = tmp_path / "broken.mat"
    p.write_bytes(b"MATLAB 5.0 MAT-file" + bytes(range(256)) * 3)
    assert main(["sfm", str(p)]) == 1
    _one_error_line(capsys, "corrupt")
    assert main(["init-meanshape", str(p)]) == 1
    _one_error_line(capsys, "corrupt")


def test_shape_file_with_other_keypoint_count(files, tmp_path, capsys):
    d, _, _ = files
    other = tmp_path / "sfm_k12.mat"
    write_sfm(other, SfmAnnotations(rot=np.tile(np.eye(3), (3, 1, 1)), scale=np.ones(3), trans=np.zeros((3, 2)),
                                    S=np.random.default_rng(0).normal(size=(3, 12))))
    assert main(["sfm", str(d / "test.mat"), "--shape", str(other)]) == 1
    _one_error_line(capsys, "12 keypoints", "15")


def test_shape_file_without_S_and_meanshape_without_S(files, tmp_path, capsys):
    d, _, _ = files
    noS = tmp_path / "sfm_noS.mat"
    write_sfm(noS, SfmAnnotations(rot=np.tile(np.eye(3), (3, 1, 1)), scale=np.ones(3), trans=np.zeros((3, 2))))
    assert main(["sfm", str(d / "test.mat"), "--shape", str(noS)]) == 1
    _one_error_line(capsys, "no mean shape")
    assert main(["init-meanshape", str(noS)]) == 1
    _one_error_line(capsys, "no mean shape")


def test_bad_subdivisions(train_sfm, tmp_path, capsys):
    assert main(["init-meanshape", str(train_sfm), "--subdivisions", "9", "-o", str(tmp_path / "x.npz")]) == 1
    _one_error_line(capsys, "--subdivisions")
