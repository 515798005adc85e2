"""One tiny trained model per test session, made with the real `train` on the session's tiny run (`tiny_run`, in
tests/conftest.py: the examples' tests share it). The model: every network at its smallest (first layer of 4
channels, 32 × 48 px, one epoch), so the suite stays fast; what the tests check is the plumbing, not accuracy.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

TINY_TRAIN = ["--quiet", "--epochs", "1", "--bpnn-epochs", "5", "--base", "4", "--size", "32x48", "--workers", "1"]


@pytest.fixture(scope="session")
def tiny_model(tiny_run, cache_dir, tmp_path_factory) -> Path:
    from models.train import train_main

    out = tmp_path_factory.mktemp("models") / "m1"
    # The default of two worker processes, once; the other trainings of the suite run in this process.
    assert train_main([str(tiny_run), "--out", str(out.parent), "--name", out.name, "--cache", str(cache_dir),
                       *TINY_TRAIN, "--workers", "2"]) == 0
    return out


def copy_run(run: Path, dest: Path) -> Path:
    """A private copy of a run that a test may damage."""
    return Path(shutil.copytree(run, dest / run.name))
