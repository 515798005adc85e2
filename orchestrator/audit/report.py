"""`audit --report DIR`: an HTML page per run with PNG plots, readable offline (no scripts, no remote assets).

DIR/index.html lists the runs; DIR/<run>/index.html holds one run's verdict, findings and the paper's statistics:
the bucket-mass histogram with its Normal fit (Fig. 12), realised dump positions with their spread (Eq. 2), load
traces of sample cycles with zero lines and stable windows (Fig. 11), validity by reason, the mass balance of each
fill, the zero line of each cell over the run, and for simulated runs the sensor-vs-truth errors; then the
photographs of a few fills, worst first by their findings: every state of the fill (the empty box at tare, then the
box after each dump) in each view with the box's opening outlined (the trapezoid the networks crop to), beside the
cycle's load trace and findings (`photos.py`; thumbnails in DIR/<run>/photos/, traces as inline SVG).
Plots use matplotlib's Agg canvas through `Figure` directly (no pyplot, no GUI, no global state).
"""

from __future__ import annotations

import html
import re
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from orchestrator.audit.findings import DEFECT, INFO, WARNING
from orchestrator.audit.photos import CELL_COLOURS, photographs_section
from orchestrator.runformat.layout import RunLayout
from orchestrator.runformat.loads import decode as decode_loads

CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:72em;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;
vertical-align:top;font-size:.9em}th{background:#f3f3f3}.defect{color:#b00020}.warning{color:#a15c00}
.clean{color:#1b7d2b}img{max-width:100%;border:1px solid #ddd;margin:.5em 0}code{font-size:.9em}
.states td{vertical-align:middle}.states td.views{white-space:nowrap}.states img{margin:0 2px 0 0;border:0;max-width:none}.states ul{margin:0;padding-left:1.1em}
.states .missing{display:inline-block;vertical-align:top;white-space:normal;overflow-wrap:anywhere;color:#b00020;font-size:.8em;border:1px dashed #b00020;margin-right:2px}"""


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
