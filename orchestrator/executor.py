"""Where rig workers run. `LocalProcessExecutor` runs one simulated rig per process on this machine; the writer
only sees `messages()`, so a distributed engine can stand in for it with the same three message kinds:

    ("event", worker, kind, state, cycle, data)     ("commit", worker, record, images, loads)
    ("done", worker, status, reason)                ("hello", worker, identities)
    ("lost", worker, reason)                        ("tick",)

"lost" means the worker vanished without saying how it ended (its process died, its node left): the writer then
logs its in-flight cycle as aborted and hands its unfinished share to a new worker. "tick" only wakes the writer.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import signal
import socket
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol


@dataclass(frozen=True)
class WorkerSpec:
    plan: Any            # orchestrator.engine.WorkPlan
    protocol: dict
    rig: dict


class Executor(Protocol):
    def start(self, specs: list[WorkerSpec]) -> None: ...

    def messages(self, timeout_s: float = 0.5) -> Iterator[tuple]: ...

    def request_stop(self, hard: bool) -> None: ...

    def close(self) -> None: ...


class MessageSink:
    """The engine's sink: turns its events and commits into executor messages for the writer."""

    def __init__(self, put: Callable[[tuple], None], worker: int) -> None:
        self.put = put
        self.worker = worker

    def event(self, kind, state, cycle, data) -> None:
        self.put(("event", self.worker, kind, state, cycle, data))

    def commit(self, record, images, loads) -> None:
        self.put(("commit", self.worker, record, images, loads))


def process_identity() -> dict:
    """Where a worker runs: lets an operator (or a test) find the process that owns a rig."""
    return {"pid": os.getpid(), "host": socket.gethostname()}


def run_worker(spec: WorkerSpec, put: Callable[[tuple], None], soft, hard) -> tuple[str, str]:
    """One worker's whole life, whatever executor hosts it: build the rig, say hello, run the engine, report the
    faults it injected, and return how it ended. Never raises: the writer must hear how every worker ended."""
    worker = spec.plan.worker
    try:
        from orchestrator.engine import CycleEngine, StopFlags
        from orchestrator.rigs import build_rig
        from protocols.schema import Protocol

        rig, estimator = build_rig(spec.rig, seed=spec.plan.seed)
        protocol = Protocol.model_validate(spec.protocol)
        sink = MessageSink(put, worker)
        engine = CycleEngine(rig, protocol, sink, spec.plan, StopFlags(soft, hard), estimator)
        try:
            rig.connect_all()
            put(("hello", worker, dict(rig.identities(), process=process_identity())))
            status, reason = engine.run()
        finally:
            rig.disconnect_all()
            injector = rig.extras.get("faults")
            if injector is not None:
                sink.event("faults_injected", None, None, {"worker": worker, "fired": [
                    {"kind": f.kind, "cycle": f.cycle, "detail": f.detail} for f in injector.fired]})
        return status, reason
    except BaseException as e:  # noqa: BLE001 - whatever happens, the writer must hear how the worker ended
        return "failed", f"worker {worker} crashed: {e!r}\n{traceback.format_exc()}"


def worker_main(spec: WorkerSpec, q, soft, hard) -> None:
    """Entry point of a local worker process. If the writer process is gone (killed), the worker stops at once:
    nobody would commit its cycles, and an orphaned rig must not go on moving."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent turns Ctrl+C into the soft/hard flags
    parent = os.getppid()

    def put(msg: tuple) -> None:
        if os.getppid() != parent:
            os._exit(3)
        q.put(msg)

    status, reason = run_worker(spec, put, soft, hard)
    q.put(("done", spec.plan.worker, status, reason))


class LocalProcessExecutor:
    """N worker processes (spawned, so every rig starts from a clean interpreter and its own PyBullet)."""

    def __init__(self) -> None:
        self.ctx = mp.get_context("spawn")
        self.q = self.ctx.Queue(maxsize=64)
        self.soft = self.ctx.Event()
        self.hard = self.ctx.Event()
        self.procs: dict[int, Any] = {}
        self.finished: set[int] = set()

    def start(self, specs: list[WorkerSpec]) -> None:
        for spec in specs:
            p = self.ctx.Process(target=worker_main, args=(spec, self.q, self.soft, self.hard),
                                 name=f"rig-worker-{spec.plan.worker}", daemon=True)
            p.start()
            self.procs[spec.plan.worker] = p

    def messages(self, timeout_s: float = 0.5) -> Iterator[tuple]:
        checked = time.monotonic()
        while len(self.finished) < len(self.procs):
            try:
                msg = self.q.get(timeout=timeout_s)
            except queue_mod.Empty:
                msg = ("tick",)
            if msg[0] == "done":
                self.finished.add(msg[1])
            yield msg
            if msg[0] == "tick" or time.monotonic() - checked >= timeout_s:
                # Checked while other workers keep talking too, so one killed worker is noticed within a second.
                checked = time.monotonic()
                yield from self._reap()

    def _reap(self) -> Iterator[tuple]:
        dead = [w for w, p in self.procs.items() if w not in self.finished and not p.is_alive()]
        if dead:
            # A worker may have put its last messages just before exiting: read them before calling it lost.
            yield from self._drain()
        for w in dead:
            if w not in self.finished:
                self.finished.add(w)
                yield ("lost", w, f"worker {w} died (exit code {self.procs[w].exitcode})")

    def _drain(self, max_s: float = 1.0) -> Iterator[tuple]:
        until = time.monotonic() + max_s  # bounded: other workers may never fall silent
        while time.monotonic() < until:
            try:
                msg = self.q.get(timeout=0.2)
            except queue_mod.Empty:
                return
            if msg[0] == "done":
                self.finished.add(msg[1])
            yield msg

    def request_stop(self, hard: bool) -> None:
        self.soft.set()
        if hard:
            self.hard.set()

    def close(self) -> None:
        for p in self.procs.values():
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
