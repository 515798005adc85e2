"""The model package's errors: each names what is wrong and with which file, so `train`, `evaluate` and `predict`
can print one line and exit 2 instead of a traceback."""

from __future__ import annotations


class ModelError(Exception):
    """Base of every error the model package raises on bad input (runs, model directories, arguments)."""


class RunFormatError(ModelError):
    """A run directory this package cannot read: no manifest, or a format version other than the one it knows."""


class NoValidCyclesError(ModelError):
    """A run (or a set of runs) without a single valid cycle whose state images and loads are usable."""


class ModelDirError(ModelError):
    """A model directory that is not one, or one of another architecture than the code or the caller expects."""
