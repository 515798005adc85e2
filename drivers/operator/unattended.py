"""Operators: who does the manual steps (place the box, empty it).

`UnattendedOperator` serves simulated rigs: each step is a callable that the simulator performs at once.
`ConsoleOperator` serves a real rig: it prompts on the terminal and waits for the operator's answer.
"""

from __future__ import annotations

import sys
import threading
from typing import Callable

from drivers.errors import DriverTimeout


class UnattendedOperator:
    """Performs manual steps itself through the given actions (e.g. the simulator empties the box)."""

    def __init__(self, actions: dict[str, Callable[[], None]] | None = None) -> None:
        self.actions = dict(actions or {})
        self.log: list[str] = []

    def request(self, step: str, message: str, timeout_s: float | None = None) -> bool:
        action = self.actions.get(step)
        if action is not None:
            action()
        self.log.append(step)
        return True


class ConsoleOperator:
    """Asks on the terminal: Enter confirms, 'n' declines; no answer within timeout_s raises DriverTimeout."""

    def __init__(self, stream_in=None, stream_out=None) -> None:
        self.stream_in = stream_in or sys.stdin
        self.stream_out = stream_out or sys.stderr

    def request(self, step: str, message: str, timeout_s: float | None = None) -> bool:
        self.stream_out.write(f"\n[operator] {step}: {message}. Press Enter when done (n to decline): ")
        self.stream_out.flush()
        answer: list[str] = []
        reader = threading.Thread(target=lambda: answer.append(self.stream_in.readline()), daemon=True)
        reader.start()
        reader.join(timeout_s)
        if not answer:
            raise DriverTimeout(f"no answer to '{step}' within {timeout_s} s", device="operator", timeout_s=timeout_s)
        return answer[0].strip().lower() not in ("n", "no")
