"""The closed-loop policies on their own (orchestrator.policy): what each chooses from a given state, and the
bookkeeping the engine and the writer do for a closed-loop run."""

import numpy as np
import pytest

from drivers.description import BoxGeometry, DumpGrid
from orchestrator.decision import BoxState
from orchestrator.policy import FixedPolicy, LeverPolicy, PlannedSchedule, RandomPolicy, next_state
from orchestrator.run import RunWriter, remaining_quota
from orchestrator.runformat.schema import PlannerDecision
from protocols.schema import Protocol

BOX = BoxGeometry()
POINTS = DumpGrid().points(BOX)  # 3 × 3, row-major from cell 1: 5 is the centre


def _loads_at(mass: float, x: float, y: float) -> list[float]:
    """Tared loads of `mass` kg whose CoG is (x, y): the lever rule's reactions."""
    u, v = x / BOX.length_m - 0.5, y / BOX.width_m - 0.5
    return [mass * (0.25 + 0.5 * u * sx + 0.5 * v * sy) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]


def state(loads, dump=2, fill=1, images=None, stale=False) -> BoxState:
    return BoxState(dump, fill, images, loads, stale)


def test_lever_dumps_into_the_empty_box_at_the_centre_and_against_an_offset():
    lever = LeverPolicy(POINTS, BOX, 0.44)
    d = lever.decide(state([0.0] * 4, dump=1))
    assert d.choice == 5 and d.state["source"] == "loads"
    # 2 kg lying towards cell 1 (x small, y small): the best dump is at the opposite corner, position 9.
    d = lever.decide(state(_loads_at(2.0, 0.17, 0.11)))
    assert d.choice == 9
    scores = {c["position_id"]: c["score"] for c in d.candidates}
    assert min(scores, key=scores.get) == 9 and len(scores) == 9
    chosen = next(c for c in d.candidates if c["position_id"] == 9)
    # The predicted CoG: the mass-weighted mean of the load's CoG and the dump point.
    want = (2.0 * np.array([0.17, 0.11]) + 0.44 * POINTS[8]) / 2.44
    assert np.allclose(chosen["cog_after_m"], want, atol=1e-6)
    assert chosen["score"] == pytest.approx(np.hypot(*(want - [0.2, 0.125])), abs=1e-6)
    PlannerDecision.model_validate(d.record())


def test_lever_on_an_unknown_reading_says_so():
    d = LeverPolicy(POINTS, BOX, 0.44).decide(state(None))
    assert d.state["source"] == "none" and d.record()["state"]["stale"] is True


def test_fixed_is_one_position_per_fill_in_turn():
    fixed = FixedPolicy(9, BOX)
    got = [fixed.decide(state([0.0] * 4, dump=k, fill=n)).choice for n in (1, 2, 9, 10) for k in (1, 5)]
    assert got == [1, 1, 2, 2, 9, 9, 1, 1]


def test_random_is_seeded_uniform_and_its_own_stream():
    a = [RandomPolicy(9, BOX, seed=3).decide(state(None)).choice for _ in range(1)]
    r1, r2, r3 = RandomPolicy(9, BOX, 3), RandomPolicy(9, BOX, 3), RandomPolicy(9, BOX, 4)
    s1 = [r1.decide(state(None)).choice for _ in range(400)]
    assert s1 == [r2.decide(state(None)).choice for _ in range(400)]
    assert s1 != [r3.decide(state(None)).choice for _ in range(400)]
    assert a == s1[:1] and set(s1) == set(range(1, 10))
    counts = np.bincount(s1, minlength=10)[1:]
    assert counts.min() > 20  # uniform: 44 expected each
    # Not the engine's stream ([seed, 7], the random schedule's) nor the world's: its own.
    assert s1[:20] != list(np.random.default_rng([3, 7]).integers(1, 10, 20))


def test_the_schedule_spends_a_total_whatever_the_positions():
    sched = PlannedSchedule({1: 2, 2: 1, 3: 0}, FixedPolicy(3, BOX))
    assert not sched.done
    for p in (3, 3, 3):
        sched.consume(p)
    assert sched.done and not sched.fill_exhausted()


def test_next_state_keeps_the_last_known_reading_and_says_stale():
    prev = state([0.1, 0.1, 0.1, 0.1], dump=1, images={"a": "frame-a"})
    s = next_state(prev, {"loads_after_kg": [0.2] * 4}, {"a": ("frame-a2", b"")})
    assert s.loads_kg == [0.2] * 4 and s.images == {"a": "frame-a2"} and not s.stale and s.dump_index == 2
    s = next_state(s, {"loads_after_kg": None}, {})
    assert s.loads_kg == [0.2] * 4 and s.images == {"a": "frame-a2"} and s.stale


def test_a_closed_loop_run_owes_a_total_on_resume(tmp_path):
    """`collect --resume` owes what `remaining_quota` says: for a closed-loop run the rest of its total, spread over
    the positions whatever positions the policy used, so the quotas sum to what the run still owes."""
    proto = {"positions": {"count": 3, "cycles_per_position": 4}, "planner": {"policy": "lever"}}
    w = RunWriter.create(tmp_path, proto, {"backend": "sim"}, 0, [[0, 0]] * 3, run_id="r")
    w.rows = [{"position_id": 2}] * 7  # seven cycles, all at position 2
    counts = w.counts_by_position()
    assert counts == {2: 7}  # counted where they were dumped
    owed = remaining_quota(Protocol.model_validate(proto), counts)
    assert set(owed) <= {1, 2, 3} and sum(owed.values()) == 12 - 7
    proto.pop("planner")  # an ordinary run owes per position: position 2 is done (over-done), 1 and 3 are not
    assert remaining_quota(Protocol.model_validate(proto), counts) == {1: 4, 3: 4}
    w.events.close()
    w.lock.release()
