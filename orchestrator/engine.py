"""One rig working through the protocol: the work of each state, validity, and the cycle record; the fault policy
(retries, reconnects) is `orchestrator.faultpolicy`, mixed in.

The engine is the only caller of drivers. It reports to a `Sink` (events and committed cycles); the sink of a worker
process forwards to the run's single writer, so the engine never touches the run directory itself.
"""

from __future__ import annotations

import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Protocol

import cv2
import numpy as np

from drivers.rigs.bundle import Rig
from drivers.errors import DeviceFault, DriverError, DriverTimeout, LimitViolation
from drivers.types import Frame, LoadSamples
from orchestrator.runformat.loads import encode as encode_loads, to_npz
from orchestrator.runformat.schema import CycleDraft, EventKind, InvalidReason
from orchestrator.runformat.validity import Observed, ValidityRules, judge
from orchestrator.decision import BoxState
from orchestrator.faultpolicy import FaultPolicyMixin, HardStop, RunFailed, StepFailed, image_stats  # noqa: F401
from orchestrator.machine import ProtocolMachine
from orchestrator.policy import next_state, planned_schedule
from orchestrator.processing import StableReading, cog_xy, find_stable, stuck_channels
from orchestrator.workplan import WorkPlan  # noqa: F401 - re-exported: the engine's callers build plans
from protocols.schema import Protocol as ExperimentProtocol


class Sink(Protocol):
    def event(self, kind: str, state: str | None, cycle: str | None, data: dict) -> None: ...

    def commit(self, record: dict, images: dict[str, bytes], loads: dict[str, np.ndarray]) -> None: ...


@dataclass
class StopFlags:
    """`soft`: finish the current cycle, then stop (first Ctrl+C). `hard`: stop the arms now (second Ctrl+C)."""

    soft: Any = field(default_factory=threading.Event)
    hard: Any = field(default_factory=threading.Event)


class PositionSchedule:
    """Which position the next cycle dumps at. per_fill: one position per fill, in turn (the paper); interleaved:
    round-robin across cycles; random: drawn with weights = remaining cycles."""

    def __init__(self, quota: dict[int, int], schedule: str, rng: np.random.Generator) -> None:
        self.remaining = {p: n for p, n in sorted(quota.items()) if n > 0}
        self.schedule = schedule
        self.rng = rng
        self._turn = 0
        self.fill_position: int | None = None

    @property
    def done(self) -> bool:
        return not self.remaining

    def start_fill(self) -> int | None:
        """Called at each tare; returns the fill's position (per_fill) or None."""
        if self.schedule != "per_fill" or self.done:
            self.fill_position = None
            return None
        positions = sorted(self.remaining)
        self.fill_position = positions[self._turn % len(positions)]
        self._turn += 1
        return self.fill_position

    def next(self) -> int:
        if self.schedule == "per_fill":
            if self.fill_position is None:
                raise RuntimeError("per_fill schedule: next() before start_fill() chose the fill's position")
            return self.fill_position
        positions = sorted(self.remaining)
        if self.schedule == "interleaved":
            p = positions[self._turn % len(positions)]
            self._turn += 1
            return p
        w = np.array([self.remaining[p] for p in positions], dtype=float)
        return int(self.rng.choice(positions, p=w / w.sum()))

    def consume(self, position: int) -> None:
        self.remaining[position] -= 1
        if self.remaining[position] <= 0:
            del self.remaining[position]

    def fill_exhausted(self) -> bool:
        return self.schedule == "per_fill" and self.fill_position not in self.remaining


# zlib level 1 with the "up" filter, instead of OpenCV's defaults: the same pixels, 18-26 % fewer bytes and about
# twice as fast to decode (training decodes every photograph), as fast to encode (docs/run-format.md, "Disk").
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]


