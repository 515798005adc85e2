"""Ray against the local process pool: cycles per second of `collect` with 1 and 2 workers on each.

Every configuration runs the same `collect` command line (same protocol, positions, cycles and seed) in a fresh
subprocess, interleaved over the repeats (local-1, ray-1, local-2, ray-2, local-1, ...) so that load on the machine
hits all of them alike. Two figures per run: the steady rate (commits per second between the first and the last
commit, from the event log's monotonic times) and the whole wall time including start-up (Ray's and the rigs').

    python benchmarks/executors.py [--cycles 40] [--repeats 3] [--out bench-out/executors.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIGS = [("local", 1), ("ray", 1), ("local", 2), ("ray", 2)]


def one(executor: str, workers: int, cycles: int, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "orchestrator.cli", "--quiet", "--positions", "1", "--cycles", str(cycles),
               "--workers", str(workers), "--executor", executor, "--seed", str(seed), "--out", tmp]
        t0 = time.monotonic()
        r = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.monotonic() - t0
        if r.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr}")
        run = next(p for p in Path(tmp).iterdir() if p.is_dir())
        commits = [json.loads(line)["mono"] for line in (run / "events.jsonl").read_bytes().splitlines()
                   if b'"cycle_committed"' in line]
    steady = (len(commits) - 1) / (commits[-1] - commits[0])
    return {"executor": executor, "workers": workers, "wall_s": wall, "steady_cyc_per_s": steady,
            "overall_cyc_per_s": cycles / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("bench-out/executors.json"))
    args = ap.parse_args()
    rows = []
    for rep in range(args.repeats):
        for executor, workers in CONFIGS:
            row = one(executor, workers, args.cycles, seed=rep)
            rows.append(row)
            print(f"{executor:5s} x{workers}: steady {row['steady_cyc_per_s']:.2f} cyc/s, wall {row['wall_s']:.1f} s",
                  flush=True)
    med = {}
    for executor, workers in CONFIGS:
        sel = [r for r in rows if r["executor"] == executor and r["workers"] == workers]
        med[f"{executor}-{workers}"] = {k: statistics.median(r[k] for r in sel)
                                        for k in ("steady_cyc_per_s", "overall_cyc_per_s", "wall_s")}
    print(f"\nmedians over {args.repeats} repeats, {args.cycles} cycles each")
    print("| executor | workers | steady cyc/s | wall s (incl. start-up) | overall cyc/s |")
    print("|---|---|---|---|---|")
    for key, m in med.items():
        ex, w = key.split("-")
        print(f"| {ex} | {w} | {m['steady_cyc_per_s']:.2f} | {m['wall_s']:.1f} | {m['overall_cyc_per_s']:.2f} |")
    for w in (1, 2):
        ratio = med[f"ray-{w}"]["steady_cyc_per_s"] / med[f"local-{w}"]["steady_cyc_per_s"]
        wall = med[f"ray-{w}"]["wall_s"] / med[f"local-{w}"]["wall_s"]
        print(f"{w} worker(s): Ray / local steady rate {ratio:.3f}, wall time {wall:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "medians": med, "cycles": args.cycles}, indent=1))


if __name__ == "__main__":
    main()
