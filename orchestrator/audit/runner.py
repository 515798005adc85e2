"""Running an audit: read the run, scan every cycle directory (in worker processes for large runs), then every
run-level check, integrity first, then quality, then the statistics; findings capped per check.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from orchestrator.audit.content import check_content, check_expect, committed_hashes
from orchestrator.audit.eventlog import check_log_end, scan_events
from orchestrator.audit.findings import Findings, Unreadable
from orchestrator.audit.scan import CycleRules, CycleScan, scan_batch, scan_many
from orchestrator.runformat.layout import CYCLES, RunLayout
from orchestrator.audit.integrity import (check_events_vs_cycles, check_identity, check_index, check_manifest,
                                         check_status, read_manifest, read_quarantine, rules_for)
from orchestrator.audit.model import RunAudit
from orchestrator.audit.stats import run_stats
from orchestrator.audit.quality import check_fills, check_outliers, check_protocol, check_sim_truth, check_zero_drift

DEFAULT_DECODE_CYCLES = 100  # cycles whose images are fully decoded by default (evenly spread); all with --all-images
PARALLEL_MIN_CYCLES = 1500  # below this, worker processes cost more than they save
SERIAL_BATCH = 256  # cycles scanned together (their stability windows filtered in one call)
MAX_PER_CHECK = 200  # findings kept per check and severity; the rest are counted in one summary finding


# --- the whole run -------------------------------------------------------------------------------------------
def _decode_set(n: int, all_images: bool, sample: int) -> set[int]:
    if all_images or n <= sample:
        return set(range(n))
    return {int(round(x)) for x in np.linspace(0, n - 1, sample)}


def _scan_all(dirs: list[Path], rules: CycleRules, decode: set[int], workers: int | None,
              progress: Callable[[int], None] | None, committed: dict[str, dict] | None = None) -> list[CycleScan]:
    flags = [i in decode for i in range(len(dirs))]
    hints = [(committed or {}).get(d.name) for d in dirs]
    if workers is None:
        n_workers = (os.cpu_count() or 1) if len(dirs) >= PARALLEL_MIN_CYCLES else 1
    else:
        n_workers = workers
    if n_workers <= 1 or len(dirs) < 2:
        out = []
        for i in range(0, len(dirs), SERIAL_BATCH):
            out.extend(scan_batch(dirs[i:i + SERIAL_BATCH], rules, flags[i:i + SERIAL_BATCH],
                                  hints[i:i + SERIAL_BATCH]))
            if progress:
                progress(len(out) - i)
        return out
    size = max(1, min(500, len(dirs) // (n_workers * 8)))
    batches = [([str(d) for d in dirs[i:i + size]], rules, flags[i:i + size], hints[i:i + size])
               for i in range(0, len(dirs), size)]
    out = []
    # fork is cheap, but unsafe once other threads run (the terminal's progress bar has one): then spawn.
    method = "fork" if threading.active_count() == 1 and "fork" in mp.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=mp.get_context(method)) as pool:
        for res in pool.map(scan_many, batches):
            out.extend(res)
            if progress:
                progress(len(res))
    return out


def _cap(f: Findings) -> None:
    """Keep the first MAX_PER_CHECK findings of each (check, severity) and one finding counting the rest."""
    seen: Counter = Counter()
    kept = []
    for x in f.items:
        seen[(x.check, x.severity)] += 1
        if seen[(x.check, x.severity)] <= MAX_PER_CHECK:
            kept.append(x)
    f.items[:] = kept
    for (check, sev), n in seen.items():
        if n > MAX_PER_CHECK:
            f.add(check, sev, "(run)", f"{n - MAX_PER_CHECK} more {check} findings of this kind not listed")


def audit_run(root: Path | str, *, all_images: bool = False, decode_sample: int = DEFAULT_DECODE_CYCLES,
              workers: int | None = None, progress: Callable[[int, int], None] | None = None,
              expect: str | None = None) -> RunAudit:
    """Audit one run directory. Never raises for a damaged run: unreadable runs come back with `unreadable` set.
    `expect`: the final chain hash noted when the run was collected (`audit --expect`), checked as events.expect."""

    lay = RunLayout(Path(root))
    a = RunAudit(lay.root)
    try:
        a.manifest = read_manifest(lay)
    except Unreadable as e:
        a.unreadable = str(e)
        return a
    check_manifest(a, lay)
    a.events = scan_events(lay, a.findings)
    check_log_end(a.events, a.manifest, a.findings)
    if expect is not None:
        check_expect(a, expect)
    read_quarantine(a, lay)
    dirs = lay.committed_cycle_dirs()
    for p in lay.partial_cycle_dirs():
        a.findings.defect("cycles.partial", f"{CYCLES}/{p.name}", "a partial cycle directory (a commit interrupted "
                          "before its rename); audit --repair moves it to quarantine/")
    if lay.cycles.is_dir():
        for p in lay.cycles.iterdir():
            if not p.is_dir():
                a.findings.warning("cycles.stray", f"{CYCLES}/{p.name}", "a file where only cycle directories belong")
    elif a.manifest is not None:
        a.findings.defect("cycles.record", f"{CYCLES}/", "the cycles folder is missing")
    done = [0]

    def tick(k: int) -> None:
        done[0] += k
        progress(done[0], len(dirs))

    a.scans = _scan_all(dirs, rules_for(a), _decode_set(len(dirs), all_images, decode_sample), workers,
                        tick if progress is not None else None, committed_hashes(a))
    for s in a.scans:
        a.findings.extend(s.findings)
    check_identity(a)
    a.records = sorted((s.record for s in a.scans if s.schema_ok and s.name not in a.impostors),
                       key=lambda r: r["index"])
    check_protocol(a)
    check_fills(a)
    check_zero_drift(a)
    check_outliers(a)
    check_sim_truth(a)
    check_index(a, lay)
    if a.events.present:
        check_events_vs_cycles(a)
        check_content(a)
    check_status(a)
    _cap(a.findings)
    stats, series = run_stats(a)
    a.stats.update(stats)
    a.series.update(series)
    return a
