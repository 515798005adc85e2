"""audit: a clean run is clean; each kind of damage is found with its place and expected vs found; repair is safe.

Runs come from tests/orchestrator/runfactory.py (through the real RunWriter); each test damages its own copy.
"""

import hashlib
import json
import os
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from orchestrator.audit import audit_main
from orchestrator.audit.runner import audit_run
from orchestrator.audit.findings import DEFECT, WARNING
from orchestrator.audit.repair import repair_run
from orchestrator.runformat.layout import RunLayout
from orchestrator.runformat.loads import decode as decode_loads
from orchestrator.synthetic import RunSpec, make_resumed_run, make_run


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("pristine")
    return {"run": make_run(base), "crashed": make_run(base, RunSpec(finish=False, run_id="run-crashed")),
            "resumed": make_resumed_run(base)}


@pytest.fixture
def run(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine["run"], tmp_path / "run-test"))


@pytest.fixture
def crashed(pristine, tmp_path) -> Path:
    root = Path(shutil.copytree(pristine["crashed"], tmp_path / "run-crashed"))
    age(root)
    return root


def age(root: Path, seconds: float = 600.0) -> None:
    """Make the run look as if its writer stopped `seconds` ago (repair keeps off runs that may be live)."""
    t = (root / "events.jsonl").stat().st_mtime - seconds
    os.utime(root / "events.jsonl", (t, t))


def defects(a, check=None):
    return [f for f in a.findings.items if f.severity == DEFECT and (check is None or f.check == check)]


def records(root: Path) -> list[dict]:
    return sorted(RunLayout(root).iter_records(), key=lambda r: r["index"])


def edit_record(root: Path, cycle_id: str, change) -> dict:
    path = root / "cycles" / cycle_id / "cycle.json"
    rec = json.loads(path.read_text())
    change(rec)
    path.write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
    return rec


