"""The experiment protocol as data: its schema, loading, and the paper's default.

A protocol is a TOML file; loading validates every key (unknown keys and bad values are errors that name the key and
say what is allowed), so a run never starts on a typo. The resolved protocol is written into the run manifest.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_serializer, \
    model_validator


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Positions(_Section):
    count: int = Field(9, ge=1, description="number of dump positions (grid points of the rig)")
    cycles_per_position: int = Field(1000, ge=1)
    schedule: Literal["per_fill", "interleaved", "random"] = "per_fill"


class Fill(_Section):
    target_kg: float = Field(6.5, gt=0)
    max_kg: float = Field(7.2, gt=0)

    @model_validator(mode="after")
    def _order(self) -> "Fill":
        if self.max_kg < self.target_kg:
            raise ValueError(f"max_kg ({self.max_kg}) must be at least target_kg ({self.target_kg})")
        return self


class Hold(_Section):
    duration_s: float = Field(0.5, ge=0.5, description="the paper holds 0.5 s; shorter is not allowed")


class Stability(_Section):
    window_s: float = Field(0.3, gt=0)
    band_kg: float = Field(0.004, gt=0)
    timeout_s: float = Field(4.0, gt=0)
    filter_cutoff_hz: float = Field(5.0, gt=0)


class CameraSteps(_Section):
    viewpoints: tuple[str, ...] = ("long_side", "short_side", "overhead")


class Motion(_Section):
    velocity_override: float = Field(0.6, ge=0.05, le=1, description="fraction of the arms' velocity limits "
                                     "(acceleration × its square, jerk × its cube); below 0.05 a move takes minutes")
    max_move_s: float = Field(60.0, gt=0, le=600, description="the longest one planned move may take, s; a plan "
                              "over it is refused when the run starts (checked on every move of the protocol)")


class Validity(_Section):
    bucket_mass_min_kg: float = Field(0.05, ge=0)
    bucket_mass_max_kg: float = Field(1.2, gt=0)
    image_black_max_mean: float = Field(8.0, ge=0, le=255)
    image_saturated_min_mean: float = Field(247.0, ge=0, le=255)
    max_zero_drift_kg: float = Field(0.05, gt=0)


DeviceName = Literal["dump_arm", "camera_arm", "camera", "logger"]


class Reconnect(_Section):
    """What the engine does when a device's link is lost (CONNECTION_LOST): close it, then reopen it with growing
    waits (first_wait_s, × factor each time, at most max_wait_s), up to `attempts` tries. The cycle in flight is
    marked invalid (`reconnected:<device>`); a reconnected logger ends the fill, so the next one starts with a tare."""

    attempts: int = Field(6, ge=0, le=50, description="connection tries per lost link; 0: a lost link fails the run")
    first_wait_s: float = Field(1.0, ge=0, le=600, description="wait before the first try, s")
    factor: float = Field(2.0, ge=1, le=10, description="each wait is the previous one × factor")
    max_wait_s: float = Field(30.0, ge=0, le=3600, description="no wait is longer than this, s")
    devices: tuple[DeviceName, ...] = Field(("dump_arm", "camera_arm", "camera", "logger"),
                                            description="the devices that are reconnected; others fail the run")
    camera_warmup_frames: int = Field(2, ge=0, le=30, description="frames dropped after a camera reconnects "
                                                                  "(auto exposure settles)")
    joint_tolerance_rad: float = Field(1e-3, gt=0, le=0.1, description="a reconnected arm's joints must be this "
                                       "close to where the motion started or ended, else the event says 'elsewhere'")


class Faults(_Section):
    step_retries: int = Field(2, ge=0, le=10)
    no_retry: tuple[str, ...] = Field((), description="device fault codes (e.g. PROTECTIVE_STOP) that fail their "
                                      "step at once instead of being retried")
    reconnect: Reconnect = Reconnect()
    call_timeout_s: float = Field(30.0, gt=0)
    on_step_failure: Literal["invalidate", "pause"] = Field(
        "invalidate", description="after the retries: mark the cycle invalid and go on (unattended), or pause "
                                  "and ask the operator first (attended rigs)")
    operator_timeout_s: float | None = Field(None, gt=0, description="how long a pause waits; None: forever")


class Logger(_Section):
    rate_hz: float = Field(1000.0, gt=0, le=100_000)


class Planner(_Section):
    """Closed-loop collection: before each dump `collect` asks a policy where to dump, as an operator would, and
    records the decision in the cycle. Absent (the default), positions follow `positions.schedule`. A closed-loop
    run's size is its total of cycles, `positions.count × positions.cycles_per_position`, whatever positions the
    policy picks among 1..count; fills end when the box is full, as always (docs/plan.md, "Closed-loop collection").
    """

    policy: Literal["model", "lever", "fixed", "random"] = Field(
        description="model: the learned model on the photographs before the dump (loads not used); lever: the "
                    "lever rule on the measured loads; fixed: one position per fill, in turn (the paper); random: "
                    "uniform over the positions, seeded")
    model: str | None = Field(None, description="policy = 'model': the model directory (what `train` wrote)")
    bucket_kg: float = Field(0.44, gt=0, le=5, description="the expected bucket mass the model and lever "
                             "policies plan with, kg (the paper's mean dig: 0.438 kg)")
    distance_weight: float = Field(1.0, ge=0, description="policy = 'model': `plan`'s weight of the CoG's "
                                   "distance from the centre")
    balance_weight: float = Field(0.5, ge=0, description="policy = 'model': `plan`'s weight of max cell / mean "
                                  "cell")
    state: Literal["images", "fused"] = Field(
        "images", description="policy = 'model': the state it plans on: images (the image networks on the last "
                              "photographs) or fused (a filter per fill over the images and the policy's own dumps, "
                              "models/state_filter.py)")
    state_calibration: str | None = Field(
        None, description="state = 'fused': the filter's calibration (JSON, benchmarks/state_calibration.py wrote)")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # A default state is left out of the dump, so the protocol of an images-state run (every closed-loop run
        # before the key existed) is recorded as it always was, and such a run resumes without a difference.
        data = handler(self)
        if data.get("state") == "images" and data.get("state_calibration") is None:
            del data["state"], data["state_calibration"]
        return data

    @field_validator("model", "state_calibration")
    @classmethod
    def _model_dir(cls, v: str | None) -> str | None:
        # Absolute, so a resume from another folder finds the same model. Whether it is a model directory is
        # checked where a run starts or resumes (`missing_model`), not here: an audit of a run whose model has
        # since moved must still read the run's protocol.
        return None if v is None else str(Path(v).expanduser().resolve())

    @model_validator(mode="after")
    def _model_only_for_model(self) -> "Planner":
        if self.policy == "model" and self.model is None:
            raise ValueError("planner.model: policy 'model' needs the model directory (model = \"DIR\")")
        if self.policy != "model" and self.model is not None:
            raise ValueError(f"planner.model: only with policy = 'model' (policy is {self.policy!r}); remove it")
        if self.policy == "model" and not (self.distance_weight or self.balance_weight):
            raise ValueError("planner.distance_weight, planner.balance_weight: at least one must be > 0")
        if self.state != "images" and self.policy != "model":
            raise ValueError(f"planner.state: only the model policy plans on a state it estimates (policy is "
                             f"{self.policy!r}); remove it")
        if self.state == "fused" and self.state_calibration is None:
            raise ValueError("planner.state_calibration: state 'fused' needs the filter's calibration "
                             "(state_calibration = \"FILE.json\", written by benchmarks/state_calibration.py)")
        if self.state != "fused" and self.state_calibration is not None:
            raise ValueError(f"planner.state_calibration: only with state = 'fused' (state is {self.state!r}); "
                             "remove it")
        return self


class Protocol(_Section):
    """The whole protocol; sections mirror the paper's steps. `planner` is absent unless given (closed-loop
    collection), and then left out of the dumped protocol, so a run without it records what it always did."""

    name: str = "paper-six-step"
    positions: Positions = Positions()
    fill: Fill = Fill()
    hold: Hold = Hold()
    stability: Stability = Stability()
    camera: CameraSteps = CameraSteps()
    motion: Motion = Motion()
    validity: Validity = Validity()
    faults: Faults = Faults()
    logger: Logger = Logger()
    planner: Planner | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        data = handler(self)
        if data.get("planner", 0) is None:
            del data["planner"]
        return data

    @model_validator(mode="after")
    def _check(self) -> "Protocol":
        if not self.camera.viewpoints:
            raise ValueError("camera.viewpoints: at least one viewpoint is needed")
        if self.validity.bucket_mass_max_kg <= self.validity.bucket_mass_min_kg:
            raise ValueError("validity.bucket_mass_max_kg must exceed validity.bucket_mass_min_kg")
        return self

    def with_overrides(self, *, positions: int | None = None, cycles: int | None = None) -> "Protocol":
        """The command line's --positions/--cycles replace the file's values (validated again)."""
        data = self.model_dump()
        if positions is not None:
            data["positions"]["count"] = positions
        if cycles is not None:
            data["positions"]["cycles_per_position"] = cycles
        return Protocol.model_validate(data)


def missing_model(protocol: "Protocol") -> str | None:
    """Why the `[planner] model` (or its `state_calibration`) of a protocol cannot be used, or None (no model
    policy, or a model directory and, for the fused state, a calibration file)."""
    planner = protocol.planner
    if planner is None or planner.model is None:
        return None
    if not (Path(planner.model) / "config.json").is_file():
        return (f"planner.model: {planner.model!r} is not a model directory (no config.json in it); give the "
                "directory `train --out DIR --name NAME` wrote, DIR/NAME")
    if planner.state_calibration is not None and not Path(planner.state_calibration).is_file():
        return (f"planner.state_calibration: {planner.state_calibration!r} is not a file; give the JSON "
                "benchmarks/state_calibration.py --out wrote")
    return None


class ProtocolError(ValueError):
    """A protocol file that cannot be used; the message names the file, the key and the fix."""


def describe_errors(err: ValidationError, source: str, what: str = "protocol") -> str:
    """Every validation error of a config file on its own line, naming the key (dotted) and the fix."""
    lines = [f"{source}: invalid {what}"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            lines.append(f"  {key}: unknown key (remove it or check its spelling)")
        else:
            lines.append(f"  {key}: {e['msg']} (got {e.get('input')!r})")
    return "\n".join(lines)


def load_protocol(path: str | Path | None = None) -> Protocol:
    """Load and validate a protocol file; None loads the paper's default."""
    if path is None:
        text = resources.files("protocols").joinpath("paper.toml").read_text()
        source = "protocols/paper.toml"
    else:
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise ProtocolError(f"{path}: cannot read protocol file ({e.strerror})") from e
        source = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ProtocolError(f"{source}: not valid TOML: {e}") from e
    try:
        protocol = Protocol.model_validate(data)
    except ValidationError as e:
        raise ProtocolError(describe_errors(e, source)) from e
    why = missing_model(protocol)
    if why:
        raise ProtocolError(f"{source}: invalid protocol\n  {why}")
    return protocol
