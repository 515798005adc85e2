"""Small checks of a run directory shared by the collect tests: hash chain, totals, unique ids."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from orchestrator.runformat.layout import FORMAT_VERSION, GENESIS, RunLayout

SMALL_PROTOCOL = """
name = "test-small"
[fill]
target_kg = 1.0
max_kg = 2.0
[stability]
timeout_s = 3.0
"""


def collect_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "orchestrator.cli", "--quiet", *args]


def run_collect(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(collect_cmd(*args), capture_output=True, text=True, timeout=timeout)


def start_collect(*args: str) -> subprocess.Popen:
    return subprocess.Popen(collect_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def only_run(out: Path) -> Path:
    runs = [p for p in out.iterdir() if p.is_dir()]
    assert len(runs) == 1, runs
    return runs[0]


def chain_ok(path: Path) -> list[dict]:
    """Verify seq, and prev_sha256 of every line; return the events."""
    prev, events = GENESIS, []
    for i, line in enumerate(path.read_bytes().splitlines()):
        e = json.loads(line)
        assert e["seq"] == i, f"line {i + 1}: seq {e['seq']}"
        assert e["prev_sha256"] == prev, f"line {i + 1}: chain broken"
        prev = hashlib.sha256(line).hexdigest()
        events.append(e)
    return events


def committed(run: Path) -> list[dict]:
    return list(RunLayout(run).iter_records())


def check_complete(run: Path, positions: int, cycles: int) -> list[dict]:
    recs = committed(run)
    ids = [r["cycle_id"] for r in recs]
    assert len(ids) == len(set(ids)) == positions * cycles
    assert sorted(r["index"] for r in recs) == list(range(positions * cycles))
    for p in range(1, positions + 1):
        assert sum(r["position_id"] == p for r in recs) == cycles
    events = chain_ok(run / "events.jsonl")
    commits = [e["cycle"] for e in events if e["kind"] == "cycle_committed"]
    assert sorted(commits) == sorted(ids)
    frame = pd.read_parquet(run / "cycles.parquet")
    assert sorted(frame["cycle_id"]) == sorted(ids)
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["format_version"] == FORMAT_VERSION
    return recs


def wait_for(predicate, timeout: float = 120.0, step: float = 0.1) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(step)
    raise AssertionError("condition not reached in time")


def _event_lines(out: Path) -> list[bytes]:
    """The lines of the (only) run's events.jsonl under `out` so far; none before it exists."""
    runs = [p for p in out.iterdir() if p.is_dir()] if out.exists() else []
    if not runs or not (runs[0] / "events.jsonl").exists():
        return []
    return (runs[0] / "events.jsonl").read_bytes().splitlines()


def _count(lines: list[bytes], kind: str) -> int:
    return sum(f'"{kind}"'.encode() in line for line in lines)


def commits_so_far(out: Path) -> int:
    return _count(_event_lines(out), "cycle_committed")


def cycle_in_flight(out: Path) -> bool:
    """A cycle has started and not yet been committed (its `cycle_start` event is in the log, its commit not)."""
    lines = _event_lines(out)
    return _count(lines, "cycle_start") > _count(lines, "cycle_committed")


def kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    os.killpg(proc.pid, sig)
    proc.communicate(timeout=30)  # reaps it and closes its pipes
