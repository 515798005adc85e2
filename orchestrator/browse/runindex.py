"""What the run browser knows of a run: a compact index of every committed cycle, kept up to date while `collect`
writes, each cycle's record and photographs, and the run's audit (run in the background: it takes seconds to
minutes, and the page must not wait for it).

The index starts from `cycles.parquet` (a few columns of it: 9 000 cycles read in tens of milliseconds) and adds the
cycle directories it does not list: `collect` rewrites the file every 50 commits, and a directory under its final
name is a committed cycle (the rename is the commit). `refresh()` looks again only when the cycles folder changed.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from orchestrator.display import TRACE_BINS, box_of, load_trace, roi_polygon
from orchestrator.runformat.index import image_path, state_before
from orchestrator.runformat.layout import CYCLE_RECORD, READ_VERSIONS, TMP_PREFIX, RunLayout

#: The columns of cycles.parquet the index takes (format 1 and 2 both have them).
COLUMNS = ("cycle_id", "index", "position_id", "fill_id", "dump_index", "valid", "invalid_reasons",
           "bucket_mass_kg")


class NotARun(Exception):
    """The directory cannot be browsed: no such directory, no readable manifest, or a format this software does
    not read (exit 2)."""


def read_manifest(lay: RunLayout) -> dict:
    if not lay.root.is_dir():
        raise NotARun(f"{lay.root}: no such run directory")
    try:
        manifest = json.loads(lay.manifest.read_text())
    except FileNotFoundError as e:
        raise NotARun(f"{lay.root}: no {lay.manifest.name}, this is not a run directory") from e
    except (OSError, ValueError) as e:
        raise NotARun(f"{lay.manifest}: unreadable ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format_version") not in READ_VERSIONS:
        version = manifest.get("format_version") if isinstance(manifest, dict) else None
        raise NotARun(f"{lay.root}: run format version {version!r}; this software reads "
                      f"{', '.join(map(str, READ_VERSIONS))}")
    return manifest


def _row(r: dict) -> dict:
    reasons = r.get("invalid_reasons") or []
    return {"cycle_id": r["cycle_id"], "index": int(r["index"]), "position_id": int(r["position_id"]),
            "fill_id": str(r["fill_id"]), "dump_index": int(r["dump_index"]), "valid": bool(r["valid"]),
            "invalid_reasons": ";".join(reasons) if isinstance(reasons, list) else str(reasons),
            "bucket_mass_kg": r.get("bucket_mass_kg")}


def _parquet_rows(path: Path) -> list[dict]:
    """The index columns of cycles.parquet, or [] where it is missing or unreadable (the records are the truth)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path, columns=list(COLUMNS)).to_pydict()
    except (OSError, ValueError, KeyError, pa.ArrowException):
        return []
    return [{k: table[k][i] for k in COLUMNS} for i in range(len(table["cycle_id"]))]


