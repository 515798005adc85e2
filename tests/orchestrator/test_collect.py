"""`collect` as a user runs it: end to end on the simulated rig, interrupted, killed, resumed, with faults."""

import json
import random
import re
import signal
import time

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from orchestrator.runformat.validity import HOLD_TOLERANCE_S
from tests.orchestrator.runcheck import (SMALL_PROTOCOL, chain_ok, check_complete, commits_so_far, committed,
                                         cycle_in_flight, kill_group, only_run, run_collect, start_collect, wait_for)


def test_collect_two_positions_end_to_end(tmp_path, small):
    out = tmp_path / "runs"
    r = run_collect("--positions", "2", "--cycles", "3", "--protocol", str(small), "--out", str(out), "--seed", "4")
    assert r.returncode == 0, r.stderr
    run = only_run(out)
    assert str(run) in r.stderr.replace("\n", "")  # the summary says where the run landed
    assert r.stdout == f"{run}\n"  # and stdout holds that path alone, for RUN=$(collect ...)
    recs = check_complete(run, 2, 3)
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["protocol"]["fill"]["target_kg"] == 1.0 and manifest["seed"] == 4
    assert manifest["devices"]["worker1"]["logger"]["calibration"]["span_kg_per_v"]
    for rec in recs:
        assert rec["round"] == 1 and rec["timings_s"]["hold"] >= 0.5 - HOLD_TOLERANCE_S and rec["valid"]
        assert len(rec["commanded_xy_m"]) == 2 and rec["sim_truth"] is not None
        cdir = run / "cycles" / rec["cycle_id"]
        for img in rec["images"]:
            pixels = cv2.imread(str(cdir / img["file"]))
            assert pixels.shape == (480, 640, 3)
        if rec["valid"]:
            truth = rec["sim_truth"]
            assert rec["box_mass_after_kg"] == pytest.approx(truth["box_mass_after_kg"], abs=0.01)
            assert np.allclose(rec["cog_after_m"], truth["cog_after_m"], atol=0.005)
    assert sum(r["valid"] for r in recs) >= 5
    firsts = [r for r in recs if r["dump_index"] == 1]
    assert firsts and all(any(i["phase"] == "before" for i in r["images"]) for r in firsts)
    index_matches_the_docs(run, recs)


def documented_index_columns() -> set[str]:
    """The columns docs/run-format.md's cycles.parquet table lists (`a` … `b` ranges expanded)."""
    doc = (Path(__file__).parents[2] / "docs" / "run-format.md").read_text()
    section = doc.split("## cycles.parquet\n", 1)[1].split("\n## ", 1)[0]
    cols: set[str] = set()
    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        cell = line.split("|")[1]
        names = re.findall(r"`([a-z0-9_]+)`", cell)
        if "…" in cell:
            (first, last) = names
            lo, hi = int(re.search(r"_(\d)_", first)[1]), int(re.search(r"_(\d)_", last)[1])
            names = [re.sub(r"_\d_", f"_{k}_", first, count=1) for k in range(lo, hi + 1)]
        cols.update(names)
    return cols


def index_matches_the_docs(run: Path, recs: list[dict]) -> None:
    """cycles.parquet of a real run holds the columns the docs list, no more, no fewer, and a user can work from it
    alone: the state-image paths resolve, the before image of dump k > 1 is the previous dump's after image."""
    frame = pd.read_parquet(run / "cycles.parquet")
    doc = documented_index_columns()
    assert set(frame.columns) == doc, (f"in the file, not the docs: {sorted(set(frame.columns) - doc)}; "
                                       f"in the docs, not the file: {sorted(doc - set(frame.columns))}")
    by_id = {r["cycle_id"]: r for r in recs}
    for row in frame.itertuples():
        r = by_id[row.cycle_id]
        assert row.loads_after_3_kg == r["loads_after_kg"][2] and row.session == r["session"]
        assert row.payload_from_torques_kg == r["payload_from_torques_kg"]
        assert (run / row.image_before_overhead_path).is_file() and (run / row.image_after_overhead_path).is_file()
        if row.dump_index > 1:
            prev = frame[(frame.fill_id == row.fill_id) & (frame.dump_index == row.dump_index - 1)]
            assert row.image_before_overhead_path == prev.image_after_overhead_path.item()


