"""The run: creating it, resuming it, and its single writer.

Workers (processes, or a distributed engine later) send events and finished cycles here; only this writer touches
the run directory, so ids, indices and the event hash chain stay consistent however many rigs work at once.
"""

from __future__ import annotations

import json
import os
import socket
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.processing import realised_positions
from orchestrator.runformat import layout as L
from orchestrator.runformat.index import cycle_row, write_index
from orchestrator.runformat.layout import EventLog, RunLayout
from orchestrator.runformat.schema import EventKind
from orchestrator.runlock import RunLock, RunLocked
from orchestrator.version import software

INDEX_EVERY = 50  # rewrite cycles.parquet after this many commits (and always at the end)


class RunError(RuntimeError):
    """A run that cannot be created or resumed as asked; the message says why and what to do."""


def new_run_id() -> str:
    return datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]


def diff_dicts(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Paths where two JSON-like values differ, e.g. ['protocol.fill.target_kg: 6.5 != 6.0']."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += diff_dicts(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b):
        out = []
        for i, (x, y) in enumerate(zip(a, b)):
            out += diff_dicts(x, y, f"{prefix}[{i}]")
        return out
    return [] if a == b else [f"{prefix}: {a!r} in the run, {b!r} now"]


@dataclass
class RunWriter:
    layout: RunLayout
    manifest: dict
    events: EventLog
    next_index: int = 0
    rows: list[dict] = field(default_factory=list)
    committed_ids: set[str] = field(default_factory=set)
    since_index: int = 0
    lock: RunLock | None = None

    # --- creation and resume -------------------------------------------------------------------------------
    @classmethod
    def create(cls, out: Path, protocol: dict, rig: dict, seed: int, positions_xy: list, run_id: str | None = None
               ) -> "RunWriter":
        run_id = run_id or new_run_id()
        root = Path(out) / run_id
        if root.exists():
            raise RunError(f"{root} exists already: pick another --out or resume it with --resume {root}")
        try:
            root.mkdir(parents=True)
            lock = RunLock.acquire(root)
        except OSError as e:
            raise RunError(f"--out {out}: cannot create the run there ({e.strerror}); give a writable folder") from e
        lay = RunLayout(root)
        lay.cycles.mkdir()
        now = L.utc_now()
        manifest = {"format_version": L.FORMAT_VERSION, "run_id": run_id, "status": "running",
                    "stop_reason": None, "protocol": protocol, "rig": rig, "seed": seed,
                    "software": software(),
                    "commanded_positions_xy_m": positions_xy, "devices": {}, "sessions": [],
                    "created": now, "updated": now}
        w = cls(lay, manifest, EventLog(lay.events), lock=lock)
        w.set_status("running", None)
        w.events.append(EventKind.RUN_CREATED, None, None, {"run_id": run_id, "seed": seed})
        w.write_index()
        return w

    @classmethod
    def resume(cls, root: Path, protocol: dict | None, rig: dict | None, force: bool = False) -> "RunWriter":
        lay = RunLayout(Path(root))
        if not lay.root.is_dir():
            raise RunError(f"--resume {root}: no such directory; give the path of a run (runs/<run id>)")
        if not lay.manifest.exists():
            raise RunError(f"{root}: no manifest.json, this is not a run directory")
        try:
            lock = RunLock.acquire(lay.root)  # before anything is read or touched: one writer per run
        except RunLocked as e:
            raise RunError(str(e)) from e
        except OSError as e:
            raise RunError(f"{root}: cannot lock the run for writing ({e.strerror})") from e
        try:
            return cls._resume(lay, lock, protocol, rig, force)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _resume(cls, lay: RunLayout, lock: RunLock, protocol: dict | None, rig: dict | None, force: bool
                ) -> "RunWriter":
        root = lay.root
        manifest = lay.read_manifest()
        version = manifest.get("format_version")
        if version != L.FORMAT_VERSION:
            # One format per run: a v1 run's cycles would otherwise mix two load encodings and two sample policies.
            commit = (manifest.get("software") or {}).get("commit")
            older = f" (software commit {commit}, its manifest's software.commit)" if commit else ""
            raise RunError(f"{root}: run format version {version!r}; this software writes version "
                           f"{L.FORMAT_VERSION} and does not add to a run of another version. Resume it with the "
                           f"software that wrote it{older}, or start a new run; audit, train and evaluate read it "
                           f"as it is")
        diffs = []
        if protocol is not None:
            diffs += diff_dicts(manifest["protocol"], protocol, "protocol")
        if rig is not None:
            diffs += diff_dicts(manifest["rig"], rig, "rig")
        if diffs and not force:
            raise RunError(f"{root}: the protocol or rig differ from the run's; resume with the run's own settings "
                           "(omit --protocol/--rig/--positions/--cycles) or pass --force:\n  " + "\n  ".join(diffs))
        events = EventLog(lay.events)
        w = cls(lay, manifest, events, lock=lock)
        if events.truncated_bytes:
            events.append(EventKind.LOG_RECOVERED, None, None, {"truncated_bytes": events.truncated_bytes})
        if diffs:
            events.append(EventKind.RESUME_FORCED, None, None, {"differences": diffs})
        for partial in lay.partial_cycle_dirs():
            dest = lay.quarantine_dir(partial, "partial cycle directory found on resume (never committed)")
            events.append(EventKind.QUARANTINED, None, partial.name.removeprefix(L.TMP_PREFIX),
                          {"from": str(partial.relative_to(lay.root)), "to": str(dest.relative_to(lay.root))})
        dir_of = {}
        records = []
        for d in lay.committed_cycle_dirs():
            records.append(lay.read_cycle(d))
            dir_of.setdefault(records[-1]["cycle_id"], d)
        w.rows = [cycle_row(r) for r in records]
        w.committed_ids = {r["cycle_id"] for r in records}
        w.next_index = 1 + max((r["index"] for r in records), default=-1)
        logged = {e["cycle"] for e in L.read_events(lay.events) if e["kind"] == EventKind.CYCLE_COMMITTED}
        started: dict[str, dict] = {}
        closed = set(logged)
        for e in L.read_events(lay.events):
            if e["kind"] == EventKind.CYCLE_START:
                started[e["cycle"]] = e
            elif e["kind"] == EventKind.CYCLE_ABORTED:
                closed.add(e["cycle"])
        for cid in sorted(w.committed_ids - logged):
            # Renamed into place, but the writer died before logging it: its bytes are gone from memory, so the
            # hashes are read back from disk now, and the event says so (they vouch for the content from here on).
            events.append(EventKind.CYCLE_COMMITTED, None, cid, {"recovered": True, "files": L.hash_cycle_files(dir_of[cid]),
                                                         "files_hashed": L.RECOVERED_HASHES})
        for cid in started:
            if cid not in closed and cid not in w.committed_ids:
                events.append(EventKind.CYCLE_ABORTED, None, cid, {"reason": "in flight when the run stopped; found on resume"})
        w.set_status("running", None)
        w.write_index()
        return w

    # --- writing ----------------------------------------------------------------------------------------------
    def event(self, kind: str, state: str | None, cycle: str | None, data: dict) -> None:
        self.events.append(kind, state, cycle, data)

    def commit(self, record: dict, images: dict[str, bytes], loads: dict[str, np.ndarray] | bytes) -> dict:
        if record["cycle_id"] in self.committed_ids:
            raise RunError(f"cycle {record['cycle_id']} committed twice")
        record = dict(record, index=self.next_index)
        written = self.layout.commit_cycle(record, images, loads)
        self.next_index += 1
        self.committed_ids.add(record["cycle_id"])
        self.rows.append(cycle_row(record))
        self.events.append(EventKind.CYCLE_COMMITTED, "record", record["cycle_id"],
                           {"index": record["index"], "valid": record["valid"],
                            "invalid_reasons": record["invalid_reasons"], "worker": record.get("worker"),
                            "files": written.files})
        self.events.sync()
        self.since_index += 1
        if self.since_index >= INDEX_EVERY:
            self.write_index()
        return record

    def write_index(self) -> None:
        write_index(self.layout.index, self.rows)
        self.since_index = 0

    def set_status(self, status: str, reason: str | None) -> None:
        if status == "running":
            # Who writes the run now: tells a live run from a crashed one (a pid that no longer runs).
            self.manifest["writer"] = {"pid": os.getpid(), "host": socket.gethostname(), "since": L.utc_now()}
            self.manifest["events_end"] = None
        self.manifest["status"] = status
        self.manifest["stop_reason"] = reason
        self.layout.write_manifest(self.manifest)

    def add_session(self, info: dict) -> int:
        self.manifest.setdefault("sessions", []).append(info)
        self.layout.write_manifest(self.manifest)
        return len(self.manifest["sessions"])

    def realised_positions(self) -> dict[str, dict]:
        """Paper Eq. 2 over the committed cycles: mean CoG after the first dump of each fill, per position."""
        recs = [{"position_id": r["position_id"], "dump_index": r["dump_index"], "valid": r["valid"],
                 "cog_after_m": None if r.get("cog_after_x_m") is None else [r["cog_after_x_m"], r["cog_after_y_m"]]}
                for r in self.rows]
        return {str(k): v for k, v in realised_positions(recs).items()}

    def finish(self, status: str, reason: str) -> None:
        """Close the run: index, realised positions, the stop record, and in the manifest the log's length and last
        line's hash (so an edited or dropped last line is detectable) instead of the live writer."""
        self.write_index()
        self.manifest["realised_positions"] = self.realised_positions()
        self.events.append(EventKind.RUN_STOPPED, None, None, {"status": status, "reason": reason,
                                                       "cycles": len(self.committed_ids)})
        self.events.close()
        self.manifest["events_end"] = {"lines": self.events.seq, "last_sha256": self.events.prev}
        self.manifest["writer"] = None
        self.set_status(status, reason)
        if self.lock is not None:
            self.lock.release()

    def counts_by_position(self) -> dict[int, int]:
        """Committed cycles per position, where they were dumped (`remaining_quota` turns them into what is owed)."""
        out: dict[int, int] = {}
        for r in self.rows:
            out[int(r["position_id"])] = out.get(int(r["position_id"]), 0) + 1
        return out


def remaining_quota(protocol, done: dict[int, int]) -> dict[int, int]:
    """What a run still owes per position, given its committed cycles per position (`counts_by_position`).

    A closed-loop run (its protocol has a `planner`) owes a total, `count × cycles_per_position`, not a number per
    position: its policy picks the positions. What it still owes is spread over positions 1..count in turn, so
    `split_quota` shares it among workers as any run's; a closed-loop worker's schedule takes only its share's sum
    (`orchestrator.policy.PlannedSchedule`)."""
    count, per = protocol.positions.count, protocol.positions.cycles_per_position
    if protocol.planner is not None:
        left = count * per - sum(done.values())
        spread = {p: left // count + (1 if p <= left % count else 0) for p in range(1, count + 1)}
        return {p: n for p, n in spread.items() if n > 0}
    return {p: per - done.get(p, 0) for p in range(1, count + 1) if per - done.get(p, 0) > 0}

def split_quota(remaining: dict[int, int], workers: int) -> list[dict[int, int]]:
    """Share the remaining cycles of each position among workers as evenly as possible (whole fills stay with one
    worker only approximately: each worker fills its own box)."""
    shares = [dict() for _ in range(workers)]
    k = 0
    for pos, n in sorted(remaining.items()):
        for i in range(workers):
            part = n // workers + (1 if i < n % workers else 0)
            if part:
                shares[(i + k) % workers][pos] = shares[(i + k) % workers].get(pos, 0) + part
        k += n % workers
    return [s for s in shares if s]


def load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())
