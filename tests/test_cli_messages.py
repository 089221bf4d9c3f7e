"""The command line's words: every command's help, errors that name the flag, plurals and
articles, a file in the way, clipped boxes, the mean-shape preview's note, and a help
that imports nothing heavy."""

from __future__ import annotations

import re

import numpy as np
import pytest

from cmr_cli.cli import main

COMMANDS = ("check", "evaluate", "export", "init-meanshape", "predict", "sfm", "synth", "texture-transfer", "train")


# --------------------------------------------------------------------------- help

def _help(capsys, *cmd) -> str:
    assert main([*cmd, "--help"]) == 0
    return capsys.readouterr().out


def _flat(text: str) -> str:
    """Help text as one line: box edges dropped, whitespace collapsed (wrapping undone)."""
    return " ".join(text.replace("│", " ").replace("`", "").split())


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_no_python_types_and_one_default_form(capsys, command):
    out = _help(capsys, command)
    for leak in ("<bool>", "<list[", "<str>", "<float>", "<int range>", "[[", "{", "(default", "(preset"):
        assert leak not in out, (command, leak)
    usage = next(ln for ln in out.splitlines() if "Usage:" in ln)
    assert "......" not in usage and "]]" not in usage
    for line in out.splitlines():  # a flag row shows no placeholder
        m = re.match(r"\W*(--(?:no-)?(?:skip-bad|markers|force|resume|overwrite|val|amp|no-texture|mean-shape))\s+(\S+)",
                     line)
        if m:
            assert not m.group(2).startswith("<"), line


def test_help_usage_argument_forms(capsys):
    assert re.search(r"Usage: cmr predict \[OPTIONS\] IMAGE\.\.\.\s", _help(capsys, "predict"))
    assert re.search(r"Usage: cmr train \[OPTIONS\] \[DIR\]\s", _help(capsys, "train"))
    assert re.search(r"Usage: cmr check \[OPTIONS\] ANNOTATIONS\s", _help(capsys, "check"))
    assert "[default: --texture]" in _flat(_help(capsys, "export"))
    root = _help(capsys)
    assert re.search(r"--debug\s+Show a traceback", root)


def test_min_visible_difference_is_explained_in_both_helps(capsys):
    check = _flat(_help(capsys, "check"))
    sfm = _flat(_help(capsys, "sfm"))
    assert "[default: 4]" in check and "[default: 3]" in sfm
    assert "cmr sfm --min-visible" in check
    assert "cmr check" in sfm and "fixes a camera" in sfm


def test_errors_name_the_flag(collection, tmp_path, capsys):
    from cmr_cli.errors import CmrError
    from cmr_cli.train.options import preset_options

    assert main(["sfm", str(collection.ann_path), "-o", str(tmp_path / "s.mat"), "--min-visible", "2"]) == 1
    err = capsys.readouterr().err
    assert "--min-visible must be at least 3" in err and "min_visible" not in err

    for flag, kw in (("--save-every", {"save_every": -1}), ("--vis-every", {"vis_every": 0}),
                     ("--val-every", {"val_every": 0})):
        with pytest.raises(CmrError, match=flag):
            preset_options("cpu", **kw)


# --------------------------------------------------------------------------- small things

def test_plurals_and_articles(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "s"), "--n-train", "2", "--n-test", "1", "--image-size", "64",
                 "--workers", "1"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "1 worker)" in out and "1 workers" not in out and not re.search(r"\b1 birds", out)
    (tmp_path / "folder.mat").mkdir()
    assert main(["check", str(tmp_path / "folder.mat"), "--images", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "not an annotation file" in err and "not a annotation" not in err
    from cmr_cli.ui import plural

    assert (plural(1, "step"), plural(2, "step"), plural(0, "epoch")) == ("1 step", "2 steps", "0 epochs")


def test_a_file_in_the_way_is_named(tmp_path, capsys):
    from cmr_cli.errors import CmrError
    from cmr_cli.utils import atomic_write_text

    (tmp_path / "f").write_text("x")
    with pytest.raises(CmrError) as e:
        atomic_write_text(tmp_path / "f" / "sub" / "out.json", "{}")
    assert "is a file, in the way of the output folder" in str(e.value) and str(tmp_path / "f") in str(e.value)
    assert "File exists" not in str(e.value)


def test_partly_outside_bbox_is_clipped_with_a_warning(capsys):
    from cmr_cli.errors import CmrError
    from cmr_cli.predict.preprocess import check_bbox, choose_box

    c = check_bbox(np.array([10.0, 10, 200, 40]), 70, 50)
    assert np.array_equal(c, [10, 10, 69, 40])
    err = capsys.readouterr().err
    assert "clipped to 10,10,69,40" in err and "warning" in err
    assert np.array_equal(check_bbox(np.array([1.0, 2, 30, 40]), 70, 50), [1, 2, 30, 40])
    assert capsys.readouterr().err == ""
    with pytest.raises(CmrError, match="wholly outside the image"):
        check_bbox(np.array([100.0, 10, 200, 40]), 70, 50)
    box = choose_box(70, 50, np.array([10.0, 10, 200, 40]), padding=0.0)
    assert box.source == "bbox" and box.size == 60  # the clipped box: 60 wide


def test_meanshape_preview_explains_a_thin_hull_tip(tmp_path):
    from cmr_cli.sfm.meanshape import init_meanshape
    from cmr_cli.sfm.preview import draw_mesh, gap_note, hull_gaps

    # A compact body with one long, thin spike (a tail) 19 degrees above +Y, between the rays.
    t = np.radians(19)
    S = np.array([[1.0, 0, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0.15, 0.8, 0.1], [-0.15, 0.8, 0.1],
                  [0, 4 * np.cos(t), 4 * np.sin(t)]])
    names = ["R", "L", "Head", "Up", "Down", "a", "b", "Tail"]
    coarse = init_meanshape(S, subdivisions=2)
    gaps = hull_gaps(coarse.mesh.verts, S, coarse.hull_faces)
    assert [g.k for g in gaps][:1] == [7] and gaps[0].relative > 0.15
    fine = init_meanshape(S, subdivisions=5)
    fine_gaps = {g.k: g for g in hull_gaps(fine.mesh.verts, S, fine.hull_faces, min_relative=0.0)}
    assert fine_gaps[7].gap < gaps[0].gap  # sampling, not a bug: finer rays come closer
    note = gap_note(gaps, names, coarse.mesh.num_verts)
    assert "Tail" in note and "vertex rays" in note
    plain = draw_mesh(coarse.mesh.verts, coarse.mesh.faces, S, names)
    noted = draw_mesh(coarse.mesh.verts, coarse.mesh.faces, S, names, note=note, rings=(7,))
    assert noted.size[1] > plain.size[1]


def test_help_imports_nothing_heavy_still():
    import subprocess
    import sys

    code = ("import sys\nfrom cmr_cli.cli import main\nmain(['--help'])\nmain(['train', '--help'])\n"
            "print('HEAVY:' + ','.join(m for m in ('torch', 'scipy', 'cv2', 'trimesh', 'xatlas') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip().splitlines()[-1] == "HEAVY:", r.stdout[-300:] + r.stderr[-300:]
