"""Audit a run: prove that what is on disk is what was collected, and find out when it is not.

`audit` reads a run directory without changing it: the manifest, the event log's hash chain, every file of every
cycle against the SHA-256 its commit event recorded, the index, and the data's quality (hold times, stability,
zero drift, mass balance per fill, the simulator's truth). This example collects a tiny run (unless given one),
audits it (clean: exit 0), then damages one photograph in a copy and audits that (exit 1, the file named).

    python examples/04_audit_a_run.py [RUN] [--out DIR]

Without RUN it first runs `collect --positions 1 --cycles 8 --protocol examples/small.toml` into DIR (about four
fills of two dumps: enough for examples 05 and 06, which train and predict on it); about 20 s in all. The last line
printed is the run's path.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from _common import DEFAULT_OUT, SMALL_PROTOCOL, newest_run, run


def collect_tiny(out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    before = set(out.iterdir())
    if run("collect", "--quiet", "--positions", "1", "--cycles", "8", "--protocol", SMALL_PROTOCOL,
           "--out", out).returncode != 0:
        raise SystemExit("collect failed")
    (new,) = [p for p in out.iterdir() if p not in before]
    return new


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", nargs="?", type=Path, help="a run directory (default: collect a tiny one)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT / "runs", help="where a new run and the damaged copy go")
    args = p.parse_args()
    run_dir = args.run or collect_tiny(args.out)

    # 1. The run as collected: every check passes, exit 0.
    clean = run("audit", run_dir)
    print(f"audit of {run_dir.name}: exit {clean.returncode}")

    # 2. One byte of one photograph changed in a copy: its hash no longer matches the commit event's.
    copy = args.out / f"damaged-{run_dir.name}"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(run_dir, copy)
    png = sorted((copy / "cycles").rglob("*.png"))[0]
    data = bytearray(png.read_bytes())
    data[len(data) // 2] ^= 0xFF
    png.write_bytes(bytes(data))
    print(f"damaged one byte of {png.relative_to(copy)}")
    damaged = run("audit", copy, "--json", capture=True)
    doc = json.loads(damaged.stdout)
    defects = [f for r in doc["runs"] for f in r["findings"] if f["severity"] == "defect"]
    print(f"audit of the damaged copy: exit {damaged.returncode}, {len(defects)} defect(s):")
    for f in defects:
        print(f"  [{f['check']}] {f['message']}")
    shutil.rmtree(copy)

    print(f"run: {run_dir}")
    return 0 if clean.returncode == 0 and damaged.returncode == 1 and defects else 1


if __name__ == "__main__":
    raise SystemExit(main())
