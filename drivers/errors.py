"""The one error hierarchy every driver raises.

The orchestrator's fault policy keys on these classes (retry a `DriverTimeout`, stop on a `LimitViolation`), so a
backend never lets a library exception escape: it wraps it in one of these with the device's name.
"""

from __future__ import annotations


class DriverError(Exception):
    """Base of all driver errors; `device` names the device that raised it."""

    def __init__(self, message: str, *, device: str = "") -> None:
        self.device = device
        super().__init__(f"{device}: {message}" if device else message)


class NotConnected(DriverError):
    """A call needs `connect()` first, or the connection was lost."""


class AlreadyConnected(DriverError):
    """`connect()` on a device that is connected already."""


class DriverTimeout(DriverError):
    """A device did not answer within the call's timeout (seconds in `timeout_s`)."""

    def __init__(self, message: str, *, device: str = "", timeout_s: float | None = None) -> None:
        self.timeout_s = timeout_s
        super().__init__(message, device=device)


class DeviceFault(DriverError):
    """The device reported a fault; `code` is its own fault code (e.g. "PROTECTIVE_STOP", "OVERRUN").

    `recoverable` tells the fault policy whether a retry can help (a protective stop can be acknowledged; a lost
    connection cannot be fixed by retrying the same call).
    """

    def __init__(self, message: str, *, device: str = "", code: str = "FAULT", recoverable: bool = True) -> None:
        self.code = code
        self.recoverable = recoverable
        super().__init__(f"[{code}] {message}", device=device)

    @classmethod
    def protective_stop(cls, device: str, detail: str = "") -> "DeviceFault":
        return cls(f"protective stop during motion {detail}".strip(), device=device, code="PROTECTIVE_STOP")

    @classmethod
    def black_frame(cls, device: str) -> "DeviceFault":
        return cls("frame is black (lens covered or lighting lost)", device=device, code="BLACK_FRAME")

    @classmethod
    def overrun(cls, device: str) -> "DeviceFault":
        return cls("scan buffer overrun: samples were lost", device=device, code="OVERRUN")

    @classmethod
    def stuck_channel(cls, device: str, channel: int) -> "DeviceFault":
        return cls(f"channel {channel} reads a constant value", device=device, code="STUCK_CHANNEL")

    @classmethod
    def connection_lost(cls, device: str) -> "DeviceFault":
        return cls("connection dropped", device=device, code="CONNECTION_LOST", recoverable=False)


class LimitViolation(DriverError):
    """A command would break a limit (joint range, speed, torque, reachability, collision); nothing moved.

    `what` names the offending item (a point, a joint, a pair of bodies), `limit` the limit and `value` the value.
    """

    def __init__(self, message: str, *, device: str = "", what: str = "", limit: object = None,
                 value: object = None) -> None:
        self.what = what
        self.limit = limit
        self.value = value
        super().__init__(message, device=device)


class ConnectErrors(DriverError):
    """Several devices failed to connect; all failures are reported together."""

    def __init__(self, errors: dict[str, BaseException]) -> None:
        self.errors = errors
        lines = "\n".join(f"  {name}: {err}" for name, err in errors.items())
        super().__init__(f"{len(errors)} device(s) failed to connect:\n{lines}")
