"""A format-2 copy of a format-1 run (`audit --migrate RUN --out DIR`), verified against the original, which is only
ever read.

What changes is what format 2 changed: each cycle's `loads.npz` holds only its own samples (format 1 repeated about
14 s of the previous cycle's in every cycle), compressed, on the pacer's time base where the times lie on one; the
samples kept are the original's, bit for bit (format 1 stored float32 volts and kg, not codes, so those are what
the copy stores: nothing is re-derived). `cycles.parquet` gets format 2's columns. Records, photographs and the
quarantine are copied byte for byte. The event log is the original's line for line, re-chained, each commit event
carrying the SHA-256 of the copy's files (hashed as they are written) and `migrated: true`; the manifest says where
the copy came from (`migrated_from`: path, version, the original log's last line hash and software). Verification:
every copied file's bytes, every kept sample against the original's, every stable window still inside the stored
samples, then a full audit of the copy.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.types import Calibration, LoadSamples
from orchestrator.runformat.index import cycle_row, write_index
from orchestrator.runformat.layout import (CYCLES, EVENTS, FORMAT_VERSION, GENESIS, INDEX, LOADS,
                                           MANIFEST, QUARANTINE, TMP_PREFIX, RunLayout, dumps, fsync_dir,
                                           read_events, sha256_hex, utc_now, write_atomic)
from orchestrator.runformat.loads import decode, encode, from_npz, to_npz
from orchestrator.runformat.schema import EventKind
from orchestrator.version import software


class MigrationError(RuntimeError):
    """The run cannot be migrated as asked; the message says why and what to do. The original is untouched."""


@dataclass
class Migration:
    """What a migration wrote and checked."""

    source: Path
    target: Path
    cycles: int = 0
    samples_before: int = 0  # stored in the original (repeats included)
    samples_after: int = 0  # stored in the copy (each once)
    bytes_before: int = 0  # loads.npz, all cycles
    bytes_after: int = 0
    problems: list[str] = field(default_factory=list)  # anything verification found; empty when the copy holds


def _rate_of(manifest: dict, rec: dict) -> float | None:
    """The pacer rate the worker's logger ran at (what its samples' times should lie on), if the manifest says."""
    dev = (manifest.get("devices") or {}).get(f"worker{rec.get('worker') or 1}") or {}
    rate = (dev.get("logger") or {}).get("rate_hz") or ((manifest.get("protocol") or {}).get("logger") or {}).get(
        "rate_hz")
    return float(rate) if isinstance(rate, (int, float)) and rate > 0 else None


def _own(prev_end: float | None, t: np.ndarray) -> slice:
    """The samples a cycle stores in format 2: those after the last one its fill's previous cycle stored."""
    return slice(0, len(t)) if prev_end is None else slice(int(np.searchsorted(t, prev_end, "right")), len(t))


def migrate_run(source: Path | str, out: Path | str) -> Migration:
    """Write the format-2 copy of format-1 run `source` at `out/<run id>` and verify it; raises MigrationError for a
    run that is not format 1, still being written, or a target that exists."""
    from orchestrator.runlock import RunLock, RunLocked

    src = RunLayout(Path(source))
    if not src.manifest.is_file():
        raise MigrationError(f"{source}: not a run directory (no {MANIFEST}); give the path of a run")
    manifest = src.read_manifest()
    version = manifest.get("format_version")
    if version == FORMAT_VERSION:
        raise MigrationError(f"{source}: already format version {FORMAT_VERSION}; nothing to migrate")
    if version != 1:
        raise MigrationError(f"{source}: format version {version!r}; --migrate reads format 1 runs")
    if manifest.get("status") == "running" and manifest.get("writer"):
        try:
            RunLock.acquire(src.root).release()
        except RunLocked as e:
            raise MigrationError(f"{source}: {e}; migrate it once it has stopped") from e
    run_id = manifest.get("run_id") or src.root.name
    target = Path(out) / run_id
    if target.exists():
        raise MigrationError(f"{target} exists already: give another --out")
    dst = RunLayout(target)
    tmp = target.with_name(TMP_PREFIX + target.name)
    if tmp.exists():
        shutil.rmtree(tmp)
    work = RunLayout(tmp)
    work.cycles.mkdir(parents=True)
    result = Migration(src.root, target)
    records = sorted(src.iter_records(), key=lambda r: r["index"])
    last_end: dict[str, float] = {}  # fill → the last sample time its latest cycle stored
    hashes: dict[str, dict[str, str]] = {}
    for rec in sorted(records, key=lambda r: (r["fill_id"], r["dump_index"])):
        cdir = src.cycle_dir(rec["cycle_id"])
        hashes[rec["cycle_id"]] = _copy_cycle(manifest, rec, cdir, work, last_end, result)
    result.cycles = len(records)
    if src.quarantine.is_dir():
        shutil.copytree(src.quarantine, work.quarantine)
    events_end = _copy_events(src, work, hashes)
    old_end = manifest.get("events_end")
    manifest = dict(manifest, format_version=FORMAT_VERSION, events_end=events_end, writer=None,
                    software=software(),
                    migrated_from={"path": str(src.root.resolve()), "format_version": version,
                                   "events_end": old_end, "software": manifest.get("software"), "at": utc_now()})
    write_atomic(work.manifest, (json.dumps(manifest, indent=2) + "\n").encode())
    write_index(work.index, [cycle_row(r) for r in records])
    fsync_dir(tmp)
    tmp.rename(target)
    fsync_dir(target.parent)
    result.problems = verify(src, dst, records)
    return result


