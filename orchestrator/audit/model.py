"""The audit's data model: what one audit found and measured (`RunAudit`), and the sensor model its tolerances come
from.

Tolerances come from the sensors, not from taste: one stable reading of the box is uncertain by the standard error
of its window mean (measured from the raw samples), the stability band it was accepted within (a uniform spread of
±band/2), and the cells' repeatability (Table 2: ±0.03 % F.S. as 3 σ, per cell); a comparison fails beyond
K = 4 combined standard uncertainties.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path


from orchestrator.audit.eventlog import EventScan
from orchestrator.audit.findings import EXIT_CLEAN, EXIT_DEFECTS, EXIT_UNREADABLE, Findings
from orchestrator.audit.scan import CycleScan

K = 4.0  # coverage factor of every sensor-derived tolerance
TABLE2 = {"rated_load_g": 5000.0, "repeatability_fs": 0.0003, "sensitivity_mv_per_v": 2.0,
          "sensitivity_tolerance_mv_per_v": 0.05, "amplifier_gain_tolerance": 0.001}


@dataclass(frozen=True)
class SensorModel:
    """Uncertainty of one stable box reading, from the rig's load-cell spec (paper Table 2 where the rig is silent)."""

    repeat_sigma_cell_kg: float  # repeatability as one standard deviation, per cell
    gain_bound: float  # worst relative span error of a cell (sensitivity tolerance + amplifier gain tolerance)
    band_kg: float  # stability band a reading was accepted within

    @classmethod
    def from_manifest(cls, rig: dict, band_kg: float) -> "SensorModel":
        cells = rig.get("loadcells") if isinstance(rig.get("loadcells"), dict) else {}
        spec = {k: float(cells.get(k, v)) for k, v in TABLE2.items()}
        sigma = spec["repeatability_fs"] * spec["rated_load_g"] / 1e3 / 3.0
        gain = spec["sensitivity_tolerance_mv_per_v"] / spec["sensitivity_mv_per_v"] + spec["amplifier_gain_tolerance"]
        return cls(sigma, gain, band_kg)

    def reading_u(self, se_kg: float | None) -> float:
        """Standard uncertainty (kg) of the total of one stable reading whose window mean has standard error se."""
        se = se_kg or 0.0
        return math.sqrt(se ** 2 + (self.band_kg / (2 * math.sqrt(3))) ** 2 + 4 * self.repeat_sigma_cell_kg ** 2)


@dataclass
class RunAudit:
    """Everything one audit found and measured; `exit_code` is 0 clean, 1 defects, 2 unreadable."""

    root: Path
    findings: Findings = field(default_factory=Findings)
    unreadable: str | None = None
    manifest: dict | None = None
    events: EventScan | None = None
    scans: list[CycleScan] = field(default_factory=list)
    records: list[dict] = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    series: dict = field(default_factory=dict)  # per-cycle arrays the report plots (kept out of --json)
    fills: list[dict] = field(default_factory=list)
    protocol: object | None = None
    box: tuple[float, float] | None = None
    sensor: SensorModel | None = None
    crashed: bool = False
    open_cycles: list[tuple[str, int]] = field(default_factory=list)  # (cycle id, line of its cycle_start)
    impostors: dict[str, str] = field(default_factory=dict)  # directory name → the cycle id it duplicates
    quarantined: dict = field(default_factory=dict)
    repairs: list[str] = field(default_factory=list)

    @property
    def run_id(self) -> str | None:
        return None if self.manifest is None else self.manifest.get("run_id")

    @property
    def exit_code(self) -> int:
        if self.unreadable is not None:
            return EXIT_UNREADABLE
        return EXIT_DEFECTS if self.findings.counts()["defect"] else EXIT_CLEAN


