"""Lost links over the real transports: a lab rig of real drivers (KST client against emulators on loopback TCP,
the CAN amplifier on python-can's virtual bus, the OpenCV camera on a video file) loses its CAN bus in one cycle
and its dumping arm's TCP link in another; the run goes on, and each loss costs exactly its cycle."""

import threading

from orchestrator.engine import CycleEngine, WorkPlan
from orchestrator.rigs import build_rig, check_rig, load_rig_config
from protocols.schema import Protocol, load_protocol
from tests.drivers.rigs.test_lab import real_lab


class Sink:
    """Records what the engine reports and pulls the plug at the start of chosen cycles."""

    def __init__(self, at_cycle_start: dict):
        self.events, self.records, self.at, self.started = [], [], at_cycle_start, 0

    def event(self, kind, state, cycle, data):
        self.events.append((kind, cycle, data))
        if kind == "cycle_start":
            self.started += 1
            if self.started in self.at:
                self.at[self.started]()

    def commit(self, record, images, loads):
        self.records.append(record)


def test_the_can_bus_going_away_and_the_kst_link_resetting_each_cost_one_cycle(tmp_path):
    timers = []

    def later(s, fn):
        t = threading.Timer(s, fn)
        timers.append(t)
        t.start()

    with real_lab(tmp_path, "pspd-reconnect-test") as lab:
        def drop_can():
            lab.amp.unplug()
            later(0.3, lab.amp.plug)

        def reset_kst():  # the cabinet's app hangs after a client vanishes: the operator restarts it
            lab.emulators[0].reset_link(on_next_line=True)
            later(0.6, lab.emulators[0].restart)

        try:
            cfg = load_rig_config(str(lab.path))
            base = load_protocol(None).with_overrides(positions=1, cycles=3).model_dump()
            base["logger"]["rate_hz"] = 200.0
            base["faults"]["reconnect"].update(first_wait_s=0.2, factor=2.0)
            protocol = Protocol.model_validate(base)
            check_rig(cfg, protocol)
            lab.rig, estimate = build_rig(cfg, seed=0)
            lab.rig.logger.disconnect()  # the amplifier's bus factory, so that unplug() shuts the driver's bus
            lab.rig.logger.bus_factory = lab.amp.bus_factory
            lab.rig.logger.connect()
            sink = Sink({2: drop_can, 3: reset_kst})
            status, reason = CycleEngine(lab.rig, protocol, sink, WorkPlan(1, 1, 1, 0, {1: 3}),
                                         payload_estimator=estimate).run()
            assert status == "complete", reason
        finally:
            for t in timers:
                t.join()
    assert len(sink.records) == 3
    # The amplifier's cells carry a constant load here (the pile is not on them), so every cycle's bucket mass is
    # 0 kg and flagged as such; what the losses add is one reason each, on their own cycle.
    reasons = [set(r["invalid_reasons"]) - {"bucket_mass_implausible"} for r in sink.records]
    assert reasons == [set(), {"reconnected:logger"}, {"reconnected:dump_arm"}]
    lost = [(d["device"], d["code"]) for k, _, d in sink.events if k == "link_lost"]
    assert lost == [("logger", "CONNECTION_LOST"), ("dump_arm", "CONNECTION_LOST")]
    back = [d for k, _, d in sink.events if k == "reconnected"]
    assert [d["device"] for d in back] == ["logger", "dump_arm"]  # (on the first try or a later one: timing)
    assert back[1]["at"] in ("start", "target")  # the arm's joints, read back after the reset, are where they were
    assert sink.records[2]["dump_index"] == 1  # the reconnected logger ended its fill: the next one tared anew
