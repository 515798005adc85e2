"""`browse RUN --static DIR`: the run browser written as files, to open without a server (file://) or to copy
beside a run.

DIR/index.html is the same page as the server's; its data are script files under DIR/data (a page opened from a
file may load scripts but not fetch JSON): `index.js` (the run's head and compact index), `findings.js` (the
audit's findings, or that none were asked for), and per CHUNK cycles in commit order `c<k>.js` (records and
photographs) and `t<k>.js` (load traces), which the page loads as it needs them. The photographs are not copied:
the page points at them in the run directory, by a path relative to DIR.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from orchestrator.browse.page import page_html
from orchestrator.browse.runindex import RunIndex, summarise

CHUNK = 100  # cycles per data file
TRACE_BINS = 60  # coarser than the server's traces: 9 000 of them are written (about 3 kB each)


def _js(path: Path, prefix: str, obj, suffix: str = ";") -> None:
    """A script that hands `obj` to the page (JSON is JavaScript)."""
    path.write_text(prefix + json.dumps(obj, separators=(",", ":")) + suffix + "\n")


def write_static(index: RunIndex, out: Path, audit: bool = True,
                 progress: Callable[[int, int], None] | None = None) -> Path:
    """Write the page and its data for `index`'s run under `out`; returns the page's path."""
    out = Path(out)
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    run_rel = Path(os.path.relpath(index.root.resolve(), out.resolve())).as_posix()
    _js(data / "index.js", "BROWSE.data = ", {"head": index.head(), "index": index.compact(0), "chunk": CHUNK})
    _js(data / "run.js", "BROWSE.run = ", run_rel)
    findings = dict(summarise(index.root), state="done") if audit else {"state": "off"}
    _js(data / "findings.js", "BROWSE.findings = ", findings)
    ids = [r["cycle_id"] for r in index.rows]
    for k in range(0, len(ids), CHUNK):
        part = ids[k:k + CHUNK]
        cycles, traces = {}, {}
        for cid in part:
            cycles[cid] = index.cycle(cid)
            try:
                traces[cid] = index.trace(cid, bins=TRACE_BINS)
            except (OSError, KeyError, ValueError, IndexError) as e:
                traces[cid] = {"error": f"{type(e).__name__}: {e}"}
        _js(data / f"c{k // CHUNK}.js", f"BROWSE.put('c{k // CHUNK}', ", cycles, ");")
        _js(data / f"t{k // CHUNK}.js", f"BROWSE.put('t{k // CHUNK}', ", traces, ");")
        if progress is not None:
            progress(min(k + CHUNK, len(ids)), len(ids))
    scripts = "".join(f"<script src='data/{n}.js'></script>" for n in ("index", "run", "findings"))
    page = out / "index.html"
    page.write_text(page_html("static", scripts))
    return page
