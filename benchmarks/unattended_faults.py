"""An unattended night in miniature: the fault-injecting rig (`rigs/sim-faults.toml`: every fault kind, about one
cycle in five meets one) through ONE `collect`, no resume, then `audit`; every injected fault is matched to what
the engine did about it (orchestrator/faultlog.py).

    python benchmarks/unattended_faults.py [--positions 9] [--cycles 20] [--seed 1] [--workers 1] [--out DIR]

Prints the accounting table and exits 1 if the run needed a resume, a fault went unseen, or the audit is not clean.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--positions", type=int, default=9)
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="keep the run here (default: a temporary folder)")
    args = ap.parse_args()
    from orchestrator.faultlog import account
    from orchestrator.runformat.layout import read_events

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        cmd = [sys.executable, "-m", "orchestrator.cli", "--quiet", "--rig", str(ROOT / "rigs/sim-faults.toml"),
               "--positions", str(args.positions), "--cycles", str(args.cycles), "--seed", str(args.seed),
               "--workers", str(args.workers), "--out", str(out)]
        t0 = time.monotonic()
        r = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.monotonic() - t0
        print(" ".join(cmd[2:]), f"→ exit {r.returncode} in {wall:.0f} s")
        print("\n".join(line for line in r.stderr.splitlines() if "│" in line or "run:" in line))
        run = max((p for p in out.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime)
        events = list(read_events(run / "events.jsonl"))
        audit = subprocess.run([sys.executable, "-c", "from orchestrator.audit import audit_main; import sys; "
                                "sys.exit(audit_main(sys.argv[1:]))", str(run), "--json"],
                               capture_output=True, text=True)
        acc = account(events)
        sessions = sum(e["kind"] == "session_started" for e in events)
        recs = [json.loads(p.read_text()) for p in run.glob("cycles/*/cycle.json")]
        reasons = Counter(x.split(":")[0] for rec in recs for x in rec["invalid_reasons"])
        print(f"\n{'injected kind':24} {'fired':>5} {'seen':>5}  outcomes")
        ok = r.returncode == 0 and sessions == 1 and audit.returncode == 0
        for kind, a in acc.items():
            ok &= a["fired"] == a["seen"] and a["per_worker_match"]
            outcomes = ", ".join(f"{k} {v}" for k, v in sorted(a["outcomes"].items()))
            print(f"{kind:24} {a['fired']:>5} {a['seen']:>5}  {outcomes}")
        print(f"\ncycles {len(recs)} ({sum(x['valid'] for x in recs)} valid); invalid reasons: "
              f"{dict(reasons.most_common())}")
        print(f"sessions {sessions} (1 = no resume); audit exit {audit.returncode}"
              f"{'' if audit.returncode == 0 else ': ' + audit.stdout[-2000:]}")
        print("PASS" if ok else "FAIL")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
