"""The typed contract: what the models accept and reject, how a rejection is named, and the shared validity rules."""

import json

import pytest

from orchestrator.runformat.schema import CycleDraft, CycleRecord, Event, EventKind, InvalidReason, Manifest, \
    field_errors
from orchestrator.runformat.validity import Observed, ValidityRules, judge
from protocols.schema import Protocol
from orchestrator.synthetic import RunSpec, make_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("schema"), RunSpec(run_id="run-schema", fills_per_position=1))


def a_record(run) -> dict:
    return json.loads(next((run / "cycles").glob("*/cycle.json")).read_text())


def test_what_the_writer_wrote_follows_every_model(run):
    assert field_errors(Manifest, json.loads((run / "manifest.json").read_text())) == []
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    assert all(field_errors(Event, e) == [] for e in events)
    for p in (run / "cycles").glob("*/cycle.json"):
        assert field_errors(CycleRecord, json.loads(p.read_text())) == []


@pytest.mark.parametrize("key, value, path, expected", [
    ("index", "3", "index", "an integer ≥ 0"),             # no coercion of a string
    ("valid", 1, "valid", "true or false"),                # nor of an int to a bool
    ("round", 0, "round", "an integer ≥ 1"),
    ("loads_after_kg", [1.0, 2.0, 3.0], "loads_after_kg", "[m1, m2, m3, m4] in kg or null"),
    ("cog_after_m", [0.1, float("nan")], "cog_after_m[1]", "a finite number"),
    ("images", [{"view": "overhead", "file": "../x.png"}], "images[0].file", "not a plain file name inside the cycle "
                                                                              "directory"),
    ("cycle_id", None, "cycle_id", "a non-empty string"),
])
def test_a_field_off_the_contract_is_named_with_what_it_must_be(run, key, value, path, expected):
    rec = dict(a_record(run), **{key: value})
    assert field_errors(CycleRecord, rec) == [(path, expected, value if path == key else
                                               (value[1] if key == "cog_after_m" else "../x.png"))]


def test_a_missing_key_is_found_as_missing_and_a_version_1_record_without_the_newer_keys_is_fine(run):
    rec = a_record(run)
    del rec["valid"]
    assert field_errors(CycleRecord, rec) == [("valid", "true or false", "the key missing")]
    old = {k: v for k, v in a_record(run).items() if k not in ("wall_s", "session", "hold_torques_nm",
                                                                 "payload_from_torques_kg", "zero_kg")}
    assert field_errors(CycleRecord, old) == []


def test_the_writer_adds_the_index_to_the_engines_draft(run):
    rec = a_record(run)
    draft = CycleDraft.model_validate({k: v for k, v in rec.items() if k != "index"})
    assert draft.record(rec["index"]) == CycleRecord.model_validate(rec).model_dump()
    assert "index" not in CycleDraft.model_fields


def test_manifest_and_event_name_their_bad_fields():
    assert ("status", "'running', 'complete', 'aborted' or 'failed'", "done") in field_errors(
        Manifest, {"status": "done"})
    errs = dict((p, f) for p, _, f in field_errors(Event, {"seq": -1, "kind": "tared", "prev_sha256": "0"}))
    assert errs["seq"] == -1 and errs["kind"] == "tared" and errs["prev_sha256"] == "0" and errs["time"] == \
        "the key missing"


def test_reasons_name_their_kind_and_detail():
    assert InvalidReason.IMAGE_BLACK.at("overhead") == "image_black:overhead"
    assert InvalidReason.STEP_FAILED.at("dig", "TIMEOUT") == "step_failed:dig:TIMEOUT"
    assert InvalidReason.of("reconnected:logger") is InvalidReason.RECONNECTED
    assert InvalidReason.of("hold_short") is InvalidReason.HOLD_SHORT and InvalidReason.of("cosmic_ray") is None
    assert EventKind("cycle_committed") == "cycle_committed"  # written to JSON as the plain string


RULES = ValidityRules.of(Protocol(), 0.25, 0.2)


def seen(**kw) -> Observed:
    base = dict(stable_before=True, stable_after=True, hold_s=0.5, views=["overhead", "long_side", "short_side"],
                image_means={"overhead": 120.0, "long_side": 110.0, "short_side": 100.0}, bucket_mass_kg=0.4,
                cog_after_m=[0.12, 0.1], overload=False)
    return Observed(**{**base, **kw})


@pytest.mark.parametrize("change, reasons", [
    ({}, []),
    ({"stable_before": False, "hold_s": 0.4999}, ["unstable_before", "hold_short"]),
    ({"hold_s": 0.5 - 5e-7}, []),  # the clock's rounding is not a short hold
    ({"views": ["overhead"]}, ["image_missing:long_side", "image_missing:short_side"]),
    ({"image_means": {"overhead": 1.0, "long_side": 254.9}}, ["image_saturated:long_side", "image_black:overhead"]),
    ({"image_means": None}, []),  # not looked at, not judged
    ({"bucket_mass_kg": 5.0, "cog_after_m": [0.3, 0.1], "overload": True},
     ["bucket_mass_implausible", "cog_outside_box", "overload"]),
])
def test_the_rules_give_the_reasons_in_record_order(change, reasons):
    assert judge(seen(**change), RULES) == reasons


def test_a_failed_step_is_judged_only_on_what_it_got():
    got = seen(stable_before=False, stable_after=False, hold_s=None, views=["overhead"],
               image_means={"overhead": 0.0}, bucket_mass_kg=None, cog_after_m=None)
    assert judge(got, RULES, step_failed=True) == ["image_black:overhead"]


def test_the_docs_list_every_invalid_reason_and_no_other():
    from pathlib import Path
    import re

    doc = (Path(__file__).parents[3] / "docs" / "run-format.md").read_text()
    (row,) = [x for x in doc.splitlines() if x.startswith("| `valid`, `invalid_reasons` |")]
    cell = row.split("|")[2].split(". The first")[0]
    listed = {name.split(":")[0] for name in re.findall(r"`([a-z_]+(?::<[a-z]+>)*)`", cell)}
    assert listed == {r.value for r in InvalidReason}
