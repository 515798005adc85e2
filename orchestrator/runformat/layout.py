"""The run directory, format version 2 (version 1 still read): the only module that knows paths inside a run.

Writer (the orchestrator), `audit` and the model package all go through here. Crash safety comes from three rules:
a cycle directory appears under its final name only after all its files are written and fsynced (temporary name,
fsync, rename, fsync of the parent); the manifest is replaced atomically; `events.jsonl` is append-only with a hash
chain, and a torn last line (a kill during a write) is cut off on reopen and the cut is logged.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from orchestrator.runformat.loads import to_npz
from orchestrator.runformat.names import (CYCLE_RECORD, CYCLES, EVENTS, INDEX, LOADS, MANIFEST, QUARANTINE,  # noqa: F401
                                          TMP_PREFIX)

FORMAT_VERSION = 2  # what this software writes: v2 stores the load samples as codes, once (orchestrator/loads.py)
READ_VERSIONS = (1, 2)  # what audit, train and evaluate read (v1 runs as they are)
GENESIS = "0" * 64
# `data.files_hashed` of a cycle_committed whose `files` hashes were read back from disk because the commit's event
# was lost (resume, audit --repair), not taken from the bytes as they were written.
RECOVERED_HASHES = "from disk, on recovery"


def sha256_hex(data: bytes) -> str:
    """The content hash of a cycle's file as its commit event records it (hex SHA-256 of the exact bytes)."""
    return hashlib.sha256(data).hexdigest()


