"""Closed-loop collection: where the next dump goes when the protocol has a `[planner]`, and the schedule that asks.

An operator decides where to dump from what they can see of the box before the dump; so does a policy here. The
engine hands it the box's state before each dump (`BoxState`: the photographs the cycle already takes, the tare's
for a fill's first dump and the previous dump's `after` ones otherwise, and the measured tared loads), and records
the `Decision` in the cycle (`planner` in cycle.json, orchestrator.runformat.schema.PlannerDecision). Policies:

- `lever`: the lever rule on the measured loads: the position whose dump of the expected bucket mass, as a point
  load at its commanded point, brings the CoG nearest the box's centre (m).
- `fixed`: the paper's sequence: every dump of a fill at one position, the positions in turn fill by fill.
- `random`: uniform over the positions, from its own seeded stream (the rig's random streams are not touched, so a
  seed's digs do not depend on the policy).
- `model`: the learned model on the photographs alone (`models.policy.ModelPolicy`, `models.plan.plan` over the
  rig's grid); imported only when asked for, so the other policies need no torch.

A policy sees nothing the operator of that policy would not: the model policy never the loads, the lever rule
never the photographs, the simulator's truth no policy.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.description import BoxGeometry
from models.physics import lever_loads  # numpy only: the statics, written once
from orchestrator.decision import BoxState, Decision, Policy, candidate, finite
from orchestrator.processing import cog_xy

class LeverPolicy:
    """The lever rule on the measured loads: each position's dump of `bucket_kg` as a point load at its commanded
    point; the CoG after is the mass-weighted mean of the load's CoG and the point; nearest the centre wins (ties:
    the lower position)."""

    name = "lever"

    def __init__(self, points: np.ndarray, box: BoxGeometry, bucket_kg: float) -> None:
        self.points, self.box, self.bucket = np.asarray(points, dtype=float), box, float(bucket_kg)
        self.target = (box.length_m / 2, box.width_m / 2)

    def decide(self, state: BoxState) -> Decision:
        loads = np.zeros(4) if state.loads_kg is None else np.asarray(state.loads_kg, dtype=float)
        L, W = self.box.length_m, self.box.width_m
        mass = float(loads.sum())
        cog = cog_xy(loads, L, W)
        cands = []
        for pid, p in enumerate(self.points, start=1):
            after = loads + lever_loads(np.asarray(self.bucket), p, L, W)
            c = cog_xy(after, L, W)
            dist = math.inf if c is None else math.hypot(c[0] - self.target[0], c[1] - self.target[1])
            cands.append(candidate(pid, dist, c, 4 * after.max() / after.sum() if after.sum() > 0 else None))
        choice = min(cands, key=lambda c: (math.inf if c["score"] is None else c["score"], c["position_id"]))
        return Decision(self.name, choice["position_id"], cands,
                        {"source": "loads" if state.loads_kg is not None else "none", "mass_kg": finite(mass),
                         "cog_m": None if cog is None else [finite(cog[0]), finite(cog[1])]},
                        self.bucket, self.target, stale=state.stale or state.loads_kg is None)


class FixedPolicy:
    """The paper's sequence: fill n dumps at position ((n − 1) mod count) + 1, every dump of it."""

    name = "fixed"

    def __init__(self, count: int, box: BoxGeometry) -> None:
        self.count = count
        self.target = (box.length_m / 2, box.width_m / 2)

    def decide(self, state: BoxState) -> Decision:
        pos = (state.fill_n - 1) % self.count + 1
        return Decision(self.name, pos, [candidate(p) for p in range(1, self.count + 1)], {"source": "none"},
                        0.0, self.target)


class RandomPolicy:
    """Uniform over positions 1..count, from a stream of its own (`[seed, 18]`)."""

    name = "random"

    def __init__(self, count: int, box: BoxGeometry, seed: int) -> None:
        self.count = count
        self.rng = np.random.default_rng([seed, 18])
        self.target = (box.length_m / 2, box.width_m / 2)

    def decide(self, state: BoxState) -> Decision:
        pos = int(self.rng.integers(1, self.count + 1))
        return Decision(self.name, pos, [candidate(p) for p in range(1, self.count + 1)], {"source": "none"},
                        0.0, self.target)


def make_policy(planner, count: int, points: np.ndarray, box: BoxGeometry, grid, seed: int) -> Policy:
    """The policy a protocol's `[planner]` names, over positions 1..count of the rig's grid."""
    if planner.policy == "lever":
        return LeverPolicy(points[:count], box, planner.bucket_kg)
    if planner.policy == "fixed":
        return FixedPolicy(count, box)
    if planner.policy == "random":
        return RandomPolicy(count, box, seed)
    from models.policy import ModelPolicy  # torch and the model only when the model policy is asked for

    return ModelPolicy(planner, count, box, grid)


class PlannedSchedule:
    """The schedule of a closed-loop run: a budget of cycles (the worker's share of the run's total) and a policy
    that picks each position. `next()` is not used: the engine asks `decide(state)`."""

    schedule = "planned"

    def __init__(self, quota: dict[int, int], policy: Policy) -> None:
        self.left = sum(n for n in quota.values() if n > 0)
        self.policy = policy
        self.fill_position = None

    @property
    def done(self) -> bool:
        return self.left <= 0

    def start_fill(self) -> None:
        return None

    def decide(self, state: BoxState) -> Decision:
        return self.policy.decide(state)

    def consume(self, position: int) -> None:
        self.left -= 1

    def fill_exhausted(self) -> bool:
        return False


def planned_schedule(plan, protocol, rig) -> PlannedSchedule:
    """The closed-loop schedule of one worker: its share of the run's cycles and the protocol's policy over
    positions 1..positions.count of the rig's grid (seeded by the worker's seed, like the rig)."""
    d = rig.description
    policy = make_policy(protocol.planner, protocol.positions.count, d.dump_points_box(), d.box, d.grid, plan.seed)
    check = getattr(policy, "check_views", None)
    if check is not None:
        check(protocol.camera.viewpoints)
    return PlannedSchedule(plan.quota, policy)


def next_state(prev: BoxState, record: dict, frames: dict) -> BoxState:
    """The state before the next dump of the fill: this dump's stable after-reading and after-photographs, and its
    decision (`prior`, from the record: what a filtering policy carries on from). Where the reading or the
    photographs are missing (unstable, a failed step) the previous one stands in and the state is marked stale."""
    loads, stale, images_stale = record.get("loads_after_kg"), False, False
    if loads is None:
        loads, stale = prev.loads_kg, True
    images = {v: f for v, (f, _) in frames.items()}
    if prev.images is not None and set(images) != set(prev.images):
        images, stale, images_stale = prev.images, True, True
    return BoxState(prev.dump_index + 1, prev.fill_n, images, loads, stale, prior=record.get("planner"),
                    images_stale=images_stale)
