"""Issue 14.4: the chain covers the content. Edits that keep every file valid (a PNG pixel re-encoded or with its CRC
fixed, any field of cycle.json, a sample of loads.npz re-saved) used to audit clean; each cycle's commit event now
records the SHA-256 of its files, and `audit` names the file that changed. `collect` prints the final chain hash and
`audit --expect HASH` checks it.

Runs come from tests/orchestrator/runfactory.py (the real RunWriter); each test damages its own copy.
"""

import hashlib
import json
import re
import shutil
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.description import RigDescription
from orchestrator.audit import audit_main
from orchestrator.audit.runner import audit_run
from orchestrator.audit.repair import repair_run
from orchestrator.runformat.layout import RECOVERED_HASHES, RunLayout, read_events
from orchestrator.runformat.loads import decode as decode_loads
from orchestrator.run import RunWriter
from tests.orchestrator.runcheck import SMALL_PROTOCOL, only_run, run_collect
from orchestrator.synthetic import FillBuilder, RunBuilder, RunSpec, make_run, protocol_for, rig_config
from tests.orchestrator.test_audit import age, defects, edit_record, records, tree_digest


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("content"))


@pytest.fixture
def run(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine, tmp_path / "run-test"))


def only_defects(a) -> list[tuple[str, str]]:
    return [(f.check, f.where) for f in defects(a)]


def commit_of(root: Path, cid: str) -> dict:
    return next(e for e in read_events(root / "events.jsonl") if e["kind"] == "cycle_committed" and e["cycle"] == cid)


def a_valid_cycle(root: Path) -> dict:
    r = records(root)[9]  # second fill at position 1, dump 2: valid, every reading set
    assert r["valid"] and r["dump_index"] > 1 and r["cog_before_m"] is not None
    return r


# --- what the writer records ------------------------------------------------------------------------------------
def test_every_commit_event_carries_the_hash_of_every_file_of_its_cycle(pristine):
    for r in records(pristine):
        cdir = pristine / "cycles" / r["cycle_id"]
        on_disk = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in cdir.iterdir()}
        assert commit_of(pristine, r["cycle_id"])["data"]["files"] == on_disk
        assert {"cycle.json", "loads.npz"} | {i["file"] for i in r["images"]} == set(on_disk)


# --- edits that keep the files valid ------------------------------------------------------------------------------
def _reencode_one_pixel(data: bytes) -> bytes:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    img[10, 20, 1] = (int(img[10, 20, 1]) + 1) % 256
    ok, out = cv2.imencode(".png", img)
    assert ok
    return out.tobytes()


def _chunk(kind: bytes, body: bytes) -> bytes:
    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


