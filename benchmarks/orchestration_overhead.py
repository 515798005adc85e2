"""Orchestration and writing overhead per cycle, against the rig's own time.

Runs the same cycles (same seed) twice through the real engine on one core: once with nothing written, once into a
real run directory (PNG files, load samples, fsynced atomic commits, hash-chained events, the Parquet index). Every
driver call is timed, so the rig's own time (motions, physics, renders, logger reads) is separated from what the
orchestrator adds (processing, validity, records, writing). Bar (issue 3): overhead <= 10 % of the rig's time.

    python benchmarks/orchestration_overhead.py [--cycles 30]
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


class DropSink:
    def __init__(self) -> None:
        self.n = 0

    def event(self, *a) -> None:
        pass

    def commit(self, record, images, loads) -> None:
        self.n += 1


def timed_devices(rig, acc: list[float]) -> None:
    """Wrap every public method of every device (and the clock's sleep) to add its wall time to acc[0]."""
    def wrap(fn):
        @functools.wraps(fn)
        def inner(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc[0] += time.perf_counter() - t
        return inner

    for dev in (rig.dump_arm, rig.camera_arm, rig.camera, rig.logger):
        for name in ("joint_positions", "measured_torques", "move_trajectory", "capture", "read", "connect",
                     "start_scan", "stop_scan"):
            if hasattr(dev, name):
                setattr(dev, name, wrap(getattr(dev, name)))
    rig.clock.sleep = wrap(rig.clock.sleep)
    rig.plan = wrap(rig.plan)
    rig.operator.request = wrap(rig.operator.request)


def one(cycles: int, seed: int, write: bool) -> tuple[float, float, int]:
    from drivers.rigs.sim import build_sim_rig
    from orchestrator.engine import CycleEngine, WorkPlan
    from orchestrator.rigs import payload_estimator
    from orchestrator.run import RunWriter
    from protocols.schema import Protocol

    rig = build_sim_rig(seed=seed)
    acc = [0.0]
    timed_devices(rig, acc)
    protocol = Protocol().with_overrides(positions=1, cycles=cycles)
    tmp = tempfile.TemporaryDirectory()
    if write:
        sink = RunWriter.create(Path(tmp.name), protocol.model_dump(mode="json"), {"bench": True}, seed, [])
    else:
        sink = DropSink()
    engine = CycleEngine(rig, protocol, sink, WorkPlan(1, 1, 1, seed, {1: cycles}),
                         payload_estimator=payload_estimator(rig.models["dump"]))
    t = time.perf_counter()
    status, _ = engine.run()
    if write:
        sink.finish(status, "bench")
    total = time.perf_counter() - t
    rig.close()
    tmp.cleanup()
    return total, acc[0], cycles


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    rows = {False: [], True: []}
    for _ in range(args.repeats):
        for write in (False, True):
            rows[write].append(one(args.cycles, 5, write))
    for write in (False, True):
        totals = [r[0] for r in rows[write]]
        rigs = [r[1] for r in rows[write]]
        over = [(t - d) / d for t, d in zip(totals, rigs)]
        print(f"{'writing a run   ' if write else 'nothing written '}: median {statistics.median(totals) / args.cycles * 1000:6.1f} "
              f"ms/cycle, rig {statistics.median(rigs) / args.cycles * 1000:6.1f} ms/cycle, orchestration overhead "
              f"{statistics.median(over):.1%}")
    t0 = statistics.median(r[0] for r in rows[False])
    t1 = statistics.median(r[0] for r in rows[True])
    print(f"writing vs not writing, same cycles: {t1 / t0:.3f}x")


if __name__ == "__main__":
    main()
