"""The audit report's photographs: a few fills, worst first by their findings, every state of each (the empty box at
tare, then the box after each dump) in each view with the box's opening outlined (the trapezoid the networks crop
to), beside the cycle's load trace (inline SVG) and findings. Thumbnails are written to DIR/<run>/photos/.
"""

from __future__ import annotations

import html
from collections import Counter
from pathlib import Path

import numpy as np

from orchestrator.audit.findings import DEFECT, INFO, WARNING
from orchestrator.display import box_of, load_trace, roi_polygon, thumbnail
from orchestrator.runformat.layout import RunLayout

CELL_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")


def _e(x) -> str:
    return html.escape("" if x is None else str(x))


# --- photographs of a few fills --------------------------------------------------------------------------------
PHOTO_FILLS = 3  # fills shown with their photographs: the worst by their findings, then a spread of the rest
PHOTOS = "photos"  # the thumbnails' folder beside the page
THUMB_WIDTH_PX = 144
REPORT_TRACE_BINS = 80  # a 300 px wide trace: two points per bin and cell keep it smooth, and the page small
_RANK = {DEFECT: 0, WARNING: 1, INFO: 2}


def named_fill(f) -> str | None:
    """The fill a finding is about when its place is the fill itself (`where` "fill <id>"), else None."""
    return f.where[len("fill "):] if f.where.startswith("fill ") else None


def findings_by_fill(a) -> dict[str, list]:
    """Each fill's findings: those of its cycles and those about the fill itself (its mass balance, its zero line)."""
    fill_of = {r["cycle_id"]: r["fill_id"] for r in a.records}
    fills = set(fill_of.values())
    out: dict[str, list] = {}
    for f in a.findings.items:
        fill = fill_of.get(f.cycle)
        if fill is None and named_fill(f) in fills:
            fill = named_fill(f)
        if fill is not None:
            out.setdefault(fill, []).append(f)
    return out


def pick_fills(a, n: int = PHOTO_FILLS) -> list[str]:
    """Up to n fills to photograph: those with findings, worst first (most defects, then warnings, then notes),
    then those with invalid cycles (most first), then fills spread evenly over the run's commit order."""
    order = list(dict.fromkeys(r["fill_id"] for r in a.records))
    found = findings_by_fill(a)
    invalid = Counter(r["fill_id"] for r in a.records if not r["valid"])
    rank = {f: k for k, f in enumerate(order)}

    def badness(fill: str) -> tuple:
        sev = [f.severity for f in found.get(fill, [])]
        return (-sev.count(DEFECT), -sev.count(WARNING), -sev.count(INFO), -invalid[fill], rank[fill])

    worst = sorted((f for f in order if f in found or invalid[f]), key=badness)[:n]
    rest = [f for f in order if f not in worst]
    if len(worst) < n and rest:
        k = min(n - len(worst), len(rest))
        worst += [rest[int(round(i))] for i in np.linspace(0, len(rest) - 1, k)]
    return list(dict.fromkeys(worst))


def trace_svg(trace: dict, width: int = 300, height: int = 110) -> str:
    """The tared load of each cell over the cycle as an inline SVG: grey bands are the stable windows."""
    cells = trace["cells"]
    values = [v for c in cells for v in c["kg"]] + [0.0]
    lo, hi = min(values), max(values)
    span_kg = (hi - lo) or 1.0
    dur = trace["duration_s"] or 1.0
    left, bottom = 34, 14

    def x(t: float) -> float:
        return left + (width - left - 2) * t / dur

    def y(v: float) -> float:
        return 2 + (height - bottom - 4) * (hi - v) / span_kg

    parts = [f"<svg width='{width}' height='{height}' "
             f"viewBox='0 0 {width} {height}' role='img' aria-label='load trace'>"]
    for phase, w in (trace.get("windows") or {}).items():
        if w:
            parts.append(f"<rect x='{x(w[0]):.1f}' y='2' width='{max(1.0, x(w[1]) - x(w[0])):.1f}' "
                         f"height='{height - bottom - 4}' fill='#ccc'><title>stable window {_e(phase)}</title></rect>")
    parts.append(f"<line x1='{left}' x2='{width - 2}' y1='{y(0):.1f}' y2='{y(0):.1f}' stroke='#888' "
                 "stroke-dasharray='3 2' stroke-width='0.8'/>")
    for k, c in enumerate(cells):
        pts = " ".join(f"{x(t):.1f},{y(v):.1f}" for t, v in zip(c["t"], c["kg"]))
        parts.append(f"<polyline points='{pts}' fill='none' stroke='{CELL_COLOURS[k % 4]}' stroke-width='0.8'>"
                     f"<title>cell {k + 1}</title></polyline>")
    parts.append(f"<text x='{left - 3}' y='10' font-size='9' text-anchor='end'>{hi:.2f}</text>"
                 f"<text x='{left - 3}' y='{height - bottom}' font-size='9' text-anchor='end'>{lo:.2f}</text>"
                 f"<text x='{left - 3}' y='{height - bottom / 2 + 3:.0f}' font-size='8' text-anchor='end'>kg</text>"
                 f"<text x='{width - 2}' y='{height - 2}' font-size='9' text-anchor='end'>{dur:.1f} s</text>"
                 f"<text x='{left}' y='{height - 2}' font-size='9'>0</text></svg>")
    return "".join(parts)


