"""Rig workers on a Ray cluster (`collect --executor ray`).

Each worker is a Ray actor that owns one simulated rig, built from the same `WorkerSpec` a local process gets, and
runs the same `run_worker`. Its messages wait in the actor's outbox until the writer (this process, the only one that
touches the run directory) pulls them, so the run comes out exactly as a local run: same atomic commits, ids and hash
chain. A commit blocks its worker until the writer has it, so a worker that dies loses at most its in-flight cycle.

Ray is an optional extra: `pip install 'pspd-lab[cluster]'`. Every node that runs workers needs this package and
its dependencies installed in the same Python version (the actor class and the specs travel by import path).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from typing import Any, Iterator

from orchestrator.executor import WorkerSpec, run_worker
from orchestrator.workplan import TICK, Commit, Done, Lost, Message

INSTALL_HINT = "--executor ray needs Ray: pip install 'pspd-lab[cluster]' (in a checkout: pip install -e '.[cluster]')"
TAKE_WAIT_S = 0.25      # how long one pull waits for a worker's next message (long polling, no busy loop)
LINGER_S = 0.2          # then how long it waits for more before replying (events reach the log at most this late)
ACK_TIMEOUT_S = 300.0   # a commit nobody takes for this long means the writer is gone: the worker stops
OUTBOX_LIMIT = 512      # messages a worker may have waiting before it blocks
SILENCE_S = 60.0        # no worker answered a pull for this long: the cluster is gone (or has no CPU for any worker)


class ExecutorUnavailable(RuntimeError):
    """The executor cannot start here (Ray missing, cluster unreachable); the message says what to do."""


def import_ray():
    try:
        import ray
    except ImportError as e:
        raise ExecutorUnavailable(INSTALL_HINT) from e
    return ray


class Outbox:
    """A worker's messages on their way to the writer. `put(..., ack=True)` returns once the writer has taken the
    message, so nothing the worker considers done can be lost with it; `last=True` marks the worker's final message.
    It never looks inside a message."""

    def __init__(self, limit: int = OUTBOX_LIMIT) -> None:
        self.items: deque = deque()
        self.cond = threading.Condition()
        self.limit = limit
        self.put_n = 0
        self.taken_n = 0
        self.urgent_n = 0   # put_n of the latest message that must not wait for company (acked or last)

    def put(self, msg: Message, ack: bool = False, timeout_s: float = ACK_TIMEOUT_S, last: bool = False) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while len(self.items) >= self.limit:
                if not self.cond.wait(max(deadline - time.monotonic(), 0.0)):
                    raise TimeoutError(f"the writer took nothing for {timeout_s:.0f} s")
            self.items.append(msg)
            self.put_n += 1
            n = self.put_n
            if ack or last:
                self.urgent_n = n
            self.cond.notify_all()
            while ack and self.taken_n < n:
                if not self.cond.wait(max(deadline - time.monotonic(), 0.0)):
                    raise TimeoutError(f"the writer did not take a commit for {timeout_s:.0f} s")

    def take(self, wait_s: float, linger_s: float = 0.0) -> list[Message]:
        """Everything waiting, after up to `wait_s` for a first message and then up to `linger_s` more for
        company (fewer, larger batches: every reply is a Ray call in the rig's process). A commit or the end
        returns at once, since its worker is waiting for it."""
        with self.cond:
            if not self.items:
                self.cond.wait(wait_s)
            until = time.monotonic() + linger_s
            while self.items and self.urgent_n <= self.taken_n and time.monotonic() < until:
                self.cond.wait(until - time.monotonic())
            out = list(self.items)
            self.items.clear()
            self.taken_n += len(out)
            self.cond.notify_all()
            return out


class RigWorker:
    """The body of a Ray actor (made remote in `RayExecutor`): one rig, its stop flags and its outbox. The actor is
    threaded, so `take` and `stop` are served while `run` works."""

    def __init__(self) -> None:
        self.soft = threading.Event()
        self.hard = threading.Event()
        self.outbox = Outbox()

    def _put(self, msg: Message) -> None:
        try:
            self.outbox.put(msg, ack=isinstance(msg, Commit))
        except TimeoutError:
            self.hard.set()  # nobody would write this rig's cycles: stop the arms
            raise

    def run(self, spec: WorkerSpec) -> str:
        status, reason = run_worker(spec, self._put, self.soft, self.hard)
        self.outbox.put(Done("done", spec.plan.worker, status, reason), last=True)
        return status

    def take(self, wait_s: float = TAKE_WAIT_S) -> list[Message]:
        return self.outbox.take(wait_s, LINGER_S)

    def stop(self, hard: bool) -> None:
        self.soft.set()
        if hard:
            self.hard.set()


class RayExecutor:
    """Workers as Ray actors (one CPU each). Without `address`, starts a private Ray instance on this machine with
    as many CPUs as workers; with one, joins that cluster ('auto' finds a local head)."""

    def __init__(self, address: str | None = None, workers: int = 1, silence_s: float = SILENCE_S) -> None:
        ray = import_ray()
        self.ray = ray
        self.owns_ray = False
        self.silence_s = silence_s
        self.lost = False
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        # Ray's own reaction to a lost head is to end this process after 60 s; we notice sooner (SILENCE_S) and
        # close the run as failed first, so give Ray's timer room.
        os.environ.setdefault("RAY_gcs_rpc_server_reconnect_timeout_s", str(int(silence_s * 3)))
        if not ray.is_initialized():
            kwargs: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.ERROR,
                                          log_to_driver=False)
            if address is None:
                kwargs.update(num_cpus=max(workers, 1), object_store_memory=256 * 1024 * 1024)
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise ExecutorUnavailable(f"--address {address}: cannot join the Ray cluster ({e}); start one with "
                                          "'ray start --head' or omit --address to run on this machine") from e
            self.owns_ray = True
        self.remote_cls = ray.remote(num_cpus=1, max_restarts=0, max_concurrency=4)(RigWorker)
        self.actors: dict[int, Any] = {}
        self.pulls: dict[Any, int] = {}     # outstanding take() -> worker
        self.runs: dict[int, Any] = {}      # worker -> run() result
        self.finished: set[int] = set()

    def start(self, specs: list[WorkerSpec]) -> None:
        for spec in specs:
            w = spec.plan.worker
            actor = self.remote_cls.options(name=None).remote()
            self.actors[w] = actor
            self.runs[w] = actor.run.remote(spec)
            self.pulls[actor.take.remote()] = w

    def messages(self, timeout_s: float = 0.5) -> Iterator[Message]:
        ray = self.ray
        from ray.exceptions import GetTimeoutError, RayActorError, RaySystemError

        heard = time.monotonic()
        while len(self.finished) < len(self.actors):
            if not self.pulls:
                yield TICK
                continue
            try:
                ready, _ = ray.wait(list(self.pulls), num_returns=len(self.pulls), timeout=timeout_s)
            except (RaySystemError, ConnectionError) as e:
                yield from self._cluster_lost(e)
                return
            if not ready:
                if time.monotonic() - heard > self.silence_s:
                    yield from self._cluster_lost(TimeoutError(f"no worker answered for {self.silence_s:.0f} s"))
                    return
                yield TICK
                continue
            heard = time.monotonic()
            for ref in ready:
                w = self.pulls.pop(ref)
                try:
                    batch = ray.get(ref, timeout=60)
                except RayActorError as e:
                    self.finished.add(w)
                    yield Lost("lost", w, f"worker {w} died ({_first_line(e)})")
                    continue
                except (RaySystemError, ConnectionError, GetTimeoutError) as e:
                    yield from self._cluster_lost(e)
                    return
                for msg in batch:
                    if isinstance(msg, Done):
                        self.finished.add(w)
                    yield msg
                if w not in self.finished:
                    self.pulls[self.actors[w].take.remote()] = w

    def _cluster_lost(self, e: BaseException) -> Iterator[Message]:
        self.lost = True
        for w in self.actors:
            if w not in self.finished:
                self.finished.add(w)
                yield Done("done", w, "failed", f"lost the connection to the Ray cluster ({_first_line(e)}); "
                                                "the run is resumable with collect --resume")

    def request_stop(self, hard: bool) -> None:
        for w, actor in self.actors.items():
            if w not in self.finished:
                try:
                    actor.stop.remote(hard)
                except Exception:  # noqa: BLE001 - a dead actor needs no stopping
                    pass

    def close(self) -> None:
        ray = self.ray
        if self.lost:
            return  # nothing to stop or kill there; Ray's exit handler cleans up what it can
        for w, ref in self.runs.items():
            try:
                ray.get(ref, timeout=10 if w in self.finished else 0.1)
            except Exception:  # noqa: BLE001 - dead or still working: killed below either way
                pass
        for actor in self.actors.values():
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # noqa: BLE001
                pass
        if self.owns_ray:
            ray.shutdown()


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__
