"""Integrity: does the run hold together? Its manifest, quarantine, ids and indices, `cycles.parquet` against the
records, the log against the cycle directories, and how the run stopped. (Each cycle directory on its own is
`scan.py`'s; the content hashes are `content.py`'s; the log on its own is `eventlog.py`'s.)
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict

import numpy as np

from orchestrator.audit.findings import Unreadable, short
from orchestrator.audit.scan import CycleRules
from orchestrator.runformat.index import index_rows, row_for
from orchestrator.runformat.layout import CYCLE_RECORD, CYCLES, EVENTS, INDEX, MANIFEST, READ_VERSIONS, RunLayout
from orchestrator.runformat.schema import EventKind, Manifest, RunStatus, field_errors
from orchestrator.runformat.validity import ValidityRules
from orchestrator.audit.model import RunAudit, SensorModel

STATUSES = tuple(RunStatus)


# --- manifest ----------------------------------------------------------------------------------------------------
def read_manifest(lay: RunLayout) -> dict:
    """The manifest, or Unreadable (exit 2) when there is none, it is not JSON, or its format is not version 1."""
    if not lay.root.exists():
        raise Unreadable(f"{lay.root}: no such run directory")
    if not lay.root.is_dir():
        raise Unreadable(f"{lay.root}: not a directory")
    try:
        text = lay.manifest.read_text()
    except FileNotFoundError as e:
        raise Unreadable(f"{lay.root}: no {MANIFEST}, this is not a run directory") from e
    except (OSError, UnicodeDecodeError) as e:
        raise Unreadable(f"{lay.manifest}: cannot be read ({e})") from e
    try:
        man = json.loads(text)
    except ValueError as e:
        raise Unreadable(f"{lay.manifest}: not valid JSON ({e})") from e
    if not isinstance(man, dict):
        raise Unreadable(f"{lay.manifest}: not a JSON object")
    if man.get("format_version") not in READ_VERSIONS:
        raise Unreadable(f"{lay.manifest}: format_version {man.get('format_version')!r}; this audit reads format "
                         f"versions {', '.join(map(str, READ_VERSIONS))}")
    return man


def check_manifest(a: RunAudit, lay: RunLayout) -> None:
    from pydantic import ValidationError

    from protocols.schema import Protocol

    man, f = a.manifest, a.findings
    for key, what, found in field_errors(Manifest, man):
        if found == "the key missing":
            f.defect("manifest.schema", MANIFEST, f"key {key!r} missing", what, "no such key")
        else:
            f.defect("manifest.schema", MANIFEST, f"{key}: not as the manifest schema says", what, short(found))
    name = lay.root.resolve().name  # `audit .` inside the run: the path's own name is ""
    if isinstance(man.get("run_id"), str) and man["run_id"] != name:
        f.warning("manifest.run_id", MANIFEST, "run_id differs from the run directory's name (renamed or copied?)",
                  name, man["run_id"])
    try:
        a.protocol = Protocol.model_validate(man.get("protocol") if isinstance(man.get("protocol"), dict) else {})
    except ValidationError as e:
        for err in e.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            f.defect("manifest.protocol", MANIFEST, f"protocol.{loc}: {err['msg']}", None, short(err.get("input")))
        a.protocol = Protocol()
        f.info("manifest.protocol", MANIFEST, "the protocol does not validate; checks use the paper's defaults")
    rig = man.get("rig") if isinstance(man.get("rig"), dict) else {}
    box = ((rig.get("description") or {}).get("box") or {}) if isinstance(rig.get("description"), dict) else {}
    L, W = box.get("length_m"), box.get("width_m")
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in (L, W)):
        a.box = (float(L), float(W))
    else:
        f.defect("manifest.rig", MANIFEST, "rig.description.box needs length_m and width_m (the CoG needs them)",
                 "positive numbers in m", f"length_m {L!r}, width_m {W!r}")
        f.info("manifest.rig", MANIFEST, "without the box size, CoG checks and statistics are skipped")
    a.sensor = SensorModel.from_manifest(rig, a.protocol.stability.band_kg)
    pts = man.get("commanded_positions_xy_m")
    if isinstance(pts, list):
        bad = [i + 1 for i, p in enumerate(pts) if not (isinstance(p, list) and len(p) == 2
                                                        and all(isinstance(x, (int, float)) for x in p))]
        if bad:
            f.defect("manifest.schema", MANIFEST, f"commanded_positions_xy_m: positions {bad} are not [x, y]")
        if len(pts) < a.protocol.positions.count:
            f.defect("manifest.schema", MANIFEST, "commanded_positions_xy_m has fewer points than the protocol's "
                     "positions", f"{a.protocol.positions.count} points", f"{len(pts)} points")


def rules_for(a: RunAudit) -> CycleRules:
    p = a.protocol
    L, W = a.box if a.box else (None, None)
    return CycleRules(ValidityRules.of(p, L, W), p.stability.window_s, p.stability.band_kg,
                      p.stability.filter_cutoff_hz)


# --- quarantine ----------------------------------------------------------------------------------------------
def read_quarantine(a: RunAudit, lay: RunLayout) -> None:
    """What was quarantined (folder and log): gaps of index and dump_index they explain are not defects."""
    q = {"indices": set(), "dumps": set(), "ids": set(), "entries": 0}
    if lay.quarantine.is_dir():
        for d in sorted(lay.quarantine.iterdir()):
            if not d.is_dir():
                continue
            q["entries"] += 1
            try:
                rec = json.loads((d / CYCLE_RECORD).read_text())
            except (OSError, ValueError):
                continue
            if isinstance(rec, dict):
                _note_quarantined(q, rec.get("cycle_id"), rec.get("index"), rec.get("fill_id"), rec.get("dump_index"))
    for e in a.events.events if a.events else []:
        if e.get("kind") == EventKind.QUARANTINED:
            d = e.get("data") if isinstance(e.get("data"), dict) else {}
            _note_quarantined(q, e.get("cycle"), d.get("index"), d.get("fill_id"), d.get("dump_index"))
    a.quarantined = q


def _note_quarantined(q: dict, cid, index, fill_id, dump) -> None:
    if isinstance(cid, str):
        q["ids"].add(cid)
    if isinstance(index, int):
        q["indices"].add(index)
    if isinstance(fill_id, str) and isinstance(dump, int):
        q["dumps"].add((fill_id, dump))


# --- ids and indices ---------------------------------------------------------------------------------------------
def check_identity(a: RunAudit) -> None:
    f = a.findings
    by_id: dict[str, list[str]] = defaultdict(list)
    by_index: dict[int, list[str]] = defaultdict(list)
    for s in a.scans:
        rec = s.record or {}
        cid = rec.get("cycle_id")
        if isinstance(cid, str):
            by_id[cid].append(s.name)
            if cid != s.name:
                f.defect("cycles.id", f"{CYCLES}/{s.name}/{CYCLE_RECORD}", "cycle_id differs from the directory's "
                         "name", repr(s.name), repr(cid), cycle=cid)
        idx = rec.get("index")
        if isinstance(idx, int) and not isinstance(idx, bool):
            by_index[idx].append(s.name)
    for cid, names in sorted(by_id.items()):
        if len(names) < 2:
            continue
        owner = cid if cid in names else names[0]
        for name in names:
            if name != owner:
                f.defect("cycles.id", f"{CYCLES}/{name}/{CYCLE_RECORD}", f"duplicate cycle id {cid!r}: it is also "
                         f"the id of {CYCLES}/{owner} (ids are never reused)", "a unique id", repr(cid), cycle=cid)
                a.impostors[name] = cid
    for idx, names in sorted(by_index.items()):
        names = sorted(names, key=lambda nm: (nm in a.impostors, nm))  # blame the copy, not the original
        for name in names[1:]:
            f.defect("cycles.index", f"{CYCLES}/{name}/{CYCLE_RECORD}", f"index {idx} is also the index of "
                     f"{CYCLES}/{names[0]} (indices are unique)", "a unique index", idx, cycle=name)
    if by_index:
        missing = sorted(set(range(max(by_index) + 1)) - set(by_index) - a.quarantined["indices"])
        if missing:
            f.defect("cycles.index", f"{CYCLES}/", "cycle indices have gaps not explained by quarantine/",
                     f"0…{max(by_index)} without gaps", "missing " + _list(missing))


def _list(items, n: int = 10) -> str:
    items = list(items)
    return ", ".join(map(str, items[:n])) + (f" … ({len(items)} in all)" if len(items) > n else "")


# --- the index -----------------------------------------------------------------------------------------------
def _null(v) -> bool:
    if v is None:
        return True
    try:
        return bool(v != v)  # NaN, pd.NA
    except (TypeError, ValueError):
        return False


def _same(x, y) -> bool:
    if _null(x) or _null(y):
        return _null(x) and _null(y)
    if isinstance(x, (bool, np.bool_)) or isinstance(y, (bool, np.bool_)):
        return bool(x) == bool(y) and type(bool(x)) is type(bool(y))
    if isinstance(x, (int, float, np.integer, np.floating)) and isinstance(y, (int, float, np.integer, np.floating)):
        return float(x) == float(y)
    return x == y


def check_index(a: RunAudit, lay: RunLayout) -> None:
    import pandas as pd

    f = a.findings
    version = a.manifest.get("format_version") if isinstance(a.manifest, dict) else None
    expected_rows = index_rows(row_for(r, version) for r in a.records)
    want = {r["cycle_id"]: r for r in expected_rows}
    n_records = len([s for s in a.scans if s.record is not None])
    if not lay.index.exists():
        f.defect("index.missing", INDEX, "missing; it is rebuilt from the records with audit --repair",
                 f"an index of {n_records} cycles", "no file")
        return
    try:
        frame = pd.read_parquet(lay.index)
    except Exception as e:  # pyarrow raises several types for a damaged file; all mean the same here
        size = lay.index.stat().st_size
        f.defect("index.unreadable", INDEX, f"unreadable ({type(e).__name__}: {str(e).splitlines()[0][:120]}); the "
                 "records under cycles/ are intact: rebuild it with audit --repair",
                 f"a Parquet index of {n_records} cycles", f"{size} bytes that do not parse")
        return
    cols = list(dict.fromkeys(c for r in expected_rows for c in r)) or list(row_for({"cycle_id": ""}, version))
    absent = [c for c in cols if c not in frame.columns]
    if absent and len(frame):
        f.defect("index.columns", INDEX, "columns missing", ", ".join(cols), "no " + ", ".join(absent))
    if "cycle_id" not in frame.columns:
        if want:
            f.defect("index.rows", INDEX, "lacks every committed cycle", f"{len(want)} rows", f"{len(frame)} rows")
        return
    ids = frame["cycle_id"].tolist()
    first_row: dict[str, int] = {}
    for row, cid in enumerate(ids):
        if cid in first_row:
            f.defect("index.duplicate", f"{INDEX} row {row}", f"cycle {cid} is indexed twice (first at row "
                     f"{first_row[cid]})", "one row per cycle", "2 rows", cycle=cid)
        else:
            first_row[cid] = row
    lacking = [cid for cid in want if cid not in first_row]
    if lacking:
        f.defect("index.rows", INDEX, f"lacks {len(lacking)} committed cycle(s): {_list(lacking, 5)} (it lags the "
                 "records: rebuild it with audit --repair)", f"{len(want)} rows", f"{len(frame)} rows")
    for cid, row in first_row.items():
        if cid not in want:
            f.defect("index.rows", f"{INDEX} row {row}", f"indexes cycle {cid}, which has no valid record under "
                     "cycles/", "a cycle directory", "none", cycle=str(cid))
    rows = [(row, cid) for cid, row in first_row.items() if cid in want]
    if not rows:
        return
    sub = frame.iloc[[r for r, _ in rows]].reset_index(drop=True)
    exp = pd.DataFrame([want[cid] for _, cid in rows])
    for col in cols:
        if col not in sub.columns:
            continue
        if sub[col].equals(exp[col]):
            continue
        bad = [(rows[i], x, y) for i, (x, y) in enumerate(zip(sub[col].tolist(), exp[col].tolist()))
               if not _same(x, y)]
        for (row, cid), found, expected in bad[:5]:
            f.defect("index.values", f"{INDEX} row {row}", f"{col} of cycle {cid} differs from its cycle.json",
                     short(expected), short(found), cycle=cid)
        if len(bad) > 5:
            f.defect("index.values", INDEX, f"{col} differs from cycle.json in {len(bad) - 5} more rows")


# --- the log against the cycles, and the stop ------------------------------------------------------------------
def check_events_vs_cycles(a: RunAudit) -> None:
    f = a.findings
    commits: dict[str, tuple[int, dict]] = {}
    starts: dict[str, tuple[int, dict]] = {}
    closed: set[str] = set()
    quarantined_at: dict[str, int] = {}
    for e in a.events.events:
        kind, cid, line = e.get("kind"), e.get("cycle"), e["_line"]
        data = e.get("data") if isinstance(e.get("data"), dict) else {}
        if kind == "cycle_committed" and isinstance(cid, str):
            if cid in commits:
                f.defect("events.cycles", f"{EVENTS}:{line}", f"cycle {cid} committed again (first at line "
                         f"{commits[cid][0]})", "one cycle_committed per cycle", "a second one", cycle=cid)
            else:
                commits[cid] = (line, data)
        elif kind == "cycle_start" and isinstance(cid, str):
            starts[cid] = (line, data)
        elif kind == "cycle_aborted" and isinstance(cid, str):
            closed.add(cid)
        elif kind == "quarantined" and isinstance(cid, str):
            quarantined_at[cid] = line
    on_disk = {}
    for s in a.scans:
        if s.record is not None and isinstance(s.record.get("cycle_id"), str) and s.name not in a.impostors:
            on_disk[s.record["cycle_id"]] = s
    for cid, s in on_disk.items():
        rec = s.record
        if cid not in commits:
            f.defect("events.cycles", f"{CYCLES}/{s.name}", "committed on disk, but events.jsonl has no "
                     "cycle_committed for it (audit --repair logs it as recovered)", "a cycle_committed event",
                     "none", cycle=cid)
            continue
        line, data = commits[cid]
        for key in ("index", "valid"):
            if key in data and key in rec and data[key] != rec[key]:
                f.defect("events.cycles", f"{EVENTS}:{line}", f"cycle_committed logged {key} {data[key]!r} for "
                         f"{cid}, its cycle.json says {rec[key]!r}", repr(rec[key]), repr(data[key]), cycle=cid)
        if cid in starts:
            sline, sdata = starts[cid]
            for key in ("position_id", "fill_id", "dump_index"):
                if key in sdata and key in rec and sdata[key] != rec[key]:
                    f.defect("events.cycles", f"{EVENTS}:{sline}", f"cycle_start logged {key} {sdata[key]!r} for "
                             f"{cid}, its cycle.json says {rec[key]!r}", repr(rec[key]), repr(sdata[key]), cycle=cid)
    for cid, (line, _) in commits.items():
        if cid in on_disk:
            continue
        if quarantined_at.get(cid, -1) > line or cid in a.quarantined["ids"]:
            continue
        f.defect("events.cycles", f"{EVENTS}:{line}", f"cycle {cid} was committed here, but {CYCLES}/{cid} is "
                 "missing (deleted?)", f"{CYCLES}/{cid}", "no such directory", cycle=cid)
    a.open_cycles = sorted(((cid, line) for cid, (line, _) in starts.items()
                            if cid not in commits and cid not in closed and cid not in on_disk),
                           key=lambda t: t[1])


def check_status(a: RunAudit) -> None:
    f, man, evs = a.findings, a.manifest, a.events.events
    status = man.get("status")
    start = next((e for e in reversed(evs) if e.get("kind") in (EventKind.SESSION_STARTED, EventKind.RUN_CREATED)), None)
    start_line = start["_line"] if start else 0
    stop = next((e for e in reversed(evs) if e.get("kind") == EventKind.RUN_STOPPED), None)
    if a.events.present and (stop is None or stop["_line"] < start_line):
        a.crashed = True
        what = (f"session {(start.get('data') or {}).get('session', '?')} started" if start and
                start.get("kind") == EventKind.SESSION_STARTED else "the run was created")
        last = evs[-1] if evs else None
        f.defect("run.stop", EVENTS, f"no run_stopped after {what} (line {start_line}): the run crashed, or it is "
                 "still being written", "a run_stopped record",
                 f"last event {last.get('kind')!r} at line {last['_line']}; manifest status {status!r}" if last
                 else "an empty log")
    elif stop is not None:
        d = stop.get("data") if isinstance(stop.get("data"), dict) else {}
        if d.get("status") != status:
            f.defect("run.status", MANIFEST, f"status disagrees with the stop record at {EVENTS}:{stop['_line']}",
                     repr(d.get("status")), repr(status))
        elif d.get("reason") != man.get("stop_reason"):
            f.defect("run.status", MANIFEST, f"stop_reason disagrees with the stop record at "
                     f"{EVENTS}:{stop['_line']}", repr(d.get("reason")), repr(man.get("stop_reason")))
        elif status in ("aborted", "failed"):
            f.warning("run.status", MANIFEST, f"the run is {status}: {man.get('stop_reason')} (collect --resume "
                      "continues it)")
    p = a.protocol
    if status == "complete" and p.planner is not None:
        # A closed-loop run owes a total: its policy chose the positions (docs/plan.md, "Closed-loop collection").
        owed = p.positions.count * p.positions.cycles_per_position
        if len(a.records) < owed:
            f.defect("run.count", MANIFEST, "the closed-loop run is complete, but it has fewer cycles than the "
                     "protocol asks for (positions.count × positions.cycles_per_position)", owed, len(a.records))
    elif status == "complete":
        count = Counter(r["position_id"] for r in a.records)
        for pid in range(1, p.positions.count + 1):
            if count.get(pid, 0) < p.positions.cycles_per_position:
                f.defect("run.count", f"position {pid}", "the run is complete, but this position has fewer "
                         "cycles than the protocol asks for", p.positions.cycles_per_position, count.get(pid, 0))
    for cid, line in a.open_cycles:
        if a.crashed:
            f.info("events.open", f"{EVENTS}:{line}", f"cycle {cid} was in flight when the run stopped",
                   cycle=cid)
        else:
            f.warning("events.open", f"{EVENTS}:{line}", f"cycle {cid} started but was never committed or aborted",
                      "cycle_committed or cycle_aborted", "neither", cycle=cid)
    n_sessions = sum(e.get("kind") == EventKind.SESSION_STARTED for e in evs)
    if isinstance(man.get("sessions"), list) and len(man["sessions"]) != n_sessions and a.events.present:
        f.warning("run.sessions", MANIFEST, f"sessions lists {len(man['sessions'])}, {EVENTS} started "
                  f"{n_sessions}", n_sessions, len(man["sessions"]))


