"""Where rig workers run. `LocalProcessExecutor` runs one simulated rig per process on this machine; the writer
only sees `messages()`, so a distributed engine can stand in for it with the same message kinds
(orchestrator.workplan):

    Event(worker, event, state, cycle, data)     Commit(worker, record, images, loads)
    Done(worker, status, reason)                 Hello(worker, identities)
    Lost(worker, reason)                         Tick()

each with its kind first (`Done("done", worker, status, reason)`). `Lost` means the worker vanished without saying
how it ended (its process died, its node left): the writer then logs its in-flight cycle as aborted and hands its
unfinished share to a new worker. `Tick` only wakes the writer.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import signal
import socket
import threading
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol

from orchestrator.workplan import TICK, Commit, Done, Event, Hello, Lost, Message


@dataclass(frozen=True)
class WorkerSpec:
    plan: Any            # orchestrator.engine.WorkPlan
    protocol: dict
    rig: dict


class Executor(Protocol):
    """Where workers run, as `collect`'s writer uses it: `LocalProcessExecutor` here, `RayExecutor` on a cluster."""

    def start(self, specs: list[WorkerSpec]) -> None: ...

    def messages(self, timeout_s: float = 0.5) -> Iterator[Message]: ...

    def request_stop(self, hard: bool) -> None: ...

    def close(self) -> None: ...


class MessageSink:
    """The engine's sink: turns its events and commits into executor messages for the writer."""

    def __init__(self, put: Callable[[Message], None], worker: int) -> None:
        self.put = put
        self.worker = worker

    def event(self, kind, state, cycle, data) -> None:
        self.put(Event("event", self.worker, kind, state, cycle, data))

    def commit(self, record, images, loads) -> None:
        self.put(Commit("commit", self.worker, record, images, loads))


def process_identity() -> dict:
    """Where a worker runs: lets an operator (or a test) find the process that owns a rig."""
    return {"pid": os.getpid(), "host": socket.gethostname()}


def run_worker(spec: WorkerSpec, put: Callable[[Message], None], soft, hard) -> tuple[str, str]:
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
        try:  # the engine connects the rig; hello then, when real devices know their serials and ports
            rig.on_connected = lambda: put(Hello("hello", worker, dict(rig.identities(), process=process_identity())))
            status, reason = engine.run()
        finally:
            rig.close()
            injector = rig.sim.faults if rig.sim is not None else None
            if injector is not None:
                sink.event("faults_injected", None, None, {"worker": worker, "fired": [
                    {"kind": f.kind, "cycle": f.cycle, "detail": f.detail} for f in injector.fired]})
        return status, reason
    except BaseException as e:  # noqa: BLE001 - whatever happens, the writer must hear how the worker ended
        return "failed", f"worker {worker} crashed: {e!r}\n{traceback.format_exc()}"


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> None:
    """Make this worker process die when `collect` (its parent, `parent_pid`) dies, however it dies.

    The kernel sends `sig` when the parent exits (prctl PR_SET_PDEATHSIG, Linux). A parent that died before this call
    is caught by comparing the parent pid: an orphan has been re-parented, so it exits before it imports the engine
    or touches a device. Called first thing in the worker; the spec it was started with imports nothing heavy
    (orchestrator.workplan). Elsewhere than Linux only the pid check runs (the writer's pipe closing still ends the
    worker at its next message).
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:
        os._exit(3)


class Orphaned(BaseException):
    """`collect` died under this worker: unwind (the rig's `finally` stops and disconnects the devices) and exit."""


def _on_parent_death(signum, frame) -> None:
    signal.alarm(ORPHAN_CLEANUP_S)  # a cleanup that hangs is ended by SIGALRM's default action
    raise Orphaned()


ORPHAN_CLEANUP_S = 10


def worker_main(spec: WorkerSpec, conn, soft, hard, parent_pid: int) -> None:
    """Entry point of a local worker process: its messages go to the writer down its own pipe `conn`.

    It dies with `collect` at any moment, start-up included (die_with_parent); on that signal it unwinds, so the
    rig's devices are stopped and disconnected (KST `end`), then exits. A writer that is gone (pipe closed) ends it
    at its next message."""
    signal.signal(signal.SIGTERM, _on_parent_death)
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent turns Ctrl+C into the soft/hard flags

    def put(msg: Message) -> None:
        try:
            conn.send(msg)
        except OSError:  # BrokenPipeError: the writer is gone; nobody would commit this worker's cycles
            os._exit(3)

    try:
        status, reason = run_worker(spec, put, soft, hard)
        put(Done("done", spec.plan.worker, status, reason))
    except Orphaned:
        os._exit(3)
    finally:
        conn.close()


_EOF = object()


class LocalProcessExecutor:
    """N worker processes (spawned, so every rig starts from a clean interpreter and its own PyBullet).

    Each worker writes to its own pipe, read here by a thread of its own into one inbox. A worker that dies, even
    halfway through a message, closes its pipe's only write end: its reader sees end-of-file, and the worker is
    reported `lost` within a read (no other worker, and not the writer, waits on a lock it held). `target` is the
    worker's entry point (tests pass their own, with worker_main's signature)."""

    def __init__(self, target: Callable = worker_main) -> None:
        self.ctx = mp.get_context("spawn")
        self.target = target
        self.inbox: queue_mod.Queue = queue_mod.Queue(maxsize=64)
        self.soft = self.ctx.Event()
        self.hard = self.ctx.Event()
        self.procs: dict[int, Any] = {}
        self.finished: set[int] = set()

    def start(self, specs: list[WorkerSpec]) -> None:
        for spec in specs:
            w = spec.plan.worker
            read, write = self.ctx.Pipe(duplex=False)
            p = self.ctx.Process(target=self.target, args=(spec, write, self.soft, self.hard, os.getpid()),
                                 name=f"rig-worker-{w}", daemon=True)
            p.start()
            write.close()  # the worker now holds the only write end: its death is this pipe's end-of-file
            self.procs[w] = p
            threading.Thread(target=self._read, args=(w, read), name=f"rig-worker-{w}-reader",
                             daemon=True).start()

    def _read(self, worker: int, conn) -> None:
        try:
            while True:
                try:
                    msg = conn.recv()
                except (EOFError, OSError):
                    break
                except Exception as e:  # noqa: BLE001 - an unreadable message: the worker's stream is broken
                    self.inbox.put((worker, Lost("lost", worker, f"worker {worker} sent an unreadable message: {e!r}")))
                    break
                self.inbox.put((worker, msg))
        finally:
            conn.close()
            self.inbox.put((worker, _EOF))

    def messages(self, timeout_s: float = 0.5) -> Iterator[Message]:
        while len(self.finished) < len(self.procs):
            try:
                worker, msg = self.inbox.get(timeout=timeout_s)
            except queue_mod.Empty:
                yield TICK
                continue
            if worker in self.finished:
                continue  # what a worker already called lost sends no more (or only its pipe's end)
            if msg is _EOF:
                p = self.procs[worker]
                p.join(timeout=5)
                self.finished.add(worker)
                yield Lost("lost", worker, f"worker {worker} died (exit code {p.exitcode})")
                continue
            if isinstance(msg, (Done, Lost)):
                self.finished.add(worker)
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
                p.join(timeout=5)
            if p.is_alive():
                p.kill()
