"""`audit`: check runs before anyone trains on them, and say precisely what is wrong.

Examples:
    audit runs/20261212-101500-ab12cd                    # terminal summary; exit 0 clean, 1 defects, 2 unreadable
    audit runs/A runs/B --json > audit.json              # machine-readable findings and statistics
    audit runs/A --report /tmp/audit-A                   # HTML page with plots (open /tmp/audit-A/index.html)
    audit runs/A --all-images                            # decode every image (default: a spread sample)
    audit --repair runs/A                                # rebuild the index, quarantine incomplete cycles, close
                                                         # a crashed run; says what it did, safe to repeat
    audit runs/A --expect HASH                           # HASH: the 64 hex digits collect printed after
                                                         # "chain:"; exit 1 unless the log still ends there
    audit --migrate runs/A --out /data/v2                # a format-2 copy at /data/v2/<run id>, verified against
                                                         # runs/A (never modified); prints the copy's path

Output: the summary (one table per run, then its defects and warnings) on stdout, or with --json one JSON document
and nothing else; progress, "report: DIR/index.html" and usage errors on stderr. With --migrate, the copy's path
alone on stdout.

Exit codes: 0 clean (with --migrate: the copy holds the original's data and audits as it does), 1 defects found
(or the copy differs), 2 unreadable run or usage error.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections import Counter
from pathlib import Path

from orchestrator.audit.findings import DEFECT, EXIT_DEFECTS, EXIT_UNREADABLE, INFO, WARNING, Finding

TERMINAL_PER_CHECK = 8  # findings shown per check in the terminal; --json and --report list them all


def _parser() -> argparse.ArgumentParser:
    from orchestrator.verbs import parser

    p = parser("audit", __doc__)
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run directories")
    p.add_argument("--json", action="store_true", help="print one JSON document (findings and statistics) on stdout "
                   "instead of the summary")
    p.add_argument("--report", type=Path, metavar="DIR", help="write an HTML report with PNG plots to DIR "
                   "(DIR/index.html; default: none)")
    p.add_argument("--all-images", action="store_true", help="decode every image (default: "
                   "every image's PNG framing, and full decodes of a spread sample of cycles)")
    p.add_argument("--repair", action="store_true", help="rebuild cycles.parquet, quarantine incomplete cycles, "
                   "close a crashed run; idempotent, never deletes")
    p.add_argument("--expect", metavar="HASH", help="the run's final chain hash as noted when it was collected "
                   "(collect prints it as 'chain: HASH'; the manifest's events_end.last_sha256): exit 1 unless "
                   "events.jsonl still ends with the line of that SHA-256 and the manifest agrees, i.e. nothing "
                   "in the log (and so no cycle's recorded file hashes) was changed, cut or appended since. "
                   "One RUN; not with --repair")
    p.add_argument("--migrate", action="store_true", help="write a format-2 copy of the format-1 RUN under --out "
                   "(at OUT/<run id>) and verify it: the same records, photographs and samples (each stored once), "
                   "the same audit statistics; RUN is only read. One RUN")
    p.add_argument("--out", type=Path, metavar="DIR", help="with --migrate: the folder the copy is created in "
                   "(like collect's --out)")
    return p


def _expect_error(args) -> str | None:
    """Why --expect cannot be used as given (None when it can)."""
    if args.migrate:
        if args.out is None:
            return "--migrate needs --out DIR: the folder the format-2 copy is created in (the run is only read)"
        if len(args.runs) != 1 or args.repair or args.expect:
            return "--migrate takes one RUN, without --repair or --expect"
        return None
    if args.out is not None:
        return "--out is the folder for --migrate's copy; without --migrate, give --report DIR for a report"
    if args.expect is None:
        return None
    if not re.fullmatch(r"[0-9a-fA-F]{64}", args.expect):
        return (f"--expect {args.expect!r}: not a SHA-256; give the 64 hex digits collect printed after 'chain:' "
                "(or the manifest's events_end.last_sha256)")
    if len(args.runs) != 1:
        return f"--expect is one run's final chain hash, and {len(args.runs)} runs were given: audit one RUN with it"
    if args.repair:
        return ("--expect with --repair: a repair may append to the log, so check first (audit RUN --expect HASH), "
                "then repair")
    return None


def _jsonable(o):
    import numpy as np

    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple, set)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def audit_document(audits) -> dict:
    runs = []
    for a in audits:
        runs.append({"run": str(a.root), "run_id": a.run_id, "exit": a.exit_code, "unreadable": a.unreadable,
                     "status": None if a.manifest is None else a.manifest.get("status"),
                     "stop_reason": None if a.manifest is None else a.manifest.get("stop_reason"),
                     "counts": a.findings.counts(), "findings": [f.as_dict() for f in a.findings.items],
                     "repairs": a.repairs, "stats": _jsonable(a.stats)})
    return {"tool": "audit", "format_version": 1, "exit": max((a.exit_code for a in audits), default=0),
            "runs": runs}


def cross_run_findings(audits) -> None:
    """Several runs trained together must not share cycles (a copied run would count twice)."""
    seen: dict[str, str] = {}
    run_ids: dict[str, str] = {}
    for a in audits:
        if a.unreadable is not None:
            continue
        if a.run_id in run_ids:
            a.findings.defect("runs.unique", "manifest.json", f"run_id {a.run_id!r} is also the id of "
                              f"{run_ids[a.run_id]}", "a unique run id", repr(a.run_id))
        run_ids.setdefault(a.run_id, str(a.root))
        shared = []
        for r in a.records:
            other = seen.get(r["cycle_id"])
            if other is not None and other != str(a.root):
                shared.append(r["cycle_id"])
            seen.setdefault(r["cycle_id"], str(a.root))
        if shared:
            a.findings.defect("runs.unique", "cycles/", f"{len(shared)} cycle id(s) also appear in another run given "
                              f"({seen[shared[0]]}): {', '.join(shared[:5])}", "ids unique across runs",
                              f"{len(shared)} shared")


def print_summary(audits, console) -> None:
    """The terminal summary: one table per run, then its defects and warnings. Every text from the run is escaped:
    rich would read "[x, y]" as markup."""
    from rich.markup import escape
    from rich.table import Table

    for a in audits:
        if a.unreadable is not None:
            console.print(f"[bold red]unreadable[/] {escape(a.unreadable)}", highlight=False, soft_wrap=True)
            for line in a.repairs:
                console.print(f"[cyan]repair:[/] {escape(line)}", highlight=False, soft_wrap=True)
            continue
        c = a.findings.counts()
        st = a.stats
        verdict = "[bold red]DEFECTS[/]" if c[DEFECT] else "[bold green]clean[/]"
        t = Table(title=f"audit {escape(str(a.run_id))} — {verdict}", show_header=False, title_justify="left")
        t.add_row("run directory", escape(str(a.root)))
        t.add_row("status", escape(f"{a.manifest.get('status')} ({first_line(a.manifest.get('stop_reason'))})"))
        n = st.get("counts", {})
        t.add_row("cycles", f"{n.get('cycles', 0)} ({n.get('valid', 0)} valid, {n.get('invalid', 0)} invalid) in "
                  f"{n.get('fills', 0)} fills; {n.get('quarantined', 0)} in quarantine/")
        if n.get("by_reason"):
            t.add_row("invalid reasons", escape(", ".join(f"{k} ×{v}" for k, v in n["by_reason"].items())))
        bm = st.get("bucket_mass")
        if bm:
            fit = f", SSE {bm['sse']:.2e}, RMSE {bm['rmse']:.2e}" if bm.get("sse") is not None else ""
            t.add_row("bucket mass", f"N({bm['mean_kg']:.4f}, {bm['sd_kg']:.5f}) kg over {bm['n']} valid dumps{fit}")
        for pid, v in st.get("realised_positions", {}).items():
            off = v.get("offset_m")
            t.add_row(f"position {pid} (Eq. 2)", f"X, Y = {v['xy_m'][0]:.4f}, {v['xy_m'][1]:.4f} m ± "
                      f"{v['std_m'][0] * 1e3:.1f}, {v['std_m'][1] * 1e3:.1f} mm over {v['n']} first dumps"
                      + (f"; {off[0] * 1e3:+.1f}, {off[1] * 1e3:+.1f} mm from commanded" if off else ""))
        mb = st.get("mass_balance") or {}
        if mb.get("checked"):
            t.add_row("mass balance", f"{mb['checked']} of {mb['fills']} fills checked, worst "
                      f"{mb['max_abs_residual_kg'] * 1e3:.1f} g (tolerance ~{mb['median_tolerance_kg'] * 1e3:.1f} g)")
        sim = st.get("sim")
        if sim and sim.get("box_mass_kg"):
            e = sim["box_mass_kg"]
            cog = sim.get("cog_m") or {}
            t.add_row("sensor − truth", f"box mass {e['mean'] * 1e3:+.1f} ± {e['sd'] * 1e3:.1f} g (max "
                      f"{e['max_abs'] * 1e3:.1f} g)" + (f"; CoG {cog['mean'] * 1e3:.1f} mm mean, max "
                                                        f"{cog['max_abs'] * 1e3:.1f} mm" if cog else ""))
        t.add_row("findings", f"{c[DEFECT]} defects, {c[WARNING]} warnings, {c[INFO]} notes")
        console.print(t)
        for sev, style in ((DEFECT, "red"), (WARNING, "yellow")):
            _print_findings([f for f in a.findings.items if f.severity == sev], sev, style, console)
        for line in a.repairs:
            console.print(f"[cyan]repair:[/] {escape(line)}", highlight=False, soft_wrap=True)


def first_line(text, width: int = 160) -> str:
    """A stop reason can carry a traceback: the terminal shows its first line (--json has all of it)."""
    s = str(text).strip().splitlines()[0] if text else str(text)
    return s if len(s) <= width else s[:width - 1] + "…"


def _print_findings(items: list[Finding], sev: str, style: str, console) -> None:
    from rich.markup import escape

    per = Counter()
    hidden = Counter()
    for f in items:
        per[f.check] += 1
        if per[f.check] > TERMINAL_PER_CHECK:
            hidden[f.check] += 1
            continue
        console.print(f"[{style}]{sev}[/] [bold]{f.check}[/] {escape(first_line(f.text(), 400))}", highlight=False,
                      soft_wrap=True)
    for check, n in hidden.items():
        console.print(f"[{style}]{sev}[/] [bold]{check}[/] … and {n} more (see --json or --report)",
                      highlight=False, soft_wrap=True)


def audit_main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the exit code: 0 clean, 1 defects found, 2 unreadable or usage error."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0) if isinstance(e.code, int) else EXIT_UNREADABLE
    from rich.console import Console

    usage = _expect_error(args)
    if usage is not None:
        Console(stderr=True).print(f"[bold red]audit:[/] {usage}", highlight=False, soft_wrap=True)
        return EXIT_UNREADABLE
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from orchestrator.audit.runner import audit_run
    from orchestrator.audit.repair import repair_run

    err = Console(stderr=True)
    if args.migrate:
        return migrate_main(args.runs[0], args.out, err)
    audits = []
    with Progress(TextColumn("[bold]audit[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[rate]}"), TimeRemainingColumn(), console=err, transient=True,
                  disable=not err.is_terminal) as bar:
        for run in args.runs:
            task = bar.add_task(run.resolve().name, total=None, rate="")

            def progress(done: int, total: int, task=task) -> None:
                bar.update(task, completed=done, total=total)

            if args.repair:
                a = repair_run(run, all_images=args.all_images, progress=progress)
            else:
                a = audit_run(run, all_images=args.all_images, progress=progress, expect=args.expect)
            audits.append(a)
    cross_run_findings(audits)
    if args.report is not None:
        from orchestrator.audit.report import write_reports

        try:
            index = write_reports(audits, args.report)
        except OSError as e:
            err.print(f"[bold red]audit:[/] cannot write the report to {args.report}: {e.strerror}")
            return EXIT_UNREADABLE
        if not args.json:
            err.print(f"report: {index}", highlight=False)
    code = max(a.exit_code for a in audits)
    if args.json:
        json.dump(audit_document(audits), sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print_summary(audits, Console())
    return code if code in (0, EXIT_DEFECTS, EXIT_UNREADABLE) else EXIT_DEFECTS


def migrate_main(run: Path, out: Path, err) -> int:
    """`audit --migrate`: copy, verify, audit both; the copy's path on stdout."""
    from orchestrator.audit.runner import audit_run
    from orchestrator.runformat.migrate import MigrationError, migrate_run

    before = audit_run(run)
    if before.unreadable is not None:
        err.print(f"[bold red]audit:[/] {run}: {before.unreadable}", highlight=False, soft_wrap=True)
        return EXIT_UNREADABLE
    try:
        m = migrate_run(run, out)
    except MigrationError as e:
        err.print(f"[bold red]audit:[/] {e}", highlight=False, soft_wrap=True)
        return EXIT_UNREADABLE
    except OSError as e:
        err.print(f"[bold red]audit:[/] --out {out}: cannot write the copy ({e.strerror}); give a writable folder",
                  highlight=False)
        return EXIT_UNREADABLE
    after = audit_run(m.target)
    same = json.dumps(_jsonable(before.stats), sort_keys=True) == json.dumps(_jsonable(after.stats), sort_keys=True)
    err.print(f"migrated {m.cycles} cycles: loads {m.bytes_before / 1e6:.1f} MB → {m.bytes_after / 1e6:.1f} MB, "
              f"{m.samples_before} → {m.samples_after} samples (each once); audit statistics "
              f"{'identical' if same else 'DIFFER'}; findings {before.findings.counts()} → "
              f"{after.findings.counts()}", highlight=False, soft_wrap=True)
    for problem in m.problems:
        err.print(f"[bold red]differs[/] {problem}", highlight=False, soft_wrap=True)
    print(m.target)
    if m.problems or not same or after.exit_code > before.exit_code:
        return EXIT_DEFECTS
    return before.exit_code


def main() -> None:
    sys.exit(audit_main())
