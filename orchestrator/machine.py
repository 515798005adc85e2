"""The paper's protocol as a state machine (python-statemachine): states, an explicit transition table, and every
transition reported as an event to the run log.

The machine only says what may follow what; the engine (orchestrator.engine) does the work of each state and fires
the events. An illegal order (say, dumping before holding) raises `TransitionNotAllowed` instead of moving an arm.
"""

from __future__ import annotations

from typing import Callable

from statemachine import State, StateMachine

# The transition table, readable as data: event -> [(source, target), ...]. `STEPS` are the states in which a
# driver call can fail (and be retried, or end the cycle as invalid).
STEPS = ("tare", "dig", "move", "hold", "dump", "photograph")
TABLE: dict[str, list[tuple[str, str]]] = {
    "start": [("idle", "tare")],
    "tared": [("tare", "dig")],
    "dug": [("dig", "move")],
    "moved": [("move", "hold")],
    "held": [("hold", "dump")],
    "dumped": [("dump", "photograph")],
    "photographed": [("photograph", "record")],
    "cycle_failed": [(s, "record") for s in ("dig", "move", "hold", "dump", "photograph")],
    "next_cycle": [("record", "dig")],
    "fill_complete": [("record", "empty"), ("tare", "empty")],
    "emptied": [("empty", "tare")],
    "new_position": [("empty", "change_position")],
    "position_changed": [("change_position", "tare")],
    # A step that ran out of retries on an attended rig pauses for the operator; once fixed, the cycle is recorded
    # (invalid, with its reason) and the fill goes on.
    "pause": [(s, "paused") for s in ("dig", "move", "hold", "dump", "photograph")],
    "resume": [("paused", "record")],
    "finish": [("record", "done"), ("empty", "done"), ("idle", "done")],
    "fault": [(s, "faulted") for s in ("idle", *STEPS, "record", "empty", "change_position", "paused")],
    "abort": [(s, "aborted") for s in ("idle", *STEPS, "record", "empty", "change_position", "paused")],
}


_STATES = ("idle", *STEPS, "record", "empty", "change_position", "paused", "faulted", "aborted", "done")
_FINAL = ("faulted", "aborted", "done")


def _machine_attrs() -> dict:
    """Build the states and events of the machine from TABLE, so the table is the single source."""
    states = {name: State(initial=(name == "idle"), final=(name in _FINAL)) for name in _STATES}
    attrs: dict = dict(states)
    for event, pairs in TABLE.items():
        transitions = None
        for source, target in pairs:
            t = states[source].to(states[target])
            transitions = t if transitions is None else transitions | t
        attrs[event] = transitions
    return attrs


class _Base(StateMachine):
    def __init__(self, on_transition: Callable[[str, str, str], None] | None = None) -> None:
        self._on_transition = on_transition
        super().__init__()

    def after_transition(self, event: str, source: State, target: State) -> None:
        if self._on_transition is not None:
            self._on_transition(str(getattr(event, "id", event)), source.id, target.id)

    @property
    def state(self) -> str:
        return next(iter(self.configuration)).id

    @property
    def finished(self) -> bool:
        """In done, aborted or faulted: no transition leaves these."""
        return self.state in _FINAL


ProtocolMachine = type(StateMachine)("ProtocolMachine", (_Base,), {
    "__doc__": "States of one rig working through the protocol; `on_transition(event, source, target)` is called "
               "after each transition (the engine writes it to events.jsonl).",
    "__module__": __name__, **_machine_attrs()})
