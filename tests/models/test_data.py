"""Samples pair each cycle with the state before its dump; splits keep fills whole and are stable on retraining;
runs the package cannot use are refused with a clear error."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from models.data import (CLASS_NAMES, fingerprint, load_runs, mass_class, read_run, split_fills)
from models.errors import NoValidCyclesError, RunFormatError
from orchestrator.runformat.layout import RunLayout
from tests.models.conftest import copy_run


def test_mass_classes_are_the_papers_half_open_ranges():
    edges = [0.0, 0.5, 1.0, 1.0001, 2.0, 2.5, 4.99, 5.0, 5.01, 6.6, 7.5]
    assert mass_class(edges).tolist() == [0, 0, 0, 1, 1, 2, 4, 4, 5, 5, 5]
    assert len(CLASS_NAMES) == 6


def test_state_images_are_tare_for_first_dump_and_previous_after_images_otherwise(tiny_run):
    _, records, samples, skipped = read_run(tiny_run)
    by_id = {r["cycle_id"]: r for r in records}
    assert samples and skipped["invalid"] == sum(not r["valid"] for r in records)
    for s in samples:
        r = by_id[s.cycle_id]
        assert s.loads_before_kg == tuple(r["loads_before_kg"]) and s.loads_after_kg == tuple(r["loads_after_kg"])
        if s.dump_index == 1:
            assert all(im.path.parent.name == s.cycle_id and im.path.name.startswith("before_") for im in s.images)
        else:
            owner = by_id[s.images[0].path.parent.name]
            assert owner["fill_id"] == r["fill_id"] and owner["dump_index"] == r["dump_index"] - 1
            assert all(im.path.name.startswith("after_") for im in s.images)
        assert [im.view for im in s.images] == sorted(im.view for im in s.images)


def test_splits_keep_fills_whole_are_seeded_and_cover_every_split(tiny_run):
    samples = load_runs([tiny_run]).samples
    a = split_fills(samples, seed=3)
    assert a == split_fills(samples, seed=3)
    assert set(a.values()) == {"train", "val", "test"}
    assert set(a) == {s.fill_key for s in samples}
    fp = fingerprint(samples, a)
    assert sum(fp[k]["n"] for k in ("train", "val", "test")) == len(samples)
    assert fp == fingerprint(list(reversed(samples)), a)


def test_stratified_by_position_on_many_fills():
    from models.data import Sample

    base = Sample("r", "c", "f", "p", 1, (), (0, 0, 0, 0), (0, 0, 0, 0), 0.4, (0.1, 0.1))
    samples = [replace(base, cycle_id=f"c{p}{f}", fill_key=f"r/{p}.{f}", position_key=str(p))
               for p in range(3) for f in range(20)]
    a = split_fills(samples, seed=0)
    for p in range(3):
        counts = [sum(1 for f in range(20) if a[f"r/{p}.{f}"] == k) for k in ("train", "val", "test")]
        assert counts == [14, 3, 3]


def test_retraining_keeps_every_earlier_fill_in_its_split():
    from models.data import Sample

    base = Sample("r", "c", "f", "p", 1, (), (0, 0, 0, 0), (0, 0, 0, 0), 0.4, (0.1, 0.1))
    old = [replace(base, cycle_id=f"c{f}", fill_key=f"r/{f}", position_key="1") for f in range(20)]
    new = old + [replace(base, run_id="r2", cycle_id=f"d{f}", fill_key=f"r2/{f}", position_key="1")
                 for f in range(20)]
    a1 = split_fills(old, seed=0)
    a2 = split_fills(new, seed=5, fixed=a1)
    assert all(a2[f] == s for f, s in a1.items())
    assert sum(v == "test" for v in a2.values()) == 6


def test_fingerprint_changes_with_the_cycles(tiny_run):
    samples = load_runs([tiny_run]).samples
    a = split_fills(samples, seed=0)
    assert fingerprint(samples, a)["all"] != fingerprint(samples[1:], a)["all"]


def test_run_of_another_format_version_is_refused(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path)
    layout = RunLayout(run)
    m = layout.read_manifest()
    m["format_version"] = 3
    layout.manifest.write_text(json.dumps(m))
    with pytest.raises(RunFormatError, match="format version 3"):
        load_runs([run])


def test_run_without_valid_cycles_is_refused(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path)
    layout = RunLayout(run)
    for d in layout.committed_cycle_dirs():
        r = layout.read_cycle(d)
        r["valid"], r["invalid_reasons"] = False, ["unstable_after"]
        (d / "cycle.json").write_text(json.dumps(r))
    with pytest.raises(NoValidCyclesError, match="no valid cycles"):
        load_runs([run])


def test_not_a_run_is_refused(tmp_path):
    with pytest.raises(RunFormatError, match="not a run directory"):
        load_runs([tmp_path])


def test_labels_match_the_records(tiny_run):
    from models.data import realised_by_key, to_arrays

    rs = load_runs([tiny_run])
    a = to_arrays(rs.samples, rs.box, realised_by_key(rs.records))
    first = [i for i, s in enumerate(rs.samples) if s.dump_index == 1]
    assert np.allclose(a.mass[first], 0, atol=0.02) and not a.has_cog[first].any()
    assert np.allclose(a.loads_after.sum(1) - a.loads_before.sum(1), a.bucket, atol=1e-9)


def test_a_format_1_run_reads_as_it_is(tmp_path):
    """Runs written before format 2 train and evaluate unchanged: their records are what the models read."""
    from orchestrator.synthetic import RunSpec, make_run

    v1 = make_run(tmp_path, RunSpec(format_version=1, run_id="run-v1"))
    v2 = make_run(tmp_path, RunSpec(run_id="run-v2"))
    assert RunLayout(v1).read_manifest()["format_version"] == 1
    a, b = read_run(v1), read_run(v2)
    assert len(a[2]) == len(b[2]) > 0 and a[3] == b[3]
    assert [s.loads_after_kg for s in a[2]] == [s.loads_after_kg for s in b[2]]