class RunIndex:
    """The committed cycles of one run, in commit order, as rows of COLUMNS (`invalid_reasons` joined by ';').
    Raises NotARun for a directory it cannot read as a run."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.layout = RunLayout(self.root)
        self.manifest = read_manifest(self.layout)
        self.box = box_of(self.manifest)
        self.rows: list[dict] = []
        self._known: dict[str, int] = {}  # cycle id → its position in rows
        self._lock = threading.Lock()
        self._manifest_mtime = self._mtime(self.layout.manifest)
        self._cycles_mtime = self._mtime(self.layout.cycles)
        on_disk = set(self._committed_names())
        for r in sorted((r for r in _parquet_rows(self.layout.index) if r["cycle_id"] in on_disk),
                        key=lambda r: r["index"]):
            self._add(dict(r, valid=bool(r["valid"])))
        self._add_new(on_disk)

    @staticmethod
    def _mtime(path: Path) -> int | None:
        try:
            return os.stat(path).st_mtime_ns
        except OSError:
            return None

    def _committed_names(self) -> list[str]:
        try:
            with os.scandir(self.layout.cycles) as it:
                return [e.name for e in it if not e.name.startswith(TMP_PREFIX) and e.is_dir()]
        except OSError:
            return []

    def _add(self, row: dict) -> None:
        self._known[row["cycle_id"]] = len(self.rows)
        self.rows.append(row)

    def _add_new(self, names) -> int:
        new = []
        for name in set(names) - self._known.keys():
            try:
                new.append(_row(self.layout.read_cycle(self.layout.cycle_dir(name))))
            except (OSError, ValueError, KeyError, TypeError):
                continue  # a damaged record: audit says what is wrong with it
        for r in sorted(new, key=lambda r: r["index"]):
            self._add(r)
        return len(new)

    def refresh(self) -> int:
        """Add the cycles committed since the last look; returns how many. Cheap when nothing changed."""
        with self._lock:
            mtime = self._mtime(self.layout.manifest)
            if mtime != self._manifest_mtime:
                try:
                    self.manifest = read_manifest(self.layout)
                    self._manifest_mtime = mtime
                except NotARun:
                    pass  # replaced while we read it: the next look gets it
            mtime = self._mtime(self.layout.cycles)
            if mtime == self._cycles_mtime:
                return 0
            self._cycles_mtime = mtime
            return self._add_new(self._committed_names())

    @property
    def status(self) -> str:
        return str(self.manifest.get("status"))

    def compact(self, start: int = 0) -> dict:
        """Rows from `start` on as columns (what the page loads: about 44 bytes a cycle): ids, positions, fills as
        numbers into `fills`, dumps, validity, bucket mass in grams, and the reasons of invalid cycles by row."""
        rows = self.rows[start:]
        fills: dict[str, int] = {}
        fill_col = [fills.setdefault(r["fill_id"], len(fills)) for r in rows]
        return {"start": start, "n": len(rows), "fills": list(fills), "id": [r["cycle_id"] for r in rows],
                "index": [r["index"] for r in rows], "pos": [r["position_id"] for r in rows], "fill": fill_col,
                "dump": [r["dump_index"] for r in rows], "valid": [1 if r["valid"] else 0 for r in rows],
                "bucket_g": [None if r["bucket_mass_kg"] is None else round(r["bucket_mass_kg"] * 1e3, 1)
                             for r in rows],
                "reasons": {str(k): r["invalid_reasons"] for k, r in enumerate(rows) if r["invalid_reasons"]}}

    def head(self) -> dict:
        m = self.manifest
        protocol = m.get("protocol") if isinstance(m.get("protocol"), dict) else {}
        views = (protocol.get("camera") or {}).get("viewpoints") if isinstance(protocol.get("camera"), dict) else None
        return {"run_id": m.get("run_id", self.root.name), "root": str(self.root), "status": self.status,
                "stop_reason": m.get("stop_reason"), "format_version": m.get("format_version"),
                "positions": len(m.get("commanded_positions_xy_m") or []), "views": views,
                "updated": m.get("updated"), "cycles": len(self.rows)}

    # --- one cycle ----------------------------------------------------------------------------------------
    def record(self, cycle_id: str) -> dict:
        """The cycle's record; KeyError for a cycle this index does not hold (nothing else is read)."""
        if cycle_id not in self._known:
            raise KeyError(cycle_id)
        return self.layout.read_cycle(self.layout.cycle_dir(cycle_id))

    def _previous(self, r: dict) -> dict | None:
        """The committed dump before `r` in its fill, from the index (no other record is read)."""
        want = (r["fill_id"], int(r["dump_index"]) - 1)
        for row in self.rows[max(0, self._known[r["cycle_id"]] - 64):self._known[r["cycle_id"]]][::-1]:
            if (row["fill_id"], row["dump_index"]) == want:
                return row
        return next((row for row in self.rows if (row["fill_id"], row["dump_index"]) == want), None)

    def cycle(self, cycle_id: str) -> dict:
        """What the page shows of a cycle: its record, each photograph with its path in the run and the box's
        opening in it, and whose photographs show the state before its dump (`state_before`)."""
        r = self.record(cycle_id)
        images = [{"view": im["view"], "phase": im.get("phase", "after"), "file": im["file"],
                   "path": image_path(cycle_id, im["file"]),
                   "width": (im.get("intrinsics") or {}).get("width"),
                   "height": (im.get("intrinsics") or {}).get("height"),
                   "roi": roi_polygon(im, self.box)} for im in r.get("images") or []]
        prev = self._previous(r) if int(r["dump_index"]) > 1 else None
        by_fill = {} if prev is None else {(prev["fill_id"], prev["dump_index"]): prev}
        before = state_before(r, by_fill)
        return {"record": r, "images": images,
                "state_before": None if before is None else {"cycle_id": before[0]["cycle_id"], "phase": before[1]}}

    def trace(self, cycle_id: str, bins: int = TRACE_BINS) -> dict:
        return load_trace(self.root, self.record(cycle_id), bins)

    def is_cycle_file(self, rel: str) -> Path | None:
        """The file at `rel` (cycles/<id>/<name>) if it is a photograph of a cycle this index holds, else None:
        nothing outside the run's cycle photographs is ever served."""
        parts = rel.split("/")
        if len(parts) != 3 or parts[0] != self.layout.cycles.name or parts[1] not in self._known:
            return None
        name = parts[2]
        if name.startswith(".") or name == CYCLE_RECORD or not name.lower().endswith((".png", ".jpg", ".jpeg")):
            return None
        path = (self.layout.cycles / parts[1] / name)
        try:
            real = path.resolve(strict=True)
        except OSError:
            return None
        cycles = self.layout.cycles.resolve()
        return real if real.is_file() and real.is_relative_to(cycles) else None