def _views_html(a, record: dict, phase: str, out: Path, box) -> str:
    lay = RunLayout(a.root)
    tiles = []
    for im in sorted((i for i in record.get("images") or [] if i.get("phase", "after") == phase),
                     key=lambda i: i["view"]):
        src = lay.cycle_dir(record["cycle_id"]) / im["file"]
        name = f"{record['cycle_id']}-{Path(im['file']).stem}.jpg"
        try:
            (out / PHOTOS / name).write_bytes(thumbnail(src, roi_polygon(im, box), THUMB_WIDTH_PX))
        except (OSError, ValueError):
            tiles.append(f"<span class='missing' style='width:{THUMB_WIDTH_PX}px;height:{THUMB_WIDTH_PX * 3 // 4}px'>"
                         f"{_e(im['view'])}: {_e(im['file'])} missing or unreadable</span>")
            continue
        tiles.append(f"<img src='{PHOTOS}/{_e(name)}' width='{THUMB_WIDTH_PX}' alt='{_e(im['view'])}, "
                     f"{_e(phase)} dump {record['dump_index']}' title='{_e(im['view'])}: {_e(im['file'])}'>")
    return "".join(tiles) or "<span class='missing'>no photographs</span>"


def _findings_list(items) -> str:
    if not items:
        return ""
    lis = "".join(f"<li class='{f.severity}'><b>{_e(f.check)}</b>: {_e(f.text())}</li>"
                  for f in sorted(items, key=lambda f: _RANK.get(f.severity, 3)))
    return f"<ul>{lis}</ul>"


def photographs_section(a, out: Path, n: int = PHOTO_FILLS) -> str:
    """The HTML of the photographs of up to n fills (see `pick_fills`), writing their thumbnails under out/photos."""
    fills = pick_fills(a, n)
    if not fills:
        return ""
    (out / PHOTOS).mkdir(exist_ok=True)
    box = box_of(a.manifest)
    found = findings_by_fill(a)
    by_cycle: dict[str, list] = {}
    for f in a.findings.items:
        by_cycle.setdefault(f.cycle, []).append(f)
    n_fills = len({r["fill_id"] for r in a.records})
    invalid = {r["fill_id"] for r in a.records if not r["valid"]}
    worst = sum(1 for f in fills if f in found or f in invalid)
    which = ("worst first by their findings, then by invalid cycles" if worst == len(fills) else
             f"{worst} with findings or invalid cycles, worst first, then a spread of the rest" if worst else
             "no fill has findings or invalid cycles: a spread over the run")
    parts = [f"<h2>Photographs ({len(fills)} of {n_fills} fills: {which})</h2>",
             "<p>Every state of each fill: the empty box at tare, then the box after each dump, in each view. The "
             "orange outline is the box's opening, the trapezoid the networks crop to, where the camera sees it"
             + ("" if box is not None else " (not drawn: the manifest has no box)") +
             ". Beside each dump: its load trace per cell, tared (dashed: zero; grey: the stable windows).</p>"]
    for fill in fills:
        recs = sorted((r for r in a.records if r["fill_id"] == fill), key=lambda r: r["dump_index"])
        sev = [f.severity for f in found.get(fill, [])]
        tally = ", ".join(f"{sev.count(s)} {w}" for s, w in ((DEFECT, "defects"), (WARNING, "warnings"),
                                                             (INFO, "notes")) if sev.count(s)) or "no findings"
        parts.append(f"<h3>fill {_e(fill)}: position {recs[0]['position_id']}, {len(recs)} dumps; {tally}</h3>"
                     + _findings_list([f for f in found.get(fill, []) if f.cycle not in {r["cycle_id"] for r in recs}])
                     + "<table class='states'><tr><th>state</th><th>views</th><th>load trace</th><th>cycle</th></tr>")
        if recs[0]["dump_index"] == 1:
            parts.append(f"<tr><td>empty box (tare)</td><td class='views'>{_views_html(a, recs[0], 'before', out, box)}</td>"
                         f"<td></td><td>before dump 1 of {_e(recs[0]['cycle_id'])}</td></tr>")
        for r in recs:
            try:
                trace = trace_svg(load_trace(a.root, r, bins=REPORT_TRACE_BINS))
            except (OSError, KeyError, ValueError, IndexError) as e:
                trace = f"<span class='missing'>loads unreadable ({_e(type(e).__name__)})</span>"
            bucket = "–" if r.get("bucket_mass_kg") is None else f"{r['bucket_mass_kg']:.3f} kg"
            box_kg = "–" if r.get("box_mass_after_kg") is None else f"{r['box_mass_after_kg']:.3f} kg"
            valid = ("<span class='clean'>valid</span>" if r["valid"] else
                     f"<span class='defect'>invalid: {_e(', '.join(r.get('invalid_reasons') or []))}</span>")
            parts.append(f"<tr><td>after dump {r['dump_index']}</td><td class='views'>{_views_html(a, r, 'after', out, box)}</td>"
                         f"<td>{trace}</td><td><code>{_e(r['cycle_id'])}</code> {valid}<br>bucket {bucket}, box "
                         f"{box_kg}{_findings_list(by_cycle.get(r['cycle_id'], []))}</td></tr>")
        parts.append("</table>")
    return "\n".join(parts)


