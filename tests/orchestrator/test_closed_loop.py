"""Closed-loop collection end to end (protocol `[planner]`): `collect` asks the policy before every dump, records
each decision, and the run is an ordinary run: its index holds the documented columns, `audit` reads it, and a
run killed with SIGKILL resumes with the same policy and every committed cycle's decision in its record."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from tests.orchestrator.runcheck import (SMALL_PROTOCOL, chain_ok, commits_so_far, committed, kill_group, only_run,
                                         run_collect, start_collect, wait_for)
from tests.orchestrator.test_collect import documented_index_columns

DOC = Path(__file__).parents[2] / "docs" / "run-format.md"


def protocol(tmp_path: Path, policy: str) -> Path:
    f = tmp_path / f"{policy}.toml"
    f.write_text(SMALL_PROTOCOL + f'[planner]\npolicy = "{policy}"\n')
    return f


def closed_loop_columns(positions: int) -> set[str]:
    """The columns docs/run-format.md's "Closed-loop cycles" table lists, `planner_score_1` … expanded to the run's
    positions."""
    section = DOC.read_text().split("## Closed-loop cycles\n", 1)[1].split("\n## ", 1)[0]
    cols: set[str] = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            names = re.findall(r"`([a-z0-9_]+)`", line.split("|")[1])
            if "…" in line.split("|")[1]:
                names = [f"planner_score_{k}" for k in range(1, positions + 1)]
            cols.update(names)
    return cols


def check_decisions(run: Path, policy: str, positions: int) -> list[dict]:
    recs = committed(run)
    for r in recs:
        d = r["planner"]
        assert d["policy"] == policy and d["choice"] == r["position_id"]
        assert [c["position_id"] for c in d["candidates"]] == list(range(1, positions + 1))
        assert r["wall_s"]["plan"] >= 0
    return recs


@pytest.fixture(scope="module")
def lever_run(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("closed")
    out = tmp / "runs"
    r = run_collect("--positions", "9", "--cycles", "1", "--protocol", str(protocol(tmp, "lever")), "--out", str(out))
    assert r.returncode == 0, r.stderr
    return only_run(out)


def test_every_cycle_records_the_lever_decision(lever_run):
    recs = check_decisions(lever_run, "lever", 9)
    assert len(recs) == 9  # the run's size: 9 positions × 1 cycle, as a total
    for r in recs:
        d = r["planner"]
        if r["dump_index"] == 1:
            assert d["state"]["mass_kg"] == 0 and d["choice"] == 5  # the empty box: the centre
        else:  # the state is the previous dump's measured loads
            prev = next(p for p in recs if p["fill_id"] == r["fill_id"] and p["dump_index"] == r["dump_index"] - 1)
            assert d["state"]["mass_kg"] == pytest.approx(prev["box_mass_after_kg"], abs=1e-6)
        best = min(d["candidates"], key=lambda c: (c["score"], c["position_id"]))
        assert best["position_id"] == d["choice"]
    manifest = json.loads((lever_run / "manifest.json").read_text())
    assert manifest["protocol"]["planner"]["policy"] == "lever"


def test_the_index_holds_the_documented_columns(lever_run):
    frame = pd.read_parquet(lever_run / "cycles.parquet")
    want = documented_index_columns() | closed_loop_columns(9)
    assert set(frame.columns) == want, (sorted(set(frame.columns) - want), sorted(want - set(frame.columns)))
    recs = {r["cycle_id"]: r for r in committed(lever_run)}
    for row in frame.itertuples():
        d = recs[row.cycle_id]["planner"]
        assert row.planner_choice == row.position_id == d["choice"] and row.planner_policy == "lever"
        assert row.planner_score == getattr(row, f"planner_score_{row.position_id}")


def test_audit_reads_a_closed_loop_run_without_defects(lever_run, tmp_path):
    from orchestrator.audit.findings import DEFECT
    from orchestrator.audit.runner import audit_run

    a = audit_run(lever_run)
    assert not a.findings.of(DEFECT), a.findings.of(DEFECT)
    # The audit holds each record to the protocol's policy: a decision that names another policy is a defect.
    run = tmp_path / lever_run.name
    shutil.copytree(lever_run, run)
    rec_path = sorted((run / "cycles").glob("*/cycle.json"))[0]
    rec = json.loads(rec_path.read_text())
    rec["planner"]["policy"] = "random"
    rec_path.write_text(json.dumps(rec))
    assert "cycles.planner" in {x.check for x in audit_run(run).findings.of(DEFECT)}


def test_a_closed_loop_run_resumes_after_kill_9_with_its_policy(tmp_path):
    out = tmp_path / "runs"
    args = ("--positions", "3", "--cycles", "3", "--protocol", str(protocol(tmp_path, "random")), "--out", str(out))
    proc = start_collect(*args)
    wait_for(lambda: commits_so_far(out) >= 2)
    kill_group(proc)
    run = only_run(out)
    before = {r["cycle_id"]: r["planner"] for r in committed(run)}
    assert 2 <= len(before) < 9
    # Another policy on resume is a different protocol: refused, the run untouched.
    r = run_collect("--resume", str(run), "--protocol", str(protocol(tmp_path, "lever")))
    assert r.returncode == 2 and "protocol.planner.policy" in r.stderr
    r = run_collect("--resume", str(run))
    assert r.returncode == 0, r.stderr
    recs = check_decisions(run, "random", 3)
    assert len(recs) == 9  # the total, whatever positions the policy drew
    after = {r["cycle_id"]: r["planner"] for r in recs}
    assert all(after[c] == d for c, d in before.items())  # what was committed before the kill is unchanged
    assert {r["session"] for r in recs} == {1, 2}
    events = chain_ok(run / "events.jsonl")
    commits = {e["cycle"] for e in events if e["kind"] == "cycle_committed"}
    assert commits == set(after)  # every committed cycle, and each carries its decision
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["protocol"]["planner"]["policy"] == "random"


def test_a_replacement_worker_of_a_closed_loop_run_owes_the_rest_of_its_total():
    from orchestrator.cli import Workforce
    from orchestrator.workplan import WorkPlan

    plan = WorkPlan(worker=1, session=1, round=1, seed=5, quota={1: 3, 2: 3, 3: 2})
    commits = [{"worker": 1, "position_id": pid, "cycle_id": f"c{i}"} for i, pid in enumerate((3, 3, 3, 1))]
    closed = Workforce([plan], 1, 0, closed_loop=True)
    for r in commits:  # the policy chose position 3 three times, more than its per-position share of 2
        closed.on_commit(r)
    assert closed.owed(1) == {1: 4}
    assert sum(closed.replacement(1).quota.values()) == 4  # 8 owed, 4 done: never more than the total
    plain = Workforce([plan], 1, 0)
    for r in commits:
        plain.on_commit(r)
    assert plain.owed(1) == {1: 2, 2: 3}  # an ordinary run owes per position


def test_the_dry_run_of_a_closed_loop_protocol_states_its_total_and_policy(tmp_path):
    r = run_collect("--dry-run", "--positions", "4", "--cycles", "5", "--protocol", str(protocol(tmp_path, "random")))
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert "closed loop: 20 cycles in all, each dump's position chosen by the random policy" in text
    assert "schedule" not in text



def test_a_run_whose_model_has_moved_is_audited_but_not_resumed(lever_run, tmp_path):
    from orchestrator.audit.runner import audit_run

    run = tmp_path / lever_run.name
    shutil.copytree(lever_run, run)
    man = json.loads((run / "manifest.json").read_text())
    man["protocol"]["planner"].update(policy="model", model=str(tmp_path / "gone"))
    (run / "manifest.json").write_text(json.dumps(man))
    events = (run / "events.jsonl").read_bytes()
    a = audit_run(run)
    assert a.protocol.planner.model == str(tmp_path / "gone")  # the run's own protocol, not the default
    assert "protocol" not in {x.check.split(".")[0] for x in a.findings.of("defect")}
    r = run_collect("--resume", str(run))
    assert r.returncode == 2 and "cannot resume" in r.stderr and "planner.model" in r.stderr, r.stderr
    assert (run / "events.jsonl").read_bytes() == events  # refused before the run was touched


# --- the model policy's fused state across a kill -9 ------------------------------------------------------------
from tests.models.conftest import tiny_model  # noqa: E402,F401  (the session's tiny model, a fixture)


def fused_chain_ok(recs: list[dict], landing: dict, cal) -> None:
    """Each fused state follows from the records alone: the tare at a fill's first dump; else the previous
    record's fused state moved by the dump it chose (`prior`), then updated with what the networks said."""
    from models.state_filter import TARE, Belief, predict, update

    by = {(r["fill_id"], r["dump_index"]): r for r in recs}
    for r in recs:
        s = r["planner"]["state"]
        assert s["source"] == "fused"
        if r["dump_index"] == 1:
            assert s["prior"] is None and s["mass_kg"] == 0 and s["cog_m"] is None
            assert Belief.from_record(s) == TARE
            continue
        prev = by[(r["fill_id"], r["dump_index"] - 1)]["planner"]
        prior = predict(Belief.from_record(prev["state"]), landing[prev["choice"]], cal)
        assert s["prior"]["mass_kg"] == pytest.approx(prior.mass_kg, abs=1e-8)
        assert s["prior"]["cog_m"] == pytest.approx(prior.cog_m, abs=1e-8)
        want = prior if s["images"] is None else update(prior, s["images"]["mass_kg"], s["images"]["cog_m"], cal)
        assert s["mass_kg"] == pytest.approx(want.mass_kg, abs=1e-8)
        assert s["cog_m"] == pytest.approx(want.cog_m, abs=1e-8)


