"""Synthetic runs: realistic run directories without a rig, written through the real RunWriter, in seconds.

What the audit's tests and its 9 000-cycle benchmark (benchmarks/audit_9000.py) audit, and a quick way to get a run
to try `audit`, `train` or a reader on.

A synthetic rig stands in for the simulator: the box fills dump by dump at two commanded positions; each cycle's
load samples hold (for the first dump of a fill) the zero line, then a stable "before" plateau, the ringing of the
impact and a stable "after" plateau, with per-cell gain error and white noise; the stable windows are found with the
engine's own `find_stable`, so the records are what the engine would write. `sim_truth` is the exact mass and CoG the
sensors saw through their gain error, so sensor and truth agree within the sensor error. The samples are 16-bit codes
of a ±10 V converter (0.25 g per code), stored as format 2 writes them, or (`RunSpec.format_version` 1) as the
format-1 arrays of the software before it, under a format-1 manifest.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from drivers.description import RigDescription
from drivers.types import AdcCodes, Calibration, LoadSamples
from orchestrator.runformat.index import rebuild_index
from orchestrator.runformat.loads import encode
from orchestrator.processing import cog_xy, find_stable
from orchestrator.run import RunWriter
from protocols.schema import Protocol

VIEWS = ("long_side", "short_side", "overhead")
IMAGE_SIZE = (48, 64)  # h, w: small, but real PNGs that decode
NOISE_KG = 0.0003  # white noise per cell and sample
TAU_S = 0.08  # decay of the box-on-cells ringing after the impact
RANGE_V = 10.0
VOLTS_PER_CODE = RANGE_V / 32768
SPAN_KG_PER_V = 5 / 6  # 5 kg at 6 V
CALIBRATION = Calibration((0.0,) * 4, (SPAN_KG_PER_V,) * 4)
SCALE = AdcCodes(np.zeros((0, 4), np.uint16), (32768.0,) * 4, (VOLTS_PER_CODE,) * 4)


@dataclass
class RunSpec:
    """What to build. `invalid` adds two legitimately invalid cycles (a black image; an unstable after window)."""

    positions: int = 2
    fills_per_position: int = 2
    dumps_per_fill: int = 4
    seed: int = 0
    invalid: bool = True
    finish: bool = True
    run_id: str = "run-test"
    rate_hz: float = 1000.0
    format_version: int = 2


@dataclass
class SyntheticRig:
    """The state of the synthetic lab: the logger clock, cell gains and zero offsets, the box's true cell loads."""

    rng: np.random.Generator
    desc: RigDescription
    rate_hz: float
    t: float = 0.0
    gains: np.ndarray = field(default_factory=lambda: np.ones(4))
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(4))
    cells: np.ndarray = field(default_factory=lambda: np.zeros(4))
    spill_fill: float = 0.0

    @classmethod
    def make(cls, seed: int, rate_hz: float) -> "SyntheticRig":
        rng = np.random.default_rng(seed)
        rig = cls(rng, RigDescription(), rate_hz)
        rig.gains = 1.0 + rng.uniform(-0.004, 0.004, 4)
        # Calibrated but not tared: each cell carries a quarter of the empty box plus its own offset.
        rig.offsets = rig.desc.box.mass_kg / 4 + rng.uniform(-0.03, 0.03, 4)
        return rig

    def raw(self, cells_true: np.ndarray) -> np.ndarray:
        return self.offsets + self.gains * cells_true

    def segment(self, level: np.ndarray, seconds: float, ring_kg: float = 0.0, ramp_kg: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray]:
        """`seconds` of samples around `level` kg per cell: their times and codes."""
        n = int(round(seconds * self.rate_hz))
        t = self.t + np.arange(n) / self.rate_hz
        self.t = float(t[-1] + 1.0 / self.rate_hz)
        kg = np.tile(level, (n, 1)) + self.rng.normal(0.0, NOISE_KG, (n, 4))
        if ring_kg:
            tt = t - t[0]
            kg += ring_kg * np.exp(-tt / TAU_S)[:, None] * np.sin(2 * np.pi * 30.0 * tt)[:, None]
        if ramp_kg:
            kg += np.linspace(0.0, ramp_kg, n)[:, None] / 4
        return t, to_codes(kg)

    def gap(self, seconds: float) -> None:
        self.t += seconds


