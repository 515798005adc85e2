"""`collect`: run the paper's protocol on a rig and land every cycle in a run directory.

Examples:
    collect --positions 9 --cycles 1000                 # the paper's data set on the simulated rig
    collect --positions 2 --cycles 5 --out /tmp/runs    # a quick look
    collect --positions 9 --cycles 1000 --workers 2     # two simulated rigs in two processes, one run
    collect --positions 9 --cycles 1000 --workers 8 --executor ray --address auto   # on a Ray cluster
    collect --resume runs/20261212-101500-ab12cd        # continue a stopped or crashed run
    collect --dry-run --positions 9                     # print the plan, check reach, limits and collisions

A worker that dies (its process killed, its node gone) loses at most its in-flight cycle, logged as aborted; the rest
of its share goes to a new worker (up to 3 replacements per worker and session), so the run still reaches its totals.
Workers die with collect. A device whose link is lost is reconnected with growing waits and its cycle marked
invalid (the protocol's [faults.reconnect]). One collect writes a run at a time: a second one exits 2 naming the first.

Output: the run's path on stdout and nothing else (also when the run failed or was interrupted, so it can be
resumed: RUN=$(collect ...) || collect --resume "$RUN"); the progress bar, the summary table, the final chain hash
and errors on stderr. With --dry-run the plan is the result, on stdout, and no run is created.

Exit codes: 0 complete, 1 failed (resumable with --resume), 2 usage or bad input (nothing was touched),
130 interrupted (Ctrl+C; resumable).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections import Counter
from pathlib import Path

from orchestrator.runformat.schema import EventKind

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
LOG_EVERY_S = 30.0
MAX_REPLACEMENTS = 3  # per session and per original worker: lost workers replaced before the run is called failed


def _parser() -> argparse.ArgumentParser:
    from orchestrator.verbs import parser

    p = parser("collect", __doc__)
    p.add_argument("--positions", type=int, help="dump positions (grid points); default: the protocol's (9)")
    p.add_argument("--cycles", type=int, help="labelled cycles (dumps) per position; default: the protocol's (1000)")
    p.add_argument("--rig", default=None, help="'sim' (the simulated lab), 'sim-kst' (the simulated lab with both "
                   "arms driven over KST against loopback emulators) or a rig file (TOML); default: sim (with "
                   "--resume: the run's)")
    p.add_argument("--protocol", type=Path, help="protocol file (TOML); default: protocols/paper.toml, the "
                   "paper's six steps (with --resume: the run's)")
    p.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR",
                   help="the folder the run is created in, as DIR/<run id> (the path printed on stdout); "
                        "default: runs")
    p.add_argument("--seed", type=int, default=0, help="run seed (an integer); each worker derives its own from it")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="independent simulated rigs working at once, one process (or Ray actor) each; a lab rig "
                        "takes 1")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where workers run: 'local' processes or actors on a Ray cluster")
    p.add_argument("--address", default=None,
                   help="Ray cluster to join (e.g. 'auto' or 'head-host:6379'); default: start one on this machine")
    p.add_argument("--cluster-timeout", type=float, default=60.0, metavar="S",
                   help="with --executor ray: the run ends failed (resumable) once no worker has answered for S "
                        "seconds (default: 60)")
    p.add_argument("--resume", type=Path, metavar="RUN", help="continue this run up to its requested totals")
    p.add_argument("--force", action="store_true", help="resume even if the protocol or rig differ")
    p.add_argument("--dry-run", action="store_true", help="print the resolved plan on stdout and check every pose "
                   "(reach, joint limits, torques with payload, collisions); moves nothing, creates no run")
    p.add_argument("--quiet", action="store_true", help="no progress bar (the summary still goes to stderr, the "
                   "run's path to stdout)")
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
    from orchestrator.executor import Executor
    from orchestrator.rigs import RigConfigError, load_rig_config
    from protocols.schema import ProtocolError, load_protocol, Protocol

    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    if args.resume is not None and not args.resume.is_dir():
        what = "is a file, not a run directory" if args.resume.exists() else "no such directory"
        raise UsageError(f"--resume {args.resume}: {what}; give the path of a run (e.g. runs/<run id>)")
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

    backend = (rig_cfg or {}).get("backend")
    if backend is None and args.resume and (args.resume / "manifest.json").is_file():
        try:  # a resumed lab run is still a lab rig: check before the run is touched
            from orchestrator.run import load_json
            backend = (load_json(args.resume / "manifest.json").get("rig") or {}).get("backend")
        except (OSError, ValueError, AttributeError):
            backend = None  # RunWriter.resume reports an unreadable manifest
    if args.workers > 1 and backend == "lab":
        raise UsageError("--workers: a lab rig is one set of hardware; run it with --workers 1")
    if args.cluster_timeout <= 0:
        raise UsageError(f"--cluster-timeout must be positive (got {args.cluster_timeout})")
    if args.executor == "ray" and backend == "lab":
        raise UsageError("--executor ray: a lab rig's devices are wired to this machine; run it with the local "
                         "executor (omit --executor)")
    if args.address is not None and args.executor != "ray":
        raise UsageError("--address names a Ray cluster: add --executor ray")

    if args.dry_run:
        from rich.console import Console

        return _dry_run(protocol or load_protocol(), rig_cfg or load_rig_config(None), Console())

    executor: Executor | None = None  # what the writer needs of any executor: start, messages, stop, close
    if args.executor == "ray":  # joined before a run is created or resumed: a cluster that is not there costs nothing
        from orchestrator.ray_executor import ExecutorUnavailable, RayExecutor
        try:
            executor = RayExecutor(address=args.address, workers=args.workers, silence_s=args.cluster_timeout)
        except ExecutorUnavailable as e:
            raise UsageError(str(e)) from e
    # Ctrl+C is the collect's own from here on: one that comes while the run is being created or resumed, before any
    # worker runs, closes the run as aborted (resumable) instead of being lost or cutting the set-up short.
    interrupts = {"n": 0}
    live: dict = {"executor": None}

    def on_sigint(signum, frame):
        interrupts["n"] += 1
        if live["executor"] is not None:
            live["executor"].request_stop(hard=interrupts["n"] >= 2)

    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        return _run(args, err, protocol, rig_cfg, backend, executor, interrupts, live)
    finally:
        signal.signal(signal.SIGINT, old)  # a late Ctrl+C must not cut the final manifest and stop record


def _run(args, err, protocol, rig_cfg, backend, executor, interrupts, live) -> int:
    from orchestrator.engine import WorkPlan
    from orchestrator.executor import LocalProcessExecutor, WorkerSpec
    from orchestrator.rigs import RigConfigError, check_rig
    from orchestrator.run import RunError, RunWriter, remaining_quota, split_quota
    from protocols.schema import Protocol

    try:
        if args.resume:
            _check_model(args.resume, protocol)
            writer = RunWriter.resume(args.resume, protocol.model_dump(mode="json") if protocol else None,
                                      rig_cfg, force=args.force)
            protocol = Protocol.model_validate(writer.manifest["protocol"])
            rig_cfg = writer.manifest["rig"]
        else:
            points = check_rig(rig_cfg, protocol)
            _check_out(args.out)
            writer = RunWriter.create(args.out, protocol.model_dump(mode="json"), rig_cfg, args.seed, points)
    except (RunError, RigConfigError) as e:
        raise UsageError(str(e)) from e

    total = protocol.positions.count * protocol.positions.cycles_per_position
    remaining = remaining_quota(protocol, writer.counts_by_position())
    session = len(writer.manifest.get("sessions", [])) + 1
    shares = split_quota(remaining, args.workers)
    seed = int(writer.manifest["seed"])
    plans = [WorkPlan(worker=i + 1, session=session, round=1, seed=worker_seed(seed, session, i + 1), quota=q)
             for i, q in enumerate(shares)]
    executor_info = {"kind": args.executor, "address": args.address}
    writer.add_session({"session": session, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                        "executor": executor_info,
                        "workers": [{"worker": p.worker, "seed": p.seed, "quota": p.quota} for p in plans]})
    writer.event("session_started", None, None, {"session": session, "workers": len(plans),
                                                 "remaining": remaining, "executor": executor_info})
    if not plans:
        writer.finish("complete", "all cycles done")
        _summary(writer, err, 0.0, total)
        _result(writer)
        return EXIT_OK

    if interrupts["n"]:
        return _finish(writer, {}, interrupts, total, 0.0, err)
    executor = live["executor"] = executor or LocalProcessExecutor()
    started = time.monotonic()
    statuses: dict[int, tuple[str, str]] = {}
    force = Workforce(plans, session, seed, replaceable=backend != "lab", closed_loop=protocol.planner is not None)
    spec_of = lambda plan: WorkerSpec(plan, protocol.model_dump(mode="json"), rig_cfg)  # noqa: E731
    try:
        executor.start([spec_of(p) for p in plans])
        statuses = _drive(executor, writer, total, args.quiet, err, interrupts, force, spec_of)
    finally:
        executor.close()
    return _finish(writer, statuses, interrupts, total, time.monotonic() - started, err, force)


def _check_out(out: Path) -> None:
    """--out must be a folder this process can create runs in; checked by doing it, before any device is touched
    (permission bits alone do not tell: root ignores them, a read-only mount does not)."""
    import tempfile

    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = tempfile.mkdtemp(prefix=".collect-probe-", dir=out)
        Path(probe).rmdir()
    except FileExistsError:
        raise UsageError(f"--out {out}: exists and is not a folder; give a folder for the runs") from None
    except NotADirectoryError:
        raise UsageError(f"--out {out}: a part of the path is a file, not a folder; give a folder for the "
                         f"runs") from None
    except OSError as e:
        raise UsageError(f"--out {out}: cannot create runs there ({e.strerror}); give a writable folder") from None


def worker_seed(run_seed: int, session: int, worker: int) -> int:
    return hash((run_seed, session, worker)) & 0x7FFFFFFF


class Workforce:
    """The session's workers, the share each still owes, and their rates. When a worker is lost, its in-flight
    cycle is closed as aborted and a new worker (a new id, seed and box) takes the rest of its share."""

    def __init__(self, plans: list, session: int, run_seed: int, replaceable: bool = True,
                 closed_loop: bool = False) -> None:
        self.plans = {p.worker: p for p in plans}
        self.closed_loop = closed_loop  # a policy picks the positions: a worker owes a total, not per position
        self.session = session
        self.run_seed = run_seed
        self.replaceable = replaceable
        self.done: dict[int, Counter] = {p.worker: Counter() for p in plans}
        self.open: dict[int, str | None] = {}
        self.origin = {p.worker: p.worker for p in plans}
        self.replaced: Counter = Counter()
        self.started = {p.worker: time.monotonic() for p in plans}
        self.reconnected: Counter = Counter()   # device → links lost and reconnected this session
        self.faults: Counter = Counter()        # fault code → faults the engine retried or gave up on

    def on_event(self, worker: int, kind: str, cycle: str | None, data: dict | None = None) -> None:
        data = data or {}
        if kind == EventKind.RECONNECTED:
            self.reconnected[str(data.get("device"))] += 1
        elif kind == EventKind.FAULT:
            self.faults[str(data.get("code"))] += 1
        if kind == EventKind.CYCLE_START:
            self.open[worker] = cycle
        elif kind == EventKind.CYCLE_ABORTED and self.open.get(worker) == cycle:
            self.open[worker] = None

    def on_commit(self, record: dict) -> None:
        w = record.get("worker")
        if w in self.done:
            self.done[w][int(record["position_id"])] += 1
            if self.open.get(w) == record["cycle_id"]:
                self.open[w] = None

    def owed(self, worker: int) -> dict[int, int]:
        plan = self.plans[worker]
        if self.closed_loop:
            # A closed-loop worker's schedule takes only the sum of its quota (orchestrator.policy.PlannedSchedule).
            left = sum(plan.quota.values()) - sum(self.done[worker].values())
            return {min(plan.quota): left} if left > 0 else {}
        return {p: n - self.done[worker][p] for p, n in plan.quota.items() if n - self.done[worker][p] > 0}

    def replacement(self, lost: int):
        """The plan for a worker that takes over `lost`'s unfinished share, or None if it owes nothing or the
        replacements are used up."""
        from orchestrator.engine import WorkPlan

        owed = self.owed(lost)
        root = self.origin[lost]
        if not owed or not self.replaceable or self.replaced[root] >= MAX_REPLACEMENTS:
            return None
        self.replaced[root] += 1
        w = max(self.plans) + 1
        plan = WorkPlan(worker=w, session=self.session, round=1, seed=worker_seed(self.run_seed, self.session, w),
                        quota=owed)
        self.plans[w] = plan
        self.done[w] = Counter()
        self.origin[w] = root
        self.started[w] = time.monotonic()
        return plan

    def rates(self) -> dict[int, tuple[int, float]]:
        now = time.monotonic()
        return {w: (sum(c.values()), sum(c.values()) / max(now - self.started[w], 1e-9)) for w, c in self.done.items()}

    def rates_text(self) -> str:
        return "  ".join(f"w{w} {n} at {r:.2f}/s" for w, (n, r) in sorted(self.rates().items()))


def _finish(writer, statuses, interrupts, total, elapsed, err, force=None) -> int:
    kinds = {s for s, _ in statuses.values()}
    if "failed" in kinds:
        status = "failed"
        reason = "; ".join(dict.fromkeys(r for s, r in statuses.values() if s == "failed"))  # once per cause
    elif len(writer.committed_ids) >= total:
        status, reason = "complete", "all cycles done"
    elif "aborted" in kinds or interrupts["n"]:
        status, reason = "aborted", "stopped by Ctrl+C" if interrupts["n"] else "stopped"
    else:
        status, reason = "failed", f"workers ended with {len(writer.committed_ids)} of {total} cycles"
    writer.finish(status, reason)
    _summary(writer, err, elapsed, total, force)
    _result(writer)
    if status == "complete":
        return EXIT_OK
    if status == "aborted":
        return EXIT_INTERRUPTED
    err.print(f"[bold red]run failed:[/] {reason.splitlines()[0] if reason else ''}", highlight=False)
    return EXIT_FAILED


def _drive(executor, writer, total, quiet, err, interrupts, force, spec_of) -> dict[int, tuple[str, str]]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn

    from orchestrator.workplan import Commit, Done, Event, Hello, Lost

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
            if isinstance(msg, Event):
                writer.event(msg.event, msg.state, msg.cycle, msg.data)
                force.on_event(msg.worker, msg.event, msg.cycle, msg.data)
                if msg.event == "cycle_start":
                    state["pos"], state["fill"] = msg.data.get("position_id"), msg.data.get("fill_id")
            elif isinstance(msg, Commit):
                rec = writer.commit(msg.record, msg.images, msg.loads)
                force.on_commit(rec)
                valid += bool(rec["valid"])
                n = len(writer.committed_ids)
                rate = (n - n0) / max(time.monotonic() - t0, 1e-9)
                info = f"valid {valid / max(n, 1):.0%} pos {state['pos']} fill {state['fill']}"
                if force.reconnected:
                    info += f" reconnected {sum(force.reconnected.values())}"
                bar.update(task, completed=n, rate=f"{rate:.2f} cyc/s", info=info)
                if log_lines and (time.monotonic() - last_line >= LOG_EVERY_S or n >= total):
                    last_line = time.monotonic()
                    eta = (total - n) / rate if rate > 0 else float("inf")
                    workers = f" | {force.rates_text()}" if len(force.plans) > 1 else ""
                    err.print(f"collect: {n}/{total} cycles, {rate:.2f} cyc/s, ETA {eta / 60:.1f} min, {info}"
                              f"{workers}", highlight=False, soft_wrap=True)
            elif isinstance(msg, Hello):
                writer.manifest.setdefault("devices", {})[f"worker{msg.worker}"] = msg.identities
                writer.layout.write_manifest(writer.manifest)
            elif isinstance(msg, Done):
                statuses[msg.worker] = (msg.status, msg.reason)
                writer.event("worker_done", None, None,
                             {"worker": msg.worker, "status": msg.status, "reason": msg.reason})
            elif isinstance(msg, Lost):
                _replace_lost(writer, executor, force, spec_of, msg.worker, msg.reason, statuses, interrupts, err)
    return statuses


def _replace_lost(writer, executor, force, spec_of, worker, reason, statuses, interrupts, err) -> None:
    """A worker vanished: close its in-flight cycle as aborted, and unless the run is stopping, give the rest of
    its share to a new worker. Without a replacement the worker counts as failed (the run stays resumable)."""
    cycle = force.open.pop(worker, None)
    if cycle is not None:
        writer.event("cycle_aborted", None, cycle, {"reason": f"{reason}; in flight when its worker was lost",
                                                    "worker": worker})
    owed = force.owed(worker)
    plan = None if interrupts["n"] else force.replacement(worker)
    writer.event("worker_lost", None, None, {"worker": worker, "reason": reason, "owed": owed,
                                             "replaced_by": plan.worker if plan else None})
    if plan is None:
        if owed:
            statuses[worker] = ("failed", reason)
        else:
            statuses[worker] = ("complete", f"{reason} after its last cycle")
        return
    writer.manifest["sessions"][-1]["workers"].append({"worker": plan.worker, "seed": plan.seed, "quota": plan.quota,
                                                       "replaces": worker})
    writer.layout.write_manifest(writer.manifest)
    err.print(f"[yellow]worker {worker} lost[/] ({reason.splitlines()[0]}); worker {plan.worker} takes over its "
              f"{sum(owed.values())} remaining cycles", highlight=False)
    executor.start([spec_of(plan)])


def _summary(writer, err, elapsed: float, total: int, force=None) -> None:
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
    if force is not None and len(force.plans) > 1:
        t.add_row("per worker", force.rates_text())
    masses = [r["bucket_mass_kg"] for r in rows if r.get("valid") and r.get("bucket_mass_kg") is not None]
    if masses:
        import numpy as np
        t.add_row("bucket mass", f"mean {np.mean(masses):.3f} kg, sd {np.std(masses):.3f} kg")
    if reasons:
        t.add_row("invalid reasons", ", ".join(f"{k} ×{v}" for k, v in reasons.most_common()))
    if force is not None and force.faults:
        t.add_row("faults", ", ".join(f"{k} ×{v}" for k, v in force.faults.most_common()))
    if force is not None and force.reconnected:
        t.add_row("reconnections", ", ".join(f"{k} ×{v}" for k, v in force.reconnected.most_common()))
    t.add_row("stop reason", str(writer.manifest.get("stop_reason")).splitlines()[0])
    err.print(t)
    chain = (writer.manifest.get("events_end") or {}).get("last_sha256")
    if chain:  # the SHA-256 of the log's last line: noted elsewhere, `audit RUN --expect HASH` checks it later
        err.print(f"chain: {chain}", soft_wrap=True, highlight=False)
    err.print(f"run: {writer.layout.root}", soft_wrap=True, highlight=False)


def _result(writer) -> None:
    """The one line on stdout: the run's path, whatever its status (a failed or interrupted run is resumable)."""
    print(writer.layout.root, flush=True)


