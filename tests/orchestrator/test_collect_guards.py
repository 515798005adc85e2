"""`collect` refuses what it cannot do before any device is touched (exit 2), and a run has one writer."""

import json
import os

import numpy as np
import pytest

from drivers.errors import LimitViolation
from drivers.robot.model import load_arm
from drivers.description import RigDescription
from drivers.robot.trajectory import plan_trajectory, trajectory_duration
from tests.orchestrator.runcheck import (chain_ok, check_complete, commits_so_far, kill_group, only_run,
                                         run_collect, start_collect, wait_for)


def test_a_second_writer_is_refused_naming_the_first_and_a_dead_writers_lock_is_taken_over(tmp_path, small):
    out = tmp_path / "runs"
    first = start_collect("--positions", "1", "--cycles", "12", "--protocol", str(small), "--out", str(out))
    try:
        wait_for(lambda: commits_so_far(out) >= 1)
        run = only_run(out)
        second = run_collect("--resume", str(run))
        assert second.returncode == 2, second.stderr
        said = " ".join(second.stderr.split())
        assert f"being written by pid {first.pid}" in said and "collect" in said
        assert (run / "events.jsonl").read_text().count('"session_started"') == 1  # the refused one logged nothing
    finally:
        kill_group(first)  # kill -9: its lock goes with it
    r = run_collect("--resume", str(run))
    assert r.returncode == 0, r.stderr
    check_complete(run, 1, 12)


def test_out_that_cannot_hold_runs_and_a_missing_resume_exit_2_naming_the_option(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out, words in ((afile / "runs", "a part of the path is a file"), (afile, "exists and is not a folder")):
        r = run_collect("--positions", "1", "--cycles", "1", "--out", str(out))
        assert r.returncode == 2 and words in " ".join(r.stderr.split()), r.stderr
        assert "Traceback" not in r.stderr
    r = run_collect("--resume", str(tmp_path / "nope"))
    assert r.returncode == 2 and "no such directory" in " ".join(r.stderr.split()) and "--resume" in r.stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders; the check is by writing")
def test_a_read_only_out_exits_2(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    r = run_collect("--positions", "1", "--cycles", "1", "--out", str(ro))
    assert r.returncode == 2 and "cannot create runs there" in " ".join(r.stderr.split()), r.stderr


def test_motion_that_would_plan_for_minutes_is_refused_up_front(tmp_path):
    tiny = tmp_path / "tiny.toml"
    tiny.write_text("[motion]\nvelocity_override = 0.001\n")
    r = run_collect("--positions", "1", "--cycles", "1", "--protocol", str(tiny), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "motion.velocity_override" in r.stderr, r.stderr
    slow = tmp_path / "slow.toml"
    slow.write_text("[motion]\nvelocity_override = 0.05\nmax_move_s = 10\n")
    for args in (("--dry-run",), ("--out", str(tmp_path / "o"))):
        r = run_collect("--positions", "1", "--cycles", "1", "--protocol", str(slow), *args)
        said = " ".join(r.stderr.split())
        assert r.returncode == 2 and "motion.max_move_s = 10 s" in said and "'dig' move" in said, r.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())  # no run was created


def test_a_plan_over_its_time_bound_is_refused_before_it_is_sampled():
    d = RigDescription()
    model = load_arm(d.dump_arm, d)
    a, b = np.zeros(7), np.full(7, 0.5)
    t = trajectory_duration([a, b], model, 0.05)
    with pytest.raises(LimitViolation) as e:
        plan_trajectory([a, b], model, 0.05, max_duration_s=t * 0.9)
    assert e.value.what == "duration" and e.value.value == pytest.approx(t)
    traj = plan_trajectory([a, b], model, 0.05, max_duration_s=t * 1.1)
    assert traj.time_s[-1] == pytest.approx(t, abs=0.005)


def test_a_ctrl_c_while_the_run_is_being_created_closes_it_aborted_before_any_worker_runs(tmp_path, small, monkeypatch):
    """The window between the run's creation and its workers' start: the Ctrl+C is collect's, not lost (the run went
    on to its totals) and not a traceback that leaves the run 'running'."""
    import signal

    from orchestrator.cli import collect_main
    from orchestrator.run import RunWriter

    created = RunWriter.create.__func__

    def create_then_ctrl_c(cls, *args, **kwargs):
        writer = created(cls, *args, **kwargs)
        signal.raise_signal(signal.SIGINT)  # as an operator's Ctrl+C just after the manifest appeared
        return writer

    monkeypatch.setattr(RunWriter, "create", classmethod(create_then_ctrl_c))
    out = tmp_path / "runs"
    before = signal.getsignal(signal.SIGINT)  # Python's handler, or SIG_IGN where pytest was started in the background
    code = collect_main(["--quiet", "--positions", "1", "--cycles", "2", "--protocol", str(small), "--out", str(out)])
    assert code == 130
    run = only_run(out)
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["status"] == "aborted" and manifest["stop_reason"] == "stopped by Ctrl+C"
    kinds = [e["kind"] for e in chain_ok(run / "events.jsonl")]
    assert "cycle_start" not in kinds and kinds[-1] == "run_stopped"
    assert signal.getsignal(signal.SIGINT) is before  # collect's handler is gone again
