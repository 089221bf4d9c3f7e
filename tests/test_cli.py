"""The CLI shell: help, version, and one-line errors without a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cmr_cli import __version__
from cmr_cli.cli import main


def test_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "Usage" in out and "check" in out
    assert main(["check", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--skip-bad" in out and "--min-visible" in out and "--category" in out


def test_usage_error_is_not_an_internal_error(capsys):
    code = main(["check"])
    err = capsys.readouterr().err
    assert "internal error" not in err and "Traceback" not in err and code == 2
    assert "Missing argument" in err
    assert main(["check", "x.mat", "--no-such-flag"]) == 2
    assert "No such option" in capsys.readouterr().err


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"cmr {__version__}"


def test_cmr_error_is_one_line_exit_1(tmp_path, capsys):
    code = main(["check", str(tmp_path / "missing.mat"), "--images", str(tmp_path)])
    cap = capsys.readouterr()
    assert code == 1
    lines = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "missing.mat" in lines[0]
    assert "Traceback" not in cap.err + cap.out


def test_debug_shows_traceback(tmp_path, capsys):
    code = main(["check", str(tmp_path / "missing.mat"), "--images", str(tmp_path), "--debug"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" in err and "error:" in err


def test_console_script_subprocess(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cmr_cli", "check", str(tmp_path / "none.mat"), "--images",
                        str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no such annotation file" in lines[0] and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "cmr_cli", "--version"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"cmr {__version__}"


def test_square_brackets_in_paths_and_messages_print_verbatim(tmp_path, capsys):
    """Paths and messages are user text: rich markup in them must neither crash nor vanish."""
    import numpy as np

    from cmr_cli.data import ImageAnnotation, write_annotations

    d = tmp_path / "a[red]b[bold]"
    (d / "images").mkdir(parents=True)
    parts = np.zeros((3, 15))
    rec = ImageAnnotation("train/[/]x[/red].jpg", np.array([1.0, 1, 10, 10]), parts, None, 20, 20)
    write_annotations(d / "t[/].mat".replace("/", "_"), [rec])
    code = main(["check", str(d / "t[_].mat"), "--images", str(d / "images")])
    err = capsys.readouterr().err
    assert code == 1
    assert "Traceback" not in err and "internal error" not in err
    flat = err.replace("\n", "")
    assert "a[red]b[bold]" in flat and "[/]x[/red].jpg" in flat


def test_help_imports_nothing_heavy():
    """Every ``cmr`` start registers every command: registering must not import torch,
    scipy (the ``.mat`` reader, about a second on a loaded machine) or the data layer."""
    code = ("import sys\nfrom cmr_cli.cli import main\nmain(['--help'])\nmain(['check', '--help'])\n"
            "print('HEAVY:' + ','.join(m for m in ('torch', 'scipy', 'cmr_cli.data', 'cv2', 'trimesh', 'xatlas')"
            " if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "check" in r.stdout and "--min-visible" in r.stdout, r.stdout[-300:] + r.stderr[-300:]
    assert r.stdout.strip().splitlines()[-1] == "HEAVY:", r.stdout[-300:]


def test_check_defaults_agree_with_the_data_layer():
    """``cmr check`` repeats two constants of :mod:`cmr_cli.data.validate` so that
    registering it imports nothing heavy; they must stay the same."""
    from cmr_cli.commands import check
    from cmr_cli.data import validate

    assert (check.DEFAULT_MIN_VISIBLE, check.RELEASE_MIN_VISIBLE) == \
        (validate.DEFAULT_MIN_VISIBLE, validate.RELEASE_MIN_VISIBLE)
