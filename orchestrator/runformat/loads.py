"""A cycle's load samples as a run stores them, and the reader that gives back time, volts, kg and overload.

Format version 2 (`loads.npz`, compressed) stores what the logger gave, once: the ADC codes with the scale that
turns them into volts and the calibration that turns volts into kg, and a time base of the pacer's actual rate plus
the start time of each run of evenly spaced samples (a new run after a gap or an overrun). Volts and kg are derived
on reading and equal, to the last bit, the float64 values the engine worked with. A logger that gives no codes has
its volts stored as float32 instead; samples whose times are not on a pacer grid keep their times. Format version 1
(`time_s`, `volts`, `kg`, `overload` as saved) reads through the same function.
Every key is described in docs/run-format.md; `encode` checks its own output decodes to the samples it was given.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from drivers.types import Calibration, LoadSamples
from orchestrator.runformat.names import CYCLES, LOADS

# A segment boundary: consecutive samples further apart than 1/rate by more than this fraction of a period.
GRID_TOL = 1e-6
# Encoded times are t0 + i / rate: they match the logger's own to about 1e-12 s (a sample is 1e-3 s apart).
TIME_TOL_S = 1e-9
# Deflate level of loads.npz: level 1 is 3.5x faster than np.savez_compressed's 6 for an 8 % larger file (a real
# simulated cycle: 50.9 kB in 4.2 ms against 46.9 kB in 13-15 ms of CPU).
DEFLATE_LEVEL = 1


class CycleLoads(NamedTuple):
    """A cycle's samples: `time_s` (n,) on the logger clock, `volts`, `kg` (calibrated, not tared) and `overload`
    (n, 4)."""

    time_s: np.ndarray
    volts: np.ndarray
    kg: np.ndarray
    overload: np.ndarray


def _segments(t: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(first index, start time) of each evenly spaced run of `t` at `rate_hz`, or None if `t` is not on that
    grid within TIME_TOL_S."""
    dt = 1.0 / rate_hz
    if len(t) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    breaks = np.flatnonzero(np.abs(np.diff(t) - dt) > GRID_TOL * dt) + 1
    start = np.r_[0, breaks].astype(np.int64)
    if len(start) > max(8, len(t) // 8):
        return None
    t0 = t[start]
    if np.abs(segment_times(start, t0, rate_hz, len(t)) - t).max() > TIME_TOL_S:
        return None
    return start, t0


def segment_times(start: np.ndarray, t0: np.ndarray, rate_hz: float, n: int) -> np.ndarray:
    """Sample i of the segment that begins at index start[s] is taken at t0[s] + (i − start[s]) / rate_hz."""
    seg = np.searchsorted(start, np.arange(n), side="right") - 1
    return t0[seg] + (np.arange(n) - start[seg]) / rate_hz


def encode(blocks: list[LoadSamples], rate_hz: float | None, calibration: Calibration) -> dict[str, np.ndarray]:
    """The format-2 arrays of one cycle's samples (what `RunLayout.commit_cycle` saves compressed).

    Codes and the time base are kept only where they give back exactly what was measured (volts and kg bit for
    bit, times within TIME_TOL_S); anything else is stored as it came, so nothing is lost by the encoding.
    """
    s = LoadSamples.concat(blocks)
    n = len(s)
    channels = s.volts.shape[1] if s.volts.ndim == 2 else 4
    out: dict[str, np.ndarray] = {}
    seg = _segments(s.time_s, rate_hz) if rate_hz else None
    if seg is None:
        out["time_s"] = np.asarray(s.time_s, dtype=np.float64)
    else:
        out["rate_hz"] = np.float64(rate_hz)
        out["segment_start"], out["segment_t0_s"] = seg
    zero = np.asarray(calibration.zero_v, dtype=np.float64)
    span = np.asarray(calibration.span_kg_per_v, dtype=np.float64)
    out["zero_v"], out["span_kg_per_v"] = zero, span
    adc = s.adc
    volts_exact = adc is not None and len(adc.codes) == n and np.array_equal(adc.to_volts(), s.volts)
    if volts_exact:
        codes = np.asarray(adc.codes)
        lo, hi = (int(codes.min()), int(codes.max())) if n else (0, 0)
        dtype = np.uint16 if lo >= 0 and hi <= 0xFFFF else np.int16 if -0x8000 <= lo and hi < 0x8000 else np.int32
        # Column-major: each channel's codes are contiguous, which deflate compresses better.
        out["codes"] = np.asfortranarray(codes.astype(dtype))
        out["code_zero"] = np.asarray(adc.zero, dtype=np.float64)
        out["volts_per_code"] = np.asarray(adc.volts_per_code, dtype=np.float64)
        volts = adc.to_volts()
    else:
        out["volts"] = np.asfortranarray(np.asarray(s.volts, dtype=np.float32).reshape(n, channels))
        volts = out["volts"].astype(np.float64)
    if not (volts_exact and np.array_equal((volts - zero) * span, s.kg)):
        out["kg"] = np.asfortranarray(np.asarray(s.kg, dtype=np.float32).reshape(n, channels))
    out["overload"] = np.asfortranarray(np.asarray(s.overload, dtype=bool).reshape(n, channels))
    return out


def to_npz(arrays: Mapping[str, np.ndarray]) -> bytes:
    """The bytes of a compressed .npz of `arrays`, as np.load reads them (one deflated `<key>.npy` member each).

    The engine calls this in the worker, so the compression runs in parallel across rigs and the writer gets ~50 kB
    a cycle instead of the arrays; `RunLayout.commit_cycle` writes and hashes the bytes as they are."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=DEFLATE_LEVEL) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    return buf.getvalue()


def from_npz(data: bytes) -> dict[str, np.ndarray]:
    """The arrays of an .npz held in memory."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def decode(z: Mapping[str, np.ndarray]) -> CycleLoads:
    """Time, volts, kg and overload from the arrays of a `loads.npz` of either format version.

    Format 1 holds them as saved. Format 2 (it always has `zero_v`) derives them: raises KeyError naming a missing
    array, ValueError for arrays that do not fit together."""
    if "zero_v" not in z:
        t, kg = z["time_s"], z["kg"]
        volts = z["volts"] if "volts" in z else np.full(kg.shape, np.nan, dtype=np.float32)
        over = z["overload"] if "overload" in z else np.zeros(kg.shape, dtype=bool)
        return CycleLoads(t, volts, kg, over)
    over = np.asarray(z["overload"])
    n = len(over)
    if "codes" in z:
        codes = np.asarray(z["codes"])
        if codes.shape != over.shape:
            raise ValueError(f"codes {codes.shape} and overload {over.shape} differ in shape")
        volts = (codes.astype(np.float64) - np.asarray(z["code_zero"])) * np.asarray(z["volts_per_code"])
    else:
        volts = np.asarray(z["volts"])
    if "kg" in z:
        kg = np.asarray(z["kg"])
    else:
        kg = (volts - np.asarray(z["zero_v"])) * np.asarray(z["span_kg_per_v"])
    if "time_s" in z:
        t = np.asarray(z["time_s"])
    else:
        start, t0, rate = np.asarray(z["segment_start"]), np.asarray(z["segment_t0_s"]), float(z["rate_hz"])
        if n and (len(start) == 0 or start[0] != 0 or np.any(np.diff(start) <= 0) or start[-1] >= n
                  or len(t0) != len(start) or not rate > 0):
            raise ValueError(f"segment_start {start.tolist()[:8]} does not index {n} samples")
        t = segment_times(start, t0, rate, n) if n else np.zeros(0)
    if volts.shape != over.shape or kg.shape != over.shape or t.shape != (n,):
        raise ValueError(f"arrays of inconsistent shape: time {t.shape}, volts {volts.shape}, kg {kg.shape}, "
                         f"overload {over.shape}")
    return CycleLoads(t, volts, kg, over)


def gaps(z: Mapping[str, np.ndarray]) -> list[dict]:
    """Where a format-2 cycle's samples are not evenly spaced: per segment after the first, the index of its first
    sample, the time it starts and how many sample periods are missing before it (0 or negative: the scan
    restarted, as after an overrun, and its clock is not the old one's continuation). Empty for format 1."""
    if "segment_start" not in z:
        return []
    start, t0, rate = np.asarray(z["segment_start"]), np.asarray(z["segment_t0_s"]), float(z["rate_hz"])
    out = []
    for s in range(1, len(start)):
        expected = t0[s - 1] + (start[s] - start[s - 1]) / rate
        out.append({"index": int(start[s]), "t0_s": float(t0[s]),
                    "missing_periods": float(round((t0[s] - expected) * rate, 3))})
    return out


def read_cycle_loads(run: str | Path, cycle_id: str) -> CycleLoads:
    """The kg and volts traces of one committed cycle of a run directory (format 1 or 2):
    `time_s, volts, kg, overload = read_cycle_loads("runs/<run-id>", "c0123456789ab")`."""
    with np.load(Path(run) / CYCLES / cycle_id / LOADS, allow_pickle=False) as z:
        return decode({k: z[k] for k in z.files})
