"""Worker entry points for the executor tests, with `worker_main`'s signature (spawned, so importable by path)."""

from __future__ import annotations

import os
import pickle
import signal
import struct
import time

from orchestrator.workplan import Commit, Done, Event


def torn_commit(spec, conn, soft, hard, parent_pid) -> None:
    """Send one event, then die halfway through a large commit: the length header and part of the pickle are in
    the pipe, the rest never comes (what a kill -9 during a 614 KB commit leaves)."""
    w = spec.plan.worker
    conn.send(Event("event", w, "cycle_start", "dig", "c000000000001", {"worker": w}))
    payload = pickle.dumps(Commit("commit", w, {"cycle_id": "c000000000001"}, {"x.png": b"\0" * 600_000}, {}))
    frame = struct.pack("!i", len(payload)) + payload[: len(payload) // 3]
    os.write(conn.fileno(), frame)
    os.kill(os.getpid(), signal.SIGKILL)


def steady(spec, conn, soft, hard, parent_pid) -> None:
    """A healthy worker: a few events a little apart, then done."""
    w = spec.plan.worker
    for i in range(5):
        conn.send(Event("event", w, "tick", None, None, {"i": i, "worker": w}))
        time.sleep(0.05)
    conn.send(Done("done", w, "complete", "all cycles done"))
