import hashlib
import json

import numpy as np
import pandas as pd
import pytest

from orchestrator.runformat.index import rebuild_index
from orchestrator.runformat.layout import GENESIS, EventLog, RunLayout, hash_cycle_files, read_events


def _record(i, cid):
    return {"cycle_id": cid, "index": i, "round": 1, "position_id": 1, "fill_id": "1.1.1", "dump_index": i + 1,
            "commanded_xy_m": [0.1, 0.06], "loads_before_kg": [0, 0, 0, 0], "loads_after_kg": [0.1, 0.1, 0.1, 0.1],
            "box_mass_before_kg": 0.0, "box_mass_after_kg": 0.4, "bucket_mass_kg": 0.4, "cog_before_m": None,
            "cog_after_m": [0.2, 0.12], "images": [], "timings_s": {"hold": 0.5}, "valid": True,
            "invalid_reasons": [], "sim_truth": None}


def test_event_chain_links_each_line_to_the_previous(tmp_path):
    log = EventLog(tmp_path / "events.jsonl")
    for k in range(3):
        log.append("transition", "dig", None, {"k": k})
    log.close()
    lines = (tmp_path / "events.jsonl").read_bytes().splitlines()
    events = [json.loads(x) for x in lines]
    assert [e["seq"] for e in events] == [0, 1, 2]
    assert events[0]["prev_sha256"] == GENESIS
    for prev, e in zip(lines, events[1:]):
        assert e["prev_sha256"] == hashlib.sha256(prev).hexdigest()


def test_torn_last_line_is_cut_and_the_chain_continues(tmp_path):
    path = tmp_path / "events.jsonl"
    log = EventLog(path)
    log.append("a", None)
    log.append("b", None)
    log.close()
    with open(path, "ab") as f:
        f.write(b'{"seq": 2, "kind": "tor')  # killed mid-write
    log = EventLog(path)
    assert log.truncated_bytes > 0
    log.append("c", None)
    log.close()
    events = read_events(path)
    assert [e["kind"] for e in events] == ["a", "b", "c"] and events[2]["seq"] == 2
    lines = path.read_bytes().splitlines()
    assert events[2]["prev_sha256"] == hashlib.sha256(lines[1]).hexdigest()


def test_commit_is_atomic_and_index_rebuilds_from_records(tmp_path):
    lay = RunLayout(tmp_path)
    lay.cycles.mkdir()
    loads = {"time_s": np.arange(5.0), "kg": np.ones((5, 4), np.float32)}
    lay.commit_cycle(_record(0, "c0"), {"after_long_side.png": b"\x89PNG"}, loads)
    lay.commit_cycle(_record(1, "c1"), {}, loads)
    assert [p.name for p in lay.committed_cycle_dirs()] == ["c0", "c1"]
    assert not lay.partial_cycle_dirs()
    with pytest.raises(FileExistsError):
        lay.commit_cycle(_record(2, "c1"), {}, loads)
    assert rebuild_index(lay) == 2
    frame = pd.read_parquet(lay.index)
    assert list(frame["cycle_id"]) == ["c0", "c1"] and frame["bucket_mass_kg"].tolist() == [0.4, 0.4]
    np.testing.assert_array_equal(lay.read_loads(lay.cycle_dir("c0"))["time_s"], np.arange(5.0))


def test_quarantine_moves_never_deletes(tmp_path):
    lay = RunLayout(tmp_path)
    (lay.cycles / ".tmp-cX").mkdir(parents=True)
    (lay.cycles / ".tmp-cX" / "cycle.json").write_text("{")
    dest = lay.quarantine_dir(lay.partial_cycle_dirs()[0], "partial")
    assert (dest / "cycle.json").read_text() == "{" and "partial" in (dest / "QUARANTINED.txt").read_text()
    assert not lay.partial_cycle_dirs()


def test_commit_returns_the_hash_of_every_file_it_wrote(tmp_path):
    lay = RunLayout(tmp_path)
    lay.cycles.mkdir()
    loads = {"time_s": np.arange(5.0), "kg": np.ones((5, 4), np.float32)}
    done = lay.commit_cycle(_record(0, "c0"), {"after_long_side.png": b"\x89PNG not really"}, loads)
    on_disk = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in done.path.iterdir()}
    assert done.path == lay.cycle_dir("c0") and set(on_disk) == {"after_long_side.png", "loads.npz", "cycle.json"}
    assert done.files == on_disk == hash_cycle_files(done.path)
    np.testing.assert_array_equal(lay.read_loads(done.path)["kg"], loads["kg"])  # saved in memory, still an .npz


@pytest.mark.parametrize("name", ["cycle.json", "loads.npz", "../outside.png", ".tmp.png", "a/b.png", ""])
def test_commit_refuses_an_image_name_that_is_not_a_plain_free_file_name(tmp_path, name):
    lay = RunLayout(tmp_path)
    lay.cycles.mkdir()
    with pytest.raises(ValueError, match=r"^images: .* give a plain name"):
        lay.commit_cycle(_record(0, "c0"), {name: b"\x89PNG"}, {"time_s": np.arange(2.0)})
    assert not any(tmp_path.rglob("*.png")) and list(lay.cycles.iterdir()) == []
