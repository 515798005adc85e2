"""`collect`: run the paper's protocol on a rig and land every cycle in a run directory.

Examples:
    collect --positions 9 --cycles 1000                 # the paper's data set on the simulated rig
    collect --positions 2 --cycles 5 --out /tmp/runs    # a quick look
    collect --positions 9 --cycles 1000 --workers 2     # two simulated rigs in two processes, one run
    collect --resume runs/20261212-101500-ab12cd        # continue a stopped or crashed run
    collect --dry-run --positions 9                     # print the plan, check reach, limits and collisions
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections import Counter
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
LOG_EVERY_S = 30.0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="collect", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--positions", type=int, help="dump positions (grid points), default: the protocol's (9)")
    p.add_argument("--cycles", type=int, help="cycles (labelled dumps) per position, default: the protocol's (1000)")
    p.add_argument("--rig", default=None, help="'sim' (default) or a rig file (TOML)")
    p.add_argument("--protocol", type=Path, help="protocol file (TOML), default: the paper's six steps")
    p.add_argument("--out", type=Path, default=Path("runs"), help="where runs are created (default: runs/)")
    p.add_argument("--seed", type=int, default=0, help="run seed; each worker derives its own from it")
    p.add_argument("--workers", type=int, default=1, help="independent simulated rigs in parallel processes")
    p.add_argument("--resume", type=Path, metavar="RUN", help="continue this run up to its requested totals")
    p.add_argument("--force", action="store_true", help="resume even if the protocol or rig differ")
    p.add_argument("--dry-run", action="store_true", help="print the resolved plan and check it; move nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def collect_main(argv: list[str] | None = None) -> int:
    from rich.console import Console

    args = _parser().parse_args(argv)
    err = Console(stderr=True)
    try:
        return _collect(args, err)
    except UsageError as e:
        err.print(f"[bold red]collect:[/] {e}", highlight=False)
        return EXIT_USAGE


class UsageError(Exception):
    pass


def _collect(args, err) -> int:
    from orchestrator.engine import WorkPlan
    from orchestrator.executor import LocalProcessExecutor, WorkerSpec
    from orchestrator.rigs import RigConfigError, check_rig, load_rig_config
    from orchestrator.run import RunError, RunWriter, split_quota
    from protocols.schema import ProtocolError, load_protocol, Protocol

    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    for name in ("positions", "cycles"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UsageError(f"--{name} must be at least 1 (got {v})")
    try:
        rig_cfg = load_rig_config(args.rig) if (args.rig is not None or not args.resume) else None
        protocol = None
        if args.protocol is not None or not args.resume or args.positions or args.cycles:
            protocol = load_protocol(args.protocol)
            if args.resume and args.protocol is None and (args.positions or args.cycles):
                from orchestrator.run import load_json
                protocol = Protocol.model_validate(load_json(args.resume / "manifest.json")["protocol"])
            protocol = protocol.with_overrides(positions=args.positions, cycles=args.cycles)
    except (ProtocolError, RigConfigError) as e:
        raise UsageError(str(e)) from e
    except ValueError as e:
        raise UsageError(str(e)) from e

    if args.workers > 1 and (rig_cfg or {}).get("backend") == "lab":
        raise UsageError("--workers: a lab rig is one set of hardware; run it with --workers 1")
    if args.dry_run:
        return _dry_run(protocol or load_protocol(), rig_cfg or load_rig_config(None), err)

    try:
        if args.resume:
            writer = RunWriter.resume(args.resume, protocol.model_dump(mode="json") if protocol else None,
                                      rig_cfg, force=args.force)
            protocol = Protocol.model_validate(writer.manifest["protocol"])
            rig_cfg = writer.manifest["rig"]
        else:
            points = check_rig(rig_cfg, protocol)
            writer = RunWriter.create(args.out, protocol.model_dump(mode="json"), rig_cfg, args.seed, points)
    except (RunError, RigConfigError) as e:
        raise UsageError(str(e)) from e

    total = protocol.positions.count * protocol.positions.cycles_per_position
    done = writer.counts_by_position()
    remaining = {p: protocol.positions.cycles_per_position - done.get(p, 0)
                 for p in range(1, protocol.positions.count + 1)}
    remaining = {p: n for p, n in remaining.items() if n > 0}
    session = len(writer.manifest.get("sessions", [])) + 1
    shares = split_quota(remaining, args.workers)
    seed = int(writer.manifest["seed"])
    plans = [WorkPlan(worker=i + 1, session=session, round=1, seed=hash((seed, session, i + 1)) & 0x7FFFFFFF,
                      quota=q) for i, q in enumerate(shares)]
    writer.add_session({"session": session, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                        "workers": [{"worker": p.worker, "seed": p.seed, "quota": p.quota} for p in plans]})
    writer.event("session_started", None, None, {"session": session, "workers": len(plans),
                                                 "remaining": remaining})
    if not plans:
        writer.finish("complete", "all cycles done")
        _summary(writer, err, 0.0, total)
        return EXIT_OK

    executor = LocalProcessExecutor()
    interrupts = {"n": 0}

    def on_sigint(signum, frame):
        interrupts["n"] += 1
        executor.request_stop(hard=interrupts["n"] >= 2)

    old = signal.signal(signal.SIGINT, on_sigint)
    started = time.monotonic()
    statuses: dict[int, tuple[str, str]] = {}
    try:
        executor.start([WorkerSpec(p, protocol.model_dump(mode="json"), rig_cfg) for p in plans])
        statuses = _drive(executor, writer, total, args.quiet, err, interrupts)
    finally:
        executor.close()
    try:
        return _finish(writer, statuses, interrupts, total, time.monotonic() - started, err)
    finally:
        signal.signal(signal.SIGINT, old)  # a late Ctrl+C must not cut the final manifest and stop record


def _finish(writer, statuses, interrupts, total, elapsed, err) -> int:
    kinds = {s for s, _ in statuses.values()}
    if "failed" in kinds:
        status = "failed"
        reason = "; ".join(r for s, r in statuses.values() if s == "failed")
    elif len(writer.committed_ids) >= total:
        status, reason = "complete", "all cycles done"
    elif "aborted" in kinds or interrupts["n"]:
        status, reason = "aborted", "stopped by Ctrl+C" if interrupts["n"] else "stopped"
    else:
        status, reason = "failed", f"workers ended with {len(writer.committed_ids)} of {total} cycles"
    writer.finish(status, reason)
    _summary(writer, err, elapsed, total)
    if status == "complete":
        return EXIT_OK
    if status == "aborted":
        return EXIT_INTERRUPTED
    err.print(f"[bold red]run failed:[/] {reason.splitlines()[0] if reason else ''}", highlight=False)
    return EXIT_FAILED


def _drive(executor, writer, total, quiet, err, interrupts) -> dict[int, tuple[str, str]]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn

    statuses: dict[int, tuple[str, str]] = {}
    valid = len([r for r in writer.rows if r.get("valid")])
    state = {"pos": "-", "fill": "-"}
    columns = [TextColumn("[bold]collect"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
               TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}")]
    t0, n0 = time.monotonic(), len(writer.committed_ids)
    log_lines = not quiet and not err.is_terminal  # a log file gets a plain line now and then instead of a bar
    last_line = t0
    seen_interrupts = 0
    with Progress(*columns, console=err, disable=quiet, transient=False) as bar:
        task = bar.add_task("collect", total=total, completed=n0, rate="", info="")
        for msg in executor.messages():
            while seen_interrupts < interrupts["n"]:
                seen_interrupts += 1
                what = "finishing the current cycle, then stopping (Ctrl+C again stops the arms now)" \
                    if seen_interrupts == 1 else "stopping the arms now; the in-flight cycle is discarded"
                writer.event("interrupt", None, None, {"count": seen_interrupts})
                err.print(f"[yellow]Ctrl+C:[/] {what}")
            kind = msg[0]
            if kind == "event":
                _, worker, ekind, estate, cycle, data = msg
                writer.event(ekind, estate, cycle, data)
                if ekind == "cycle_start":
                    state["pos"], state["fill"] = data.get("position_id"), data.get("fill_id")
            elif kind == "commit":
                rec = writer.commit(msg[2], msg[3], msg[4])
                valid += bool(rec["valid"])
                n = len(writer.committed_ids)
                rate = (n - n0) / max(time.monotonic() - t0, 1e-9)
                info = f"valid {valid / max(n, 1):.0%} pos {state['pos']} fill {state['fill']}"
                bar.update(task, completed=n, rate=f"{rate:.2f} cyc/s", info=info)
                if log_lines and (time.monotonic() - last_line >= LOG_EVERY_S or n >= total):
                    last_line = time.monotonic()
                    eta = (total - n) / rate if rate > 0 else float("inf")
                    err.print(f"collect: {n}/{total} cycles, {rate:.2f} cyc/s, ETA {eta / 60:.1f} min, {info}",
                              highlight=False, soft_wrap=True)
            elif kind == "hello":
                writer.manifest.setdefault("devices", {})[f"worker{msg[1]}"] = msg[2]
                writer.layout.write_manifest(writer.manifest)
            elif kind == "done":
                statuses[msg[1]] = (msg[2], msg[3])
                writer.event("worker_done", None, None, {"worker": msg[1], "status": msg[2], "reason": msg[3]})
    return statuses


def _summary(writer, err, elapsed: float, total: int) -> None:
    from rich.table import Table

    rows = writer.rows
    n = len(rows)
    valid = sum(bool(r.get("valid")) for r in rows)
    reasons = Counter(x for r in rows for x in (r.get("invalid_reasons") or "").split(";") if x)
    t = Table(title=f"run {writer.manifest['run_id']}: {writer.manifest['status']}", show_header=False)
    t.add_row("cycles", f"{n} of {total} ({valid} valid, {n - valid} invalid)")
    if elapsed > 0:
        t.add_row("wall time", f"{elapsed:.1f} s")
    by_pos = Counter(int(r["position_id"]) for r in rows)
    t.add_row("per position", "  ".join(f"{p}:{c}" for p, c in sorted(by_pos.items())) or "-")
    fills = len({r["fill_id"] for r in rows})
    t.add_row("fills", str(fills))
    masses = [r["bucket_mass_kg"] for r in rows if r.get("valid") and r.get("bucket_mass_kg") is not None]
    if masses:
        import numpy as np
        t.add_row("bucket mass", f"mean {np.mean(masses):.3f} kg, sd {np.std(masses):.3f} kg")
    if reasons:
        t.add_row("invalid reasons", ", ".join(f"{k} ×{v}" for k, v in reasons.most_common()))
    t.add_row("stop reason", str(writer.manifest.get("stop_reason")).splitlines()[0])
    err.print(t)
    err.print(f"run: {writer.layout.root}", soft_wrap=True, highlight=False)


def _dry_run(protocol, rig_cfg, err) -> int:
    from orchestrator.rigs import RigConfigError, check_rig
    from rich.table import Table

    try:
        points = check_rig(rig_cfg, protocol)
    except RigConfigError as e:
        raise UsageError(str(e)) from e
    t = Table(title=f"plan: protocol {protocol.name}")
    t.add_column("position")
    t.add_column("commanded x, y (m, box frame)")
    t.add_column("cycles")
    for i, (x, y) in enumerate(points, start=1):
        t.add_row(str(i), f"{x:.3f}, {y:.3f}", str(protocol.positions.cycles_per_position))
    err.print(t)
    err.print(f"schedule {protocol.positions.schedule}, fill target {protocol.fill.target_kg} kg, hold "
              f"{protocol.hold.duration_s} s, viewpoints {', '.join(protocol.camera.viewpoints)}")
    err.print("[green]reachability, joint limits, torques with payload and collisions: all poses OK[/]")
    return EXIT_OK


def main() -> None:
    sys.exit(collect_main())


if __name__ == "__main__":
    main()
