"""The typed contract of a run directory: the manifest, the cycle record and the event, and the names they use.

The engine builds each cycle record as a `CycleDraft` (the writer adds its `index`), `audit` validates every
`cycle.json` and the manifest against these models, and the model package reads records through them. Event kinds
and invalid reasons are enums, so a writer, `audit` and `repair` cannot drift apart on a spelling. The models are
strict (no "3" for 3, no true for 1, only finite numbers) because a run is data: a value that needs coercing is
damage to report, not to repair. Unknown keys are kept (a later minor version may add one; version 1 records lack
a few that version 2 always writes, hence the defaults of None).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_serializer

Num = Annotated[float, Field(allow_inf_nan=False)]
XY = Annotated[list[Num], Field(min_length=2, max_length=2)]
Cells = Annotated[list[Num], Field(min_length=4, max_length=4)]


class RunStatus(StrEnum):
    """`manifest.status`: a run is running until its writer closes it (or a crash leaves it so)."""

    RUNNING = "running"
    COMPLETE = "complete"
    ABORTED = "aborted"
    FAILED = "failed"


class EventKind(StrEnum):
    """Every `kind` an `events.jsonl` line may have (docs/run-format.md says what each carries)."""

    RUN_CREATED = "run_created"
    SESSION_STARTED = "session_started"
    TRANSITION = "transition"
    TARE = "tare"
    TARE_REPEATED = "tare_repeated"
    CYCLE_START = "cycle_start"
    CYCLE_FAILED = "cycle_failed"
    CYCLE_ABORTED = "cycle_aborted"
    CYCLE_COMMITTED = "cycle_committed"
    FILL_ENDED = "fill_ended"
    POSITION_CHANGE = "position_change"
    FAULT = "fault"
    FAULTS_INJECTED = "faults_injected"
    LINK_LOST = "link_lost"
    RECONNECT_ATTEMPT = "reconnect_attempt"
    RECONNECTED = "reconnected"
    RECONNECT_FAILED = "reconnect_failed"
    PAUSED = "paused"
    OPERATOR_RESUMED = "operator_resumed"
    INTERRUPT = "interrupt"
    WORKER_DONE = "worker_done"
    WORKER_LOST = "worker_lost"
    RUN_FAILED = "run_failed"
    RUN_STOPPED = "run_stopped"
    LOG_RECOVERED = "log_recovered"
    RESUME_FORCED = "resume_forced"
    QUARANTINED = "quarantined"


class InvalidReason(StrEnum):
    """Why a cycle is not used for training. A reason in a record is the value, or `value:detail` for the ones
    that name a thing (`image_black:overhead`, `step_failed:dig:TIMEOUT`, `reconnected:logger`)."""

    UNSTABLE_BEFORE = "unstable_before"
    UNSTABLE_AFTER = "unstable_after"
    HOLD_SHORT = "hold_short"
    IMAGE_MISSING = "image_missing"  # :view
    IMAGE_BLACK = "image_black"  # :view
    IMAGE_SATURATED = "image_saturated"  # :view
    BUCKET_MASS_IMPLAUSIBLE = "bucket_mass_implausible"
    COG_OUTSIDE_BOX = "cog_outside_box"
    OVERLOAD = "overload"
    LOGGER_OVERRUN = "logger_overrun"
    STUCK_CHANNEL = "stuck_channel"
    RECONNECTED = "reconnected"  # :device (the link was lost and re-made during the cycle)
    STEP_FAILED = "step_failed"  # :step:code
    ZERO_DRIFT = "zero_drift"  # set on every cycle of a fill whose tare drifted

    def at(self, *detail: str) -> str:
        """The reason as a record writes it: `InvalidReason.IMAGE_BLACK.at("overhead")` → 'image_black:overhead'."""
        return ":".join((self.value, *detail))

    @classmethod
    def of(cls, reason: str) -> "InvalidReason | None":
        """The kind of a recorded reason ('image_black:overhead' → IMAGE_BLACK); None for one this version does
        not know."""
        try:
            return cls(reason.split(":", 1)[0])
        except ValueError:
            return None


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="allow")


class CameraPose(_Strict):
    position: Annotated[list[Num], Field(min_length=3, max_length=3, description="[x, y, z] in m, world frame")]
    quaternion: Annotated[list[Num], Field(min_length=4, max_length=4, description="[x, y, z, w]")]


class IntrinsicsRecord(_Strict):
    width: Annotated[int, Field(gt=0, description="px")]
    height: Annotated[int, Field(gt=0, description="px")]
    fx: Num
    fy: Num
    cx: Num
    cy: Num


class ImageEntry(_Strict):
    """One photograph of the cycle: which view, before or after the dump, its file and the camera that took it."""

    view: str
    phase: str = Field("after", description="'before' (the tare's, first dump of a fill) or 'after'")
    file: str = Field(description="a file name inside the cycle directory")
    time: Num | None = Field(None, description="the camera clock's time of the frame, s")
    camera_pose: CameraPose | None = None
    intrinsics: IntrinsicsRecord | None = None

    @field_validator("file")
    @classmethod
    def _plain_name(cls, v: str) -> str:
        if not v or "/" in v or v.startswith("."):
            raise ValueError("not a plain file name inside the cycle directory")
        return v


class StableWindows(_Strict):
    before: XY | None = Field(None, description="[t_start, t_end] on the logger clock, s")
    after: XY | None = Field(None, description="[t_start, t_end] on the logger clock, s")


class PlannerCandidate(_Strict):
    """One position a closed-loop policy weighed: its score (lower is better; null for policies that do not score:
    fixed, random), and the CoG after the dump and max cell / mean cell it predicted (null where it predicts
    nothing)."""

    position_id: Annotated[int, Field(ge=1)]
    score: Num | None = None
    cog_after_m: Annotated[list[Num | None], Field(min_length=2, max_length=2)] | None = None
    balance: Num | None = None


class PlannerEstimate(_Strict):
    """A state estimate inside a fused state: mass, CoG (null on the empty box) and, for the filter's own, the
    variances of mass, CoG x and CoG y (kg², m²; null where not finite: the tare's CoG)."""

    mass_kg: Num | None = None
    cog_m: Annotated[list[Num | None], Field(min_length=2, max_length=2)] | None = None
    var: Annotated[list[Num | None], Field(min_length=3, max_length=3)] | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        data = handler(self)
        if "var" not in self.model_fields_set:  # the images' estimate has no variance of its own
            data.pop("var", None)
        return data


class PlannerState(_Strict):
    """What the policy took the box before the dump to be: `source` images (the model), fused (the model's filter
    over its images and its own dumps: `[planner] state = "fused"`), loads (the lever rule) or none (fixed, random;
    or no reading yet); `stale`: the last dump's reading or photographs were missing, so the state before it stood
    in. A fused state also keeps `var` (its variances), `images` (what the networks said of this state's
    photographs; null at the tare and where they were stale) and `prior` (the filter's state before that update:
    the previous fused state moved by the previous dump; null at a fill's first dump)."""

    source: str
    mass_kg: Num | None = None
    cog_m: Annotated[list[Num | None], Field(min_length=2, max_length=2)] | None = None
    stale: bool = False
    var: Annotated[list[Num | None], Field(min_length=3, max_length=3)] | None = None
    images: PlannerEstimate | None = None
    prior: PlannerEstimate | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # Only a fused state has these keys: an images or loads state is written as it was before they existed.
        data = handler(self)
        for k in ("var", "images", "prior"):
            if k not in self.model_fields_set:
                data.pop(k, None)
        return data


class PlannerDecision(_Strict):
    """`planner` in a closed-loop cycle's record (protocol `[planner]`): the policy, the candidates it weighed,
    the position it chose (the cycle's `position_id`)."""

    policy: str
    choice: Annotated[int, Field(ge=1)]
    bucket_kg: Num
    target_xy_m: XY
    state: PlannerState
    candidates: Annotated[list[PlannerCandidate], Field(min_length=1)]


_FIELD_TEXT = {  # what audit says a field must be ("expected"), where the type alone says it badly
    "cycle_id": "a non-empty string", "fill_id": "a non-empty string", "index": "an integer ≥ 0",
    "round": "an integer ≥ 1", "position_id": "an integer ≥ 1", "dump_index": "an integer ≥ 1",
    "commanded_xy_m": "[x, y] in m", "loads_before_kg": "[m1, m2, m3, m4] in kg",
    "loads_after_kg": "[m1, m2, m3, m4] in kg", "zero_kg": "[z1, z2, z3, z4] in kg",
    "box_mass_before_kg": "a number (kg)", "box_mass_after_kg": "a number (kg)", "bucket_mass_kg": "a number (kg)",
    "cog_before_m": "[x, y] in m", "cog_after_m": "[x, y] in m", "images": "a list of objects",
    "timings_s": "an object of phase: seconds", "wall_s": "an object of phase: seconds", "valid": "true or false",
    "invalid_reasons": "a list of strings", "sim_truth": "an object",
    "stable_windows_s": "an object of phase: [t_start, t_end] or null",
    "hold_torques_nm": "the 7 joint torques in N·m", "payload_from_torques_kg": "a number (kg)",
    "worker": "an integer ≥ 1", "session": "an integer ≥ 1",
    "planner": "an object: policy, choice, bucket_kg, target_xy_m, state, candidates",
}


class CycleDraft(_Strict):
    """A cycle record as the engine builds it; the run's writer adds `index` (`CycleRecord`)."""

    cycle_id: Annotated[str, Field(min_length=1)]
    round: Annotated[int, Field(ge=1)]
    position_id: Annotated[int, Field(ge=1)]
    fill_id: Annotated[str, Field(min_length=1)]
    dump_index: Annotated[int, Field(ge=1)]
    worker: Annotated[int, Field(ge=1)] | None = None
    session: Annotated[int, Field(ge=1)] | None = None
    commanded_xy_m: XY
    loads_before_kg: Cells | None
    loads_after_kg: Cells | None
    box_mass_before_kg: Num | None
    box_mass_after_kg: Num | None
    bucket_mass_kg: Num | None
    cog_before_m: XY | None
    cog_after_m: XY | None
    zero_kg: Cells | None = None
    stable_windows_s: StableWindows | None = None
    images: list[ImageEntry]
    timings_s: dict[str, Num]
    wall_s: dict[str, Num] | None = None
    hold_torques_nm: Annotated[list[Num], Field(min_length=7, max_length=7)] | None = None
    payload_from_torques_kg: Num | None = None
    valid: bool
    invalid_reasons: list[str]
    sim_truth: dict[str, Any] | None
    #: Closed-loop runs only; an ordinary run's records have no `planner` key (the engine leaves the None out).
    planner: PlannerDecision | None = None

    def record(self, index: int) -> dict:
        """The record as `cycle.json` holds it."""
        return CycleRecord.model_validate({**self.model_dump(), "index": index}).model_dump()


class CycleRecord(CycleDraft):
    """`cycle.json`: one labelled dump. Field by field in docs/run-format.md."""

    index: Annotated[int, Field(ge=0)]


class Software(_Strict):
    version: str
    commit: str | None = None


class Manifest(_Strict):
    """`manifest.json`: what the run is (protocol, rig, seed, software) and where it stands (status)."""

    format_version: Annotated[int, Field(ge=1)]
    run_id: str
    status: Annotated[RunStatus, Field(strict=False)]  # JSON gives the value; any other string is damage
    stop_reason: str | None
    protocol: dict[str, Any]
    rig: dict[str, Any]
    seed: int
    software: Software
    commanded_positions_xy_m: list[XY]
    devices: dict[str, Any]
    sessions: list[Any]
    created: str
    updated: str

    @field_validator("created", "updated")
    @classmethod
    def _iso(cls, v: str) -> str:
        from datetime import datetime

        try:
            datetime.fromisoformat(v.replace("Z", "+00:00"))
        except ValueError:
            raise ValueError("not an ISO 8601 time, e.g. 2026-01-01T12:00:00Z") from None
        return v


class Event(_Strict):
    """One line of `events.jsonl`. `prev_sha256` chains it to the line before (layout.EventLog)."""

    seq: Annotated[int, Field(ge=0)]
    time: str
    mono: Num
    kind: Annotated[EventKind, Field(strict=False)]
    state: str | None
    cycle: str | None
    data: dict[str, Any]
    prev_sha256: Annotated[str, Field(min_length=64, max_length=64)]


EVENT_FIELDS = tuple(Event.model_fields)


def field_errors(model: type[BaseModel], data: dict) -> list[tuple[str, str, Any]]:
    """(field path, what it must be, what was found) for every field of `data` that `model` rejects: a missing key
    is found as 'the key missing'. Paths read as in the JSON: `images[0].file`, `stable_windows_s.before`."""
    try:
        model.model_validate(data)
        return []
    except ValidationError as e:
        errors = e.errors(include_url=False)
    out: dict[str, tuple[str, str, Any]] = {}
    for err in errors:
        loc = err["loc"]
        path = ""
        for part in loc:
            if isinstance(part, int):
                path += f"[{part}]"
            elif part in ("list[constrained-float]", "constrained-float", "function-after", "int", "str",
                          "float") or "[" in str(part) or str(part).startswith(("function-", "constrained-")):
                continue  # pydantic's names of union members, not keys
            else:
                path += f".{part}" if path else str(part)
        top = str(loc[0])
        field = model.model_fields.get(top)
        nullable = field is not None and not field.is_required() or _accepts_none(field)
        what = _FIELD_TEXT.get(top) if path == top else None
        if what is None and err["type"] == "missing":
            what = "a value (the key is required)"
        elif what is None:
            what = err["msg"].removeprefix("Value error, ").removeprefix("Input should be ")
        if path == top and nullable and "or null" not in what:
            what += " or null"
        found = "the key missing" if err["type"] == "missing" else err.get("input")
        out.setdefault(path, (path, what, found))  # one finding per field, the first reason pydantic gives
    return list(out.values())


def _accepts_none(field) -> bool:
    if field is None:
        return False
    ann = field.annotation
    return type(None) in getattr(ann, "__args__", ())