def _copy_cycle(manifest: dict, rec: dict, cdir: Path, work: RunLayout, last_end: dict[str, float],
                result: Migration) -> dict[str, str]:
    out = work.cycles / cdir.name
    out.mkdir()
    files: dict[str, str] = {}
    for p in sorted(cdir.iterdir()):
        if p.name == LOADS or not p.is_file():
            continue
        data = p.read_bytes()
        (out / p.name).write_bytes(data)
        files[p.name] = sha256_hex(data)
    raw = (cdir / LOADS).read_bytes()
    z = from_npz(raw)
    t, volts, kg, over = decode(z)
    keep = _own(last_end.get(rec["fill_id"]), t)
    if len(t):
        last_end[rec["fill_id"]] = float(t[-1])
    samples = LoadSamples(time_s=np.asarray(t[keep], np.float64), volts=volts[keep], kg=kg[keep],
                          overload=over[keep])
    cal = _calibration(manifest, rec, volts, kg)
    arrays = encode([samples], _rate_of(manifest, rec), cal)
    data = to_npz(arrays)
    (out / LOADS).write_bytes(data)
    files[LOADS] = sha256_hex(data)
    result.samples_before += len(t)
    result.samples_after += len(samples)
    result.bytes_before += len(raw)
    result.bytes_after += len(data)
    return dict(sorted(files.items()))


def _calibration(manifest: dict, rec: dict, volts: np.ndarray, kg: np.ndarray) -> Calibration:
    """The logger's calibration as the manifest recorded it (format 2 keeps it beside the samples); kg are stored
    as they were in any case (encode keeps them when they do not follow from volts exactly)."""
    dev = (manifest.get("devices") or {}).get(f"worker{rec.get('worker') or 1}") or {}
    cal = ((dev.get("logger") or {}).get("calibration")) or {}
    try:
        return Calibration(tuple(map(float, cal["zero_v"])), tuple(map(float, cal["span_kg_per_v"])))
    except (KeyError, TypeError, ValueError):
        n = volts.shape[1] if volts.ndim == 2 else 4
        return Calibration((0.0,) * n, (1.0,) * n)


def _copy_events(src: RunLayout, work: RunLayout, hashes: dict[str, dict[str, str]]) -> dict:
    """The original's events in order, re-chained; each commit event gets the copy's file hashes."""
    prev, n = GENESIS, 0
    with open(work.events, "wb") as f:
        for e in read_events(src.events):
            e = dict(e)
            if e.get("kind") == EventKind.CYCLE_COMMITTED and e.get("cycle") in hashes:
                data = dict(e.get("data") or {})
                data.pop("files_hashed", None)  # the copy's hashes are of the bytes written, not read back
                data["files"] = hashes[e["cycle"]]
                data["migrated"] = True
                e["data"] = data
            e["prev_sha256"] = prev
            line = dumps(e).encode()
            f.write(line + b"\n")
            prev = hashlib.sha256(line).hexdigest()
            n += 1
        f.flush()
    return {"lines": n, "last_sha256": prev}


def verify(src: RunLayout, dst: RunLayout, records: list[dict]) -> list[str]:
    """What differs between the copy and the original that should not: files, samples, windows. Empty: it holds."""
    problems = []
    for rec in records:
        cid = rec["cycle_id"]
        a, b = src.cycle_dir(cid), dst.cycle_dir(cid)
        for p in sorted(a.iterdir()):
            if p.name != LOADS and p.is_file() and (b / p.name).read_bytes() != p.read_bytes():
                problems.append(f"{CYCLES}/{cid}/{p.name}: the copy's bytes differ from the original's")
        old = decode(from_npz((a / LOADS).read_bytes()))
        new = decode(from_npz((b / LOADS).read_bytes()))
        n = len(new.time_s)
        tail = slice(len(old.time_s) - n, len(old.time_s))
        for name in ("volts", "kg", "overload"):
            if not np.array_equal(getattr(old, name)[tail], getattr(new, name), equal_nan=name == "volts"):
                problems.append(f"{CYCLES}/{cid}/{LOADS}: {name} of the kept samples differ from the original's")
        if n and np.abs(old.time_s[tail] - new.time_s).max() > 1e-9:
            problems.append(f"{CYCLES}/{cid}/{LOADS}: sample times differ from the original's by more than 1 ns")
        for phase, span in (rec.get("stable_windows_s") or {}).items():
            if span is not None and not (n and new.time_s[0] <= span[0] + 1e-9 and span[1] <= new.time_s[-1] + 1e-9):
                problems.append(f"{CYCLES}/{cid}: the {phase} window {span} is not inside the kept samples")
    if not (dst.root / INDEX).is_file() or not (dst.root / EVENTS).is_file():
        problems.append("the copy lacks its index or event log")
    return problems


__all__ = ["Migration", "MigrationError", "QUARANTINE", "migrate_run", "verify"]
