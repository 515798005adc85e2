"""Test switches: `slow` and `hardware` tests are skipped unless asked for."""

import pytest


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
