"""What the numbered examples share: the command-line verbs of this environment, the examples' small protocol and
where their output goes by default."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SMALL_PROTOCOL = HERE / "small.toml"
DEFAULT_OUT = HERE.parent / "runs" / "examples"   # runs/ is not in git


def verb(name: str) -> str:
    """The console script `name` (collect, audit, train, evaluate, predict, kst-emulator) installed beside this
    Python, so the examples run the same code as the interpreter that runs them."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        raise SystemExit(f"{name}: not found; install the package first: pip install -e '.[dev]'")
    return found


def run(name: str, *args, capture: bool = False) -> subprocess.CompletedProcess:
    """Run a verb as a user would type it (the command line is printed first); its stderr (progress, summaries)
    goes to ours; with `capture` its stdout is returned instead of printed."""
    print("$", name, *args, flush=True)
    return subprocess.run([verb(name), *map(str, args)], stdout=subprocess.PIPE if capture else None, text=True)


def newest_run(folder: Path) -> Path:
    """The run directory `collect` created last under `folder` (run ids start with their UTC start time)."""
    runs = sorted(p for p in folder.iterdir() if (p / "manifest.json").is_file()) if folder.is_dir() else []
    if not runs:
        raise SystemExit(f"no run under {folder}: run examples/04_audit_a_run.py first (it collects one)")
    return runs[-1]
