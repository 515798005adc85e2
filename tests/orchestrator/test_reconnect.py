"""A lost link costs its cycle, not the run: the engine closes the device, reopens it with growing waits, makes its
state safe again and marks the cycle in flight invalid; past the protocol's limits the run fails (resumable)."""

import pytest

from drivers.errors import DriverTimeout
from drivers.rigs.sim import SimRigConfig, build_sim_rig
from drivers.sim.faults import FaultConfig, FaultSpec
from orchestrator.engine import CycleEngine, WorkPlan
from orchestrator.faultlog import account
from protocols.schema import Protocol
from tests.orchestrator.test_engine import ListSink


def _protocol(**reconnect) -> Protocol:
    base = Protocol().with_overrides(positions=1, cycles=3).model_dump()
    base["fill"].update(target_kg=1.0, max_kg=2.0)
    base["faults"]["reconnect"].update(dict(first_wait_s=0.001, max_wait_s=0.01) | reconnect)
    return Protocol.model_validate(base)


def _run(kind: str, protocol: Protocol, seed: int = 2, at_cycles=(1,), rig_hook=None):
    with build_sim_rig(SimRigConfig(faults=FaultConfig(faults=(FaultSpec(kind=kind, at_cycles=at_cycles),))),
                       seed=seed) as rig:
        if rig_hook is not None:
            rig_hook(rig)
        sink = ListSink()
        status, reason = CycleEngine(rig, protocol, sink, WorkPlan(1, 1, 1, seed, {1: 3})).run()
    fired = [{"kind": f.kind, "cycle": f.cycle} for f in rig.sim.faults.fired]
    events = [{"kind": k, "state": s, "cycle": c, "data": d} for k, s, c, d in sink.events]
    events.append({"kind": "faults_injected", "data": {"worker": 1, "fired": fired}})
    return status, reason, [r for r, _, _ in sink.records], events


@pytest.mark.parametrize("kind,device", [("arm.connection_lost", "dump_arm"), ("camera.connection_lost", "camera"),
                                         ("logger.connection_lost", "logger")])
def test_a_link_lost_mid_cycle_is_reconnected_and_costs_exactly_that_cycle(kind, device):
    status, _, recs, events = _run(kind, _protocol())
    assert status == "complete" and len(recs) == 3
    invalid = [r for r in recs if not r["valid"]]
    assert len(invalid) == 1 and invalid[0]["invalid_reasons"] == [f"reconnected:{device}"]
    assert invalid[0]["dump_index"] == 2  # the rig's cycle 1 is the fill's second dump
    lost = [e for e in events if e["kind"] == "link_lost"]
    back = [e for e in events if e["kind"] == "reconnected"]
    assert [e["data"]["device"] for e in lost] == [device] == [e["data"]["device"] for e in back]
    assert lost[0]["cycle"] == invalid[0]["cycle_id"] == back[0]["cycle"]
    assert account(events)[kind] == {"fired": 1, "seen": 1, "per_worker_match": True,
                                     "outcomes": {"reconnected, cycle invalid": 1}}
    if device == "dump_arm":
        assert back[0]["data"]["at"] in ("start", "target")  # joints read back and placed on the motion
    if device == "logger":  # its zero is taken anew: the fill ends after the cycle and the next one tares
        assert any(e["kind"] == "fill_ended" for e in events)
        assert recs[2]["dump_index"] == 1 and recs[2]["fill_id"] != invalid[0]["fill_id"]
    if device == "camera":
        assert back[0]["data"]["dropped_frames"] == 2


def _flaky_connect(dev, failures: int):
    """Once connected, the device does not come back for its first `failures` tries (a USB re-enumeration)."""
    dev.connect()
    real = dev.connect
    tries = {"n": 0}

    def connect(timeout_s=10.0):
        tries["n"] += 1
        if tries["n"] <= failures:
            raise DriverTimeout("no such device (yet)", device=dev.name, timeout_s=timeout_s)
        return real(timeout_s)
    dev.connect = connect
    return tries


def test_reconnection_waits_grow_and_a_device_that_returns_late_is_still_reconnected():
    hook = {}
    status, _, recs, events = _run("camera.connection_lost", _protocol(first_wait_s=0.001, factor=3.0, attempts=4),
                                   rig_hook=lambda rig: hook.setdefault("tries", _flaky_connect(rig.camera, 2)))
    assert status == "complete" and sum(not r["valid"] for r in recs) == 1
    tries = [e["data"] for e in events if e["kind"] == "reconnect_attempt"]
    assert [t["attempt"] for t in tries] == [1, 2] and all(not t["ok"] for t in tries)
    assert tries[1]["waited_s"] == pytest.approx(3 * tries[0]["waited_s"])
    assert [e["data"]["attempts"] for e in events if e["kind"] == "reconnected"] == [3]


def test_a_link_that_stays_down_past_the_limits_fails_the_run_resumably():
    status, reason, recs, events = _run("logger.connection_lost", _protocol(attempts=3),
                                        rig_hook=lambda rig: _flaky_connect(rig.logger, 99))
    assert status == "failed" and "not reconnected after 3 tries" in reason
    assert [e["kind"] for e in events if e["kind"].startswith("reconnect")] == ["reconnect_attempt"] * 3 + [
        "reconnect_failed"]
    assert any(e["kind"] == "cycle_aborted" for e in events)  # the cycle in flight is never half-recorded
    assert len(recs) == 1 and recs[0]["valid"]


def test_a_device_left_out_of_the_reconnect_list_fails_the_run():
    status, reason, _, events = _run("camera.connection_lost", _protocol(devices=["logger"]))
    assert status == "failed" and "faults.reconnect" in reason
    assert not any(e["kind"] == "reconnected" for e in events)


def test_a_link_lost_during_the_tare_makes_the_tare_start_over():
    # The rig's first opportunities come before cycle 0: a camera lost at its first capture is lost in the tare.
    status, _, recs, events = _run("camera.connection_lost", _protocol(), at_cycles=(), seed=3,
                                   rig_hook=lambda rig: _lose_camera_first(rig))
    assert status == "complete" and all(r["valid"] for r in recs)
    assert [e["kind"] for e in events if e["kind"] in ("tare_repeated", "reconnected")][:2] == [
        "reconnected", "tare_repeated"]


def _lose_camera_first(rig):
    from drivers.errors import DeviceFault

    real = rig.camera.capture
    state = {"lost": False}

    def capture(timeout_s=2.0):
        if not state["lost"]:
            state["lost"] = True
            rig.camera._connected = False
            raise DeviceFault.connection_lost(rig.camera.name)
        return real(timeout_s)
    rig.camera.capture = capture
