"""Measurement processing of paper section 3.2: filtering, stable windows, tare and zero drift, mass and CoG.

All functions work on blocks of logger samples (`drivers.types.LoadSamples`): time in s, calibrated kg per cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

# scipy.signal and scipy.ndimage are imported where they are used: together they cost ~1.5 s to import, which every
# process importing this module for its CoG or positions (the run's writer, `collect --dry-run`) would pay.


@dataclass(frozen=True)
class StableReading:
    """The mean of a stable window: per-cell kg (tared when a zero was given), its spread and where it lies."""

    cells_kg: np.ndarray
    total_std_kg: float
    t_start: float
    t_end: float
    n: int

    @property
    def total_kg(self) -> float:
        return float(self.cells_kg.sum())


@lru_cache(maxsize=16)
def _butter_sos(rate_hz: float, cutoff_hz: float) -> np.ndarray:
    from scipy.signal import butter

    return butter(4, cutoff_hz, btype="low", fs=rate_hz, output="sos")


def lowpass(kg: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase 4th-order Butterworth low-pass along time, on each column (offline: the whole window is known);
    unfiltered below 30 samples. The design is cached: designing costs more than filtering a 0.3 s window, and an
    audit filters two windows per cycle (all of a batch's windows as the columns of one call)."""
    if len(kg) < 30 or cutoff_hz >= rate_hz / 2:
        return kg
    from scipy.signal import sosfiltfilt

    return sosfiltfilt(_butter_sos(rate_hz, cutoff_hz), kg, axis=0)


def find_stable(time_s: np.ndarray, kg: np.ndarray, *, window_s: float, band_kg: float, rate_hz: float,
                cutoff_hz: float, last: bool = True, zero: np.ndarray | None = None,
                t_min: float | None = None, t_max: float | None = None) -> StableReading | None:
    """The last (or first) window of `window_s` in which the filtered total stays within ±band_kg/2 of its centre.

    Stability is judged on the total of the four cells (what the box weighs); the reading is the per-cell mean of
    the unfiltered samples in that window, so filtering never biases the value. Returns None when no window is
    stable.
    """
    sel = np.ones(len(time_s), dtype=bool)
    if t_min is not None:
        sel &= time_s >= t_min
    if t_max is not None:
        sel &= time_s <= t_max
    t, x = time_s[sel], kg[sel]
    n = int(round(window_s * rate_hz))
    if n < 2 or len(t) < n:
        return None
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    total = lowpass(x.sum(axis=1), rate_hz, cutoff_hz)
    # Range of every window of n samples, via running max/min centred at i + n//2.
    hi = maximum_filter1d(total, n, mode="nearest")
    lo = minimum_filter1d(total, n, mode="nearest")
    half = n // 2
    spans = (hi - lo)[half:len(total) - (n - half) + 1]
    ok = np.flatnonzero(spans <= band_kg)
    if ok.size == 0:
        return None
    start = int(ok[-1] if last else ok[0])
    w = x[start:start + n]
    cells = w.mean(axis=0)
    if zero is not None:
        cells = cells - zero
    return StableReading(cells, float(w.sum(axis=1).std()), float(t[start]), float(t[start + n - 1]), n)


#: Below this box mass (kg) the CoG is undefined: the empty box, whose cells read noise around zero.
MIN_COG_MASS_KG = 0.02


def cog_xy(cells_kg: np.ndarray, length_m: float, width_m: float, min_mass_kg: float = MIN_COG_MASS_KG
           ) -> list[float] | None:
    """Centre of gravity on the box floor from the four tared cells (cells counter-clockwise from O):
    x = L (m2 + m3) / M, y = W (m3 + m4) / M. None when the box holds too little to say."""
    m1, m2, m3, m4 = (float(v) for v in cells_kg)
    total = m1 + m2 + m3 + m4
    if total < min_mass_kg:
        return None
    return [length_m * (m2 + m3) / total, width_m * (m3 + m4) / total]


def realised_positions(records: list[dict]) -> dict[int, dict]:
    """Paper Eq. 2: the realised dump position of position i is the mean CoG after the first dump of each fill at i.

    Only valid first dumps count. Returns {position_id: {"xy_m": [X, Y], "std_m": [sx, sy], "n": N}}.
    """
    by_pos: dict[int, list[list[float]]] = {}
    for r in records:
        if r.get("dump_index") == 1 and r.get("valid") and r.get("cog_after_m") is not None:
            by_pos.setdefault(int(r["position_id"]), []).append(r["cog_after_m"])
    out = {}
    for pos, pts in sorted(by_pos.items()):
        a = np.asarray(pts)
        out[pos] = {"xy_m": a.mean(axis=0).tolist(), "std_m": a.std(axis=0).tolist(), "n": len(a)}
    return out


def stuck_channels(volts: np.ndarray, min_run: int = 50) -> list[int]:
    """Cells (1-based) whose channel repeats exactly one value for `min_run` samples in a row. With about 1.4 LSB
    of noise a live channel essentially never does (p ≈ 0.3^50)."""
    if len(volts) < min_run:
        return []
    same = np.diff(volts, axis=0) == 0
    out = []
    for ch in range(volts.shape[1]):
        runs = np.diff(np.flatnonzero(np.diff(np.r_[0, same[:, ch].astype(np.int8), 0])))[::2]
        if runs.size and runs.max() + 1 >= min_run:
            out.append(ch + 1)
    return out