def hash_cycle_files(cycle_dir: Path) -> dict[str, str]:
    """SHA-256 of every regular file in a cycle directory, read back from disk. Only for a commit whose event was
    lost (resume, repair): a normal commit hashes the bytes it writes, before they reach the disk."""
    out = {}
    for entry in sorted(os.scandir(cycle_dir), key=lambda e: e.name):
        if entry.is_file(follow_symlinks=False):
            with open(entry.path, "rb") as f:
                out[entry.name] = hashlib.file_digest(f, "sha256").hexdigest()
    return out


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds").replace("+00:00", "Z")


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Replace `path` with `data` so a reader sees the old file or the new one, never a mix."""
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj: Any) -> str:
    return json.dumps(obj, default=_json_default, sort_keys=True, separators=(",", ":"))


@dataclass(frozen=True)
class CommittedCycle:
    """A cycle just committed: its directory and `files`, file name → SHA-256 of the bytes written."""

    path: Path
    files: dict[str, str]


@dataclass(frozen=True)
class RunLayout:
    """Paths of one run directory."""

    root: Path

    @property
    def manifest(self) -> Path:
        return self.root / MANIFEST

    @property
    def events(self) -> Path:
        return self.root / EVENTS

    @property
    def cycles(self) -> Path:
        return self.root / CYCLES

    @property
    def index(self) -> Path:
        return self.root / INDEX

    @property
    def quarantine(self) -> Path:
        return self.root / QUARANTINE

    def cycle_dir(self, cycle_id: str) -> Path:
        return self.cycles / cycle_id

    def committed_cycle_dirs(self) -> list[Path]:
        """Cycle directories under their final names, sorted by name (not commit order: sort records by `index`)."""
        if not self.cycles.is_dir():
            return []
        return sorted(p for p in self.cycles.iterdir() if p.is_dir() and not p.name.startswith(TMP_PREFIX))

    def partial_cycle_dirs(self) -> list[Path]:
        if not self.cycles.is_dir():
            return []
        return sorted(p for p in self.cycles.iterdir() if p.name.startswith(TMP_PREFIX))

    # --- manifest -------------------------------------------------------------------------------------------
    def read_manifest(self) -> dict:
        return json.loads(self.manifest.read_text())

    def write_manifest(self, manifest: dict) -> None:
        manifest = dict(manifest, updated=utc_now())
        write_atomic(self.manifest, (json.dumps(manifest, default=_json_default, indent=2) + "\n").encode())

    # --- cycles ---------------------------------------------------------------------------------------------
    def commit_cycle(self, record: dict, images: dict[str, bytes], loads: dict[str, np.ndarray] | bytes
                     ) -> "CommittedCycle":
        """Write one cycle atomically: files under a temporary name, fsync each, rename, fsync the parent.

        `images` maps file names to encoded PNG bytes; `loads` is the .npz: its bytes as `orchestrator.runformat.loads.to_npz`
        made them (the engine's, format 2), or arrays, saved compressed when they are format 2 (they have `zero_v`:
        `orchestrator.runformat.loads.encode`), as they are otherwise (format 1). Returns the
        directory and the SHA-256 of every file's bytes as written (hashed in memory, not read back), which the
        writer puts in the cycle's commit event so that `audit` can tell any later edit.
        """
        cycle_id = record["cycle_id"]
        for name in images:
            if not name or "/" in name or name.startswith(".") or name in (LOADS, CYCLE_RECORD):
                raise ValueError(f"images: {name!r} is not a usable image file name; give a plain name such as "
                                 f"'after_overhead.png' ({LOADS!r} and {CYCLE_RECORD!r} are taken)")
        final = self.cycle_dir(cycle_id)
        if final.exists():
            raise FileExistsError(f"cycle {cycle_id} is committed already: ids are never reused")
        tmp = self.cycles / f"{TMP_PREFIX}{cycle_id}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        if isinstance(loads, (bytes, bytearray)):
            npz = bytes(loads)
        elif "zero_v" in loads:
            npz = to_npz(loads)
        else:
            buf = io.BytesIO()  # saved in memory so the hash is of the exact bytes (the same layout as on a file)
            np.savez(buf, **loads)
            npz = buf.getvalue()
        files: list[tuple[str, bytes]] = list(images.items())
        files.append((LOADS, npz))
        files.append((CYCLE_RECORD, (json.dumps(record, default=_json_default, indent=1, sort_keys=True)
                                     + "\n").encode()))
        hashes = {}
        for name, data in files:
            with open(tmp / name, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            hashes[name] = sha256_hex(data)
        fsync_dir(tmp)
        os.rename(tmp, final)
        fsync_dir(self.cycles)
        return CommittedCycle(final, dict(sorted(hashes.items())))

    def read_cycle(self, cycle_dir: Path) -> dict:
        return json.loads((cycle_dir / CYCLE_RECORD).read_text())

    def iter_records(self) -> Iterator[dict]:
        for d in self.committed_cycle_dirs():
            yield self.read_cycle(d)

    def read_loads(self, cycle_dir: Path) -> dict[str, np.ndarray]:
        """The arrays of a cycle's loads.npz as stored (either format; `orchestrator.runformat.loads.decode` reads them)."""
        with np.load(cycle_dir / LOADS, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def quarantine_dir(self, path: Path, reason: str) -> Path:
        """Move a directory into the quarantine folder (never delete data); returns its new path."""
        self.quarantine.mkdir(exist_ok=True)
        dest = self.quarantine / f"{path.name.removeprefix(TMP_PREFIX)}-{int(time.time() * 1e6)}"
        os.rename(path, dest)
        (dest / "QUARANTINED.txt").write_text(reason + "\n")
        fsync_dir(self.quarantine)
        return dest


class EventLog:
    """Append-only, hash-chained `events.jsonl`. Each line carries `prev_sha256`, the SHA-256 of the previous line's
    exact bytes without its newline, so any edit, deletion or reordering breaks the chain at that line."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.seq = 0
        self.prev = GENESIS
        self.truncated_bytes = 0
        if path.exists():
            self._recover()
        self._f = open(path, "ab")

    def _recover(self) -> None:
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            # A torn last line (killed mid-write): cut it so the chain stays intact; the cut is logged by the caller.
            self.truncated_bytes = len(data) - end
            with open(self.path, "r+b") as f:
                f.truncate(end)
                os.fsync(f.fileno())
            data = data[:end]
        lines = data.splitlines()
        if lines:
            last = lines[-1]
            self.prev = hashlib.sha256(last).hexdigest()
            self.seq = json.loads(last)["seq"] + 1

    def append(self, kind: str, state: str | None, cycle: str | None = None, data: dict | None = None) -> dict:
        event = {"seq": self.seq, "time": utc_now(), "mono": time.monotonic(), "kind": kind, "state": state,
                 "cycle": cycle, "data": data or {}, "prev_sha256": self.prev}
        line = dumps(event).encode()
        self._f.write(line + b"\n")
        self._f.flush()
        self.prev = hashlib.sha256(line).hexdigest()
        self.seq += 1
        return event

    def sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self.sync()
            self._f.close()


def read_events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_bytes().splitlines() if line.strip()]
