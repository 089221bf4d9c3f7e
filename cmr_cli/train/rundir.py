"""The run folder of ``cmr train`` (its layout is in :mod:`cmr_cli.train.loop`): whether
it may be used, the clean-up of killed or replaced runs, and ``metrics.jsonl``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from ..errors import CmrError
from ..utils import atomic_write_text

__all__ = ["RUN_FILES", "check_run_dir", "remove_stale_temp_files", "clear_run", "truncate_metrics", "MetricsLog"]

RUN_FILES = ("latest.pt", "metrics.jsonl", "options.json")


def check_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> bool:
    """Whether ``run_dir`` holds a run; refuses one unless ``resume`` or ``overwrite``."""
    if run_dir.exists() and not run_dir.is_dir():
        raise CmrError("--out exists and is not a folder", run_dir)
    has_run = run_dir.is_dir() and any((run_dir / n).exists() for n in RUN_FILES)
    if resume and overwrite:
        raise CmrError("--resume and --overwrite exclude each other")
    started_only = has_run and not (run_dir / "latest.pt").exists() and not any(run_dir.glob("epoch_*.pt"))
    if has_run and not (resume or overwrite) and not started_only:
        raise CmrError("the output folder holds another run: use --resume to continue it or --overwrite to "
                       "replace it", run_dir)
    if resume and not (run_dir / "latest.pt").is_file():
        if started_only:
            raise CmrError("--resume: the run in the output folder was stopped before its first checkpoint; "
                           "start it again without --resume", run_dir)
        raise CmrError("--resume: no latest.pt in the output folder to resume from", run_dir)
    return has_run


def remove_stale_temp_files(run_dir: Path) -> None:
    """Temporary files that a killed run left behind (``atomic_path``'s ``.NAME.*.tmp*`` and
    the epoch copies' ``.epoch_NNNN.pt.tmp``); they never hold a finished file."""
    for d in (run_dir, run_dir / "vis"):
        if d.is_dir():
            for p in d.glob(".*.tmp*"):
                if p.is_file():
                    p.unlink(missing_ok=True)


def clear_run(run_dir: Path) -> None:
    """Delete a run's files (``--overwrite``, or a run stopped before its first checkpoint)."""
    for n in RUN_FILES:
        (run_dir / n).unlink(missing_ok=True)
    for p in run_dir.glob("epoch_*.pt"):
        p.unlink()
    if (run_dir / "vis").is_dir():
        shutil.rmtree(run_dir / "vis")


def truncate_metrics(path: Path, step: int, epochs_done: int | None = None) -> None:
    """Keep the records a checkpoint at ``step`` (``epochs_done`` whole epochs) covers: a run
    killed after writing an epoch's record but before its end-of-epoch checkpoint resumes
    inside that epoch and writes the record again. Cut lines (a kill mid-write) go."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
            if int(rec.get("step", 0)) > step:
                continue
            if (epochs_done is not None and rec.get("type") in ("epoch", "val")
                    and int(rec.get("epoch", 0)) > epochs_done):
                continue
            keep.append(line)
        except (ValueError, TypeError, AttributeError, json.JSONDecodeError):
            continue
    atomic_write_text(path, "".join(k + "\n" for k in keep))


class MetricsLog:
    """``metrics.jsonl``: one JSON object appended per line (only on rank 0: ``enabled``)."""

    def __init__(self, path: Path, enabled: bool = True):
        self.path = path
        self.enabled = enabled

    def write(self, obj: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(obj, allow_nan=True) + "\n")
