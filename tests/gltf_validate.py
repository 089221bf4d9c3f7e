"""Run the Khronos glTF validator (npm ``gltf-validator``) on files, from the tests.

``validate(*paths)`` returns one report dict per file (the validator's JSON: ``issues``
with ``numErrors``, ``numWarnings``, ``numInfos``, ``numHints`` and ``messages``).
``validator_missing()`` says why it cannot run (no ``node``, or the package is not
installed: run ``npm ci`` at the repository root), or ``None``.

Also a command: ``python tests/gltf_validate.py FILE.glb...`` prints a summary per file
and exits 1 when any file has errors.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(__file__).with_suffix(".js")


def validator_missing() -> str | None:
    """``None`` when the validator can run, else the reason it cannot."""
    if shutil.which("node") is None:
        return "node is not on PATH (the glTF validator is a node package)"
    if not (ROOT / "node_modules" / "gltf-validator" / "package.json").is_file():
        return "npm package gltf-validator is not installed (run `npm ci` at the repo root)"
    return None


def validate(*paths) -> list[dict]:
    """Validator reports, one per path (raises ``RuntimeError`` when it cannot run)."""
    why = validator_missing()
    if why:
        raise RuntimeError(why)
    r = subprocess.run(["node", str(SCRIPT), *map(str, paths)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"gltf validator failed (exit {r.returncode}): {r.stderr.strip()}")
    return json.loads(r.stdout)


def summary(report: dict) -> str:
    """One line per report plus one per message: ``file: E errors, W warnings, ...``."""
    i = report["issues"]
    lines = [f"{report.get('file', report.get('uri'))}: {i['numErrors']} errors, {i['numWarnings']} warnings, "
             f"{i['numInfos']} infos, {i['numHints']} hints (validator {report.get('validatorVersion')})"]
    sev = {0: "error", 1: "warning", 2: "info", 3: "hint"}
    for m in i["messages"]:
        lines.append(f"  {sev.get(m['severity'], m['severity'])} {m['code']} {m.get('pointer', '')}: {m['message']}")
    return "\n".join(lines)


if __name__ == "__main__":
    reports = validate(*sys.argv[1:])
    for rep in reports:
        print(summary(rep))
    sys.exit(1 if any(rep["issues"]["numErrors"] for rep in reports) else 0)
