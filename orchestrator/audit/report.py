"""`audit --report DIR`: an HTML page per run with PNG plots, readable offline (no scripts, no remote assets).

DIR/index.html lists the runs; DIR/<run>/index.html holds one run's verdict, findings and the paper's statistics:
the bucket-mass histogram with its Normal fit (Fig. 12), realised dump positions with their spread (Eq. 2), load
traces of sample cycles with zero lines and stable windows (Fig. 11), validity by reason, the mass balance of each
fill, the zero line of each cell over the run, and for simulated runs the sensor-vs-truth errors; then the
photographs of a few fills, worst first by their findings: every state of the fill (the empty box at tare, then the
box after each dump) in each view with the box's opening outlined (the trapezoid the networks crop to), beside the
cycle's load trace and findings (thumbnails in DIR/<run>/photos/, traces as inline SVG).
Plots use matplotlib's Agg canvas through `Figure` directly (no pyplot, no GUI, no global state).
"""

from __future__ import annotations

import html
import re
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from orchestrator.audit.findings import DEFECT, INFO, WARNING
from orchestrator.display import box_of, load_trace, roi_polygon, thumbnail
from orchestrator.runformat.layout import RunLayout
from orchestrator.runformat.loads import decode as decode_loads

CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:72em;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;
vertical-align:top;font-size:.9em}th{background:#f3f3f3}.defect{color:#b00020}.warning{color:#a15c00}
.clean{color:#1b7d2b}img{max-width:100%;border:1px solid #ddd;margin:.5em 0}code{font-size:.9em}
.states td{vertical-align:middle}.states td.views{white-space:nowrap}.states img{margin:0 2px 0 0;border:0;max-width:none}.states ul{margin:0;padding-left:1.1em}
.states .missing{display:inline-block;vertical-align:top;white-space:normal;overflow-wrap:anywhere;color:#b00020;font-size:.8em;border:1px dashed #b00020;margin-right:2px}"""
CELL_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")


def _e(x) -> str:
    return html.escape("" if x is None else str(x))


def _figure(w: float = 7.0, h: float = 4.0):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=100, layout="constrained")


def _save(fig, path: Path) -> str:
    fig.savefig(path, format="png")
    return path.name


def plot_bucket_mass(a, out: Path) -> str | None:
    x = a.series.get("bucket_mass_kg")
    fit = a.stats.get("bucket_mass")
    if x is None or len(x) < 3 or not fit:
        return None
    from scipy import stats

    fig = _figure()
    ax = fig.subplots()
    ax.hist(x, bins=fit["bins"], density=True, color="#9ecae1", edgecolor="#3182bd", label="valid dumps")
    if fit["sd_kg"] > 0:
        grid = np.linspace(x.min() - fit["sd_kg"], x.max() + fit["sd_kg"], 300)
        ax.plot(grid, stats.norm.pdf(grid, fit["mean_kg"], fit["sd_kg"]), color="#d62728",
                label=f"N({fit['mean_kg']:.4f}, {fit['sd_kg']:.5f})")
    ax.set_xlabel("bucket mass (kg)")
    ax.set_ylabel("density (1/kg)")
    ax.set_title(f"Bucket mass of {len(x)} valid dumps (cf. paper Fig. 12)")
    ax.legend()
    return _save(fig, out / "bucket_mass.png")


def plot_positions(a, out: Path) -> str | None:
    pts = a.series.get("first_dump_cog") or {}
    realised = a.stats.get("realised_positions") or {}
    if not realised or a.box is None:
        return None
    from matplotlib.patches import Ellipse, Rectangle

    L, W = a.box
    fig = _figure(7.0, 7.0 * W / L + 0.8)
    ax = fig.subplots()
    ax.add_patch(Rectangle((0, 0), L, W, fill=False, color="#555"))
    for k, (pid, v) in enumerate(sorted(realised.items(), key=lambda kv: int(kv[0]))):
        c = CELL_COLOURS[k % 4]
        xy = pts.get(int(pid))
        if xy is not None and len(xy):
            ax.scatter(xy[:, 0], xy[:, 1], s=6, color=c, alpha=0.35)
        X, Y = v["xy_m"]
        sx, sy = v["std_m"]
        ax.add_patch(Ellipse((X, Y), 4 * sx, 4 * sy, fill=False, color=c, lw=1.5))
        ax.plot([X], [Y], "o", color=c, label=f"position {pid}: realised (±2σ)")
        if v.get("commanded_xy_m"):
            ax.plot(*v["commanded_xy_m"], "x", color=c, ms=10, mew=2)
    ax.set_xlim(-0.02 * L, 1.02 * L)
    ax.set_ylim(-0.02 * W, 1.02 * W)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m), box frame from cell 1")
    ax.set_ylabel("y (m)")
    ax.set_title("Realised dump positions (Eq. 2): mean CoG after each fill's first dump; × commanded",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    return _save(fig, out / "positions.png")


def _sample_cycles(a, n: int = 3) -> list[dict]:
    valid = [r for r in a.records if r["valid"] and r.get("stable_windows_s")]
    if not valid:
        return []
    firsts = [r for r in valid if r["dump_index"] == 1]
    picks = ([firsts[0]] if firsts else []) + [valid[len(valid) // 2], valid[-1]]
    out, seen = [], set()
    for r in picks:
        if r["cycle_id"] not in seen:
            seen.add(r["cycle_id"])
            out.append(r)
    return out[:n]


def plot_load_traces(a, out: Path) -> str | None:
    picks = _sample_cycles(a)
    lay = RunLayout(a.root)
    traces = []
    for r in picks:
        try:
            traces.append((r, decode_loads(lay.read_loads(lay.cycle_dir(r["cycle_id"])))))
        except (OSError, ValueError, KeyError):
            continue
    if not traces:
        return None
    fig = _figure(8.0, 2.6 * len(traces))
    axes = np.atleast_1d(fig.subplots(len(traces), 1))
    for ax, (r, z) in zip(axes, traces):
        t, x = z.time_s, np.asarray(z.kg, dtype=float)
        t0 = t[0]
        for c in range(x.shape[1]):
            ax.plot(t - t0, x[:, c], lw=0.7, color=CELL_COLOURS[c % 4], label=f"m{c + 1}")
            if r.get("zero_kg"):
                ax.axhline(r["zero_kg"][c], color=CELL_COLOURS[c % 4], ls="--", lw=0.8)
        for phase, span in (r.get("stable_windows_s") or {}).items():
            if span:
                ax.axvspan(span[0] - t0, span[1] - t0, color="#999", alpha=0.25)
        ax.set_title(f"{r['cycle_id']}: position {r['position_id']}, fill {r['fill_id']}, dump {r['dump_index']} — "
                     "dashed: zero lines, grey: stable windows", fontsize=9)
        ax.set_ylabel("kg (calibrated)")
        ax.legend(fontsize=7, ncol=4, loc="upper left")
    axes[-1].set_xlabel("time (s) from the first sample")
    return _save(fig, out / "load_traces.png")


def plot_validity(a, out: Path) -> str | None:
    counts = a.stats.get("counts") or {}
    if not counts.get("cycles"):
        return None
    labels = ["valid"] + list(counts.get("by_reason", {}))
    values = [counts["valid"]] + list(counts.get("by_reason", {}).values())
    fig = _figure(7.0, 0.9 + 0.35 * len(labels))
    ax = fig.subplots()
    ax.barh(range(len(labels)), values, color=["#1b7d2b"] + ["#b00020"] * (len(labels) - 1))
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("cycles")
    ax.set_title(f"{counts['cycles']} cycles: valid, and invalid by reason (a cycle may have several)")
    return _save(fig, out / "validity.png")


def plot_mass_balance(a, out: Path) -> str | None:
    checked = [f for f in a.fills if f.get("checked")]
    if not checked:
        return None
    fig = _figure(7.0, 3.2)
    ax = fig.subplots()
    k = np.arange(len(checked))
    res = np.array([f["residual_kg"] for f in checked]) * 1e3
    tol = np.array([f["tolerance_kg"] for f in checked]) * 1e3
    ax.fill_between(k, -tol, tol, color="#ddd", step="mid", label="tolerance (K = 4)")
    ax.plot(k, res, "o", ms=3, color="#3182bd", label="final box − Σ bucket")
    ax.set_xlabel("fill (commit order)")
    ax.set_ylabel("g")
    ax.set_title("Mass balance per fill")
    ax.legend(fontsize=8)
    return _save(fig, out / "mass_balance.png")


def plot_zero_drift(a, out: Path) -> str | None:
    drift = a.stats.get("zero_drift") or {}
    groups = [(g, np.asarray(v["zero_kg"])) for g, v in drift.items() if len(v["zero_kg"]) > 1]
    if not groups:
        return None
    fig = _figure(7.0, 3.2)
    ax = fig.subplots()
    for gi, (g, z) in enumerate(groups):
        for c in range(z.shape[1]):
            ax.plot((z[:, c] - z[0, c]) * 1e3, lw=1, color=CELL_COLOURS[c % 4],
                    ls=("-", "--", ":", "-.")[gi % 4], label=f"cell {c + 1}" if gi == 0 else None)
    ax.set_xlabel("fill (per rig and session)")
    ax.set_ylabel("zero line − first (g)")
    ax.set_title("Zero line of each cell over the run")
    ax.legend(fontsize=8, ncol=4)
    return _save(fig, out / "zero_drift.png")


def plot_sim(a, out: Path) -> str | None:
    errs = a.series.get("sim_errors")
    if not errs:
        return None
    panels = [("box_mass_kg", 1e3, "box mass: sensor − truth (g)"),
              ("bucket_mass_kg", 1e3, "bucket mass − landed truth (g)"), ("cog_m", 1e3, "CoG error |Δ| (mm)")]
    panels = [p for p in panels if errs.get(p[0])]
    if not panels:
        return None
    fig = _figure(9.0, 3.0)
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    for ax, (key, scale, label) in zip(axes, panels):
        v = np.asarray(errs[key]) * scale
        ax.hist(v, bins=int(np.clip(np.sqrt(len(v)), 5, 50)), color="#bcbddc", edgecolor="#756bb1")
        ax.set_xlabel(label, fontsize=8)
    axes[0].set_ylabel("cycles")
    fig.suptitle("Sensors against the simulator's truth", fontsize=10)
    return _save(fig, out / "sim_errors.png")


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


def _table(rows: list[tuple], head: tuple | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _findings_table(items) -> str:
    return _table([(f.check, f.where, f.message, f.expected or "", f.found or "") for f in items],
                  ("check", "where", "what", "expected", "found"))


def write_run_report(a, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>audit {_e(a.run_id or a.root.name)}</title>"
             f"<style>{CSS}</style></head><body>"]
    if a.unreadable is not None:
        parts.append(f"<h1>audit {_e(a.root.name)}: <span class='defect'>unreadable</span></h1><p>{_e(a.unreadable)}"
                     "</p></body></html>")
        (out / "index.html").write_text("\n".join(parts))
        return out / "index.html"
    c = a.findings.counts()
    verdict = "<span class='defect'>defects found</span>" if c[DEFECT] else "<span class='clean'>clean</span>"
    st, man = a.stats, a.manifest
    n = st.get("counts", {})
    parts.append(f"<h1>audit {_e(a.run_id)}: {verdict}</h1>")
    parts.append(_table([
        ("run directory", str(a.root)), ("status", f"{man.get('status')} ({man.get('stop_reason')})"),
        ("created / updated", f"{man.get('created')} / {man.get('updated')}"),
        ("cycles", f"{n.get('cycles', 0)}: {n.get('valid', 0)} valid, {n.get('invalid', 0)} invalid, in "
                   f"{n.get('fills', 0)} fills; {n.get('quarantined', 0)} in quarantine/"),
        ("findings", f"{c[DEFECT]} defects, {c[WARNING]} warnings, {c[INFO]} notes"),
        ("images decoded", f"{st.get('images', {}).get('cycles_decoded', 0)} cycles (every PNG's framing checked)"),
        ("audited", datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")),
    ]))
    if a.repairs:
        parts.append("<h2>Repair</h2><ul>" + "".join(f"<li>{_e(x)}</li>" for x in a.repairs) + "</ul>")
    for sev, title in ((DEFECT, "Defects"), (WARNING, "Warnings")):
        items = a.findings.of(sev)
        if items:
            parts.append(f"<h2 class='{sev}'>{title} ({len(items)})</h2>" + _findings_table(items))
    infos = a.findings.of(INFO)
    if infos:
        parts.append(f"<details><summary>Notes ({len(infos)})</summary>{_findings_table(infos)}</details>")
    parts.append(photographs_section(a, out))
    bm = st.get("bucket_mass")
    img = plot_bucket_mass(a, out)
    if bm:
        parts.append("<h2>Bucket mass (paper Fig. 12)</h2>")
        if img:
            parts.append(f"<img src='{img}' alt='bucket mass histogram'>")
        parts.append(_table([("valid dumps", bm["n"]), ("Normal fit", f"N({bm['mean_kg']:.4f}, {bm['sd_kg']:.5f}) kg"),
                             ("range", f"{bm['min_kg']:.4f} … {bm['max_kg']:.4f} kg"),
                             ("SSE / RMSE of bin fractions", f"{bm['sse']} / {bm['rmse']} over {bm['bins']} bins"),
                             ("KS statistic / p", f"{bm['ks_statistic']} / {bm['ks_p']}")]))
    realised = st.get("realised_positions") or {}
    if realised:
        parts.append("<h2>Realised dump positions (paper Eq. 2)</h2>")
        img = plot_positions(a, out)
        if img:
            parts.append(f"<img src='{img}' alt='realised dump positions'>")
        rows = []
        for pid, v in sorted(realised.items(), key=lambda kv: int(kv[0])):
            cmd = v.get("commanded_xy_m")
            off = v.get("offset_m")
            rows.append((pid, v["n"], f"{v['xy_m'][0]:.4f}, {v['xy_m'][1]:.4f}",
                         f"{v['std_m'][0] * 1e3:.1f}, {v['std_m'][1] * 1e3:.1f}",
                         "" if cmd is None else f"{cmd[0]:.4f}, {cmd[1]:.4f}",
                         "" if off is None else f"{off[0] * 1e3:+.1f}, {off[1] * 1e3:+.1f}"))
        parts.append(_table(rows, ("position", "first dumps", "X, Y (m)", "σx, σy (mm)", "commanded (m)",
                                   "offset (mm)")))
    img = plot_load_traces(a, out)
    if img:
        parts.append(f"<h2>Load traces of sample cycles (paper Fig. 11)</h2><img src='{img}' alt='load traces'>")
    img = plot_validity(a, out)
    if img:
        parts.append(f"<h2>Validity</h2><img src='{img}' alt='validity by reason'>")
        parts.append(_table([(p, v.get("valid", 0), v.get("invalid", 0)) for p, v in n.get("by_position", {}).items()],
                            ("position", "valid", "invalid")))
    img = plot_mass_balance(a, out)
    if img:
        mb = st.get("mass_balance") or {}
        parts.append(f"<h2>Mass balance per fill</h2><p>{mb.get('checked')} of {mb.get('fills')} fills checked "
                     f"(Σ bucket masses against the final box mass)</p><img src='{img}' alt='mass balance'>")
    img = plot_zero_drift(a, out)
    if img:
        parts.append(f"<h2>Zero drift</h2><img src='{img}' alt='zero drift'>")
    sim = st.get("sim")
    if sim:
        parts.append("<h2>Sensors against the simulator's truth</h2>")
        img = plot_sim(a, out)
        if img:
            parts.append(f"<img src='{img}' alt='sensor versus truth errors'>")
        rows = [(k, v["n"], f"{v['mean']:.6f}", f"{v['sd']:.6f}", f"{v['p95_abs']:.6f}", f"{v['max_abs']:.6f}")
                for k, v in sim.items() if isinstance(v, dict)]
        parts.append(_table(rows, ("quantity (kg or m)", "n", "mean", "sd", "95 % |·|", "max |·|")))
    parts.append("</body></html>")
    path = out / "index.html"
    path.write_text("\n".join(parts))
    return path


def write_reports(audits, out: Path) -> Path:
    """One page per run and an index; returns the index's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows, used = [], set()
    for a in audits:
        slug = re.sub(r"[^A-Za-z0-9._-]+", "_", a.run_id or a.root.name) or "run"
        base, k = slug, 1
        while slug in used:
            k += 1
            slug = f"{base}-{k}"
        used.add(slug)
        write_run_report(a, out / slug)
        c = a.findings.counts()
        verdict = "unreadable" if a.unreadable else ("defects" if c[DEFECT] else "clean")
        rows.append(f"<tr><td><a href='{_e(slug)}/index.html'>{_e(a.run_id or a.root.name)}</a></td>"
                    f"<td class='{'clean' if verdict == 'clean' else 'defect'}'>{verdict}</td><td>{c[DEFECT]}</td>"
                    f"<td>{c[WARNING]}</td><td>{_e(a.root)}</td></tr>")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>audit</title><style>{CSS}</style></head><body>"
            "<h1>audit</h1><table><tr><th>run</th><th>verdict</th><th>defects</th><th>warnings</th><th>directory</th>"
            "</tr>" + "".join(rows) + "</table></body></html>")
    (out / "index.html").write_text(page)
    return out / "index.html"
