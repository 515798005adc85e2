"""`audit --repair`: make a damaged run consistent again without losing a byte.

What it does, in order, each step only when the audit found the problem (so a second run does nothing):
1. a torn last line of `events.jsonl` is saved under `quarantine/` and cut (as a resume would);
2. partial cycle directories, and committed ones that are incomplete (record, images or load samples missing or
   broken) or that duplicate another cycle's id, move to `quarantine/` (never deleted), each logged `quarantined`;
3. committed cycles the log does not know are logged `cycle_committed` (recovered, with the hashes of their files
   as they are on disk now, marked so); cycles left in flight by a crash are logged `cycle_aborted`;
4. `cycles.parquet` is rebuilt from the records when it is missing, unreadable, or disagrees with them (the old
   one is kept under `quarantine/`);
5. the status: a crashed run (no stop record) gets one, and the manifest's status follows the stop record;
6. a stopped run whose log it appended to gets the new end in the manifest's `events_end` (as a writer's stop
   does), unless the old end record or the chain was already contradicted.

Edited data and a broken hash chain are evidence, not damage: repair leaves them as found and says so. A cycle
whose files no longer match the hashes of its commit is never re-hashed, and a commit event without hashes (a run
written before they were recorded) never gets any: the hashes vouch for the bytes as they were written.
Every event repair appends carries `"repaired": true`.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from pathlib import Path
from typing import Callable

from orchestrator.audit.model import RunAudit
from orchestrator.audit.runner import audit_run
from orchestrator.audit.findings import DEFECT
from orchestrator.runformat.index import rebuild_index
from orchestrator.runformat.layout import CYCLES, EVENTS, INDEX, QUARANTINE, RECOVERED_HASHES, TMP_PREFIX, EventLog, RunLayout, \
    hash_cycle_files
from orchestrator.runlock import LOCK_FILE, RunLock, RunLocked
from orchestrator.runformat.schema import EventKind

LIVE_WINDOW_S = 60.0  # a 'running' run whose log changed this recently may still have a writer: hands off
INDEX_CHECKS = ("index.missing", "index.unreadable", "index.rows", "index.values", "index.duplicate", "index.columns")


class _Log:
    """Appends repair events lazily, only once there is something to say."""

    def __init__(self, lay: RunLayout, usable: bool) -> None:
        self.lay, self.usable, self.log = lay, usable, None

    def append(self, kind: str, cycle: str | None, data: dict) -> None:
        if not self.usable:
            return
        if self.log is None:
            self.log = EventLog(self.lay.events)
        self.log.append(kind, None, cycle, dict(data, repaired=True))

    def close(self) -> None:
        if self.log is not None:
            self.log.close()


def repair_run(root: Path | str, *, all_images: bool = False, live_window_s: float = LIVE_WINDOW_S,
               progress: Callable[[int, int], None] | None = None) -> RunAudit:
    """Repair one run; returns the audit made after the repair, with `repairs` saying what was done (and not)."""
    lay = RunLayout(Path(root))
    before = audit_run(lay.root, all_images=all_images, progress=progress)
    if before.unreadable is not None:
        before.repairs.append("nothing done: the run cannot be read")
        return before
    man = dict(before.manifest)
    # A run written by this version has a lock file: a free lock proves its writer is gone, whatever the log's age.
    # Older runs have none; for them a recently changed log still means hands off (and nothing is touched).
    if not (lay.root / LOCK_FILE).exists():
        age = time.time() - lay.events.stat().st_mtime if lay.events.exists() else float("inf")
        if man.get("status") == "running" and age < live_window_s:
            before.repairs.append(f"nothing done: status is 'running' and {EVENTS} changed {age:.0f} s ago, so a "
                                  f"writer may still be at work; stop it (or wait {live_window_s:.0f} s) and repeat")
            return before
    try:
        lock = RunLock.acquire(lay.root, what="audit --repair")
    except RunLocked as e:
        before.repairs.append(f"nothing done: {e}")
        return before
    try:
        return _repair_locked(lay, before, man, all_images, progress)
    finally:
        lock.release()


def _repair_locked(lay: RunLayout, before: RunAudit, man: dict, all_images: bool,
                   progress: Callable[[int, int], None] | None) -> RunAudit:
    actions: list[str] = []
    ev = before.events
    log = _Log(lay, ev.present and ev.last_line_ok)
    try:
        _cut_torn_tail(lay, before, log, actions)
        moved = _quarantine(lay, before, log, actions)
        _log_commits(lay, before, moved, log, actions)
        _rebuild_index(lay, before, moved, actions)
        _close(lay, before, man, moved, log, actions)
    finally:
        log.close()
    _record_log_end(lay, before, man, log, actions)
    after = audit_run(lay.root, all_images=all_images, progress=progress)
    after.repairs = actions or ["nothing to repair"]
    if not log.usable and (before.crashed or moved):
        after.repairs.append(f"repairs not logged: {EVENTS} is missing or its last line does not parse")
    left = Counter(f.check for f in after.findings.items if f.severity == DEFECT)
    if left:
        after.repairs.append("left as found (evidence, not damage; see the findings): "
                             + ", ".join(f"{k} ×{v}" for k, v in sorted(left.items())))
    return after


def _cut_torn_tail(lay: RunLayout, a: RunAudit, log: _Log, actions: list[str]) -> None:
    if not a.events.torn_bytes:
        return
    data = lay.events.read_bytes()
    tail = data[data.rfind(b"\n") + 1:]
    lay.quarantine.mkdir(exist_ok=True)
    saved = lay.quarantine / f"{EVENTS}.torn-{int(time.time() * 1e6)}"
    with open(saved, "wb") as fh:
        fh.write(tail)
        fh.flush()
        os.fsync(fh.fileno())
    if not log.usable:
        actions.append(f"saved the torn last line of {EVENTS} as {QUARANTINE}/{saved.name} (not cut: the log "
                       "cannot be appended to)")
        return
    log.append(EventKind.LOG_RECOVERED, None, {"truncated_bytes": len(tail), "saved_to": f"{QUARANTINE}/{saved.name}"})
    actions.append(f"cut the torn last line of {EVENTS} ({len(tail)} bytes), saved as {QUARANTINE}/{saved.name}")


def _quarantine(lay: RunLayout, a: RunAudit, log: _Log, actions: list[str]) -> set[str]:
    moved: set[str] = set()
    for p in lay.partial_cycle_dirs():
        dest = lay.quarantine_dir(p, "partial cycle directory (never committed); moved by audit --repair")
        cid = p.name.removeprefix(TMP_PREFIX)
        log.append(EventKind.QUARANTINED, cid, {"from": f"{CYCLES}/{p.name}", "to": f"{QUARANTINE}/{dest.name}",
                                        "reason": "partial cycle directory"})
        actions.append(f"moved the partial {CYCLES}/{p.name} to {QUARANTINE}/{dest.name}")
    for s in a.scans:
        why = s.incomplete
        if s.name in a.impostors:
            why = f"duplicates the id of cycle {a.impostors[s.name]}"
        if why is None:
            continue
        src = lay.cycle_dir(s.name)
        dest = lay.quarantine_dir(src, f"{why}; moved by audit --repair")
        rec = s.record or {}
        data = {"from": f"{CYCLES}/{s.name}", "to": f"{QUARANTINE}/{dest.name}", "reason": why}
        for key in ("index", "fill_id", "dump_index"):
            if key in rec:
                data[key] = rec[key]
        log.append(EventKind.QUARANTINED, rec.get("cycle_id") if isinstance(rec.get("cycle_id"), str) else s.name, data)
        moved.add(s.name)
        actions.append(f"moved {CYCLES}/{s.name} to {QUARANTINE}/{dest.name} ({why})")
    return moved


def _log_commits(lay: RunLayout, a: RunAudit, moved: set[str], log: _Log, actions: list[str]) -> None:
    logged = {e.get("cycle") for e in a.events.events if e.get("kind") == EventKind.CYCLE_COMMITTED}
    for s in a.scans:
        rec = s.record
        if s.name in moved or rec is None or not s.schema_ok or s.name in a.impostors:
            continue
        if rec["cycle_id"] not in logged:
            log.append(EventKind.CYCLE_COMMITTED, rec["cycle_id"], {"index": rec["index"], "valid": rec["valid"],
                                                            "invalid_reasons": rec["invalid_reasons"],
                                                            "recovered": True,
                                                            "files": hash_cycle_files(lay.cycle_dir(s.name)),
                                                            "files_hashed": RECOVERED_HASHES})
            actions.append(f"logged cycle_committed for {rec['cycle_id']} (on disk, missing from {EVENTS}), with "
                           "the hashes of its files as they are now")
    for cid, line in a.open_cycles:
        log.append(EventKind.CYCLE_ABORTED, cid, {"reason": "in flight when the run stopped; found by audit --repair"})
        actions.append(f"logged cycle_aborted for {cid} (started at {EVENTS}:{line}, never finished)")


def _rebuild_index(lay: RunLayout, a: RunAudit, moved: set[str], actions: list[str]) -> None:
    stale = sorted({f.check for f in a.findings.items if f.check in INDEX_CHECKS})
    if not stale and not moved:
        return
    if lay.index.exists():  # the old index may be evidence (of an edited record): kept, not overwritten
        lay.quarantine.mkdir(exist_ok=True)
        what = "unreadable" if "index.unreadable" in stale else "replaced"
        keep = lay.quarantine / f"{INDEX}.{what}-{int(time.time() * 1e6)}"
        os.replace(lay.index, keep)
        actions.append(f"kept the {what} {INDEX} as {QUARANTINE}/{keep.name}")
    n = rebuild_index(lay)
    why = ", ".join(stale) if stale else "cycles were quarantined"
    actions.append(f"rebuilt {INDEX} from the records: {n} cycles ({why})")


def _close(lay: RunLayout, a: RunAudit, man: dict, moved: set[str], log: _Log, actions: list[str]) -> None:
    p = a.protocol
    stop = next((e for e in reversed(a.events.events) if e.get("kind") == EventKind.RUN_STOPPED), None)
    stop_data = (stop.get("data") or {}) if stop else {}
    counts = Counter(r["position_id"] for r in a.records if r["cycle_id"] not in moved)
    n = sum(counts.values())
    total = p.positions.count * p.positions.cycles_per_position
    if p.planner is not None:  # closed loop: a total, whichever positions the policy chose
        complete = n >= total
    else:
        complete = all(counts.get(pid, 0) >= p.positions.cycles_per_position
                       for pid in range(1, p.positions.count + 1))
    if a.crashed:
        status, reason = (("complete", "all cycles done; the stop record was missing (closed by audit --repair)")
                          if complete else ("failed", f"crashed with {n} of {total} cycles (no stop record; closed "
                                                      "by audit --repair)"))
    elif stop_data.get("status") == "complete" and not complete:
        status, reason = "failed", f"{n} of {total} cycles after audit --repair quarantined incomplete ones"
    else:
        status, reason = stop_data.get("status"), stop_data.get("reason")
    if status is None:
        return
    if a.crashed or (status, reason) != (stop_data.get("status"), stop_data.get("reason")):
        if log.usable:
            log.append(EventKind.RUN_STOPPED, None, {"status": status, "reason": reason, "cycles": n})
            actions.append(f"logged run_stopped: {status} ({reason})")
    if (man.get("status"), man.get("stop_reason")) != (status, reason):
        old = man.get("status")
        man["status"], man["stop_reason"] = status, reason
        lay.write_manifest(man)
        actions.append(f"set the manifest status from {old!r} to {status!r} ({reason})")


def _record_log_end(lay: RunLayout, a: RunAudit, man: dict, log: _Log, actions: list[str]) -> None:
    """Lines appended to a stopped run's log would otherwise contradict the manifest's `events_end` (events.end):
    record the new end, as a writer's stop does. Not when the old end or the chain was already contradicted before
    the repair: recording a new end then would cover whatever was appended or changed (evidence, left as found)."""
    if log.log is None or man.get("status") in (None, "running"):
        return
    if any(f.severity == DEFECT and f.check in ("events.end", "events.chain") for f in a.findings.items):
        return
    lines = lay.events.read_bytes().count(b"\n")
    man["events_end"] = {"lines": lines, "last_sha256": log.log.prev}
    man["writer"] = None
    lay.write_manifest(man)
    actions.append(f"recorded the log's new end in the manifest (events_end: {lines} lines, final chain hash "
                   f"{log.log.prev})")
