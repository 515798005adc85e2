"""What crosses the process boundary between the writer and a worker: the plan going out, the messages coming back,
in a module that imports nothing heavy.

A `WorkPlan` travels to every worker process inside its spec; unpickling it there must not import the engine (numpy,
OpenCV, the drivers) before the worker has made sure it dies with `collect` (orchestrator.executor.die_with_parent).

The messages are NamedTuples, so they pickle across processes and Ray as plain tuples do. Each one's first field is
its `kind`, fixed by its class: a message still reads, and compares, as the tuple it replaced (`("done", 2,
"complete", "all cycles done")`), while the writer reads its fields by name. Give a message's kind as its class says
(`Done("done", ...)`); the writer dispatches on the class.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple


@dataclass
class WorkPlan:
    """What one worker does: cycles per position, its seed and identity within the run."""

    worker: int
    session: int
    round: int
    seed: int
    quota: dict[int, int]


class Event(NamedTuple):
    """An engine event for the run's event log (`event` is its own kind: cycle_start, transition, fault, ...)."""

    kind: Literal["event"]
    worker: int
    event: str
    state: str | None
    cycle: str | None
    data: dict


class Commit(NamedTuple):
    """A finished cycle for the writer to commit: its record, its files' bytes by name, its load samples (format 2:
    the loads.npz bytes; format 1: the arrays)."""

    kind: Literal["commit"]
    worker: int
    record: dict
    images: dict
    loads: object


class Hello(NamedTuple):
    """A worker has connected its rig: the devices' identities and where the worker runs (for the manifest)."""

    kind: Literal["hello"]
    worker: int
    identities: dict


class Done(NamedTuple):
    """A worker ended and says how: status complete | aborted | failed, and why."""

    kind: Literal["done"]
    worker: int
    status: str
    reason: str


class Lost(NamedTuple):
    """A worker vanished without a `Done` (its process died, its node left); only executors send it."""

    kind: Literal["lost"]
    worker: int
    reason: str


class Tick(NamedTuple):
    """Nothing arrived for a while: only wakes the writer (to notice Ctrl+C, say)."""

    kind: Literal["tick"]


TICK = Tick("tick")

Message = Event | Commit | Hello | Done | Lost | Tick
