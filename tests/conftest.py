"""Test switches (`slow` and `hardware` tests are skipped unless asked for), and the session's tiny simulated run.

The run: 2 positions × 8 cycles of the short protocol in tests/models/small.toml (fills of about 1 kg, so a handful
of fills per position and a test split that holds whole fills), made once with the real `collect`; the model tests
and the examples' tests train, audit and predict on it.
"""

import subprocess
import sys
from pathlib import Path

import pytest

SMALL = Path(__file__).parent / "models" / "small.toml"


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", help="also run tests marked slow")
    parser.addoption("--run-hardware", action="store_true", help="also run tests that need real devices")


def pytest_collection_modifyitems(config, items):
    skips = {
        "slow": (config.getoption("--run-slow"), pytest.mark.skip(reason="slow: pass --run-slow")),
        "hardware": (config.getoption("--run-hardware"), pytest.mark.skip(reason="hardware: pass --run-hardware")),
    }
    for item in items:
        for marker, (enabled, skip) in skips.items():
            if marker in item.keywords and not enabled:
                item.add_marker(skip)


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
