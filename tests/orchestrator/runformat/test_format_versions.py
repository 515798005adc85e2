"""Format 2 runs next to format 1 runs: audit reads both, the reader gives both, resume refuses to mix them."""

import json
import shutil

import numpy as np
import pytest

from orchestrator.audit import audit_main
from orchestrator.audit.runner import audit_run
from orchestrator.runformat.layout import FORMAT_VERSION, RunLayout
from orchestrator.runformat.loads import read_cycle_loads
from orchestrator.run import RunError, RunWriter
from orchestrator.synthetic import RunSpec, make_run
from tests.orchestrator.test_audit import defects, edit_record


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("formats")
    return {1: make_run(base, RunSpec(format_version=1, run_id="run-v1", invalid=False)),
            2: make_run(base, RunSpec(run_id="run-v2", invalid=False))}


def _recs(root):
    return sorted(RunLayout(root).iter_records(), key=lambda r: r["index"])


def test_both_versions_audit_clean_and_read_alike(runs):
    assert FORMAT_VERSION == 2
    for version, root in runs.items():
        assert RunLayout(root).read_manifest()["format_version"] == version
        assert audit_main([str(root)]) == 0
        for r in _recs(root):
            t, volts, kg, over = read_cycle_loads(root, r["cycle_id"])
            assert kg.shape == volts.shape == over.shape == (len(t), 4)
            for phase in ("before", "after"):
                lo, hi = r["stable_windows_s"][phase]
                w = kg[(t >= lo - 1e-9) & (t <= hi + 1e-9)].astype(float)
                assert np.abs(w.mean(axis=0) - r["zero_kg"] - r[f"loads_{phase}_kg"]).max() < 2e-6
    z1 = RunLayout(runs[1]).read_loads(RunLayout(runs[1]).cycle_dir(_recs(runs[1])[0]["cycle_id"]))
    z2 = RunLayout(runs[2]).read_loads(RunLayout(runs[2]).cycle_dir(_recs(runs[2])[0]["cycle_id"]))
    assert {"time_s", "volts", "kg", "overload"} == set(z1) and "codes" in z2 and "kg" not in z2


def test_a_window_the_stored_samples_do_not_hold_is_a_defect(runs, tmp_path):
    root = shutil.copytree(runs[2], tmp_path / "run-v2")
    r = _recs(root)[1]
    t = read_cycle_loads(root, r["cycle_id"]).time_s
    edit_record(root, r["cycle_id"], lambda x: x["stable_windows_s"].update(before=[t[0] - 0.5, t[0] - 0.2]))
    (f,) = defects(audit_run(root), "cycles.windows")
    assert f.where == f"cycles/{r['cycle_id']}/loads.npz" and "too few samples" in f.message


def test_resume_refuses_a_format_1_run_and_says_what_to_do(runs, tmp_path):
    root = shutil.copytree(runs[1], tmp_path / "run-v1")
    before = (root / "events.jsonl").read_bytes()
    with pytest.raises(RunError, match="run format version 1; this software writes version 2") as err:
        RunWriter.resume(root, None, None)
    assert "start a new run" in str(err.value) and "audit, train and evaluate read it" in str(err.value)
    assert (root / "events.jsonl").read_bytes() == before  # refused before anything was written
    assert json.loads((root / "manifest.json").read_text())["format_version"] == 1
