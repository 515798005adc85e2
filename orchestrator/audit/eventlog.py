"""Checks of `events.jsonl` on its own: framing, fields, the SHA-256 chain, sequence numbers, and time.

The chain is checked on the exact bytes of each line (what the writer hashed), before any parsing, so an edit that
keeps the JSON valid is still found: line k's `prev_sha256` must be the SHA-256 of line k−1, so the first broken
line is the one after the edit (or after a removed line).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from datetime import datetime

from orchestrator.audit.findings import Findings, short
from orchestrator.runformat.layout import EVENTS, GENESIS, RunLayout
from orchestrator.runformat.schema import EVENT_FIELDS, EventKind

FIELDS = EVENT_FIELDS
_KINDS = frozenset(EventKind)
WALL_CLOCK_SLACK_S = 1.0  # NTP may step the wall clock back a little; `mono` is the clock that must not go back
# A new writer process (resume, repair) restarts the monotonic clock after a reboot; these are the first events such
# a process can append (a resume closes cycles left in flight with cycle_aborted), so `mono` may drop only at them.
_RESTART_KINDS = {EventKind.LOG_RECOVERED, EventKind.RESUME_FORCED, EventKind.QUARANTINED, EventKind.SESSION_STARTED,
                  EventKind.CYCLE_ABORTED}


@dataclass
class EventScan:
    """The parsed log: `events` are the lines that parsed, each with its 1-based line number under '_line'."""

    present: bool = False
    n_lines: int = 0
    events: list[dict] = field(default_factory=list)
    torn_bytes: int = 0
    last_line_ok: bool = True  # the last complete line parses (a writer can append after it)
    chain_broken_at: int | None = None
    last_sha256: str = GENESIS


def _may_start_writer(e: dict) -> bool:
    data = e.get("data") if isinstance(e.get("data"), dict) else {}
    return e.get("kind") in _RESTART_KINDS or bool(data.get("recovered")) or bool(data.get("repaired"))


def _parse_time(s) -> float | None:
    if not isinstance(s, str):
        return None
    try:
        return datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return None


def scan_events(layout: RunLayout, f: Findings) -> EventScan:
    out = EventScan()
    try:
        data = layout.events.read_bytes()
    except FileNotFoundError:
        f.defect("events.file", EVENTS, "missing: every run has its append-only event log")
        return out
    except OSError as e:
        f.defect("events.file", EVENTS, f"cannot be read ({e.strerror})")
        return out
    out.present = True
    end = data.rfind(b"\n") + 1
    if end < len(data):
        out.torn_bytes = len(data) - end
        n = data[:end].count(b"\n") + 1
        f.defect("events.torn", f"{EVENTS}:{n}",
                 f"torn last line ({out.torn_bytes} bytes without a newline): the writer was killed mid-write; "
                 "audit --repair saves it under quarantine/ and cuts it", "a newline-terminated line",
                 short(data[end:end + 40]))
    lines = data[:end].split(b"\n")[:-1] if end else []
    out.n_lines = len(lines)
    prev_hash = GENESIS
    breaks: list[int] = []
    expected_seq = 0
    last_time: float | None = None
    last_mono: float | None = None
    for i, raw in enumerate(lines):
        no = i + 1
        where = f"{EVENTS}:{no}"
        try:
            e = json.loads(raw)
        except ValueError as err:
            e = None
            f.defect("events.json", where, f"not valid JSON ({err})")
        if e is not None and not isinstance(e, dict):
            f.defect("events.json", where, "not a JSON object", "an object", type(e).__name__)
            e = None
        if e is None:
            prev_hash = hashlib.sha256(raw).hexdigest()
            if no == len(lines):
                out.last_line_ok = False
            expected_seq += 1
            continue
        missing = [k for k in FIELDS if k not in e]
        if missing:
            f.defect("events.fields", where, f"lacks {', '.join(missing)}", ", ".join(FIELDS),
                     ", ".join(k for k in e if not k.startswith("_")))
        if isinstance(e.get("kind"), str) and e["kind"] not in _KINDS:
            f.warning("events.kind", where, "an event kind this software does not know (written by a newer "
                      "version?)", "one of runformat.schema.EventKind", short(e["kind"]))
        prev = e.get("prev_sha256")
        if prev != prev_hash:
            if not breaks:
                if i == 0:
                    msg = "hash chain broken: the first line's prev_sha256 must be 64 zeros"
                else:
                    msg = (f"hash chain broken: prev_sha256 is not the SHA-256 of line {i}; line {i} was edited, "
                           f"or lines were removed or inserted before line {no}")
                f.defect("events.chain", where, msg, prev_hash[:16] + "…",
                         (str(prev)[:16] + "…") if prev is not None else "no prev_sha256")
                out.chain_broken_at = no
            breaks.append(no)
        prev_hash = hashlib.sha256(raw).hexdigest()
        seq = e.get("seq")
        if seq != expected_seq:
            if isinstance(seq, int) and not isinstance(seq, bool) and seq > expected_seq:
                gap = f": {seq - expected_seq} line(s) missing before line {no}"
            else:
                gap = ""
            f.defect("events.seq", where, "sequence number out of order" + gap, expected_seq, short(seq))
        expected_seq = (seq + 1) if isinstance(seq, int) and not isinstance(seq, bool) else expected_seq + 1
        t = _parse_time(e.get("time"))
        if t is None and "time" in e:
            f.defect("events.time", where, "time is not an ISO 8601 timestamp", "e.g. 2026-01-01T12:00:00.000000Z",
                     short(e.get("time")))
        elif t is not None and last_time is not None and t < last_time - WALL_CLOCK_SLACK_S:
            f.warning("events.time", where, f"wall-clock time went back {last_time - t:.1f} s",
                      "non-decreasing time", e.get("time"))
        if t is not None:
            last_time = t if last_time is None else max(last_time, t)
        mono = e.get("mono")
        if isinstance(mono, (int, float)) and not isinstance(mono, bool) and math.isfinite(mono):
            if last_mono is not None and mono < last_mono and not _may_start_writer(e):
                f.defect("events.mono", where, f"monotonic time went back {last_mono - mono:.6f} s within one "
                         "writer", f"≥ {last_mono:.6f}", f"{mono:.6f}")
            last_mono = mono
        elif "mono" in e:
            f.defect("events.fields", where, "mono is not a number (monotonic seconds)", "a number", short(mono))
        if not isinstance(e.get("data"), dict) and "data" in e:
            f.defect("events.fields", where, "data is not an object", "an object", short(e.get("data")))
        e["_line"] = no
        out.events.append(e)
    if len(breaks) > 1:
        rest = breaks[1:]
        f.defect("events.chain", EVENTS, f"{len(rest)} more chain break(s) after line {breaks[0]}: lines "
                 + ", ".join(map(str, rest[:10])) + (" …" if len(rest) > 10 else ""))
    if out.events:
        first = out.events[0]
        if first["_line"] != 1 or first.get("kind") != EventKind.RUN_CREATED:
            f.defect("events.first", f"{EVENTS}:1", "the log does not open with run_created", "run_created",
                     short(first.get("kind")))
    elif out.n_lines == 0:
        f.defect("events.first", EVENTS, "the log is empty: run_created is always its first line")
    out.last_sha256 = hashlib.sha256(lines[-1]).hexdigest() if lines else GENESIS
    return out


def check_log_end(scan: EventScan, manifest: dict | None, f: Findings) -> None:
    """The chain cannot protect the last lines (nothing follows them); the manifest's `events_end`, written at each
    stop, does: the log must still have that many lines ending in that hash (later sessions only append)."""
    end = (manifest or {}).get("events_end")
    if not scan.present or not isinstance(end, dict) or (manifest or {}).get("status") == "running":
        return
    lines, sha = end.get("lines"), end.get("last_sha256")
    if scan.n_lines != lines:
        f.defect("events.end", EVENTS, "the log's length differs from the one recorded at the stop (lines were "
                 "removed or appended after it)", f"{lines} lines", f"{scan.n_lines} lines")
    elif scan.last_sha256 != sha:
        f.defect("events.end", f"{EVENTS}:{scan.n_lines}", "the last line is not the one recorded at the stop "
                 "(it was edited)", str(sha)[:16] + "…", scan.last_sha256[:16] + "…")
