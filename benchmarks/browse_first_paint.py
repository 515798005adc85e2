"""Benchmark: first paint of `browse` on a 9000-cycle run (the paper's data set size) in headless Chromium; bar: 2 s.

The run is the synthetic one of benchmarks/audit_9000.py (9 positions, fills of 14 dumps, real PNGs and load
samples; built in under a minute without fsync). Each repeat starts `browse RUN --port 0` as a new process and
opens the page in a new browser context (nothing cached), and measures:

    server start   process spawned → its URL printed (imports, cycles.parquet, the cycles folder listed)
    FCP            navigation → first contentful paint (the page's header), Performance API
    list painted   navigation → the list of cycles on screen (the page's "list-painted" mark: two animation
                   frames after the rows were drawn, i.e. after the browser painted them)
    total          process spawned → list painted: what a user waits for after typing `browse RUN`

    python benchmarks/browse_first_paint.py                   # build into a temp dir, 5 repeats, print medians
    python benchmarks/browse_first_paint.py --keep /tmp/b     # keep the run there (and reuse it next time)
    python benchmarks/browse_first_paint.py --cycles 16       # the same on a small run, for comparison

Needs Chromium (Debian's `chromium`, or --chromium PATH) and playwright (the dev extra).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

from audit_9000 import build  # the benchmark beside this one (this script's folder is on sys.path)

BAR_S = 2.0


def _start(run: Path) -> tuple[subprocess.Popen, str, float]:
    """`browse RUN --port 0`; returns the process, its URL and the seconds until it printed it."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.browse.cli", str(run), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    started = time.perf_counter() - t0
    if "http://" not in line:
        proc.kill()
        raise RuntimeError(f"browse did not start: {line!r} {proc.stderr.read()[:500]}")
    return proc, re.search(r"http://\S+", line).group(0), started


def _measure(browser, url: str) -> dict:
    context = browser.new_context(viewport={"width": 1400, "height": 950})
    page = context.new_page()
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    navigated = time.perf_counter()
    page.goto(url)
    page.wait_for_function("performance.getEntriesByName('list-painted').length > 0", timeout=60_000)
    timing = page.evaluate("""() => ({
        fcp: (performance.getEntriesByName('first-contentful-paint')[0] || {}).startTime,
        painted: performance.getEntriesByName('list-painted')[0].startTime,
        rows: document.querySelectorAll('#spacer .row').length,
        shown: document.querySelector('#shown').textContent,
        index_kb: (performance.getEntriesByType('resource').find(r => r.name.includes('/api/index')) || {})
                  .transferSize / 1e3})""")
    context.close()
    if errors:
        raise RuntimeError(f"the page reported errors: {errors[:3]}")
    return dict(timing, navigated=navigated)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cycles", type=int, default=9000)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--keep", type=Path, help="build the run here (reused if it exists) instead of a temp dir")
    p.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser"))
    args = p.parse_args(argv)
    if not args.chromium:
        print("no Chromium: apt-get install chromium, or give --chromium PATH", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="browse-bench-") as tmp:
        root = (args.keep or Path(tmp)) / f"bench-{args.cycles}"
        if not root.exists():
            t = time.perf_counter()
            with mock.patch.object(os, "fsync", lambda fd: None):  # a throwaway run needs no durability
                build(root, args.cycles)
            print(f"built {args.cycles} cycles in {time.perf_counter() - t:.1f} s: {root}")
        rows = []
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium)
            for k in range(args.repeat):
                t0 = time.perf_counter()
                proc, url, started = _start(root)
                try:
                    m = _measure(browser, url)
                    total = m["navigated"] - t0 + m["painted"] / 1e3
                finally:
                    proc.terminate()
                    proc.wait(10)
                rows.append(dict(m, started=started, total=total))
                print(f"run {k + 1}: server start {started:.2f} s, FCP {m['fcp'] / 1e3:.3f} s, list painted "
                      f"{m['painted'] / 1e3:.3f} s ({m['rows']} rows drawn, '{m['shown']}', index "
                      f"{m['index_kb']:.0f} kB sent), total {total:.2f} s; load average {os.getloadavg()[0]:.1f}")
            browser.close()
    med = {k: statistics.median(r[k] for r in rows) for k in ("started", "fcp", "painted", "total")}
    print(f"browse on {args.cycles} cycles, median of {args.repeat}: server start {med['started']:.2f} s, "
          f"FCP {med['fcp'] / 1e3:.3f} s, list painted {med['painted'] / 1e3:.3f} s after navigation; "
          f"total from the command to the list {med['total']:.2f} s; bar {BAR_S} s: "
          f"{'met' if med['total'] <= BAR_S else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