def tree_digest(root: Path) -> dict[str, str]:
    """Every file's hash but the writer lock's (who holds it is not run data; every writer rewrites it)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "writer.lock"}


# --- clean runs -----------------------------------------------------------------------------------------------
def test_clean_run_audits_clean_with_its_invalid_cycles_kept(run, capsys):
    assert audit_main([str(run)]) == 0
    a = audit_run(run)
    assert not defects(a) and not a.findings.of(WARNING)
    assert a.stats["counts"]["invalid"] == 2  # a black image and an unstable window: kept, with reasons
    assert a.stats["counts"]["by_reason"] == {"image_black:long_side": 1, "unstable_after": 1}
    assert "clean" in capsys.readouterr().out


def test_audit_dot_inside_the_run_compares_the_run_id_with_the_directory_name(run, monkeypatch):
    monkeypatch.chdir(run)
    assert not audit_run(Path(".")).findings.of(WARNING)  # was "(expected , found run-test)": "."'s name is ""
    renamed = run.rename(run.with_name("renamed"))
    monkeypatch.chdir(renamed)
    (w,) = audit_run(Path(".")).findings.of(WARNING)
    assert w.check == "manifest.run_id" and (w.expected, w.found) == ("renamed", "run-test")


def test_resumed_run_with_quarantine_and_aborted_cycle_audits_clean(pristine):
    root = pristine["resumed"]
    a = audit_run(root)
    assert not defects(a), [f.text() for f in defects(a)]
    assert len(a.manifest["sessions"]) == 2 and a.stats["counts"]["quarantined"] == 1
    kinds = [e["kind"] for e in a.events.events]
    assert "cycle_aborted" in kinds and "quarantined" in kinds


def test_statistics_follow_the_paper(run):
    a = audit_run(run)
    bm = a.stats["bucket_mass"]
    masses = [r["bucket_mass_kg"] for r in records(run) if r["valid"]]
    assert bm["n"] == len(masses) and bm["mean_kg"] == pytest.approx(np.mean(masses))
    assert bm["sse"] >= 0 and bm["rmse"] >= 0
    firsts = [r["cog_after_m"] for r in records(run) if r["valid"] and r["dump_index"] == 1 and r["position_id"] == 1]
    pos = a.stats["realised_positions"]["1"]
    np.testing.assert_allclose(pos["xy_m"], np.mean(firsts, axis=0))  # Eq. 2
    assert pos["n"] == len(firsts)
    sim = a.stats["sim"]
    assert sim["box_mass_kg"]["max_abs"] < 0.01  # the synthetic cells have ±0.4 % gain error
    assert a.stats["mass_balance"]["checked"] >= 3


# --- the must-show defects ------------------------------------------------------------------------------------
def test_an_edited_event_line_breaks_the_chain_at_the_next_line(run):
    path = run / "events.jsonl"
    lines = path.read_bytes().split(b"\n")
    k = next(i for i, x in enumerate(lines) if b'"kind":"transition"' in x and i > 5)
    event = json.loads(lines[k])
    event["state"] = "hold"  # a plausible edit, still valid JSON
    lines[k] = json.dumps(event, sort_keys=True, separators=(",", ":")).encode()
    path.write_bytes(b"\n".join(lines))
    assert audit_main([str(run)]) == 1
    (chain,) = [f for f in defects(audit_run(run), "events.chain")]
    assert chain.where == f"events.jsonl:{k + 2}"
    assert f"line {k + 1} was edited" in chain.message
    assert chain.expected == hashlib.sha256(lines[k]).hexdigest()[:16] + "…"
    assert chain.found != chain.expected


def test_a_removed_event_line_is_found_by_chain_and_sequence(run):
    path = run / "events.jsonl"
    lines = path.read_bytes().split(b"\n")
    del lines[10]
    path.write_bytes(b"\n".join(lines))
    a = audit_run(run)
    assert defects(a, "events.chain")[0].where == "events.jsonl:11"
    (seq,) = defects(a, "events.seq")
    assert seq.where == "events.jsonl:11" and "1 line(s) missing" in seq.message and seq.expected == "10"


def test_a_deleted_image_is_named_with_its_listing(run):
    cid = records(run)[5]["cycle_id"]
    (run / "cycles" / cid / "after_short_side.png").unlink()
    assert audit_main([str(run)]) == 1
    (f,) = defects(audit_run(run), "cycles.images")
    assert f.where == f"cycles/{cid}/after_short_side.png" and f.cycle == cid
    assert "missing (listed in cycle.json images[" in f.message and "view short_side, phase after" in f.message


def test_a_truncated_index_is_unreadable_and_the_records_are_not(run):
    path = run / "cycles.parquet"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert audit_main([str(run)]) == 1
    (f,) = defects(audit_run(run), "index.unreadable")
    assert f.where == "cycles.parquet" and f.expected == "a Parquet index of 16 cycles"
    assert f.found == f"{len(data) // 2} bytes that do not parse"


def test_an_index_that_lags_or_disagrees_is_found_row_by_row(run):
    frame = pd.read_parquet(run / "cycles.parquet")
    frame.loc[3, "bucket_mass_kg"] = 0.999
    frame.drop(index=7).to_parquet(run / "cycles.parquet", index=False)
    a = audit_run(run)
    (values,) = defects(a, "index.values")
    assert values.where == "cycles.parquet row 3" and "bucket_mass_kg" in values.message and values.found == "0.999"
    (rows,) = defects(a, "index.rows")
    assert "lacks 1 committed cycle(s)" in rows.message and records(run)[7]["cycle_id"] in rows.message


def test_a_copied_cycle_directory_is_a_duplicated_cycle_id(run):
    cid = records(run)[4]["cycle_id"]
    shutil.copytree(run / "cycles" / cid, run / "cycles" / "c-copy")
    assert audit_main([str(run)]) == 1
    a = audit_run(run)
    ids = defects(a, "cycles.id")
    dup = [f for f in ids if "duplicate cycle id" in f.message]
    assert len(dup) == 1 and dup[0].where == "cycles/c-copy/cycle.json" and f"cycles/{cid}" in dup[0].message
    assert any(f.message.startswith("cycle_id differs from the directory's name") for f in ids)
    assert defects(a, "cycles.index")[0].where == "cycles/c-copy/cycle.json"


def test_an_edited_cycle_id_is_a_duplicated_cycle_id(run):
    recs = records(run)
    edit_record(run, recs[6]["cycle_id"], lambda r: r.update(cycle_id=recs[2]["cycle_id"]))
    a = audit_run(run)
    dup = [f for f in defects(a, "cycles.id") if "duplicate" in f.message]
    assert dup[0].where == f"cycles/{recs[6]['cycle_id']}/cycle.json" and dup[0].found == repr(recs[2]["cycle_id"])


def test_a_hand_edited_bucket_mass_is_caught_by_its_own_arithmetic_and_the_fill_balance(run):
    r = records(run)[1]
    edit_record(run, r["cycle_id"], lambda x: x.update(bucket_mass_kg=x["bucket_mass_kg"] + 0.1))
    assert audit_main([str(run)]) == 1
    a = audit_run(run)
    (m,) = defects(a, "cycles.masses")
    assert m.where == f"cycles/{r['cycle_id']}/cycle.json"
    assert m.message == "bucket_mass_kg is not box_mass_after_kg − box_mass_before_kg"
    assert m.expected == f"{r['box_mass_after_kg'] - r['box_mass_before_kg']:.4f} kg"
    assert m.found == f"{r['bucket_mass_kg'] + 0.1:.4f} kg"
    (fill,) = defects(a, "mass.fill")
    assert fill.where == f"fill {r['fill_id']}" and fill.found.startswith("a difference of -10")
    assert defects(a, "index.values")  # the index still has the original


def test_a_consistent_forgery_of_a_reading_is_caught_by_the_raw_samples(run):
    """Scale one cycle's after reading with all the numbers derived from it: only the raw samples, the next
    cycle's before reading and the simulator's truth still tell."""
    r = records(run)[9]
    box = (0.40, 0.25)

    def forge(x):
        x["loads_after_kg"] = [v * 1.10 for v in x["loads_after_kg"]]
        x["box_mass_after_kg"] = sum(x["loads_after_kg"])
        x["bucket_mass_kg"] = x["box_mass_after_kg"] - x["box_mass_before_kg"]
        m1, m2, m3, m4 = x["loads_after_kg"]
        total = x["box_mass_after_kg"]
        x["cog_after_m"] = [box[0] * (m2 + m3) / total, box[1] * (m3 + m4) / total]

    edit_record(run, r["cycle_id"], forge)
    a = audit_run(run)
    assert not defects(a, "cycles.masses")
    (w,) = defects(a, "cycles.windows")
    assert w.where == f"cycles/{r['cycle_id']}/cycle.json" and "loads_after_kg is not the mean" in w.message
    assert [f.cycle for f in a.findings.items if f.check == "mass.gap"] == [records(run)[10]["cycle_id"]]
    assert defects(a, "sim.mass")


def test_a_crashed_run_has_no_stop_record(crashed):
    assert audit_main([str(crashed)]) == 1
    a = audit_run(crashed)
    (stop,) = defects(a, "run.stop")
    assert stop.where == "events.jsonl"
    assert stop.message.startswith("no run_stopped after session 1 started (line 2): the run crashed")
    assert "manifest status 'running'" in stop.found
    assert defects(a, "index.rows")  # the index is rewritten every 50 commits: it lags


# --- more damage, each with its place ---------------------------------------------------------------------------
def _short_hold(root, r):
    edit_record(root, r["cycle_id"], lambda x: x["timings_s"].update(hold=0.3))
    return "cycles.timing", f"cycles/{r['cycle_id']}/cycle.json"


def _overload(root, r):
    p = root / "cycles" / r["cycle_id"] / "loads.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["overload"][100:140, 2] = True
    with open(p, "wb") as fh:
        np.savez(fh, **arrays)
    return "cycles.validity", f"cycles/{r['cycle_id']}/cycle.json"


def _unstable_window(root, r):
    p = root / "cycles" / r["cycle_id"] / "loads.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    lo, hi = r["stable_windows_s"]["after"]
    t = decode_loads(arrays).time_s
    sel = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    ramp = np.round(np.linspace(-40, 40, int(sel.sum())))  # ±10 g in codes of 0.25 g
    ramp = (ramp - ramp.mean()).astype(np.int64)[:, None]  # same mean, but the box was still moving
    arrays["codes"][sel] = (arrays["codes"][sel].astype(np.int64) + ramp).astype(np.uint16)
    with open(p, "wb") as fh:
        np.savez(fh, **arrays)
    return "cycles.stability", f"cycles/{r['cycle_id']}/loads.npz"


def _deleted_cycle(root, r):
    shutil.rmtree(root / "cycles" / r["cycle_id"])
    return "events.cycles", "events.jsonl:"


def _truth_edit(root, r):
    edit_record(root, r["cycle_id"], lambda x: x["sim_truth"].update(box_mass_after_kg=x["box_mass_after_kg"] + 0.2))
    return "sim.mass", f"cycles/{r['cycle_id']}/cycle.json"


def _commanded(root, r):
    edit_record(root, r["cycle_id"], lambda x: x.update(commanded_xy_m=[0.3, 0.2]))
    return "cycles.protocol", f"cycles/{r['cycle_id']}/cycle.json"


def _unflagged_zero_drift(root, r):
    fill = r["fill_id"]
    for x in records(root):
        if x["fill_id"] == fill:
            def shift(y):
                y["zero_kg"] = [z + 0.06 for z in y["zero_kg"]]
            edit_record(root, x["cycle_id"], shift)
    return "quality.zero_drift", f"fill {fill}"


def _valid_flag_in_log(root, r):
    edit_record(root, r["cycle_id"], lambda x: x.update(valid=False, invalid_reasons=["hold_short"]))
    return "events.cycles", "events.jsonl:"


def _manifest_status(root, r):
    man = json.loads((root / "manifest.json").read_text())
    man["status"] = "failed"
    (root / "manifest.json").write_text(json.dumps(man))
    return "run.status", "manifest.json"


def _torn_log(root, r):
    with open(root / "events.jsonl", "ab") as fh:
        fh.write(b'{"seq": 999, "kind": "tra')
    return "events.torn", "events.jsonl:"


@pytest.mark.parametrize("damage", [_short_hold, _overload, _unstable_window, _deleted_cycle, _truth_edit,
                                    _commanded, _unflagged_zero_drift, _valid_flag_in_log, _manifest_status,
                                    _torn_log])
def test_each_damage_is_a_defect_at_its_place(run, damage):
    r = records(run)[9]  # a valid cycle (second fill at position 1)
    assert r["valid"] and r["dump_index"] > 1
    check, where = damage(run, r)
    a = audit_run(run)
    found = defects(a, check)
    assert found, [f.text() for f in defects(a)]
    assert any(f.where.startswith(where) for f in found), [f.text() for f in found]
    assert a.exit_code == 1


def test_a_deleted_cycle_leaves_gaps_in_index_and_fill(run):
    r = records(run)[9]
    shutil.rmtree(run / "cycles" / r["cycle_id"])
    a = audit_run(run)
    (gap,) = defects(a, "cycles.index")
    assert gap.found == f"missing {r['index']}"
    assert any(f.where == f"fill {r['fill_id']}" and f"missing {r['dump_index']}" in f.found
               for f in defects(a, "cycles.fills"))


def test_a_corrupt_image_outside_the_sample_needs_all_images(run):
    r = records(run)[7]
    p = run / "cycles" / r["cycle_id"] / "after_long_side.png"
    data = bytearray(p.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 16] = bytes(16)  # framing intact, pixel data broken
    p.write_bytes(bytes(data))
    sampled = audit_run(run, decode_sample=2)
    assert not defects(sampled, "cycles.images") and sampled.stats["images"]["cycles_decoded"] == 2
    full = audit_run(run, all_images=True)
    (f,) = defects(full, "cycles.images")
    assert f.where == f"cycles/{r['cycle_id']}/after_long_side.png" and "does not decode" in f.message
    assert full.stats["images"]["cycles_decoded"] == 16


def test_parallel_and_serial_scans_agree(run):
    (run / "cycles" / records(run)[3]["cycle_id"] / "loads.npz").unlink()
    serial = audit_run(run, workers=1)
    parallel = audit_run(run, workers=2)
    assert [f.text() for f in serial.findings.items] == [f.text() for f in parallel.findings.items]


# --- unreadable and usage ----------------------------------------------------------------------------------------
def test_unreadable_runs_and_usage_errors_exit_2(run, tmp_path, capsys):
    assert audit_main([str(tmp_path / "nowhere")]) == 2
    (tmp_path / "empty").mkdir()
    assert audit_main([str(tmp_path / "empty")]) == 2
    man = json.loads((run / "manifest.json").read_text())
    (run / "manifest.json").write_text(json.dumps(dict(man, format_version=3)))
    assert audit_main([str(run)]) == 2
    assert "format_version 3" in capsys.readouterr().out
    (run / "manifest.json").write_text("{not json")
    assert audit_main([str(run), "--json"]) == 2
    doc = json.loads(capsys.readouterr().out)
    assert doc["exit"] == 2 and "not valid JSON" in doc["runs"][0]["unreadable"]
    assert audit_main([]) == 2
    assert audit_main([str(run), "--no-such-flag"]) == 2


def test_the_worst_run_decides_the_exit_code(pristine, crashed):
    assert audit_main([str(pristine["run"]), str(crashed)]) == 1


def test_runs_sharing_cycles_are_a_defect(pristine, tmp_path):
    copy = shutil.copytree(pristine["run"], tmp_path / "run-copy")
    assert audit_main([str(pristine["run"]), str(copy)]) == 1


# --- output ---------------------------------------------------------------------------------------------------
def test_json_lists_every_finding_with_its_place(run, capsys):
    cid = records(run)[0]["cycle_id"]
    (run / "cycles" / cid / "before_long_side.png").unlink()
    assert audit_main([str(run), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    (r,) = doc["runs"]
    assert r["exit"] == 1 and r["counts"]["defect"] >= 1 and r["stats"]["counts"]["cycles"] == 16
    f = next(x for x in r["findings"] if x["check"] == "cycles.images")
    assert f == {"check": "cycles.images", "severity": "defect", "where": f"cycles/{cid}/before_long_side.png",
                 "message": f["message"], "cycle": cid}


def test_report_is_an_offline_page_with_plots(run, tmp_path):
    out = tmp_path / "report"
    assert audit_main([str(run), "--report", str(out)]) == 0
    page = (out / "run-test" / "index.html").read_text()
    for name in ("bucket_mass.png", "positions.png", "load_traces.png", "validity.png", "sim_errors.png"):
        assert f"src='{name}'" in page
        img = cv2.imread(str(out / "run-test" / name))
        assert img is not None and img.shape[0] > 100
    assert "http" not in page and "<script" not in page
    assert "run-test/index.html" in (out / "index.html").read_text()


# --- repair -------------------------------------------------------------------------------------------------
def test_repair_fixes_what_it_can_never_deletes_and_is_idempotent(crashed, capsys):
    recs = records(crashed)
    victim = recs[10]["cycle_id"]
    (crashed / "cycles" / victim / "after_long_side.png").unlink()
    (crashed / "cycles" / ".tmp-cpartial").mkdir()
    (crashed / "cycles" / ".tmp-cpartial" / "loads.npz").write_bytes(b"PK")
    data = (crashed / "cycles.parquet").read_bytes()
    (crashed / "cycles.parquet").write_bytes(data[:10])
    with open(crashed / "events.jsonl", "ab") as fh:
        fh.write(b'{"seq": 1')
    age(crashed)
    old = tree_digest(crashed)
    old_log = (crashed / "events.jsonl").read_bytes()
    assert audit_run(crashed).exit_code == 1

    assert audit_main(["--repair", str(crashed)]) == 0
    said = capsys.readouterr().out
    for words in ("cut the torn last line", "moved the partial cycles/.tmp-cpartial", f"moved cycles/{victim}",
                  "rebuilt cycles.parquet from the records: 15 cycles", "logged run_stopped: failed",
                  "set the manifest status from 'running' to 'failed'"):
        assert words in said, said
    new = tree_digest(crashed)
    assert set(old.values()) - set(new.values()) <= {old["cycles.parquet"], old["events.jsonl"],
                                                     old["manifest.json"]}
    kept = [p for p in (crashed / "quarantine").iterdir() if p.name.startswith("cycles.parquet")]
    assert kept and kept[0].read_bytes() == data[:10]
    log = (crashed / "events.jsonl").read_bytes()
    assert log.startswith(old_log[: old_log.rfind(b"\n") + 1])
    assert any(p.read_bytes() == b'{"seq": 1' for p in (crashed / "quarantine").iterdir() if p.is_file())
    assert (crashed / "quarantine").joinpath(next(p.name for p in (crashed / "quarantine").iterdir()
                                                  if p.name.startswith(victim)), "loads.npz").exists()
    after = audit_run(crashed)
    assert after.exit_code == 0, [f.text() for f in defects(after)]
    assert after.manifest["status"] == "failed"

    snapshot = tree_digest(crashed)
    assert audit_main(["--repair", str(crashed)]) == 0
    assert "nothing to repair" in capsys.readouterr().out
    assert tree_digest(crashed) == snapshot


def test_repair_leaves_evidence_alone_and_says_so(run):
    r = records(run)[1]
    edit_record(run, r["cycle_id"], lambda x: x.update(bucket_mass_kg=x["bucket_mass_kg"] + 0.1))
    a = repair_run(run)
    assert a.exit_code == 1 and defects(a, "cycles.masses")
    assert (run / "cycles" / r["cycle_id"]).is_dir()
    (kept,) = (run / "quarantine").glob("cycles.parquet.replaced-*")  # the index still holds the original value
    assert pd.read_parquet(kept).set_index("cycle_id").loc[r["cycle_id"], "bucket_mass_kg"] == r["bucket_mass_kg"]
    assert any(x.startswith("left as found") and "cycles.masses" in x for x in a.repairs)


def test_repair_keeps_off_a_run_that_may_be_live(crashed):
    (crashed / "writer.lock").unlink()  # a run from before the lock: a recent log is the only sign of a writer
    before = tree_digest(crashed)
    a = repair_run(crashed, live_window_s=3600)
    assert a.repairs[0].startswith("nothing done: status is 'running'")
    assert tree_digest(crashed) == before


def test_repair_keeps_off_a_run_whose_writer_holds_the_lock_and_takes_a_free_one(crashed):
    from orchestrator.runlock import RunLock

    with RunLock.acquire(crashed, what="collect --resume"):
        before = tree_digest(crashed)
        a = repair_run(crashed)
        assert a.repairs[0].startswith("nothing done: ") and f"pid {os.getpid()}" in a.repairs[0]
        assert tree_digest(crashed) == before
    os.utime(crashed / "events.jsonl")  # a log changed just now does not matter once the lock is free
    a = repair_run(crashed, live_window_s=3600)
    assert a.exit_code == 0 and a.manifest["status"] != "running"


def test_repair_of_a_complete_run_with_a_lagging_index_only_rebuilds_it(run):
    pd.read_parquet(run / "cycles.parquet").head(3).to_parquet(run / "cycles.parquet", index=False)
    a = repair_run(run)
    assert a.repairs[0].startswith("kept the replaced cycles.parquet as quarantine/cycles.parquet.replaced-")
    assert a.repairs[1:] == ["rebuilt cycles.parquet from the records: 16 cycles (index.rows)"]
    (kept,) = (run / "quarantine").iterdir()
    assert len(pd.read_parquet(kept)) == 3
    assert a.exit_code == 0 and a.manifest["status"] == "complete"
    assert repair_run(run).repairs == ["nothing to repair"]


def test_outliers_are_one_warning_naming_the_extreme_cycles():
    from orchestrator.audit.model import RunAudit
    from orchestrator.audit.quality import check_outliers

    rng = np.random.default_rng(3)
    recs = [{"cycle_id": f"c{i}", "valid": True, "bucket_mass_kg": float(m), "dump_index": 1, "position_id": 1,
             "cog_after_m": [0.1 + float(rng.normal(0, 0.002)), 0.06 + float(rng.normal(0, 0.002))]}
            for i, m in enumerate(rng.normal(0.44, 0.07, 200))]
    recs[17]["bucket_mass_kg"] = 1.15
    recs[40]["cog_after_m"] = [0.16, 0.06]
    a = RunAudit(Path("run"))
    a.records = recs
    check_outliers(a)
    (mass,) = [f for f in a.findings.items if f.check == "mass.outlier"]
    assert mass.severity == WARNING and mass.cycle == "c17" and "c17 (1.1500 kg)" in mass.message
    (cog,) = [f for f in a.findings.items if f.check == "cog.outlier"]
    assert cog.where == "position 1" and cog.cycle == "c40"
    a = RunAudit(Path("run"))
    a.records = recs[:17] + recs[18:40] + recs[41:]
    check_outliers(a)
    assert not a.findings.items


def test_the_fast_npz_reader_reads_what_np_load_reads_and_refuses_damage(tmp_path):
    from orchestrator.runformat.npz import read_npz

    arrays = {"time_s": np.arange(7.0), "kg": np.ones((7, 4), np.float32) * 0.25, "overload": np.eye(7, 4, dtype=bool),
              "fortran": np.asfortranarray(np.arange(12.0).reshape(3, 4)), "scalar": np.float64(2.5)}
    with open(tmp_path / "a.npz", "wb") as fh:
        np.savez(fh, **arrays)
    got = read_npz(tmp_path / "a.npz")
    assert set(got) == set(arrays)
    for k, v in arrays.items():
        assert got[k].dtype == np.asarray(v).dtype
        np.testing.assert_array_equal(got[k], v)
    np.savez_compressed(tmp_path / "b.npz", **arrays)  # compressed: np.load reads it
    np.testing.assert_array_equal(read_npz(tmp_path / "b.npz")["kg"], arrays["kg"])
    data = bytearray((tmp_path / "a.npz").read_bytes())
    data[200] ^= 0xFF  # a flipped bit inside time_s: the CRC says so
    (tmp_path / "c.npz").write_bytes(bytes(data))
    with pytest.raises(Exception, match="CRC"):
        read_npz(tmp_path / "c.npz")


def test_a_corrupt_load_file_makes_the_cycle_incomplete(run):
    r = records(run)[4]
    p = run / "cycles" / r["cycle_id"] / "loads.npz"
    data = bytearray(p.read_bytes())
    data[len(data) // 3] ^= 0x01
    p.write_bytes(bytes(data))
    a = audit_run(run)
    (f,) = defects(a, "cycles.loads")
    assert f.where == f"cycles/{r['cycle_id']}/loads.npz" and f.message.startswith("unreadable")
    assert next(s for s in a.scans if s.name == r["cycle_id"]).incomplete == "loads.npz unreadable"


def test_workers_start_by_spawn_when_other_threads_run(run):
    import threading

    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        a = audit_run(run, workers=2)
    finally:
        stop.set()
        t.join()
    assert a.exit_code == 0 and len(a.scans) == 16


def test_monotonic_time_may_restart_only_where_a_new_writer_begins(pristine, tmp_path):
    def rewrite(root, change):
        """Rewrite the log with a changed event, re-chaining every line after it (a careful forger, or a reboot)."""
        path = root / "events.jsonl"
        events = [json.loads(x) for x in path.read_bytes().splitlines()]
        change(events)
        prev, out = "0" * 64, []
        for e in events:
            e["prev_sha256"] = prev
            line = json.dumps(e, sort_keys=True, separators=(",", ":")).encode()
            prev = hashlib.sha256(line).hexdigest()
            out.append(line)
        path.write_bytes(b"\n".join(out) + b"\n")
        manifest = json.loads((root / "manifest.json").read_text())
        if manifest.get("events_end"):  # a rewritten log carries its own end record, as a writer would leave it
            manifest["events_end"] = {"lines": len(out), "last_sha256": prev}
            (root / "manifest.json").write_text(json.dumps(manifest))

    resumed = Path(shutil.copytree(pristine["resumed"], tmp_path / "resumed"))
    events = [json.loads(x) for x in (resumed / "events.jsonl").read_bytes().splitlines()]
    first_of_resume = next(i for i, e in enumerate(events) if e["kind"] == "quarantined")

    def reboot(evs):  # the resuming process started after a reboot: its monotonic clock restarted
        for e in evs[first_of_resume:]:
            e["mono"] -= 1e6
    rewrite(resumed, reboot)
    assert not defects(audit_run(resumed))

    def back_in_time(evs):
        evs[first_of_resume + 3]["mono"] -= 1e6
    rewrite(resumed, back_in_time)
    (f,) = defects(audit_run(resumed), "events.mono")
    assert f.where == f"events.jsonl:{first_of_resume + 4}"


def test_terminal_output_prints_bracketed_values_verbatim(run, capsys):
    r = records(run)[9]
    edit_record(run, r["cycle_id"], lambda x: x.update(invalid_reasons=["[bold]x, y[/]"]))
    assert audit_main([str(run)]) == 1
    assert "['[bold]x, y[/]']" in capsys.readouterr().out


def test_the_fast_npz_reader_skips_members_not_asked_for(tmp_path):
    from orchestrator.runformat.npz import read_npz

    with open(tmp_path / "a.npz", "wb") as fh:
        np.savez(fh, time_s=np.arange(5.0), volts=np.zeros((5, 4), np.float32), kg=np.ones((5, 4), np.float32))
    got = read_npz(tmp_path / "a.npz", ("time_s", "kg"))
    assert set(got) == {"time_s", "kg"} and got["kg"].shape == (5, 4)


def test_an_edited_or_dropped_last_line_is_found_through_the_manifest(tmp_path):
    """The hash chain cannot cover the last line; the manifest's events_end (written at the stop) does."""
    import json as _json

    from orchestrator.audit import audit_main
    from orchestrator.synthetic import make_run

    run = make_run(tmp_path)
    assert audit_main([str(run)]) == 0
    events = run / "events.jsonl"
    lines = events.read_bytes().splitlines(keepends=True)
    last = _json.loads(lines[-1])
    last["data"]["cycles"] = 999
    events.write_bytes(b"".join(lines[:-1]) + (_json.dumps(last, sort_keys=True, separators=(",", ":")) + "\n").encode())
    assert audit_main([str(run), "--json"]) == 1
    events.write_bytes(b"".join(lines[:-1]))
    assert audit_main([str(run)]) == 1


def test_the_fast_npz_reader_inflates_format_2_files_and_refuses_damage(monkeypatch):
    """Format 2's loads.npz is deflated: the reader parses it itself (np.load costs more) and sees a damaged
    member."""
    from orchestrator.runformat.npz import read_npz
    from orchestrator.runformat.loads import to_npz

    arrays = {"codes": np.asfortranarray(np.arange(4000, dtype=np.uint16).reshape(1000, 4)),
              "zero_v": np.zeros(4), "rate_hz": np.float64(1000.0)}
    data = to_npz(arrays)
    with monkeypatch.context() as m:
        m.setattr(np, "load", None)  # the fallback is not taken
        got = read_npz(data)
        assert read_npz(data, ("zero_v",)).keys() == {"zero_v"}
    assert set(got) == set(arrays) and all(np.array_equal(got[k], v) for k, v in arrays.items())
    assert got["codes"].dtype == np.uint16
    bad = bytearray(data)
    bad[len(data) // 3] ^= 0xFF  # inside the deflated codes
    with pytest.raises(zipfile.BadZipFile):
        read_npz(bytes(bad))