def to_codes(kg: np.ndarray) -> np.ndarray:
    """What the converter gives for these loads: offset-binary codes (n, 4) uint16."""
    volts = kg / SPAN_KG_PER_V
    return np.clip(np.round(volts / VOLTS_PER_CODE) + 32768, 0, 65535).astype(np.uint16)


def samples(t: np.ndarray, codes: np.ndarray) -> LoadSamples:
    """The codes as a logger gives them: volts and calibrated kg computed from them, as a driver does."""
    adc = AdcCodes(codes, SCALE.zero, SCALE.volts_per_code)
    volts = adc.to_volts()
    return LoadSamples(t, volts, CALIBRATION.to_kg(volts), np.zeros(codes.shape, dtype=bool), adc)


def png(mean: float, seed: int) -> bytes:
    """A small BGR image around `mean` grey (a gradient with noise), PNG-encoded."""
    h, w = IMAGE_SIZE
    rng = np.random.default_rng(seed)
    grad = np.linspace(-20, 20, w)[None, :, None]
    img = np.clip(mean + grad + rng.normal(0, 4, (h, w, 3)), 0, 255).astype(np.uint8)
    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("cv2.imencode could not encode the synthetic image")
    return data.tobytes()


def intrinsics() -> dict:
    h, w = IMAGE_SIZE
    return {"width": w, "height": h, "fx": 60.0, "fy": 60.0, "cx": w / 2, "cy": h / 2}


def protocol_for(spec: RunSpec) -> Protocol:
    return Protocol().with_overrides(positions=spec.positions, cycles=spec.fills_per_position * spec.dumps_per_fill)


def rig_config() -> dict:
    return {"backend": "sim", "description": RigDescription().model_dump(mode="json")}


def _corner_weights(xy: np.ndarray, length: float, width: float) -> np.ndarray:
    """How a point load splits over the four corner cells (lever rule; cells counter-clockwise from O)."""
    u, v = xy[0] / length, xy[1] / width
    return np.array([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v])