def test_a_fused_state_run_resumes_after_kill_9_from_its_records(tiny_model, tmp_path):  # noqa: F811
    from models.model import load_model
    from models.plan import grid_candidates
    from models.state_filter import load_calibration
    from drivers.description import DumpGrid
    from tests.models.test_policy import calibration_file

    cal_path = calibration_file(tmp_path / "cal.json")
    proto = tmp_path / "fused.toml"
    proto.write_text(SMALL_PROTOCOL + f'[planner]\npolicy = "model"\nmodel = "{tiny_model}"\nstate = "fused"\n'
                                      f'state_calibration = "{cal_path}"\n')
    out = tmp_path / "runs"
    proc = start_collect("--positions", "2", "--cycles", "5", "--protocol", str(proto), "--out", str(out))
    wait_for(lambda: commits_so_far(out) >= 3, timeout=300)
    kill_group(proc)
    run = only_run(out)
    before = {r["cycle_id"]: r["planner"] for r in committed(run)}
    assert 3 <= len(before) < 10
    r = run_collect("--resume", str(run))
    assert r.returncode == 0, r.stderr
    recs = check_decisions(run, "model", 2)
    assert len(recs) == 10 and {r["session"] for r in recs} == {1, 2}
    assert all({c: r["planner"] for c, r in ((r["cycle_id"], r) for r in recs)}[c] == d for c, d in before.items())
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["protocol"]["planner"]["state"] == "fused"
    grid = DumpGrid.model_validate(manifest["rig"]["description"]["grid"])
    xy, _, ids = grid_candidates(load_model(tiny_model), grid)
    fused_chain_ok(recs, {p: tuple(v) for p, v in zip(ids, xy)}, load_calibration(cal_path))
    # the resumed session started a fill of its own: its filter began at a tare, not where the killed one was
    first_of_session_2 = min((r for r in recs if r["session"] == 2), key=lambda r: r["index"])
    assert first_of_session_2["dump_index"] == 1 and first_of_session_2["planner"]["state"]["prior"] is None