def test_sigkill_at_random_moments_then_resume(tmp_path, small):
    out = tmp_path / "runs"
    rnd = random.Random(11)
    args = ("--positions", "2", "--cycles", "3", "--protocol", str(small), "--out", str(out))
    proc = start_collect(*args)
    wait_for(lambda: commits_so_far(out) >= 1)
    kill_group(proc)
    run = only_run(out)
    seen = {r["cycle_id"] for r in committed(run)}
    for _ in range(2):
        proc = start_collect("--resume", str(run))
        wait_for(lambda: commits_so_far(out) >= len(seen) or proc.poll() is not None)
        time.sleep(rnd.uniform(0.0, 1.5))
        if proc.poll() is None:
            kill_group(proc)
        now = {r["cycle_id"] for r in committed(run)}
        assert seen <= now  # nothing committed is ever lost
        seen = now
        chain_ok(run / "events.jsonl")
    r = run_collect("--resume", str(run))
    assert r.returncode == 0, r.stderr
    recs = check_complete(run, 2, 3)
    assert seen <= {x["cycle_id"] for x in recs}
    events = chain_ok(run / "events.jsonl")
    assert any(e["kind"] == "cycle_aborted" for e in events)  # the in-flight cycle of a kill is logged
    assert sum(e["kind"] == "session_started" for e in events) >= 2


def test_ctrl_c_once_finishes_the_cycle_then_resume_completes(tmp_path, small):
    out = tmp_path / "runs"
    proc = start_collect("--positions", "2", "--cycles", "3", "--protocol", str(small), "--out", str(out))
    wait_for(lambda: commits_so_far(out) >= 1)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130
    run = only_run(out)
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["status"] == "aborted"
    events = chain_ok(run / "events.jsonl")
    started = {e["cycle"] for e in events if e["kind"] == "cycle_start"}
    done = {e["cycle"] for e in events if e["kind"] == "cycle_committed"}
    assert started == done  # the current cycle was finished, not dropped
    assert events[-1]["kind"] == "run_stopped"
    r = run_collect("--resume", str(run))
    assert r.returncode == 0, r.stderr
    check_complete(run, 2, 3)


def test_ctrl_c_twice_stops_at_once_and_discards_the_cycle(tmp_path, small):
    out = tmp_path / "runs"
    proc = start_collect("--positions", "1", "--cycles", "6", "--protocol", str(small), "--out", str(out))
    # Both presses inside one cycle: right after a commit the next cycle may not have started yet (a loaded machine
    # widens that gap), and a hard stop between cycles has nothing to discard.
    wait_for(lambda: commits_so_far(out) >= 1 and cycle_in_flight(out), step=0.02)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.15)  # two presses, not one: signals sent back to back can merge into one
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130
    run = only_run(out)
    events = chain_ok(run / "events.jsonl")
    assert json.loads((run / "manifest.json").read_text())["status"] == "aborted"
    assert sum(e["kind"] == "interrupt" for e in events) == 2
    assert any(e["kind"] == "cycle_aborted" and e["data"]["reason"] == "hard stop" for e in events)
    committed_n = len(committed(run))
    assert committed_n < 6
    r = run_collect("--resume", str(run))
    assert r.returncode == 0, r.stderr
    check_complete(run, 1, 6)


def test_partial_cycle_directory_is_quarantined_on_resume(tmp_path, small):
    out = tmp_path / "runs"
    proc = start_collect("--positions", "1", "--cycles", "4", "--protocol", str(small), "--out", str(out))
    wait_for(lambda: commits_so_far(out) >= 1)
    kill_group(proc)
    run = only_run(out)
    partial = run / "cycles" / ".tmp-cdeadbeef0000"
    partial.mkdir()
    (partial / "cycle.json").write_text('{"cycle_id": "cdeadbeef0000", "bucket')  # torn write
    r = run_collect("--resume", str(run))
    assert r.returncode == 0, r.stderr
    recs = check_complete(run, 1, 4)
    assert "cdeadbeef0000" not in {x["cycle_id"] for x in recs}
    quarantined = list((run / "quarantine").iterdir())
    assert len(quarantined) == 1 and (quarantined[0] / "cycle.json").exists()
    events = chain_ok(run / "events.jsonl")
    assert any(e["kind"] == "quarantined" and e["cycle"] == "cdeadbeef0000" for e in events)


