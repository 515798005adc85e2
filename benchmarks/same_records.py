"""Do two versions of the code collect the same data? `collect` with a fixed seed, its cycle records normalised.

A refactoring must not change what a run holds. This collects a small run with a fixed seed and writes its cycle
records, in commit order, with what differs between any two runs taken out: the random ids (cycle, fill, session),
clock times and host timings. Run it on two trees and compare the files byte for byte:

    python benchmarks/same_records.py --out /tmp/before.json      # on the old tree
    python benchmarks/same_records.py --out /tmp/after.json       # on the new one
    cmp /tmp/before.json /tmp/after.json

or `--compare /tmp/before.json` to collect and compare in one go (exit 1 and the first differing line on a change).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path



def _normalise(obj, ids: dict[str, str]):
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if k in ("timings_s", "wall_s"):
                out[k] = sorted(v) if isinstance(v, dict) else v  # which phases were timed, not how long
            elif k in ("cycle_id", "fill_id", "session") and isinstance(v, str):
                out[k] = ids.setdefault(v, f"<{k}:{len(ids)}>")
            elif k == "time":
                out[k] = None if v is None else "<time>"
            else:
                out[k] = _normalise(v, ids)
        return out
    if isinstance(obj, list):
        return [_normalise(v, ids) for v in obj]
    return obj


def collect_records(positions: int, cycles: int, seed: int) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(sys.executable).with_name("collect")
        subprocess.run([str(exe), "--positions", str(positions), "--cycles", str(cycles), "--seed", str(seed),
                        "--out", tmp, "--quiet"], check=True, stdout=subprocess.DEVNULL)
        (run,) = [p for p in Path(tmp).iterdir() if p.is_dir()]
        recs = [json.loads(p.read_text()) for p in (run / "cycles").glob("*/cycle.json")]
        recs.sort(key=lambda r: r["index"])
        ids: dict[str, str] = {}
        return "\n".join(json.dumps(_normalise(r, ids), sort_keys=True) for r in recs) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--seed", type=int, default=7)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", type=Path, help="write the normalised records here")
    g.add_argument("--compare", type=Path, help="compare with records written earlier by --out")
    a = ap.parse_args(argv)
    text = collect_records(a.positions, a.cycles, a.seed)
    if a.out:
        a.out.write_text(text)
        print(f"{text.count(chr(10))} records written to {a.out}")
        return 0
    old = a.compare.read_text().splitlines()
    new = text.splitlines()
    for i, (x, y) in enumerate(zip(old, new)):
        if x != y:
            print(f"record {i} differs:\n  before: {x[:400]}\n  after:  {y[:400]}")
            return 1
    if len(old) != len(new):
        print(f"{len(old)} records before, {len(new)} after")
        return 1
    print(f"{len(new)} records identical")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