class FillBuilder:
    """One fill's cycles: tare, then dumps, each returned as (record, images, loads) ready for RunWriter.commit."""

    def __init__(self, rig: SyntheticRig, protocol: Protocol, *, position: int, commanded: list[float],
                 fill_id: str, session: int, worker: int, round_: int = 1, format_version: int = 2) -> None:
        self.rig, self.p = rig, protocol
        self.format_version = format_version
        self.position, self.commanded, self.fill_id = position, commanded, fill_id
        self.session, self.worker, self.round = session, worker, round_
        self.dump_index = 0
        self.tail: dict[str, np.ndarray] | None = None
        rig.cells = np.zeros(4)
        rig.spill_fill = 0.0
        self.zero_t, self.zero_codes = rig.segment(rig.raw(rig.cells), 0.5)
        st = protocol.stability
        zero = find_stable(self.zero_t, samples(self.zero_t, self.zero_codes).kg, window_s=st.window_s, band_kg=st.band_kg,
                           rate_hz=rig.rate_hz, cutoff_hz=st.filter_cutoff_hz)
        self.zero = zero.cells_kg

    def _stable(self, t, kg, t_min, t_max):
        st = self.p.stability
        return find_stable(t, kg, window_s=st.window_s, band_kg=st.band_kg, rate_hz=self.rig.rate_hz,
                           cutoff_hz=st.filter_cutoff_hz, zero=self.zero, t_min=t_min, t_max=t_max)

    def cycle(self, cycle_id: str, *, black_image: bool = False, unstable_after: bool = False
              ) -> tuple[dict, dict[str, bytes], dict[str, np.ndarray]]:
        rig, box = self.rig, self.rig.desc.box
        self.dump_index += 1
        rig.gap(4.0)  # dig and move
        content = float(np.clip(rig.rng.normal(0.44, 0.07), 0.15, 0.9))
        spill = content * float(rig.rng.uniform(0.0, 0.02))
        landed = content - spill
        land_xy = np.clip(np.asarray(self.commanded) + rig.rng.normal(0, 0.01, 2), [0.02, 0.02],
                          [box.length_m - 0.02, box.width_m - 0.02])
        before_true = rig.cells.copy()
        after_true = before_true + landed * _corner_weights(land_xy, box.length_m, box.width_m)
        parts = []
        if self.dump_index == 1:
            parts.append((self.zero_t, self.zero_codes))
        t_hold = rig.t
        parts.append(rig.segment(rig.raw(before_true), 0.6))
        t_dump = rig.t
        parts.append(rig.segment(rig.raw(after_true), 0.5, ring_kg=0.25))
        if unstable_after:
            parts.append(rig.segment(rig.raw(after_true), 0.7, ramp_kg=0.03))  # material still sliding
        else:
            parts.append(rig.segment(rig.raw(after_true), 0.7))
        block = samples(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))
        t, kg = block.time_s, block.kg
        before = self._stable(t, kg, t_hold, t_dump - 0.5 / rig.rate_hz)
        after = None if unstable_after else self._stable(t, kg, t_dump, None)
        rig.cells = after_true
        rig.spill_fill += spill

        reasons = []
        if unstable_after:
            reasons.append("unstable_after")
        images, entries = {}, []
        phases = (("before", 120.0), ("after", 140.0)) if self.dump_index == 1 else (("after", 140.0),)
        for phase, mean in phases:
            for k, view in enumerate(VIEWS):
                name = f"{phase}_{view}.png"
                dark = black_image and phase == "after" and view == "long_side"
                images[name] = png(3.0 if dark else mean, zlib.crc32(f"{cycle_id}/{name}".encode()))
                entries.append({"view": view, "phase": phase, "file": name, "time": rig.t + k,
                                "camera_pose": {"position": [0.8, -0.3 + 0.1 * k, 0.7],
                                                "quaternion": [0.0, 0.0, 0.0, 1.0]},
                                "intrinsics": intrinsics()})
                if dark:
                    reasons.append(f"image_black:{view}")
        lb, la = before.cells_kg.tolist(), None if after is None else after.cells_kg.tolist()
        mb, ma = before.total_kg, None if after is None else after.total_kg
        bucket = None if ma is None else ma - mb
        record = {
            "cycle_id": cycle_id, "round": self.round, "position_id": self.position, "fill_id": self.fill_id,
            "dump_index": self.dump_index, "worker": self.worker, "session": self.session,
            "commanded_xy_m": list(self.commanded),
            "loads_before_kg": lb, "loads_after_kg": la,
            "box_mass_before_kg": mb, "box_mass_after_kg": ma, "bucket_mass_kg": bucket,
            "cog_before_m": cog_xy(before.cells_kg, box.length_m, box.width_m),
            "cog_after_m": None if after is None else cog_xy(after.cells_kg, box.length_m, box.width_m),
            "zero_kg": self.zero.tolist(),
            "stable_windows_s": {"before": [before.t_start, before.t_end],
                                 "after": None if after is None else [after.t_start, after.t_end]},
            "images": entries,
            "timings_s": {"dig": 2.1, "move": 1.4, "hold": 0.62, "dump": 1.7, "photograph": 3.2,
                          "after_wait": 0.4},
            "hold_torques_nm": [0.1, 40.0 + content, 0.2, -12.0, 0.0, 1.5, 0.0],
            "payload_from_torques_kg": content + float(rig.rng.normal(0, 0.02)),
            "valid": not reasons, "invalid_reasons": reasons,
            "sim_truth": {"bucket_mass_kg": content, "box_mass_after_kg": float(after_true.sum()),
                          "cog_after_m": cog_xy(after_true, box.length_m, box.width_m), "spill_kg": spill,
                          "spill_total_kg": rig.spill_fill},
        }
        if self.format_version == 1:
            # As that software stored them: float32 volts and kg, each cycle also repeating the last second of the
            # previous cycle's samples (format 2 stores each sample once).
            loads = {"time_s": t, "volts": block.volts.astype(np.float32), "kg": kg.astype(np.float32),
                     "overload": block.overload}
            tail, self.tail = self.tail, {k: v[t > t[-1] - 1.0] for k, v in loads.items()}
            if tail is not None:
                loads = {k: np.concatenate([tail[k], v]) for k, v in loads.items()}
        else:
            loads = encode([block], rig.rate_hz, CALIBRATION)
        return record, images, loads


