"""The engine's fault policy: a driver call retried on recoverable faults and timeouts, a lost link closed,
reopened with growing waits and made safe again, or the run failed (the protocol's `[faults]` and
`[faults.reconnect]`).

`FaultPolicyMixin` is that half of `orchestrator.engine.CycleEngine`, kept apart because it is the part a lab
reads when a night went wrong; the engine supplies the protocol (`p`), the rig, the stop flags, `_event`, and the
state a reconnect restores (`arm_motion`, `rate_hz`, `end_fill`, `reconnections`, `link_flags`).
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from drivers.errors import DeviceFault, DriverError, DriverTimeout, LimitViolation, NotConnected
from orchestrator.runformat.schema import EventKind, InvalidReason


class HardStop(Exception):
    """Raised between steps once a hard stop is requested: the in-flight cycle is discarded."""


class StepFailed(Exception):
    def __init__(self, step: str, error: DriverError) -> None:
        self.step = step
        self.error = error
        super().__init__(f"{step}: {error}")


class RunFailed(Exception):
    """An unrecoverable fault: the arms were stopped; the run ends as failed (resumable)."""


def image_stats(rgb: np.ndarray) -> float:
    """Mean grey level of a frame: what the validity rules call black or saturated."""
    return float(rgb.mean())


class FaultPolicyMixin:
    """CycleEngine's driver calls under the fault policy, and its reconnects."""

    def _call(self, step: str, fn: Callable[[], Any]) -> Any:
        """Run a driver call; retry recoverable faults and timeouts up to `step_retries` times. A lost link
        (CONNECTION_LOST, or a device that says it is not connected) is reconnected first (`_reconnect`), and the
        call is then tried again; that try counts as one of the step's retries."""
        attempts = self.p.faults.step_retries + 1
        no_retry = set(self.p.faults.no_retry)
        for attempt in range(1, attempts + 1):
            self._check_stop()
            retry = attempt < attempts
            try:
                return fn()
            except LimitViolation:
                raise
            except NotConnected as e:
                self._reconnect(step, e, "NOT_CONNECTED", retry)
                last: DriverError = e
            except DeviceFault as e:
                if e.code == "CONNECTION_LOST":
                    self._reconnect(step, e, e.code, retry)
                elif not e.recoverable:
                    raise RunFailed(f"{step}: {e}") from e
                else:
                    retry = retry and e.code not in no_retry
                    self._event(EventKind.FAULT, {"step": step, "code": e.code, "message": str(e), "attempt": attempt,
                                          "retry": retry})
                last = e
                if not retry:
                    break
            except DriverTimeout as e:
                self._event(EventKind.FAULT, {"step": step, "code": "TIMEOUT", "message": str(e), "attempt": attempt,
                                      "retry": retry})
                last = e
        raise StepFailed(step, last)

    # --- lost links --------------------------------------------------------------------------------------------
    def _device_key(self, error: DriverError) -> str | None:
        for key, dev in self.rig.devices.items():
            if error.device in (key, getattr(dev, "name", None)):
                return key
        return None

    def _reconnect(self, step: str, error: DriverError, code: str, retry: bool) -> None:
        """Close the lost device, reopen it with growing waits, make its state safe again; or fail the run.

        Closing first matters on real links: KST's `end` if it can still be sent (a cabinet whose client vanished
        serves nobody until restarted), the logger's scan stopped, the capture released. The waits are host time
        (a USB device re-enumerates, a TCP peer restarts, in real seconds); a hard stop ends them at once."""
        cfg = self.p.faults.reconnect
        key = self._device_key(error)
        self._event(EventKind.LINK_LOST, {"device": key or error.device, "step": step, "code": code, "message": str(error)})
        if key is None or key not in cfg.devices or cfg.attempts == 0:
            raise RunFailed(f"{step}: {error} (reconnecting {key or error.device!r} is not enabled: "
                            f"faults.reconnect)") from error
        dev = self.rig.devices[key]
        down = time.monotonic()
        wait = cfg.first_wait_s
        for k in range(1, cfg.attempts + 1):
            try:
                dev.disconnect()
            except Exception:  # noqa: BLE001 - closing a dead link may fail; the reconnect says whether it matters
                pass
            if self.flags.hard.wait(wait):
                raise HardStop()
            try:
                dev.connect(self.p.faults.call_timeout_s)
                checks = self._make_safe(key, dev)
            except (DriverError, OSError) as e:
                code = getattr(e, "code", "TIMEOUT" if isinstance(e, DriverTimeout) else type(e).__name__)
                self._event(EventKind.RECONNECT_ATTEMPT, {"device": key, "attempt": k, "waited_s": wait, "ok": False,
                                                  "code": code, "error": str(e)})
                wait = min(wait * cfg.factor, cfg.max_wait_s)
                continue
            self.reconnections[key] = self.reconnections.get(key, 0) + 1
            self.link_flags.add(InvalidReason.RECONNECTED.at(key))
            self._event(EventKind.RECONNECTED, {"device": key, "step": step, "attempts": k,
                                        "down_s": round(time.monotonic() - down, 3), "retry": retry, **checks})
            return
        self._event(EventKind.RECONNECT_FAILED, {"device": key, "step": step, "attempts": cfg.attempts})
        raise RunFailed(f"{step}: {key} lost and not reconnected after {cfg.attempts} tries: {error}") from error

    def _make_safe(self, key: str, dev: Any) -> dict:
        """After a reconnect, before anything else is asked of the device: an arm's joints are read back and
        compared with where its last motion started and ended; the logger's scan is restarted and the fill ends
        (its zero is re-taken at the next tare); the camera's first frames are dropped."""
        cfg = self.p.faults.reconnect
        timeout = self.p.faults.call_timeout_s
        if key in ("dump_arm", "camera_arm"):
            q = np.asarray(dev.joint_positions(timeout_s=timeout), dtype=float)
            start, target = self.arm_motion.get(key.removesuffix("_arm"), (None, None))
            if start is None:
                return {"joints": q.tolist(), "at": "unknown"}
            dev_start, dev_target = (float(np.max(np.abs(q - x))) for x in (start, target))
            at = ("target" if dev_target <= cfg.joint_tolerance_rad else
                  "start" if dev_start <= cfg.joint_tolerance_rad else "elsewhere")
            return {"joints": q.tolist(), "at": at, "from_start_rad": dev_start, "from_target_rad": dev_target}
        if key == "logger":
            self.rate_hz = dev.start_scan(self.p.logger.rate_hz) or self.rate_hz
            self.end_fill = True
            return {"scan_rate_hz": self.rate_hz, "fill_ends": True}
        if key == "camera":
            for _ in range(cfg.camera_warmup_frames):
                frame = dev.capture(timeout_s=timeout)
                if image_stats(frame.rgb) < self.p.validity.image_black_max_mean:
                    self._event(EventKind.FAULT, {"step": "reconnect", "code": "BLACK_FRAME", "retry": False,
                                          "message": "a warm-up frame after the reconnect was black (dropped)"})
            return {"dropped_frames": cfg.camera_warmup_frames}
        return {}


__all__ = ["FaultPolicyMixin", "HardStop", "RunFailed", "StepFailed", "image_stats"]
