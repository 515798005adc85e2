"""One simulated cycle, as one `collect` worker runs it: the package's API without the command line.

A worker gets a `WorkerSpec` (its plan, the protocol and the rig configuration, all plain data), builds the rig,
runs the cycle engine and reports through one callback: a `Hello` with the devices' identities, `Event`s for the
run's log (state transitions, the tare, the cycle's start), one `Commit` per finished cycle (its record, its
photographs as PNG bytes, its load samples) and a `Done`. `collect` is this plus a writer that turns the messages
into a run directory; here they are only printed, and the photographs saved.

    python examples/01_simulated_cycle.py [--out DIR] [--seed N]

Takes about 5 s: building the simulated lab (PyBullet world, two arms, camera, load cells), taring, one dig →
hold → dump → photograph cycle at dump position 1.
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

from _common import DEFAULT_OUT
from orchestrator.executor import WorkerSpec, run_worker
from orchestrator.rigs import load_rig_config
from orchestrator.workplan import Commit, Event, Hello, WorkPlan
from protocols.schema import load_protocol


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT / "01-cycle", help="where the photographs go")
    p.add_argument("--seed", type=int, default=3, help="the rig's seed (material, noise, dig)")
    args = p.parse_args()

    protocol = load_protocol()                 # the paper's protocol (protocols/paper.toml), validated
    rig = load_rig_config("sim")               # the simulated lab with its defaults, as `collect --rig sim`
    plan = WorkPlan(worker=1, session=1, round=1, seed=args.seed, quota={1: 1})   # one cycle at position 1
    spec = WorkerSpec(plan, protocol.model_dump(mode="json"), rig)

    messages = []
    soft, hard = threading.Event(), threading.Event()   # what Ctrl+C sets in `collect`: finish / stop now
    status, reason = run_worker(spec, messages.append, soft, hard)
    print(f"worker ended: {status} ({reason})")

    hello = next(m for m in messages if isinstance(m, Hello))
    print("devices:", ", ".join(f"{name} ({d['backend']})" for name, d in hello.identities.items() if "backend" in d))
    print("states:", " → ".join(m.state for m in messages if isinstance(m, Event) and m.event == "transition"))
    (commit,) = [m for m in messages if isinstance(m, Commit)]
    r = commit.record
    why = f" ({', '.join(r['invalid_reasons'])})" if r["invalid_reasons"] else ""
    print(f"cycle {r['cycle_id']} at position {r['position_id']}, fill {r['fill_id']}: valid {r['valid']}{why}")
    print(f"  bucket {r['bucket_mass_kg']:.3f} kg; box {r['box_mass_before_kg']:.3f} → {r['box_mass_after_kg']:.3f} kg")
    print("  loads after, m1..m4 (kg):", " ".join(f"{v:.4f}" for v in r["loads_after_kg"]))
    print(f"  CoG after: ({r['cog_after_m'][0]:.4f}, {r['cog_after_m'][1]:.4f}) m in the box frame")

    args.out.mkdir(parents=True, exist_ok=True)
    for name, png in commit.images.items():
        (args.out / name).write_bytes(png)
    (args.out / "record.json").write_text(json.dumps(r, indent=1) + "\n")
    print(f"{len(commit.images)} photographs and record.json written to {args.out}")
    return 0 if status == "complete" and r["valid"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
