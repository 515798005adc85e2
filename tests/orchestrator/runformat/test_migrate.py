"""`audit --migrate`: a format-2 copy of a format-1 run, with the original's data, and the original untouched."""

import hashlib
import json

import numpy as np
import pytest

from models.data import fingerprint, read_run, split_fills
from orchestrator.audit import audit_main
from orchestrator.audit.runner import audit_run
from orchestrator.runformat.layout import RunLayout
from orchestrator.runformat.loads import read_cycle_loads
from orchestrator.synthetic import RunSpec, make_run


def tree_hash(root) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "writer.lock":
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def migrated(tmp_path_factory):
    base = tmp_path_factory.mktemp("migrate")
    v1 = make_run(base / "v1", RunSpec(format_version=1, run_id="run-old", fills_per_position=2))
    before = tree_hash(v1)
    return v1, before, base / "v2"


def test_the_copy_holds_the_originals_data_and_the_original_is_untouched(migrated, capsys):
    v1, before, out = migrated
    assert audit_main(["--migrate", str(v1), "--out", str(out)]) == 0
    copy = out / "run-old"
    assert capsys.readouterr().out.strip() == str(copy)  # the copy's path, alone on stdout
    assert tree_hash(v1) == before
    manifest = RunLayout(copy).read_manifest()
    assert manifest["format_version"] == 2 and manifest["migrated_from"]["format_version"] == 1
    a, b = audit_run(v1), audit_run(copy)
    assert not [f for f in b.findings.items if f.severity == "defect"], [f.text() for f in b.findings.items]
    assert json.dumps(a.stats, sort_keys=True, default=str) == json.dumps(b.stats, sort_keys=True, default=str)
    # The same training data: the same samples (records, images) and the same split fingerprint.
    _, _, s1, skip1 = read_run(v1)
    _, _, s2, skip2 = read_run(copy)
    assert skip1 == skip2 and [s.key for s in s1] == [s.key for s in s2]
    assert fingerprint(s1, split_fills(s1)) == fingerprint(s2, split_fills(s2))
    for x, y in zip(s1, s2):
        assert [im.path.read_bytes() for im in x.images] == [im.path.read_bytes() for im in y.images]
    # Each sample stored once, bit for bit the original's, and every quoted window still inside the samples.
    recs = sorted(RunLayout(copy).iter_records(), key=lambda r: (r["fill_id"], r["dump_index"]))
    repeated = 0
    for prev, r in zip(recs, recs[1:]):
        old, new = read_cycle_loads(v1, r["cycle_id"]), read_cycle_loads(copy, r["cycle_id"])
        assert np.array_equal(old.kg[len(old.kg) - len(new.kg):], new.kg)
        if prev["fill_id"] == r["fill_id"]:
            assert new.time_s[0] > read_cycle_loads(copy, prev["cycle_id"]).time_s[-1]
            repeated += len(old.kg) - len(new.kg)
        for lo, hi in filter(None, r["stable_windows_s"].values()):
            assert new.time_s[0] <= lo + 1e-9 and hi <= new.time_s[-1] + 1e-9
    assert repeated > 0  # the format-1 run did repeat samples, and the copy does not


def test_migrate_refuses_what_it_cannot_do_and_touches_nothing(migrated, tmp_path, capsys):
    v1, before, out = migrated
    assert audit_main(["--migrate", str(v1)]) == 2
    assert "--migrate needs --out DIR" in capsys.readouterr().err
    (tmp_path / "run-old").mkdir()
    assert audit_main(["--migrate", str(v1), "--out", str(tmp_path)]) == 2
    assert "exists already" in capsys.readouterr().err
    v2 = make_run(tmp_path / "new", RunSpec(run_id="run-new"))
    assert audit_main(["--migrate", str(v2), "--out", str(tmp_path / "again")]) == 2
    assert "already format version 2" in capsys.readouterr().err and not (tmp_path / "again").exists()
    assert tree_hash(v1) == before