@dataclass
class AuditJob:
    """The run's audit, in a thread: findings per cycle for the page's filters and its cycle panel."""

    root: Path
    state: str = "idle"  # idle | running | done | failed
    result: dict | None = None
    started: float | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self) -> None:
        with self._lock:
            if self.state == "running":
                return
            self.state, self.started = "running", time.time()
        threading.Thread(target=self._run, name="browse-audit", daemon=True).start()

    def _run(self) -> None:
        try:
            result = summarise(self.root)
        except Exception as e:  # noqa: BLE001 - the page says the audit failed and why; the browser goes on
            with self._lock:
                self.state, self.result = "failed", {"error": f"{type(e).__name__}: {e}"}
            return
        with self._lock:
            self.state, self.result = "done", result

    def snapshot(self) -> dict:
        with self._lock:
            return {"state": self.state, "started": self.started, **(self.result or {})}


def summarise(root: Path) -> dict:
    """Run the audit and keep what the page shows: each finding as [severity, check, text], by cycle (those that
    name one), by fill (those about a fill itself) and for the run; the count of each check."""
    from orchestrator.audit.photos import named_fill
    from orchestrator.audit.runner import audit_run

    t0 = time.perf_counter()
    a = audit_run(root)
    fills = {r["fill_id"] for r in a.records}
    by_cycle: dict[str, list] = {}
    by_fill: dict[str, list] = {}
    run: list = []
    checks: dict[str, int] = {}
    for f in a.findings.items:
        item = [f.severity, f.check, f.text()]
        if f.cycle:
            by_cycle.setdefault(f.cycle, []).append(item)
        elif named_fill(f) in fills:
            by_fill.setdefault(named_fill(f), []).append(item)
        else:
            run.append(item)
        checks[f.check] = checks.get(f.check, 0) + 1
    c = a.findings.counts()
    return {"by_cycle": by_cycle, "by_fill": by_fill, "run": run, "checks": checks, "counts": c, "exit": a.exit_code,
            "unreadable": a.unreadable, "cycles": len(a.records), "seconds": round(time.perf_counter() - t0, 2)}