def _check_model(run: Path, protocol) -> None:
    """A closed-loop run of the model policy resumes only where its model still is (before the run is touched)."""
    from orchestrator.run import load_json
    from protocols.schema import Protocol, missing_model

    try:
        protocol = protocol or Protocol.model_validate(load_json(run / "manifest.json")["protocol"])
    except (OSError, ValueError, KeyError, TypeError):
        return  # RunWriter.resume reports an unreadable manifest
    why = missing_model(protocol)
    if why:
        raise UsageError(f"{run}: cannot resume: the run's {why}")


def _dry_run(protocol, rig_cfg, out) -> int:
    """The plan, on `out` (stdout: it is the dry run's result); a plan the rig cannot carry out is a UsageError."""
    from orchestrator.rigs import RigConfigError, check_rig
    from rich.table import Table

    try:
        points = check_rig(rig_cfg, protocol)
    except RigConfigError as e:
        raise UsageError(str(e)) from e
    closed = protocol.planner
    t = Table(title=f"plan: protocol {protocol.name}")
    t.add_column("position")
    t.add_column("commanded x, y (m, box frame)")
    if closed is None:
        t.add_column("cycles")
    for i, (x, y) in enumerate(points, start=1):
        t.add_row(str(i), f"{x:.3f}, {y:.3f}", *([] if closed else [str(protocol.positions.cycles_per_position)]))
    out.print(t)
    if closed is None:
        how = f"schedule {protocol.positions.schedule}"
    else:  # closed loop: the policy picks each dump's position; the run owes a total (docs/plan.md)
        total = protocol.positions.count * protocol.positions.cycles_per_position
        how = (f"closed loop: {total} cycles in all, each dump's position chosen by the {closed.policy} policy"
               + (f" ({closed.model})" if closed.model else ""))
    out.print(f"{how}, fill target {protocol.fill.target_kg} kg, hold "
              f"{protocol.hold.duration_s} s, viewpoints {', '.join(protocol.camera.viewpoints)}")
    out.print("[green]reachability, joint limits, torques with payload and collisions: all poses OK[/]")
    return EXIT_OK


def main() -> None:
    sys.exit(collect_main())


if __name__ == "__main__":
    main()
