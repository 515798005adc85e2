"""Which software wrote a run or a model: the package version and, in a git checkout, the commit."""

from __future__ import annotations

import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

try:
    SOFTWARE_VERSION = version("pspd-lab")
except PackageNotFoundError:  # a source tree that was never installed
    SOFTWARE_VERSION = "0.1.0"


def software_commit() -> str | None:
    """HEAD of the checkout this code runs from, or None outside git (an installed wheel)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def software() -> dict:
    """The manifest's `software` object."""
    return {"version": SOFTWARE_VERSION, "commit": software_commit()}
