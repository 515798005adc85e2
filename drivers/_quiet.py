"""Import PyBullet without its build banner: it writes "pybullet build time: ..." to the process's stderr from C,
which would land in every worker's output and in `collect`'s summary."""

from __future__ import annotations

import os
import sys


def import_pybullet_quietly() -> None:
    if "pybullet" in sys.modules:
        return
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet  # noqa: F401
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
