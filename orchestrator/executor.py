"""Where rig workers run. `LocalProcessExecutor` runs one simulated rig per process on this machine; the writer
only sees `messages()`, so a distributed engine can stand in for it with the same three message kinds:

    ("event", worker, kind, state, cycle, data)     ("commit", worker, record, images, loads)
    ("done", worker, status, reason)                ("hello", worker, identities)
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import signal
import traceback
from dataclasses import dataclass
from typing import Any, Iterator, Protocol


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


class _QueueSink:
    """Forwards to the writer. If the writer process is gone (killed), the worker stops at once: nobody would
    commit its cycles, and an orphaned rig must not go on moving."""

    def __init__(self, q, worker: int) -> None:
        self.q = q
        self.worker = worker
        self.parent = os.getppid()

    def _put(self, msg: tuple) -> None:
        if os.getppid() != self.parent:
            os._exit(3)
        self.q.put(msg)

    def event(self, kind, state, cycle, data) -> None:
        self._put(("event", self.worker, kind, state, cycle, data))

    def commit(self, record, images, loads) -> None:
        self._put(("commit", self.worker, record, images, loads))


def worker_main(spec: WorkerSpec, q, soft, hard) -> None:
    """Entry point of a worker process: build its rig, run the engine, report how it ended."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent turns Ctrl+C into the soft/hard flags
    worker = spec.plan.worker
    try:
        from orchestrator.engine import CycleEngine, StopFlags
        from orchestrator.rigs import build_rig
        from protocols.schema import Protocol

        rig, estimator = build_rig(spec.rig, seed=spec.plan.seed)
        protocol = Protocol.model_validate(spec.protocol)
        sink = _QueueSink(q, worker)
        engine = CycleEngine(rig, protocol, sink, spec.plan, StopFlags(soft, hard), estimator)
        try:
            rig.connect_all()
            q.put(("hello", worker, rig.identities()))
            status, reason = engine.run()
        finally:
            rig.disconnect_all()
            injector = rig.extras.get("faults")
            if injector is not None:
                sink.event("faults_injected", None, None, {"worker": worker, "fired": [
                    {"kind": f.kind, "cycle": f.cycle, "detail": f.detail} for f in injector.fired]})
        q.put(("done", worker, status, reason))
    except BaseException as e:  # noqa: BLE001 - whatever happens, the writer must hear how the worker ended
        q.put(("done", worker, "failed", f"worker {worker} crashed: {e!r}\n{traceback.format_exc()}"))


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
        while len(self.finished) < len(self.procs):
            try:
                msg = self.q.get(timeout=timeout_s)
            except queue_mod.Empty:
                for w, p in self.procs.items():
                    if w not in self.finished and not p.is_alive():
                        self.finished.add(w)
                        yield ("done", w, "failed", f"worker {w} died (exit code {p.exitcode})")
                yield ("tick",)
                continue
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