def test_injected_faults_are_all_accounted_for(tmp_path, small):
    rig = tmp_path / "faulty.toml"
    rig.write_text("""backend = "sim"
[[faults.faults]]
kind = "arm.protective_stop"
rate = 0.06
[[faults.faults]]
kind = "camera.timeout"
rate = 0.06
[[faults.faults]]
kind = "camera.black_frame"
rate = 0.06
[[faults.faults]]
kind = "logger.overrun"
rate = 0.03
""")
    out = tmp_path / "runs"
    r = run_collect("--positions", "2", "--cycles", "5", "--protocol", str(small), "--rig", str(rig),
                    "--out", str(out), "--seed", "2")
    assert r.returncode == 0, r.stderr
    run = only_run(out)
    recs = check_complete(run, 2, 5)
    events = chain_ok(run / "events.jsonl")
    fired = [f for e in events if e["kind"] == "faults_injected" for f in e["data"]["fired"]]
    code = {"arm.protective_stop": "PROTECTIVE_STOP", "camera.timeout": "TIMEOUT",
            "camera.black_frame": "BLACK_FRAME", "logger.overrun": "OVERRUN"}
    faults = [e["data"]["code"] for e in events if e["kind"] == "fault"]
    assert len(fired) >= 3  # the rates give several faults in this run
    for kind, c in code.items():
        assert faults.count(c) == sum(f["kind"] == kind for f in fired), kind
    # A step that ran out of retries left an invalid cycle that says so; overruns flag their cycle.
    failed = [e for e in events if e["kind"] == "cycle_failed"]
    flagged = [x for rec in recs for x in rec["invalid_reasons"] if x.startswith("step_failed:")]
    assert len(failed) == len(flagged)
    overruns = sum(f["kind"] == "logger.overrun" for f in fired)
    assert sum("logger_overrun" in rec["invalid_reasons"] for rec in recs) <= overruns
    if overruns:
        assert any("logger_overrun" in rec["invalid_reasons"] for rec in recs)


def test_bad_protocol_and_rig_files_exit_2_naming_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[hold]\nduration_s = 0.1\n[fill]\ntarget = 5\n")
    r = run_collect("--protocol", str(bad), "--out", str(tmp_path / "runs"))
    assert r.returncode == 2
    assert "hold.duration_s" in r.stderr and "fill.target: unknown key" in r.stderr
    rig = tmp_path / "rig.toml"
    rig.write_text('backend = "sim"\n[description.box]\nlength_m = -1\n')
    r = run_collect("--rig", str(rig), "--out", str(tmp_path / "runs"))
    assert r.returncode == 2 and "description.box.length_m" in r.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_resume_refuses_a_different_protocol_unless_forced(tmp_path, small):
    out = tmp_path / "runs"
    r = run_collect("--positions", "1", "--cycles", "1", "--protocol", str(small), "--out", str(out))
    assert r.returncode == 0, r.stderr
    run = only_run(out)
    other = tmp_path / "other.toml"
    other.write_text(SMALL_PROTOCOL.replace("target_kg = 1.0", "target_kg = 1.5"))
    r = run_collect("--resume", str(run), "--protocol", str(other), "--positions", "1", "--cycles", "1")
    assert r.returncode == 2 and "protocol.fill.target_kg" in r.stderr and "--force" in r.stderr


def test_dry_run_prints_the_plan_and_moves_nothing(tmp_path):
    r = run_collect("--dry-run", "--positions", "9", "--out", str(tmp_path / "runs"))
    assert r.returncode == 0, r.stderr
    assert "all poses OK" in r.stdout and "0.300, 0.188" in r.stdout  # the plan is the dry run's result
    assert not (tmp_path / "runs").exists()
    rig = tmp_path / "far.toml"
    rig.write_text('backend = "sim"\n[description.box]\norigin_xyz_m = [1.6, -0.2, 0.25]\n')
    r = run_collect("--dry-run", "--rig", str(rig))
    assert r.returncode == 2 and "dump point" in r.stderr


def test_a_lab_rig_takes_one_worker(tmp_path):
    from pathlib import Path

    lab = Path(__file__).resolve().parents[2] / "rigs" / "lab.toml"
    r = run_collect("--rig", str(lab), "--workers", "2", "--out", str(tmp_path / "runs"))
    assert r.returncode == 2 and "--workers" in r.stderr and "lab rig" in r.stderr


def test_a_lab_rig_runs_on_the_local_executor_only(tmp_path):
    from pathlib import Path

    lab = Path(__file__).resolve().parents[2] / "rigs" / "lab.toml"
    r = run_collect("--rig", str(lab), "--executor", "ray", "--out", str(tmp_path / "runs"))
    assert r.returncode == 2 and "--executor ray" in r.stderr and "lab rig" in r.stderr
    assert not (tmp_path / "runs").exists()


def test_resuming_a_lab_run_keeps_to_one_local_worker(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    manifest = {"format_version": 1, "rig": {"backend": "lab"}, "protocol": {}, "status": "failed"}
    (run / "manifest.json").write_text(json.dumps(manifest))
    for extra, word in ((("--workers", "2"), "--workers"), (("--executor", "ray"), "--executor ray")):
        r = run_collect("--resume", str(run), *extra)
        assert r.returncode == 2 and word in r.stderr and "lab rig" in r.stderr
    assert json.loads((run / "manifest.json").read_text()) == manifest  # refused before the run was touched