def _pixel_byte_with_crc_fixed(data: bytes) -> bytes:
    """Change one byte of the image data in place: inflate IDAT, change a pixel byte of row 10 (not its filter byte),
    deflate, and write the chunk with its length and CRC right, as a careful forger would."""
    chunks, pos = [], 8
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        chunks.append((data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]))
        pos += 12 + n
    width = int.from_bytes(chunks[0][1][:4], "big")
    assert chunks[0][1][8:10] == b"\x08\x02"  # 8-bit RGB: 3 bytes a pixel, one filter byte a row
    raw = bytearray(zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT")))
    raw[10 * (1 + 3 * width) + 1 + 3 * 20] ^= 0x04
    out, done = [data[:8]], False
    for kind, body in chunks:
        if kind != b"IDAT":
            out.append(_chunk(kind, body))
        elif not done:
            out.append(_chunk(b"IDAT", zlib.compress(bytes(raw))))
            done = True
    return b"".join(out)


@pytest.mark.parametrize("edit", [_reencode_one_pixel, _pixel_byte_with_crc_fixed])
def test_a_pixel_edit_that_still_decodes_is_found_and_named(run, edit):
    r = a_valid_cycle(run)
    p = run / "cycles" / r["cycle_id"] / "after_overhead.png"
    old = p.read_bytes()
    new = edit(old)
    before, after = (cv2.imdecode(np.frombuffer(x, np.uint8), cv2.IMREAD_UNCHANGED) for x in (old, new))
    assert after is not None and after.shape == before.shape and (after != before).any()  # a valid, edited PNG
    p.write_bytes(new)
    assert audit_main([str(run), "--all-images"]) == 1
    a = audit_run(run, all_images=True)
    assert only_defects(a) == [("cycles.content", f"cycles/{r['cycle_id']}/after_overhead.png")]
    (f,) = defects(a)
    assert f.cycle == r["cycle_id"] and f.message.startswith("content changed since its commit at events.jsonl:")
    assert f.expected == "SHA-256 " + hashlib.sha256(old).hexdigest()[:16] + "…"
    assert f.found == "SHA-256 " + hashlib.sha256(new).hexdigest()[:16] + "…"


def _torques(x):
    x["hold_torques_nm"][1] += 0.5


def _payload(x):
    x["payload_from_torques_kg"] += 0.05


def _camera_pose(x):
    x["images"][0]["camera_pose"]["position"][0] += 0.01


@pytest.mark.parametrize("change", [_torques, _payload, _camera_pose])
def test_record_edits_nothing_else_checks_are_found_and_named(run, change):
    """The issue's cases: each audited clean before (nothing derives from these fields); the hash tells, and where
    cycles.parquet carries the field (torques, payload), so does the index row the edit now disagrees with."""
    r = a_valid_cycle(run)
    edit_record(run, r["cycle_id"], change)
    assert audit_main([str(run)]) == 1
    a = audit_run(run)
    found = only_defects(a)
    assert ("cycles.content", f"cycles/{r['cycle_id']}/cycle.json") in found
    index = [f for f in found if f[0] == "index.values"]
    assert len(found) == 1 + len(index) and len(index) == (change is not _camera_pose)


def perturb(v):
    """A different value of the same JSON type (a number moved a little), so the record still parses."""
    if isinstance(v, bool):
        return not v
    if isinstance(v, int):
        return v + 1
    if isinstance(v, float):
        return v + max(1e-6, abs(v) * 1e-9)
    if isinstance(v, str):
        return v + "x"
    if isinstance(v, list):
        return [perturb(v[0]), *v[1:]] if v else [0]
    if isinstance(v, dict):
        k = sorted(v)[0] if v else None
        return {**v, k: perturb(v[k])} if v else {"x": 0}
    return 0.0  # null


def assert_every_field_edit_is_named(root: Path, cid: str, tmp_path: Path, **audit_args) -> int:
    """Edit each top-level key of the cycle's record in its own copy of the run; the content check names
    cycle.json of that cycle every time, and no other cycle."""
    keys = sorted(json.loads((root / "cycles" / cid / "cycle.json").read_text()))
    for key in keys:
        copy = Path(shutil.copytree(root, tmp_path / f"edit-{key}"))
        old = json.loads((copy / "cycles" / cid / "cycle.json").read_text())[key]
        rec = edit_record(copy, cid, lambda x: x.update({key: perturb(x[key])}))
        assert rec[key] != old and json.loads(json.dumps(rec[key])) == rec[key]
        a = audit_run(copy, **audit_args)
        named = defects(a, "cycles.content")
        assert [(f.where, f.cycle) for f in named] == [(f"cycles/{cid}/cycle.json", cid)], (key, named)
        shutil.rmtree(copy)
    return len(keys)


def test_an_edit_of_any_field_of_cycle_json_is_found_and_named(pristine, tmp_path):
    assert assert_every_field_edit_is_named(pristine, a_valid_cycle(pristine)["cycle_id"], tmp_path) >= 25


def test_a_sample_edited_in_loads_npz_and_resaved_is_found_and_named(run):
    r = a_valid_cycle(run)
    p = run / "cycles" / r["cycle_id"] / "loads.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    t = decode_loads(arrays).time_s
    outside = np.ones(len(t), bool)
    for lo, hi in r["stable_windows_s"].values():
        outside &= (t < lo - 1e-9) | (t > hi + 1e-9)
    i = int(np.flatnonzero(outside)[len(np.flatnonzero(outside)) // 2])  # a sample of the impact, in no window
    arrays["codes"][i, 2] += 8  # 2 g, as a 16-bit code
    with open(p, "wb") as fh:
        np.savez_compressed(fh, **arrays)  # a valid file: every CRC right
    assert audit_main([str(run)]) == 1
    assert only_defects(audit_run(run)) == [("cycles.content", f"cycles/{r['cycle_id']}/loads.npz")]


def test_files_missing_or_added_since_the_commit_are_named(run):
    recs = records(run)
    (run / "cycles" / recs[3]["cycle_id"] / "notes.txt").write_text("looked fine\n")
    (run / "cycles" / recs[3]["cycle_id"] / "extra").mkdir()
    (run / "cycles" / recs[4]["cycle_id"] / "loads.npz").unlink()
    a = audit_run(run)
    content = {f.where: f for f in defects(a, "cycles.content")}
    assert set(content) == {f"cycles/{recs[3]['cycle_id']}/notes.txt", f"cycles/{recs[3]['cycle_id']}/extra",
                            f"cycles/{recs[4]['cycle_id']}/loads.npz"}
    assert "not in its commit at events.jsonl:" in content[f"cycles/{recs[3]['cycle_id']}/notes.txt"].message
    assert "not a regular file" in content[f"cycles/{recs[3]['cycle_id']}/extra"].message
    assert content[f"cycles/{recs[4]['cycle_id']}/loads.npz"].message.startswith("missing: recorded in its commit")


# --- runs without hashes, recovered commits, repair -----------------------------------------------------------
def rechain(root: Path, change) -> None:
    """Rewrite the log with `change` applied to every event, re-chaining the lines (and the manifest's end)."""
    path = root / "events.jsonl"
    prev, out = "0" * 64, []
    for e in (json.loads(x) for x in path.read_bytes().splitlines()):
        change(e)
        e["prev_sha256"] = prev
        line = json.dumps(e, sort_keys=True, separators=(",", ":")).encode()
        prev = hashlib.sha256(line).hexdigest()
        out.append(line)
    path.write_bytes(b"\n".join(out) + b"\n")
    man = json.loads((root / "manifest.json").read_text())
    man["events_end"] = {"lines": len(out), "last_sha256": prev}
    (root / "manifest.json").write_text(json.dumps(man))


def test_a_run_written_before_the_hashes_audits_clean_with_one_note(run):
    rechain(run, lambda e: e["data"].pop("files", None))
    a = audit_run(run)
    assert a.exit_code == 0
    (note,) = [f for f in a.findings.items if f.check == "cycles.content"]
    assert note.severity == "info" and note.message.startswith("16 of 16 committed cycles have no file hashes")
    assert repair_run(run).repairs == ["nothing to repair"]  # never adds hashes to an old commit


def _crash_after_rename(tmp_path: Path) -> tuple[Path, str]:
    """A writer killed between a cycle's rename and its cycle_committed line (one fill done, the next begun)."""
    spec = RunSpec(positions=1, fills_per_position=2, dumps_per_fill=2, invalid=False, run_id="run-lost")
    points = RigDescription().dump_points_box()[:1].tolist()
    w = RunWriter.create(tmp_path, protocol_for(spec).model_dump(mode="json"), rig_config(), 0, points,
                         run_id=spec.run_id)
    b = RunBuilder(w, spec, session=1)
    b.fill(1, 2)
    fb = FillBuilder(b.rig, b.protocol, position=1, commanded=points[0], fill_id="1.1.2", session=1, worker=1)
    w.event("tare", "tare", None, {"fill_id": "1.1.2", "zero_kg": fb.zero.tolist(), "position_id": 1, "worker": 1})
    cid = "c-lost-event"
    w.event("cycle_start", "dig", cid, {"position_id": 1, "fill_id": "1.1.2", "dump_index": 1, "worker": 1})
    rec, imgs, loads = fb.cycle(cid)
    w.layout.commit_cycle(dict(rec, index=w.next_index), imgs, loads)  # renamed into place; then killed
    w.events.close()
    w.lock.release()
    age(w.layout.root)
    return w.layout.root, cid


@pytest.mark.parametrize("recover", ["resume", "repair"])
def test_a_recovered_commit_gets_the_hashes_on_disk_and_says_so(tmp_path, recover):
    root, cid = _crash_after_rename(tmp_path)
    cdir = root / "cycles" / cid
    on_disk = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in cdir.iterdir()}
    if recover == "resume":
        RunWriter.resume(root, None, None).finish("failed", "stopped for the test")
    else:
        repair_run(root)
    data = commit_of(root, cid)["data"]
    assert data["recovered"] and data["files"] == on_disk and data["files_hashed"] == RECOVERED_HASHES
    a = audit_run(root)
    assert not defects(a), [f.text() for f in defects(a)]
    (note,) = [f for f in a.findings.items if f.check == "cycles.content"]
    assert note.severity == "info" and "read back from disk" in note.message and cid in note.message
    edit_record(root, cid, _camera_pose)  # from the recovery on, the hashes hold
    assert only_defects(audit_run(root)) == [("cycles.content", f"cycles/{cid}/cycle.json")]


def test_repair_never_rehashes_a_changed_file(run):
    r = a_valid_cycle(run)
    p = run / "cycles" / r["cycle_id"] / "after_long_side.png"
    p.write_bytes(_reencode_one_pixel(p.read_bytes()))
    before = tree_digest(run)
    a = repair_run(run)
    assert a.repairs[0] == "nothing to repair" and tree_digest(run) == before
    assert any(x.startswith("left as found") and "cycles.content ×1" in x for x in a.repairs)
    assert only_defects(a) == [("cycles.content", f"cycles/{r['cycle_id']}/after_long_side.png")]


def test_repair_that_appends_to_a_stopped_run_records_its_new_end(run):
    """Quarantining a broken cycle appends events; the manifest's events_end follows, so the repaired run audits
    clean (it used to keep the old end: events.end after every such repair) and --expect takes the new hash."""
    (run / "cycles" / records(run)[5]["cycle_id"] / "after_short_side.png").unlink()
    a = repair_run(run)
    assert not defects(a), [f.text() for f in defects(a)]
    end = a.manifest["events_end"]
    lines = (run / "events.jsonl").read_bytes().splitlines()
    assert end == {"lines": len(lines), "last_sha256": hashlib.sha256(lines[-1]).hexdigest()}
    assert audit_main([str(run), "--expect", end["last_sha256"]]) == 0


# --- the final chain hash -------------------------------------------------------------------------------------
def final_hash(root: Path) -> str:
    return hashlib.sha256((root / "events.jsonl").read_bytes().splitlines()[-1]).hexdigest()


def test_expect_passes_the_noted_hash_and_names_anything_else(run, capsys):
    h = final_hash(run)
    assert json.loads((run / "manifest.json").read_text())["events_end"]["last_sha256"] == h
    assert audit_main([str(run), "--expect", h.upper()]) == 0
    a = audit_run(run, expect=h)
    assert [f.severity for f in a.findings.items if f.check == "events.expect"] == ["info"]

    assert audit_main([str(run), "--expect", "ab" * 32]) == 1
    a = audit_run(run, expect="ab" * 32)
    log, man = (f for f in defects(a, "events.expect"))
    assert "no line of the log has it" in log.message and log.found == h[:16] + "…"
    assert man.where == "manifest.json" and "events_end.last_sha256" in man.message


def test_expect_says_where_the_noted_hash_is_when_lines_were_appended(run):
    noted = final_hash(run)
    n = len((run / "events.jsonl").read_bytes().splitlines())
    w = RunWriter.resume(run, None, None)  # a later session appends; its stop updates events_end
    w.finish("complete", "all cycles done")
    assert audit_run(run).exit_code == 0
    assert audit_main([str(run), "--expect", noted]) == 1
    log, man = defects(audit_run(run, expect=noted), "events.expect")
    assert log.where == f"events.jsonl:{n}" and f"it is the hash of line {n}" in log.message
    assert "line(s) were appended after it (" in log.message and "run_stopped ×1" in log.message
    assert man.where == "manifest.json"


def test_expect_finds_a_manifest_whose_end_was_changed(run):
    h = final_hash(run)
    man = json.loads((run / "manifest.json").read_text())
    man["events_end"]["last_sha256"] = "0" * 64
    (run / "manifest.json").write_text(json.dumps(man))
    assert [f.where for f in defects(audit_run(run, expect=h), "events.expect")] == ["manifest.json"]


def test_expect_usage_errors_exit_2(run, pristine, capsys):
    assert audit_main([str(run), "--expect", "xyz"]) == 2
    assert "not a SHA-256; give the 64 hex digits" in capsys.readouterr().err
    assert audit_main([str(run), str(pristine), "--expect", "a" * 64]) == 2
    assert "audit one RUN with it" in capsys.readouterr().err
    assert audit_main([str(run), "--repair", "--expect", "a" * 64]) == 2
    assert "check first" in capsys.readouterr().err


def test_collect_prints_the_final_chain_hash_and_audit_expect_accepts_it(tmp_path):
    small = tmp_path / "small.toml"
    small.write_text(SMALL_PROTOCOL)
    out = tmp_path / "runs"
    r = run_collect("--positions", "1", "--cycles", "2", "--protocol", str(small), "--out", str(out), "--seed", "3")
    assert r.returncode == 0, r.stderr
    root = only_run(out)
    lines = r.stderr.splitlines()
    (i,) = [k for k, x in enumerate(lines) if x.startswith("chain: ")]
    assert lines[i + 1].startswith("run: ")
    printed = lines[i].removeprefix("chain: ")
    assert re.fullmatch(r"[0-9a-f]{64}", printed)
    assert printed == json.loads((root / "manifest.json").read_text())["events_end"]["last_sha256"] == final_hash(root)
    assert audit_main([str(root), "--expect", printed]) == 0
    # The real writer's records: an edit of any of their fields is named too.
    cid = RunLayout(root).committed_cycle_dirs()[-1].name
    assert assert_every_field_edit_is_named(root, cid, tmp_path, decode_sample=0) >= 25