class CycleEngine(FaultPolicyMixin):
    def __init__(self, rig: Rig, protocol: ExperimentProtocol, sink: Sink, plan: WorkPlan,
                 flags: StopFlags | None = None, payload_estimator: Callable[[np.ndarray, np.ndarray], float] | None = None):
        self.rig = rig
        self.p = protocol
        self.sink = sink
        self.plan = plan
        self.flags = flags or StopFlags()
        self.payload_estimator = payload_estimator
        self.rng = np.random.default_rng([plan.seed, 7])
        self.planned = None  # closed-loop collection (protocol.planner): the schedule asks a policy
        if protocol.planner is not None:
            self.planned = planned_schedule(plan, protocol, rig)
        self.schedule = self.planned or PositionSchedule(plan.quota, protocol.positions.schedule, self.rng)
        self.decision = None
        self.box_state = None  # closed loop: what the box looked like and weighed before the next dump
        self.machine = ProtocolMachine(self._on_transition)
        self.cycle_id: str | None = None
        self.zero: np.ndarray | None = None
        self.prev_zero: np.ndarray | None = None
        self.samples: list[LoadSamples] = []
        self.fill_n = 0
        self.fill_flags: list[str] = []
        self.tare_images: dict[str, tuple[Frame, bytes]] = {}
        self.read_flags: set[str] = set()
        self.cycles_started = 0
        self.rate_hz = protocol.logger.rate_hz
        self.points = rig.description.dump_points_box()
        self.validity_rules = ValidityRules.of(protocol, rig.description.box.length_m,
                                               rig.description.box.width_m)
        self.link_flags: set[str] = set()   # `reconnected:<device>` since the cycle (or tare) began
        self.end_fill = False               # a reconnected logger: this fill ends, the next one tares anew
        self.reconnections: dict[str, int] = {}
        self.arm_motion: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # arm → (start, target) of its last move

    # --- reporting ---------------------------------------------------------------------------------------------
    def _on_transition(self, event: str, source: str, target: str) -> None:
        self.sink.event(EventKind.TRANSITION, target, self.cycle_id, {"event": event, "from": source,
                                                              "worker": self.plan.worker})

    def _event(self, kind: str, data: dict | None = None) -> None:
        self.sink.event(kind, self.machine.state, self.cycle_id, dict(data or {}, worker=self.plan.worker))

    # --- driver calls with the fault policy --------------------------------------------------------------------
    def _check_stop(self) -> None:
        if self.flags.hard.is_set():
            raise HardStop()

    def _move(self, arm: str, target: np.ndarray, step: str, via: list[np.ndarray] = ()) -> float:
        dev = self.rig.dump_arm if arm == "dump" else self.rig.camera_arm
        timeout = self.p.faults.call_timeout_s

        def go() -> float:
            q0 = np.asarray(dev.joint_positions(timeout_s=timeout), dtype=float)
            traj = self.rig.plan([q0, *via, target], arm=arm, override=self.p.motion.velocity_override)
            self.arm_motion[arm] = (q0, np.asarray(target, dtype=float))
            duration = dev.move_trajectory(traj, timeout_s=timeout).duration_s
            self.arm_motion[arm] = (self.arm_motion[arm][1], self.arm_motion[arm][1])
            return duration

        return self._call(step, go)

    def _read(self) -> LoadSamples:
        """Read the logger. An overrun loses samples and stops the scan: restart it and flag the cycle. A channel
        that repeats one value is flagged too (its readings cannot be trusted)."""
        logger = self.rig.logger

        def read() -> LoadSamples:
            try:
                return logger.read(timeout_s=self.p.faults.call_timeout_s)
            except DeviceFault as e:
                if e.code == "OVERRUN":
                    self.read_flags.add(InvalidReason.LOGGER_OVERRUN.value)
                    logger.stop_scan()
                    logger.start_scan(self.rate_hz)
                raise

        block = self._call("read_loads", read)
        stuck = stuck_channels(block.volts)
        if stuck:
            self.read_flags.add(InvalidReason.STUCK_CHANNEL.value)
            self._event(EventKind.FAULT, {"step": "read_loads", "code": "STUCK_CHANNEL", "channels": stuck, "retry": False,
                                  "message": f"channel(s) {stuck} repeat one value"})
        self.samples.append(block)
        return block

    def _samples(self) -> LoadSamples:
        return LoadSamples.concat(self.samples)

    def _stable(self, t_min: float, last: bool, zero: np.ndarray | None) -> StableReading | None:
        s = self._samples()
        st = self.p.stability
        return find_stable(s.time_s, s.kg, window_s=st.window_s, band_kg=st.band_kg, rate_hz=self.rate_hz,
                           cutoff_hz=st.filter_cutoff_hz, last=last, zero=zero, t_min=t_min)

    def _wait_stable(self, t_min: float, zero: np.ndarray | None) -> StableReading | None:
        """Read until the load is stable (the last stable window after t_min) or the stability timeout passes."""
        deadline = self.rig.clock.now() + self.p.stability.timeout_s
        while True:
            self._read()
            found = self._stable(t_min, last=True, zero=zero)
            if found is not None or self.rig.clock.now() >= deadline:
                return found
            self.rig.clock.sleep(min(0.1, self.p.stability.window_s / 2))

    @contextmanager
    def _phase(self, name: str) -> Iterator[None]:
        """Time a phase on the rig's clock (timings_s, what the run records) and on the host (wall_s, cost)."""
        t, w = self.rig.clock.now(), time.perf_counter()
        try:
            yield
        finally:
            self._timings[name] = self.rig.clock.now() - t
            self._wall[name] = time.perf_counter() - w

    def _photograph(self, phase: str) -> dict[str, tuple[Frame, bytes]]:
        out = {}
        timeout = self.p.faults.call_timeout_s
        camera = self.rig.camera

        def capture() -> Frame:
            frame = camera.capture(timeout_s=timeout)
            if image_stats(frame.rgb) < self.p.validity.image_black_max_mean:
                raise DeviceFault.black_frame(camera.name)  # retried like any recoverable fault
            return frame
        for view in self.p.camera.viewpoints:
            self._move("camera", self.rig.poses.views[view], "photograph")
            frame = self._call("photograph", capture)
            ok, png = cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), PNG_PARAMS)
            out[view] = (frame, png.tobytes())
        self._move("camera", self.rig.poses.camera_home, "photograph")
        return out

    # --- states --------------------------------------------------------------------------------------------------
    def run(self) -> tuple[str, str]:
        """Work through the plan. Returns (status, reason): complete, aborted (stopped by request) or failed."""
        try:
            self._call("connect", lambda: self.rig.connect_all(self.p.faults.call_timeout_s))
            self.rig.logger.start_scan(self.rate_hz)
            self.machine.send("start")
            while not self.schedule.done:
                self._fill()
                if self.flags.soft.is_set():
                    if not self.machine.finished:
                        self.machine.send("abort")
                    return "aborted", "stopped by request"
            self.machine.send("finish")
            return "complete", "all cycles done"
        except HardStop:
            self.rig.stop_all()
            if self.cycle_id is not None:
                self._event(EventKind.CYCLE_ABORTED, {"reason": "hard stop"})
            self.machine.send("abort")
            return "aborted", "hard stop"
        except (RunFailed, StepFailed, LimitViolation) as e:
            self.rig.stop_all()
            if self.cycle_id is not None:
                self._event(EventKind.CYCLE_ABORTED, {"reason": str(e)})
            self._event(EventKind.RUN_FAILED, {"reason": str(e)})
            if not self.machine.finished:
                self.machine.send("fault")
            return "failed", str(e)
        finally:
            try:
                self.rig.logger.stop_scan()
            except DriverError:
                pass

    def _tare(self) -> None:
        """Step 1: empty box on the cells; record the zero line and photograph the empty box. A link lost and
        reconnected during the tare makes it start over (at most twice): a fill's zero and first state are never
        taken across a reconnection."""
        self.fill_n += 1
        self.fill_id = f"{self.plan.session}.{self.plan.worker}.{self.fill_n}"
        self.dump_index = 0
        self.fill_flags = []
        self.end_fill = False
        self.schedule.start_fill()
        for _ in range(3):
            self.link_flags = set()
            zero = self._tare_once()
            if not self.link_flags:
                break
            self._event(EventKind.TARE_REPEATED, {"fill_id": self.fill_id, "because": sorted(self.link_flags)})
            self.end_fill = False
        else:
            self.fill_flags.extend(sorted(self.link_flags))
        if self.prev_zero is not None:
            drift = float(np.abs(zero.cells_kg - self.prev_zero).max())
            if drift > self.p.validity.max_zero_drift_kg:
                self.fill_flags.append(InvalidReason.ZERO_DRIFT.value)
        self.prev_zero = self.zero = zero.cells_kg
        self._event(EventKind.TARE, {"fill_id": self.fill_id, "zero_kg": zero.cells_kg.tolist(),
                             "position_id": self.schedule.fill_position})

    def _tare_once(self) -> StableReading:
        self.samples = []
        self._read()
        t0 = self.rig.clock.now()
        self.rig.clock.sleep(self.p.stability.window_s * 1.5)
        zero = self._wait_stable(t0, None)
        if zero is None:
            raise StepFailed("tare", DriverTimeout("no stable zero line on the empty box", device="logger"))
        self.tare_images = self._photograph("tare")
        return zero

    def _decide(self) -> int:
        """Closed loop: ask the policy where this dump goes, on the state before it; the decision goes into the
        cycle's record (`planner`) and its host time into `wall_s.plan`."""
        t = time.perf_counter()
        self.box_state.dump_index = self.dump_index + 1
        self.decision = self.schedule.decide(self.box_state)
        self.decision.ms = 1000 * (time.perf_counter() - t)
        return self.decision.choice

    def _fill(self) -> None:
        self._tare()
        self.machine.send("tared")
        box_kg = 0.0
        if self.planned is not None:
            self.box_state = BoxState(1, self.fill_n, {v: f for v, (f, _) in self.tare_images.items()},
                                      [0.0, 0.0, 0.0, 0.0])
        while True:
            self._check_stop()
            position = self.schedule.next() if self.planned is None else self._decide()
            record, images, loads = self._cycle(position)
            self.schedule.consume(position)
            if self.planned is not None:
                self.box_state = next_state(self.box_state, record, self.after_frames)
            self.sink.commit(record, images, loads)
            self.cycle_id = None
            box_kg = record["box_mass_after_kg"] if record["box_mass_after_kg"] is not None else box_kg
            full = box_kg >= self.p.fill.target_kg or box_kg + self.p.validity.bucket_mass_max_kg > self.p.fill.max_kg
            if self.end_fill:
                self._event(EventKind.FILL_ENDED, {"fill_id": self.fill_id, "reason": "the logger was reconnected: the "
                                                                              "next fill tares anew"})
            if self.end_fill or self.schedule.done or full or self.schedule.fill_exhausted() or self.flags.soft.is_set():
                break
            self.machine.send("next_cycle")
        if self.flags.soft.is_set():
            return
        self.machine.send("fill_complete")
        self._call("empty", lambda: self.rig.operator.request("empty_box", "empty the box back into the bin"))
        if self.schedule.done:
            return
        if self.p.positions.schedule == "per_fill" and self.planned is None:
            self.machine.send("new_position")
            self._event(EventKind.POSITION_CHANGE, {})
            self.machine.send("position_changed")
        else:
            self.machine.send("emptied")

    def _cycle(self, position: int) -> tuple[dict, dict[str, bytes], bytes]:
        self.cycle_id = f"c{uuid.uuid4().hex[:12]}"
        self.dump_index += 1
        if self.rig.on_cycle is not None:
            self.rig.on_cycle(self.cycles_started)
        self.cycles_started += 1
        reasons: list[str] = list(self.fill_flags)
        self.link_flags = set()
        timings = self._timings = {}
        self._wall = {}
        self._event(EventKind.CYCLE_START, {"position_id": position, "fill_id": self.fill_id,
                                    "dump_index": self.dump_index})
        # A cycle stores only the samples read from its start on (each sample once in the run); the first of a fill
        # also the tare's last read, which holds its zero line. Its before-window lies after t_hold in any case.
        self.samples = self.samples[-1:] if self.dump_index == 1 else []
        clock = self.rig.clock
        poses = self.rig.poses
        images: dict[str, tuple[Frame, bytes]] = {}
        self.after_frames = images
        before = after = None
        torques = payload = None
        failed = None
        try:
            with self._phase("dig"):
                self._move("dump", poses.dig_lift, "dig", via=[poses.dig_lift, poses.dig])
            self.machine.send("dug")
            with self._phase("move"):
                self._move("dump", poses.hold[position], "move", via=[poses.approach[position]])
            self.machine.send("moved")
            with self._phase("hold"):
                t_hold = clock.now()
                self._read()
                clock.sleep(self.p.hold.duration_s)
                timeout = self.p.faults.call_timeout_s
                torques = self._call("hold", lambda: self.rig.dump_arm.measured_torques(timeout_s=timeout))
                q_hold = self._call("hold", lambda: self.rig.dump_arm.joint_positions(timeout_s=timeout))
                if self.payload_estimator is not None:
                    payload = self.payload_estimator(np.asarray(torques), q_hold)
                before = self._wait_stable(t_hold, self.zero)
            self.machine.send("held")
            with self._phase("dump"):
                self._move("dump", poses.dig_lift, "dump", via=[poses.tip[position], poses.approach[position]])
            t_after = clock.now()
            self.machine.send("dumped")
            with self._phase("photograph"):
                images = self.after_frames = self._photograph("after")
            with self._phase("after_wait"):
                after = self._wait_stable(t_after, self.zero)
            self.machine.send("photographed")
        except StepFailed as e:
            failed = e
            reasons.append(InvalidReason.STEP_FAILED.at(e.step, getattr(e.error, "code", "TIMEOUT")))
            self._event(EventKind.CYCLE_FAILED, {"step": e.step, "error": str(e.error)})
            if self.p.faults.on_step_failure == "pause":
                self._pause_for_operator(e)
            else:
                self.machine.send("cycle_failed")
        return self._record(position, before, after, images, timings, reasons, torques, payload, failed)

    def _pause_for_operator(self, e: StepFailed) -> None:
        """Attended rigs: stop the arms, ask the operator to clear the fault; a refusal stops the run."""
        self.rig.stop_all()
        self.machine.send("pause")
        self._event(EventKind.PAUSED, {"step": e.step, "error": str(e.error)})
        ok = self._call("operator", lambda: self.rig.operator.request(
            "recover", f"{e.step} failed ({e.error}); clear the fault, then confirm (n stops the run)",
            timeout_s=self.p.faults.operator_timeout_s))
        if not ok:
            raise RunFailed(f"operator stopped the run after: {e}")
        self._event(EventKind.OPERATOR_RESUMED, {"step": e.step})
        self.machine.send("resume")

    def _record(self, position, before, after, images, timings, reasons, torques, payload, failed):
        box = self.rig.description.box
        lb = None if before is None else before.cells_kg.tolist()
        la = None if after is None else after.cells_kg.tolist()
        mb = None if before is None else before.total_kg
        ma = None if after is None else after.total_kg
        bucket = None if (mb is None or ma is None) else ma - mb
        cog_b = None if before is None else cog_xy(before.cells_kg, box.length_m, box.width_m)
        cog_a = None if after is None else cog_xy(after.cells_kg, box.length_m, box.width_m)
        samples = self._samples()
        seen = Observed(stable_before=before is not None, stable_after=after is not None,
                        hold_s=timings.get("hold"), views=list(images),
                        image_means={view: image_stats(frame.rgb) for view, (frame, _) in images.items()},
                        bucket_mass_kg=bucket, cog_after_m=cog_a, overload=bool(samples.overload.any()))
        reasons.extend(judge(seen, self.validity_rules, step_failed=failed is not None))
        reasons.extend(sorted(self.read_flags))
        self.read_flags = set()
        reasons.extend(sorted(self.link_flags))
        files, entries = {}, []
        for phase, imgs in (("before", self.tare_images if self.dump_index == 1 else {}), ("after", images)):
            for view, (frame, png) in imgs.items():
                name = f"{phase}_{view}.png"
                files[name] = png
                pose = frame.camera_pose
                entries.append({"view": view, "phase": phase, "file": name, "time": frame.time_s,
                                "camera_pose": None if pose is None else {"position": list(pose.position),
                                                                          "quaternion": list(pose.quaternion)},
                                "intrinsics": frame.intrinsics.as_dict()})
        draft = CycleDraft(
            cycle_id=self.cycle_id, round=self.plan.round, position_id=position,
            fill_id=self.fill_id, dump_index=self.dump_index, worker=self.plan.worker,
            session=self.plan.session,
            commanded_xy_m=self.points[position - 1].tolist(),
            loads_before_kg=lb, loads_after_kg=la,
            box_mass_before_kg=mb, box_mass_after_kg=ma, bucket_mass_kg=bucket,
            cog_before_m=cog_b, cog_after_m=cog_a,
            zero_kg=None if self.zero is None else self.zero.tolist(),
            stable_windows_s={"before": None if before is None else [before.t_start, before.t_end],
                              "after": None if after is None else [after.t_start, after.t_end]},
            images=entries, timings_s=timings,
            wall_s=dict(self._wall) if self.decision is None else dict(self._wall, plan=self.decision.ms / 1000),
            hold_torques_nm=None if torques is None else np.asarray(torques).tolist(),
            payload_from_torques_kg=None if payload is None else float(payload),
            valid=not reasons, invalid_reasons=reasons,
            sim_truth=self.rig.truth() if self.rig.truth is not None else None,
            planner=None if self.decision is None else self.decision.record(),
        )
        record = draft.model_dump()
        if self.decision is None:  # an ordinary run: the record is as it always was, with no `planner` key
            del record["planner"]
        self.decision = None
        loads = to_npz(encode_loads(self.samples, self.rate_hz, self.rig.logger.calibration))
        return record, files, loads
