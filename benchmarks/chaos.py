"""Chaos: kill -9 `collect` or one of its workers at random moments, over and over, then resume to the end.

`collect --workers 2` runs on the simulated rig; N times (default 100) the benchmark waits for the run to make
progress, sleeps a random fraction of a cycle (so kills land anywhere in it: digging, pouring, photographing,
writing, sending a commit, starting up), then kill -9s either the `collect` process alone (its workers must die
with it) or one worker (collect must notice and replace it). Whenever collect is not running it is resumed. At the
end: exact totals per position, no duplicate cycle ids or indices, an intact hash chain, a clean `audit`, and no
process of any of the process groups left behind.

    python benchmarks/chaos.py [--kills 100] [--positions 2] [--cycles 100] [--seed 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMALL = 'name = "chaos"\n[fill]\ntarget_kg = 1.5\nmax_kg = 2.5\n[stability]\ntimeout_s = 3.0\n' \
        '[faults.reconnect]\nfirst_wait_s = 0.1\n'


def workers_of(pid: int) -> list[int]:
    """The rig workers of collect `pid`: its spawned children (not multiprocessing's resource tracker)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid and \
                        b"spawn_main" in (d / "cmdline").read_bytes():
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


def commits(run: Path | None) -> int:
    if run is None or not (run / "events.jsonl").exists():
        return 0
    return (run / "events.jsonl").read_bytes().count(b'"cycle_committed"')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--positions", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=100)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rnd = random.Random(args.seed)
    tmp = tempfile.TemporaryDirectory()
    out = args.out or Path(tmp.name)
    protocol = out / "chaos.toml"
    out.mkdir(parents=True, exist_ok=True)
    protocol.write_text(SMALL)
    base = [sys.executable, "-m", "orchestrator.cli", "--quiet", "--workers", "2"]
    new = [*base, "--positions", str(args.positions), "--cycles", str(args.cycles), "--protocol", str(protocol),
           "--seed", str(args.seed), "--out", str(out)]
    groups: list[int] = []
    kinds: Counter = Counter()
    run: Path | None = None
    proc = None
    t_start = time.monotonic()

    def start():
        cmd = new if run is None else [*base, "--resume", str(run)]
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                             cwd=ROOT)
        groups.append(p.pid)
        return p

    kills = 0
    while kills < args.kills:
        if proc is None or proc.poll() is not None:
            if proc is not None and proc.returncode == 0:
                break  # the run completed before all kills were spent
            proc = start()
        n0 = commits(run)
        deadline = time.monotonic() + 30
        while commits(run) == n0 and proc.poll() is None and time.monotonic() < deadline:
            if run is None:  # the first collect creates the run: until then a kill must not start another one
                found = [p for p in out.iterdir() if p.is_dir()]
                run = found[0] if found else None
            time.sleep(0.02)
        if run is None:
            continue  # no run yet: wait on (a kill now would make the next start create a second run)
        if proc.poll() is not None:
            continue
        time.sleep(rnd.uniform(0.0, 1.5))
        workers = workers_of(proc.pid)
        target_worker = workers and rnd.random() < 0.5
        if target_worker:
            os.kill(rnd.choice(workers), signal.SIGKILL)
            kinds["worker"] += 1
        else:
            proc.kill()
            proc.wait()
            kinds["collect"] += 1
            deadline = time.monotonic() + 30
            while group_alive(proc.pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            if group_alive(proc.pid):
                print(f"FAIL: processes of collect {proc.pid} outlived it by 30 s")
                os.killpg(proc.pid, signal.SIGKILL)
                return 1
        kills += 1
    if proc is not None and proc.poll() is None:
        proc.wait()
    for _ in range(10):  # finish: resume until complete
        if run is not None and json.loads((run / "manifest.json").read_text())["status"] == "complete":
            break
        r = subprocess.run([*base, "--resume", str(run)], capture_output=True, text=True, cwd=ROOT)
    deadline = time.monotonic() + 30  # the last collect's workers and resource tracker end after it
    while any(group_alive(g) for g in groups) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [g for g in groups if group_alive(g)]
    for g in left:
        print(f"left behind in process group {g}:")
        print(subprocess.run(["ps", "-o", "pid,ppid,stat,etime,args", "-g", str(g)], capture_output=True,
                             text=True).stdout)
    runs = [p for p in out.iterdir() if p.is_dir()]
    from orchestrator.runformat.layout import RunLayout, read_events

    recs = list(RunLayout(run).iter_records())
    ids = [r["cycle_id"] for r in recs]
    per_pos = Counter(r["position_id"] for r in recs)
    events = list(read_events(run / "events.jsonl"))
    audit = subprocess.run([sys.executable, "-c", "from orchestrator.audit import audit_main; import sys; "
                            "sys.exit(audit_main(sys.argv[1:]))", str(run)], capture_output=True, text=True, cwd=ROOT)
    checks = {
        "exact totals": all(per_pos[p] == args.cycles for p in range(1, args.positions + 1)) and
                        len(recs) == args.positions * args.cycles,
        "no duplicate ids": len(ids) == len(set(ids)),
        "indices 0..n-1": sorted(r["index"] for r in recs) == list(range(len(recs))),
        "audit clean (chain intact)": audit.returncode == 0,
        "no process left": not left,
        "one run": runs == [run],
    }
    print(f"{kills} kills ({kinds['collect']} of collect, {kinds['worker']} of a worker) in "
          f"{time.monotonic() - t_start:.0f} s; {len(groups)} collect processes; "
          f"{sum(e['kind'] == 'worker_lost' for e in events)} workers lost, "
          f"{sum(e['kind'] == 'cycle_aborted' for e in events)} cycles aborted; run {run}")
    for name, ok in checks.items():
        print(f"  {'ok  ' if ok else 'FAIL'} {name}")
    if audit.returncode != 0:
        print(audit.stdout[-3000:])
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