class RunBuilder:
    """Drives a RunWriter the way `collect` does: session, tare, cycle events, commits, stop."""

    def __init__(self, writer: RunWriter, spec: RunSpec, session: int) -> None:
        self.w, self.spec, self.session = writer, spec, session
        self.protocol = Protocol.model_validate(writer.manifest["protocol"])
        self.rig = SyntheticRig.make(spec.seed * 100 + session, spec.rate_hz)
        self.fill_n = 0
        self.w.add_session({"session": session, "workers": [{"worker": 1, "seed": spec.seed}]})
        self.w.event("session_started", None, None, {"session": session, "workers": 1})

    def fill(self, position: int, dumps: int, *, black_at: int | None = None, unstable_at: int | None = None,
             crash_at: int | None = None) -> list[dict]:
        """Commit one fill; `crash_at` leaves that dump in flight (started, never committed) and returns early."""
        self.fill_n += 1
        fill_id = f"{self.session}.1.{self.fill_n}"
        commanded = self.w.manifest["commanded_positions_xy_m"][position - 1]
        fb = FillBuilder(self.rig, self.protocol, position=position, commanded=commanded, fill_id=fill_id,
                         session=self.session, worker=1, format_version=self.spec.format_version)
        self.w.event("tare", "tare", None, {"fill_id": fill_id, "zero_kg": fb.zero.tolist(),
                                            "position_id": position, "worker": 1})
        out = []
        for d in range(1, dumps + 1):
            cid = f"c{self.session}{self.fill_n:03d}{d:02d}{self.spec.seed:04d}"
            self.w.event("cycle_start", "dig", cid, {"position_id": position, "fill_id": fill_id,
                                                     "dump_index": d, "worker": 1})
            if crash_at == d:
                return out
            for ev, src, dst in (("dug", "dig", "move"), ("moved", "move", "hold"), ("held", "hold", "dump"),
                                 ("dumped", "dump", "photograph"), ("photographed", "photograph", "record")):
                self.w.event("transition", dst, cid, {"event": ev, "from": src, "worker": 1})
            rec, imgs, loads = fb.cycle(cid, black_image=black_at == d, unstable_after=unstable_at == d)
            out.append(self.w.commit(rec, imgs, loads))
        self.w.event("transition", "empty", None, {"event": "fill_complete", "from": "record", "worker": 1})
        return out


def make_run(out: Path, spec: RunSpec | None = None) -> Path:
    """A finished run of spec.positions × spec.fills_per_position fills (or a crashed one with finish=False)."""
    spec = spec or RunSpec()
    protocol = protocol_for(spec)
    points = RigDescription().dump_points_box()[:spec.positions].tolist()
    w = RunWriter.create(Path(out), protocol.model_dump(mode="json"), rig_config(), spec.seed, points,
                         run_id=spec.run_id)
    if spec.format_version != 2:
        w.manifest["format_version"] = spec.format_version  # as the software of that format wrote it
        w.layout.write_manifest(w.manifest)
    b = RunBuilder(w, spec, session=1)
    n = 0
    for f in range(spec.fills_per_position):
        for pos in range(1, spec.positions + 1):
            n += 1
            b.fill(pos, spec.dumps_per_fill, black_at=2 if spec.invalid and n == 1 else None,
                   unstable_at=3 if spec.invalid and n == 2 else None)
    if spec.finish:
        w.finish("complete", "all cycles done")
    else:
        w.events.close()
        w.lock.release()  # as a killed writer's lock goes with it
    if spec.format_version == 1:
        rebuild_index(w.layout)  # the columns that software wrote
    return w.layout.root


def make_resumed_run(out: Path, spec: RunSpec | None = None) -> Path:
    """A run that crashed mid-cycle (a partial cycle directory, an unclosed cycle) and was resumed to completion."""
    spec = spec or RunSpec(positions=2, fills_per_position=2, dumps_per_fill=3, run_id="run-resumed")
    protocol = protocol_for(spec)
    points = RigDescription().dump_points_box()[:spec.positions].tolist()
    w = RunWriter.create(Path(out), protocol.model_dump(mode="json"), rig_config(), spec.seed, points,
                         run_id=spec.run_id)
    b = RunBuilder(w, spec, session=1)
    b.fill(1, spec.dumps_per_fill)
    b.fill(2, spec.dumps_per_fill, crash_at=2)
    w.events.close()
    w.lock.release()  # as a killed writer's lock goes with it
    partial = w.layout.cycles / ".tmp-c-partial"
    partial.mkdir()
    (partial / "after_long_side.png").write_bytes(png(100.0, 1)[:50])  # killed while writing

    w = RunWriter.resume(w.layout.root, None, None)
    b = RunBuilder(w, spec, session=2)
    b.fill(2, spec.dumps_per_fill - 1)
    b.fill(1, spec.dumps_per_fill)
    b.fill(2, spec.dumps_per_fill)
    w.finish("complete", "all cycles done")
    return w.layout.root
