"""Benchmark: `audit` of a 9000-cycle run (the paper's data set size) without --report; target ≤ 20 s.

The run is written through `orchestrator.runformat.layout` (RunLayout.commit_cycle, EventLog; index.rebuild_index) into a temporary
directory: 9 positions, fills of 14 dumps, the events a real `collect` logs per cycle. To be fast to build it reuses
a few template fills (realistic load samples and real PNGs from tests/orchestrator/runfactory.py) and skips fsync,
so every cycle directory is complete and the run audits clean; only ids, indices and fill ids differ between copies.
Each commit event carries its cycle's file hashes, as the writer's do, so the audit verifies every file's content.

    python benchmarks/audit_9000.py                  # build, audit 3 times, print the median
    python benchmarks/audit_9000.py --all-images     # the same, decoding every image
    python benchmarks/audit_9000.py --keep /tmp/b    # keep the run there (and reuse it on the next call)
"""

from __future__ import annotations

import argparse
import copy
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock


from drivers.description import RigDescription
from orchestrator.runformat import layout as L
from orchestrator.audit.runner import audit_run
from orchestrator.runformat.index import rebuild_index
from orchestrator.runformat.layout import EventLog, RunLayout
from protocols.schema import Protocol
from orchestrator.synthetic import FillBuilder, SyntheticRig, rig_config

POSITIONS = 9
DUMPS_PER_FILL = 14  # ~6.2 kg at the paper's mean bucket mass: the fill target
VARIANTS = 2  # template fills per position


def build(root: Path, cycles: int) -> Path:
    protocol = Protocol().with_overrides(positions=POSITIONS, cycles=-(-cycles // POSITIONS))
    points = RigDescription().dump_points_box()[:POSITIONS].tolist()
    rig = SyntheticRig.make(seed=7, rate_hz=protocol.logger.rate_hz)
    templates = {}
    for pos in range(1, POSITIONS + 1):
        for v in range(VARIANTS):
            fb = FillBuilder(rig, protocol, position=pos, commanded=points[pos - 1], fill_id="template",
                             session=1, worker=1)
            templates[(pos, v)] = [fb.cycle(f"t{pos}{v}{d}") for d in range(DUMPS_PER_FILL)]
    lay = RunLayout(root)
    root.mkdir(parents=True)
    lay.cycles.mkdir()
    now = L.utc_now()
    manifest = {"format_version": L.FORMAT_VERSION, "run_id": root.name, "status": "running", "stop_reason": None,
                "protocol": protocol.model_dump(mode="json"), "rig": rig_config(), "seed": 7,
                "software": {"version": "bench", "commit": None}, "commanded_positions_xy_m": points,
                "devices": {}, "sessions": [{"session": 1, "workers": [{"worker": 1}]}], "created": now,
                "updated": now}
    lay.write_manifest(manifest)
    log = EventLog(lay.events)
    log.append("run_created", None, None, {"run_id": root.name, "seed": 7})
    log.append("session_started", None, None, {"session": 1, "workers": 1})
    index, fill_n = 0, 0
    per_pos = {p: 0 for p in range(1, POSITIONS + 1)}
    while index < cycles:
        pos = fill_n % POSITIONS + 1
        fill_n += 1
        fill_id = f"1.1.{fill_n}"
        cyc = templates[(pos, (fill_n // POSITIONS) % VARIANTS)]
        log.append("tare", "tare", None, {"fill_id": fill_id, "position_id": pos, "worker": 1,
                                          "zero_kg": cyc[0][0]["zero_kg"]})
        for d, (rec, images, loads) in enumerate(cyc, start=1):
            if index >= cycles or per_pos[pos] >= protocol.positions.cycles_per_position:
                break
            cid = f"c{index:06d}{fill_n:05d}"
            rec = copy.deepcopy(rec)
            rec.update(cycle_id=cid, index=index, fill_id=fill_id)
            log.append("cycle_start", "dig", cid, {"position_id": pos, "fill_id": fill_id, "dump_index": d,
                                                   "worker": 1})
            for ev, src, dst in (("dug", "dig", "move"), ("moved", "move", "hold"), ("held", "hold", "dump"),
                                 ("dumped", "dump", "photograph"), ("photographed", "photograph", "record")):
                log.append("transition", dst, cid, {"event": ev, "from": src, "worker": 1})
            done = lay.commit_cycle(rec, images, loads)
            log.append("cycle_committed", "record", cid, {"index": index, "valid": rec["valid"],
                                                         "invalid_reasons": rec["invalid_reasons"], "worker": 1,
                                                         "files": done.files})
            index += 1
            per_pos[pos] += 1
    rebuild_index(lay)
    log.append("run_stopped", None, None, {"status": "complete", "reason": "all cycles done", "cycles": index})
    log.close()
    lay.write_manifest(dict(manifest, status="complete", stop_reason="all cycles done"))
    return root


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the audit's worker processes): the cost of the
    audit itself, which wall time on a shared machine is not."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cycles", type=int, default=9000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--all-images", action="store_true", help="decode every image (default: a spread sample)")
    p.add_argument("--keep", type=Path, help="build the run here (reused if it exists) instead of a temp dir")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="audit-bench-") as tmp:
        root = (args.keep or Path(tmp)) / f"bench-{args.cycles}"
        if not root.exists():
            t = time.perf_counter()
            # A throwaway run needs no durability: without fsync the build takes seconds, not minutes. The files
            # and their layout are exactly what commit_cycle writes.
            with mock.patch.object(os, "fsync", lambda fd: None):
                build(root, args.cycles)
            print(f"built {args.cycles} cycles in {time.perf_counter() - t:.1f} s: {root}")
        times, cpus = [], []
        for k in range(args.repeat):
            c0 = _cpu_s()
            t = time.perf_counter()
            a = audit_run(root, all_images=args.all_images)
            times.append(time.perf_counter() - t)
            cpus.append(_cpu_s() - c0)
            c = a.findings.counts()
            print(f"run {k + 1}: {times[-1]:.2f} s wall, {cpus[-1]:.2f} s CPU (all processes), exit {a.exit_code}, "
                  f"{c['defect']} defects, {c['warning']} warnings, {a.stats['images']['cycles_decoded']} cycles' "
                  f"images decoded; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
            for f in a.findings.items[:5]:
                print("   ", f.severity, f.check, f.text())
        med = statistics.median(times)
        print(f"audit of {args.cycles} cycles{' (all images)' if args.all_images else ''}: median {med:.2f} s wall "
              f"({statistics.median(cpus):.2f} s CPU) over {args.repeat} runs, {args.cycles / med:.0f} cycles/s; "
              f"target ≤ 20 s: {'met' if med <= 20 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
