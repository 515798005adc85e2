"""What a closed-loop policy is given and what it answers (orchestrator.policy has the policies, models.policy the
learned one): the box's state before a dump, and the decision the cycle record keeps as `planner`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from drivers.types import Frame

#: Candidate scores written to a record: a score that is not finite is written as null.
ROUND = 9


@dataclass
class BoxState:
    """The box before a dump, as the rig measured it. `images`: view → the photograph (None when no complete set of
    photographs was taken since the last known state); `loads_kg`: tared cells 1..4 (zeros at the tare; None when
    the last dump's after-reading was not stable). `stale`: a part of the state is older than the last dump (that
    dump's reading or photographs failed), so the policy plans on the state before it; `images_stale`: the
    photographs are (they show the box before the last dump). `prior`: the previous dump's decision as its record
    keeps it (`planner`; None at a fill's first dump): a policy that carries a state from dump to dump (the model
    policy's fused state) restarts from what the records hold, not from its memory."""

    dump_index: int
    fill_n: int
    images: dict[str, Frame] | None
    loads_kg: list[float] | None
    stale: bool = False
    prior: dict | None = None
    images_stale: bool = False


@dataclass
class Decision:
    """One decision: the position chosen, every candidate with its score (lower is better; None for policies that
    do not score), what the policy took the state to be, and how long it took (host ms, not in the record)."""

    policy: str
    choice: int
    candidates: list[dict]
    state: dict
    bucket_kg: float
    target_xy_m: tuple[float, float]
    stale: bool = False
    ms: float = 0.0
    extra: dict = field(default_factory=dict)

    def record(self) -> dict:
        """The cycle record's `planner` object (docs/run-format.md, "Closed-loop cycles")."""
        return {"policy": self.policy, "choice": self.choice, "bucket_kg": self.bucket_kg,
                "target_xy_m": [float(v) for v in self.target_xy_m], "state": dict(self.state, stale=self.stale),
                "candidates": self.candidates, **self.extra}


class Policy(Protocol):
    name: str

    def decide(self, state: BoxState) -> Decision: ...


def finite(v) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else round(float(v), ROUND)


def candidate(position_id: int, score=None, cog=None, balance=None) -> dict:
    return {"position_id": int(position_id), "score": finite(score),
            "cog_after_m": None if cog is None else [finite(cog[0]), finite(cog[1])], "balance": finite(balance)}


