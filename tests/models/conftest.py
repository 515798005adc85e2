"""One tiny simulated run and one tiny trained model per test session, made with the real `collect` and `train`.

The run: 2 positions × 8 cycles of the short protocol in `small.toml` (fills of about 1 kg, so a handful of fills
per position and a test split that holds whole fills). The model: every network at its smallest (first layer of
4 channels, 32 × 48 px, one epoch), so the suite stays fast; what the tests check is the plumbing, not accuracy.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SMALL = Path(__file__).with_name("small.toml")
TINY_TRAIN = ["--quiet", "--epochs", "1", "--bpnn-epochs", "5", "--base", "4", "--size", "32x48", "--workers", "1"]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", "--quiet", "--positions", "2", "--cycles", "8",
                           "--protocol", str(SMALL), "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    return run


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="session")
def tiny_model(tiny_run, cache_dir, tmp_path_factory) -> Path:
    from models.train import train_main

    out = tmp_path_factory.mktemp("models") / "m1"
    # The default of two worker processes, once; the other trainings of the suite run in this process.
    assert train_main([str(tiny_run), "--out", str(out), "--cache", str(cache_dir), *TINY_TRAIN, "--workers", "2"]) == 0
    return out


def copy_run(run: Path, dest: Path) -> Path:
    """A private copy of a run that a test may damage."""
    return Path(shutil.copytree(run, dest / run.name))
