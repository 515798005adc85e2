"""Cost of the simulated rig per cycle (dig -> hold -> dump -> one 640 x 480 photograph per protocol viewpoint: three by
default), on one core.

Runs whole fills through the real engine with nothing written (a sink that drops the cycles), then prints the median
wall seconds per cycle, split by phase, and the cost of dump 12 of a fill over dump 1. Bar (issue 2): <= 0.4 s
median per cycle and a ratio <= 1.5.

    python benchmarks/sim_cycle.py [--fills 3] [--seed 0]

It pins itself to the lowest core it may use; `PSPD_CORE=N` picks core N instead (to measure beside other work).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


class DropSink:
    def __init__(self) -> None:
        self.records: list[dict] = []

    def event(self, kind, state, cycle, data) -> None:
        pass

    def commit(self, record, images, loads) -> None:
        self.records.append(record)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fills", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.sched_setaffinity(0, {int(os.environ.get("PSPD_CORE", min(os.sched_getaffinity(0))))})  # one core

    from drivers.rigs.sim import build_sim_rig
    from orchestrator.engine import CycleEngine, WorkPlan
    from orchestrator.rigs import payload_estimator
    from protocols.schema import Protocol

    t0 = time.perf_counter()
    rig = build_sim_rig(seed=args.seed)
    build_s = time.perf_counter() - t0
    protocol = Protocol().with_overrides(positions=1, cycles=10_000)
    sink = DropSink()
    fills_done = {"n": 0}

    class Stopper:
        """Stop after the requested number of fills (checked when a fill's box is emptied)."""

        def __init__(self, op):
            self.op = op

        def request(self, step, message, timeout_s=None):
            fills_done["n"] += 1
            if fills_done["n"] >= args.fills:
                engine.flags.soft.set()
            return self.op.request(step, message, timeout_s)

    rig.operator = Stopper(rig.operator)
    engine = CycleEngine(rig, protocol, sink, WorkPlan(1, 1, 1, args.seed, {1: 10_000}),
                         payload_estimator=payload_estimator(rig.models["dump"]))
    t0 = time.perf_counter()
    status = engine.run()
    total_s = time.perf_counter() - t0
    recs = sink.records
    walls = [sum(r["wall_s"].values()) for r in recs]
    phases = sorted({k for r in recs for k in r["wall_s"]})
    by_dump: dict[int, list[float]] = {}
    for r, w in zip(recs, walls):
        by_dump.setdefault(r["dump_index"], []).append(w)
    print(f"rig build {build_s:.2f} s; {len(recs)} cycles in {fills_done['n']} fills, {total_s:.1f} s "
          f"(incl. tares and emptying), engine status {status[0]}")
    print(f"median wall per cycle: {statistics.median(walls):.3f} s")
    for ph in phases:
        vals = [r["wall_s"].get(ph, 0.0) for r in recs]
        print(f"  {ph:<12} median {statistics.median(vals) * 1000:7.1f} ms")
    d1, d12 = by_dump.get(1), by_dump.get(12)
    if d1 and d12:
        print(f"dump 12 / dump 1 (median cycle wall): {statistics.median(d12) / statistics.median(d1):.2f} "
              f"({statistics.median(d12):.3f} s / {statistics.median(d1):.3f} s)")
    sim_cycle = statistics.median([sum(v for k, v in r["timings_s"].items()) for r in recs])
    print(f"simulated time per cycle (median): {sim_cycle:.1f} s, i.e. {sim_cycle / statistics.median(walls):.0f}x "
          "faster than real time")


if __name__ == "__main__":
    main()
