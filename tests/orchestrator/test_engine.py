"""The engine on a simulated rig, in process: records, validity and the fault policy."""

import numpy as np
import pytest

from drivers.sim.faults import FaultConfig, FaultSpec
from drivers.rigs.sim import SimRigConfig, build_sim_rig
from orchestrator.engine import CycleEngine, WorkPlan
from orchestrator.runformat.loads import decode, from_npz
from protocols.schema import Protocol


class ListSink:
    def __init__(self):
        self.events, self.records = [], []

    def event(self, kind, state, cycle, data):
        self.events.append((kind, state, cycle, data))

    def commit(self, record, images, loads):
        self.records.append((record, images, loads))


class ScriptedOperator:
    def __init__(self, inner, answers):
        self.inner, self.answers, self.asked = inner, list(answers), []

    def request(self, step, message, timeout_s=None):
        self.asked.append(step)
        if step == "recover":
            return self.answers.pop(0)
        return self.inner.request(step, message, timeout_s)


def _protocol(**faults):
    base = Protocol().with_overrides(positions=1, cycles=3).model_dump()
    base["fill"].update(target_kg=1.0, max_kg=2.0)
    base["faults"].update(faults)
    return Protocol.model_validate(base)


def _rig(kind, at_cycles):
    cfg = SimRigConfig(faults=FaultConfig(faults=(FaultSpec(kind=kind, rate=0.0, at_cycles=at_cycles),)))
    return build_sim_rig(cfg, seed=2)


def test_records_hold_what_the_run_format_promises():
    rig = build_sim_rig(seed=3)
    sink = ListSink()
    status, _ = CycleEngine(rig, _protocol(), sink, WorkPlan(1, 1, 1, 3, {1: 3})).run()
    assert status == "complete" and len(sink.records) == 3
    for rec, images, loads in sink.records:
        assert rec["valid"], rec["invalid_reasons"]
        assert rec["bucket_mass_kg"] == pytest.approx(rec["box_mass_after_kg"] - rec["box_mass_before_kg"])
        assert rec["timings_s"]["hold"] >= 0.5
        t0, t1 = rec["stable_windows_s"]["before"]
        assert t1 - t0 >= 0.29
        assert {i["file"] for i in rec["images"]} == set(images)
        t, _, kg, _ = decode(from_npz(loads))
        assert kg.shape[1] == 4 and np.all(np.diff(t) > 0) and from_npz(loads)["codes"].dtype == np.uint16
        truth = rec["sim_truth"]
        assert rec["bucket_mass_kg"] == pytest.approx(truth["bucket_mass_kg"] - truth["spill_kg"], abs=0.005)
    kinds = [e[0] for e in sink.events]
    fills = {rec["fill_id"] for rec, _, _ in sink.records}
    assert kinds.count("cycle_start") == 3 and kinds.count("tare") == len(fills)
    assert [rec["dump_index"] for rec, _, _ in sink.records][0] == 1


def test_exhausted_retries_mark_the_cycle_invalid_and_the_run_goes_on():
    # Black frames at random; with one retry some steps still run out and end their cycle as invalid.
    cfg = SimRigConfig(faults=FaultConfig(faults=(FaultSpec(kind="camera.black_frame", rate=0.35),)))
    rig = build_sim_rig(cfg, seed=4)
    sink = ListSink()
    status, _ = CycleEngine(rig, _protocol(step_retries=1), sink, WorkPlan(1, 1, 1, 4, {1: 3})).run()
    assert status == "complete" and len(sink.records) == 3
    faults = [e for e in sink.events if e[0] == "fault"]
    assert faults and all(f[3]["code"] == "BLACK_FRAME" for f in faults)
    failed = [r for r, _, _ in sink.records if not r["valid"]]
    assert all("step_failed:photograph:BLACK_FRAME" in r["invalid_reasons"] or
               "step_failed:tare:BLACK_FRAME" in r["invalid_reasons"] for r in failed)


def test_attended_rig_pauses_for_the_operator_then_goes_on():
    # Cycle 1 (the rig's second) and cycle 2 each lose one capture; no retries, so each step fails at once.
    cfg = SimRigConfig(faults=FaultConfig(faults=(FaultSpec(kind="camera.timeout", at_cycles=(1, 2)),)))
    rig = build_sim_rig(cfg, seed=6)
    rig.operator = ScriptedOperator(rig.operator, [True, False])  # fixes the first, stops at the second
    sink = ListSink()
    status, reason = CycleEngine(rig, _protocol(on_step_failure="pause", step_retries=0), sink,
                                 WorkPlan(1, 1, 1, 6, {1: 3})).run()
    assert rig.operator.asked.count("recover") == 2
    assert status == "failed" and "operator stopped" in reason
    recs = [r for r, _, _ in sink.records]
    assert len(recs) == 2 and recs[0]["valid"] and "step_failed:photograph:TIMEOUT" in recs[1]["invalid_reasons"]
    kinds = [e[0] for e in sink.events]
    assert kinds.count("paused") == 2 and kinds.count("operator_resumed") == 1
    assert ("transition", "record") in [(e[0], e[1]) for e in sink.events if e[3].get("event") == "resume"]


def test_each_sample_is_stored_once_and_every_window_lies_in_its_cycles_samples():
    """A cycle stores the samples read from its start (the first of a fill also the tare's last read); the engine
    used to carry the previous cycle's last read, its pour included, into the next."""
    rig = build_sim_rig(seed=4)
    sink = ListSink()
    status, _ = CycleEngine(rig, _protocol(), sink, WorkPlan(1, 1, 1, 3, {1: 3})).run()
    assert status == "complete" and len(sink.records) == 3
    spans = []
    for rec, _, npz in sink.records:
        loads = from_npz(npz)
        t = decode(loads).time_s
        spans.append((t[0], t[-1]))
        for window in rec["stable_windows_s"].values():
            assert window is not None and t[0] <= window[0] and window[1] <= t[-1]
            assert np.sum((t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)) >= 0.29 * rig.logger.rate_hz
        assert len(loads["segment_start"]) == 1  # no gap or restart in a fault-free cycle
    for (_, end), (start, _), (rec, _, _) in zip(spans, spans[1:], sink.records[1:]):
        if rec["dump_index"] > 1:
            assert start > end and start - end < 1.5 / rig.logger.rate_hz  # contiguous, none twice
