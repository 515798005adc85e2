"""The local executor as the writer sees it: every worker's end is heard, whatever the worker was doing."""

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from orchestrator.executor import LocalProcessExecutor, WorkerSpec
from orchestrator.workplan import WorkPlan
from tests.orchestrator import executor_targets
from tests.orchestrator.runcheck import collect_cmd


def _spec(worker: int) -> WorkerSpec:
    return WorkerSpec(WorkPlan(worker=worker, session=1, round=1, seed=worker, quota={1: 1}), {}, {})


def _drain(executor: LocalProcessExecutor) -> list[tuple]:
    out = []
    for msg in executor.messages(timeout_s=0.2):
        if msg[0] != "tick":
            out.append(msg)
    return out


@pytest.mark.timeout(120)
def test_a_worker_killed_halfway_through_a_message_is_lost_and_nothing_waits_on_it():
    ex = LocalProcessExecutor(target=executor_targets.torn_commit)
    ex.start([_spec(1)])
    ex.target = executor_targets.steady
    ex.start([_spec(2)])
    try:
        msgs = _drain(ex)  # returns: neither the torn worker nor its half message blocks the writer
    finally:
        ex.close()
    lost = [m for m in msgs if m[0] == "lost"]
    assert [m[1] for m in lost] == [1] and "exit code -9" in lost[0][2]
    assert not any(m[0] == "commit" for m in msgs)  # the half-sent commit never reaches the writer
    assert [m for m in msgs if m[0] == "done"] == [("done", 2, "complete", "all cycles done")]
    assert sum(m[0] == "event" and m[1] == 2 for m in msgs) == 5  # the healthy worker's stream is whole
    assert [m[1] for m in msgs if m[0] == "event" and m[2] == "cycle_start"] == [1]


def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                kids.append(int(d.name))
    return kids


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


@pytest.mark.timeout(180)
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux) to find the worker")
def test_a_worker_whose_collect_dies_during_its_start_up_does_not_run_on(tmp_path, small):
    # collect's output goes to a file, not a pipe nobody reads (a full pipe would stall it before its worker starts),
    # and a collect that ends before it starts one says why.
    err = open(tmp_path / "collect.err", "w")
    proc = subprocess.Popen(collect_cmd("--positions", "1", "--cycles", "50", "--protocol", str(small), "--out",
                                        str(tmp_path / "runs")), stdout=subprocess.DEVNULL, stderr=err,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not _children(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        state = "still running" if proc.poll() is None else f"exited {proc.returncode}"
        said = (tmp_path / "collect.err").read_text()[-2000:]
        assert _children(proc.pid), f"collect never started a worker ({state}): {said}"
        proc.kill()  # collect only, at once: its worker is still starting (importing, unpickling its spec)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 60
        while _group_alive(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _group_alive(proc.pid), "a worker outlived collect"
    finally:
        if _group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        err.close()
