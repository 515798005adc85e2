"""Run-level checks: the manifest, the cycles against each other, the protocol, the index, the log and the stop.

`audit_run` reads a run through `orchestrator.runformat.layout`, scans every cycle directory (`scan.py`), then checks what
only the whole run can show: ids and indices, fills and their mass balance, zero drift, outliers, the simulator's
truth, `cycles.parquet` against the records, `events.jsonl` against the cycle directories, every cycle's files
against the hashes its commit event recorded (`content.py`), and the status.

Tolerances come from the sensors, not from taste: one stable reading of the box is uncertain by the standard error
of its window mean (measured from the raw samples), the stability band it was accepted within (a uniform spread of
±band/2), and the cells' repeatability (Table 2: ±0.03 % F.S. as 3 σ, per cell); a comparison fails beyond
K = 4 combined standard uncertainties.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import threading
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from orchestrator.audit.content import check_content, check_expect, committed_hashes
from orchestrator.audit.eventlog import EventScan, check_log_end, scan_events
from orchestrator.audit.findings import (EXIT_CLEAN, EXIT_DEFECTS, EXIT_UNREADABLE, Findings, Unreadable, kg, m,
                                         short)
from orchestrator.audit.scan import CycleRules, CycleScan, scan_batch, scan_many
from orchestrator.runformat.index import index_rows, row_for
from orchestrator.runformat.layout import CYCLE_RECORD, CYCLES, EVENTS, INDEX, MANIFEST, READ_VERSIONS, RunLayout
from orchestrator.runformat.schema import EventKind, Manifest, RunStatus, field_errors
from orchestrator.runformat.validity import ValidityRules

K = 4.0  # coverage factor of every sensor-derived tolerance
STATUSES = tuple(RunStatus)
DEFAULT_DECODE_CYCLES = 100  # cycles whose images are fully decoded by default (evenly spread); all with --all-images
PARALLEL_MIN_CYCLES = 1500  # below this, worker processes cost more than they save
SERIAL_BATCH = 256  # cycles scanned together (their stability windows filtered in one call)
OUTLIER_IQR = 3.0  # Tukey's far-out fences for bucket masses and first-dump CoGs
MAX_PER_CHECK = 200  # findings kept per check and severity; the rest are counted in one summary finding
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


# --- manifest ----------------------------------------------------------------------------------------------------
def read_manifest(lay: RunLayout) -> dict:
    """The manifest, or Unreadable (exit 2) when there is none, it is not JSON, or its format is not version 1."""
    if not lay.root.exists():
        raise Unreadable(f"{lay.root}: no such run directory")
    if not lay.root.is_dir():
        raise Unreadable(f"{lay.root}: not a directory")
    try:
        text = lay.manifest.read_text()
    except FileNotFoundError as e:
        raise Unreadable(f"{lay.root}: no {MANIFEST}, this is not a run directory") from e
    except (OSError, UnicodeDecodeError) as e:
        raise Unreadable(f"{lay.manifest}: cannot be read ({e})") from e
    try:
        man = json.loads(text)
    except ValueError as e:
        raise Unreadable(f"{lay.manifest}: not valid JSON ({e})") from e
    if not isinstance(man, dict):
        raise Unreadable(f"{lay.manifest}: not a JSON object")
    if man.get("format_version") not in READ_VERSIONS:
        raise Unreadable(f"{lay.manifest}: format_version {man.get('format_version')!r}; this audit reads format "
                         f"versions {', '.join(map(str, READ_VERSIONS))}")
    return man


def check_manifest(a: RunAudit, lay: RunLayout) -> None:
    from pydantic import ValidationError

    from protocols.schema import Protocol

    man, f = a.manifest, a.findings
    for key, what, found in field_errors(Manifest, man):
        if found == "the key missing":
            f.defect("manifest.schema", MANIFEST, f"key {key!r} missing", what, "no such key")
        else:
            f.defect("manifest.schema", MANIFEST, f"{key}: not as the manifest schema says", what, short(found))
    if isinstance(man.get("run_id"), str) and man["run_id"] != lay.root.name:
        f.warning("manifest.run_id", MANIFEST, "run_id differs from the run directory's name (renamed or copied?)",
                  lay.root.name, man["run_id"])
    try:
        a.protocol = Protocol.model_validate(man.get("protocol") if isinstance(man.get("protocol"), dict) else {})
    except ValidationError as e:
        for err in e.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            f.defect("manifest.protocol", MANIFEST, f"protocol.{loc}: {err['msg']}", None, short(err.get("input")))
        a.protocol = Protocol()
        f.info("manifest.protocol", MANIFEST, "the protocol does not validate; checks use the paper's defaults")
    rig = man.get("rig") if isinstance(man.get("rig"), dict) else {}
    box = ((rig.get("description") or {}).get("box") or {}) if isinstance(rig.get("description"), dict) else {}
    L, W = box.get("length_m"), box.get("width_m")
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in (L, W)):
        a.box = (float(L), float(W))
    else:
        f.defect("manifest.rig", MANIFEST, "rig.description.box needs length_m and width_m (the CoG needs them)",
                 "positive numbers in m", f"length_m {L!r}, width_m {W!r}")
        f.info("manifest.rig", MANIFEST, "without the box size, CoG checks and statistics are skipped")
    a.sensor = SensorModel.from_manifest(rig, a.protocol.stability.band_kg)
    pts = man.get("commanded_positions_xy_m")
    if isinstance(pts, list):
        bad = [i + 1 for i, p in enumerate(pts) if not (isinstance(p, list) and len(p) == 2
                                                        and all(isinstance(x, (int, float)) for x in p))]
        if bad:
            f.defect("manifest.schema", MANIFEST, f"commanded_positions_xy_m: positions {bad} are not [x, y]")
        if len(pts) < a.protocol.positions.count:
            f.defect("manifest.schema", MANIFEST, "commanded_positions_xy_m has fewer points than the protocol's "
                     "positions", f"{a.protocol.positions.count} points", f"{len(pts)} points")


def rules_for(a: RunAudit) -> CycleRules:
    p = a.protocol
    L, W = a.box if a.box else (None, None)
    return CycleRules(ValidityRules.of(p, L, W), p.stability.window_s, p.stability.band_kg,
                      p.stability.filter_cutoff_hz)


# --- quarantine ----------------------------------------------------------------------------------------------
def read_quarantine(a: RunAudit, lay: RunLayout) -> None:
    """What was quarantined (folder and log): gaps of index and dump_index they explain are not defects."""
    q = {"indices": set(), "dumps": set(), "ids": set(), "entries": 0}
    if lay.quarantine.is_dir():
        for d in sorted(lay.quarantine.iterdir()):
            if not d.is_dir():
                continue
            q["entries"] += 1
            try:
                rec = json.loads((d / CYCLE_RECORD).read_text())
            except (OSError, ValueError):
                continue
            if isinstance(rec, dict):
                _note_quarantined(q, rec.get("cycle_id"), rec.get("index"), rec.get("fill_id"), rec.get("dump_index"))
    for e in a.events.events if a.events else []:
        if e.get("kind") == EventKind.QUARANTINED:
            d = e.get("data") if isinstance(e.get("data"), dict) else {}
            _note_quarantined(q, e.get("cycle"), d.get("index"), d.get("fill_id"), d.get("dump_index"))
    a.quarantined = q


def _note_quarantined(q: dict, cid, index, fill_id, dump) -> None:
    if isinstance(cid, str):
        q["ids"].add(cid)
    if isinstance(index, int):
        q["indices"].add(index)
    if isinstance(fill_id, str) and isinstance(dump, int):
        q["dumps"].add((fill_id, dump))


# --- ids and indices ---------------------------------------------------------------------------------------------
def check_identity(a: RunAudit) -> None:
    f = a.findings
    by_id: dict[str, list[str]] = defaultdict(list)
    by_index: dict[int, list[str]] = defaultdict(list)
    for s in a.scans:
        rec = s.record or {}
        cid = rec.get("cycle_id")
        if isinstance(cid, str):
            by_id[cid].append(s.name)
            if cid != s.name:
                f.defect("cycles.id", f"{CYCLES}/{s.name}/{CYCLE_RECORD}", "cycle_id differs from the directory's "
                         "name", repr(s.name), repr(cid), cycle=cid)
        idx = rec.get("index")
        if isinstance(idx, int) and not isinstance(idx, bool):
            by_index[idx].append(s.name)
    for cid, names in sorted(by_id.items()):
        if len(names) < 2:
            continue
        owner = cid if cid in names else names[0]
        for name in names:
            if name != owner:
                f.defect("cycles.id", f"{CYCLES}/{name}/{CYCLE_RECORD}", f"duplicate cycle id {cid!r}: it is also "
                         f"the id of {CYCLES}/{owner} (ids are never reused)", "a unique id", repr(cid), cycle=cid)
                a.impostors[name] = cid
    for idx, names in sorted(by_index.items()):
        names = sorted(names, key=lambda nm: (nm in a.impostors, nm))  # blame the copy, not the original
        for name in names[1:]:
            f.defect("cycles.index", f"{CYCLES}/{name}/{CYCLE_RECORD}", f"index {idx} is also the index of "
                     f"{CYCLES}/{names[0]} (indices are unique)", "a unique index", idx, cycle=name)
    if by_index:
        missing = sorted(set(range(max(by_index) + 1)) - set(by_index) - a.quarantined["indices"])
        if missing:
            f.defect("cycles.index", f"{CYCLES}/", "cycle indices have gaps not explained by quarantine/",
                     f"0…{max(by_index)} without gaps", "missing " + _list(missing))


def _list(items, n: int = 10) -> str:
    items = list(items)
    return ", ".join(map(str, items[:n])) + (f" … ({len(items)} in all)" if len(items) > n else "")


# --- protocol, positions, fills --------------------------------------------------------------------------------
def check_protocol(a: RunAudit) -> None:
    f, p, man = a.findings, a.protocol, a.manifest
    pts = man.get("commanded_positions_xy_m") if isinstance(man.get("commanded_positions_xy_m"), list) else []
    count = Counter()
    for r in a.records:
        where = f"{CYCLES}/{r['cycle_id']}/{CYCLE_RECORD}"
        pid = r["position_id"]
        count[pid] += 1
        if pid > p.positions.count:
            f.defect("cycles.protocol", where, "position_id outside the protocol's positions",
                     f"1…{p.positions.count}", pid, cycle=r["cycle_id"])
        elif pid <= len(pts) and isinstance(pts[pid - 1], list) and len(pts[pid - 1]) == 2:
            want = pts[pid - 1]
            if max(abs(x - y) for x, y in zip(want, r["commanded_xy_m"])) > 1e-9:
                f.defect("cycles.protocol", where, f"commanded_xy_m is not position {pid}'s commanded point in "
                         f"{MANIFEST}", short(want), short(r["commanded_xy_m"]), cycle=r["cycle_id"])
    for pid, n in sorted(count.items()):
        if n > p.positions.cycles_per_position:
            f.defect("cycles.protocol", f"position {pid}", "more cycles than the protocol asks for",
                     f"≤ {p.positions.cycles_per_position} (positions.cycles_per_position)", n)


def loads_trusted(r: dict) -> bool:
    """Whether a cycle's load readings can be held to the mass balance: valid, or invalid only for its images.
    Invalid for a sensor reason (stuck channel, overrun, overload, unstable, failed step, ...) means the engine
    already distrusts the readings, so the balance is not judged across them."""
    return r["valid"] or all(x.startswith("image_") for x in r["invalid_reasons"])


def _fill_groups(records: list[dict]) -> dict[str, list[dict]]:
    fills: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        fills[r["fill_id"]].append(r)
    for cs in fills.values():
        cs.sort(key=lambda r: (r["dump_index"], r["index"]))
    return dict(sorted(fills.items(), key=lambda kv: kv[1][0]["index"]))


def check_fills(a: RunAudit) -> None:
    """Each fill: one position (per_fill), one session/worker/round, one tare; dumps 1, 2, ... in commit order;
    an empty box at the start; and its mass balance: Σ bucket masses = the final box mass (telescoping over the
    readings between dumps, where nothing should change)."""
    f, p, sensor = a.findings, a.protocol, a.sensor
    se = {s.record["cycle_id"]: s.window_se_kg for s in a.scans if s.schema_ok}

    def u(r: dict, phase: str) -> float:
        return sensor.reading_u(se.get(r["cycle_id"], {}).get(phase))

    for fid, cs in _fill_groups(a.records).items():
        where = f"fill {fid}"
        summary = {"fill_id": fid, "position_id": cs[0]["position_id"], "n": len(cs), "checked": False}
        a.fills.append(summary)
        positions = sorted({r["position_id"] for r in cs})
        if len(positions) > 1 and p.positions.schedule == "per_fill":
            f.defect("cycles.fills", where, "dumps at several positions, but the schedule is per_fill (one "
                     "position per fill)", "one position", f"positions {positions}")
        for key in ("session", "worker", "round"):
            vals = {json.dumps(r.get(key)) for r in cs}
            if len(vals) > 1:
                f.defect("cycles.fills", where, f"its cycles disagree on {key} (a fill is one rig's, in one "
                         "session)", f"one {key}", f"{key}s {sorted(vals)}")
        zeros = {tuple(r["zero_kg"]) for r in cs if r.get("zero_kg") is not None}
        if len(zeros) > 1:
            f.defect("cycles.fills", where, "its cycles carry different zero lines (one tare per fill)",
                     "one zero_kg", f"{len(zeros)} different")
        dumps = [r["dump_index"] for r in cs]
        for d, n in Counter(dumps).items():
            if n > 1:
                ids = [r["cycle_id"] for r in cs if r["dump_index"] == d]
                f.defect("cycles.fills", where, f"dump_index {d} is used by {n} cycles: {', '.join(ids)}",
                         "unique dump indices", n)
        missing = [d for d in range(1, max(dumps) + 1) if d not in dumps]
        unexplained = [d for d in missing if (fid, d) not in a.quarantined["dumps"]]
        if unexplained:
            f.defect("cycles.fills", where, "dump_index has gaps not explained by quarantine/",
                     f"1…{max(dumps)}", "missing " + _list(unexplained))
        idx = [r["index"] for r in cs]
        if idx != sorted(idx):
            f.defect("cycles.fills", where, "dumps were committed out of order (dump_index against index)",
                     "index increasing with dump_index", short(list(zip(dumps, idx))))
        first = cs[0] if cs[0]["dump_index"] == 1 else None
        if first is not None and first["box_mass_before_kg"] is not None and loads_trusted(first):
            tol = K * u(first, "before")
            if abs(first["box_mass_before_kg"]) > tol:
                f.defect("mass.tare", f"{CYCLES}/{first['cycle_id']}/{CYCLE_RECORD}", f"fill {fid} does not "
                         "start on a tared empty box (box_mass_before_kg of dump 1)", f"0 ± {kg(tol)}",
                         kg(first["box_mass_before_kg"]), cycle=first["cycle_id"])
        _mass_balance(a, fid, cs, missing, u, summary)


def _mass_balance(a: RunAudit, fid: str, cs: list[dict], missing: list[int], u: Callable, summary: dict) -> None:
    f = a.findings
    var = 0.0
    for x, y in zip(cs, cs[1:]):
        if y["dump_index"] != x["dump_index"] + 1:
            continue
        if x["box_mass_after_kg"] is None or y["box_mass_before_kg"] is None or not (loads_trusted(x)
                                                                                   and loads_trusted(y)):
            continue
        gap = y["box_mass_before_kg"] - x["box_mass_after_kg"]
        g_var = u(x, "after") ** 2 + u(y, "before") ** 2
        var += g_var
        tol = K * math.sqrt(g_var)
        if abs(gap) > tol:
            f.warning("mass.gap", f"fill {fid}", f"the box changed by {gap * 1e3:+.1f} g with no dump, between "
                      f"{x['cycle_id']} (dump {x['dump_index']}, after) and {y['cycle_id']} (dump "
                      f"{y['dump_index']}, before)", f"0 ± {kg(tol)}", kg(gap), cycle=y["cycle_id"])
    unusable = [r for r in cs if r["bucket_mass_kg"] is None or not loads_trusted(r)]
    if missing or unusable or cs[0]["dump_index"] != 1:
        why = (f"dumps {_list(missing)} are not in cycles/" if missing else
               f"{unusable[0]['cycle_id']} (dump {unusable[0]['dump_index']}) has no trusted bucket mass "
               f"({', '.join(unusable[0]['invalid_reasons']) or 'no reading'})" if unusable else "dump 1 is missing")
        f.info("mass.fill", f"fill {fid}", f"mass balance not checked: {why}")
        return
    total = float(sum(r["bucket_mass_kg"] for r in cs))
    final = cs[-1]["box_mass_after_kg"]
    var += u(cs[0], "before") ** 2
    tol = K * math.sqrt(var)
    resid = final - total
    summary.update(checked=True, sum_bucket_kg=total, final_kg=final, residual_kg=resid, tolerance_kg=tol)
    if abs(resid) > tol:
        f.defect("mass.fill", f"fill {fid}", f"Σ bucket_mass_kg of its {len(cs)} cycles is {kg(total)}, but the "
                 f"final box mass ({cs[-1]['cycle_id']}, box_mass_after_kg) is {kg(final)}",
                 f"equal within ± {kg(tol)}", f"a difference of {resid * 1e3:+.1f} g", cycle=cs[-1]["cycle_id"])


def check_zero_drift(a: RunAudit) -> None:
    """The engine flags a fill 'zero_drift' when its zero line moved more than validity.max_zero_drift_kg from the
    previous fill of the same rig (session, worker); a valid cycle in such a fill contradicts that rule."""
    f, limit = a.findings, a.protocol.validity.max_zero_drift_kg
    groups: dict[tuple, list[tuple[str, np.ndarray, list[dict]]]] = defaultdict(list)
    for fid, cs in _fill_groups(a.records).items():
        zero = next((r["zero_kg"] for r in cs if r.get("zero_kg") is not None), None)
        if zero is not None:
            groups[(cs[0].get("session"), cs[0].get("worker"))].append((fid, np.asarray(zero), cs))
    drift = {}
    for (session, worker), fills in groups.items():
        for (fa, za, _), (fb, zb, cs) in zip(fills, fills[1:]):
            d = np.abs(zb - za)
            if d.max() > limit:
                bad = [r["cycle_id"] for r in cs if r["valid"] and "zero_drift" not in r["invalid_reasons"]]
                if bad:
                    f.defect("quality.zero_drift", f"fill {fb}", f"its zero line moved {d.max() * 1e3:.1f} g on "
                             f"cell {int(d.argmax()) + 1} from fill {fa}'s, yet {len(bad)} of its cycles are valid "
                             "without 'zero_drift'", f"≤ {limit * 1e3:.1f} g (validity.max_zero_drift_kg) or flagged",
                             f"{d.max() * 1e3:.1f} g", cycle=bad[0])
        z = np.array([zz for _, zz, _ in fills])
        rng = z.max(axis=0) - z.min(axis=0)
        drift[f"session {session}, worker {worker}"] = {"fills": len(fills), "range_kg": rng.tolist(),
                                                       "zero_kg": z.tolist()}
        for c in np.flatnonzero(rng > limit):
            f.warning("quality.zero_drift", f"cell {c + 1} (session {session}, worker {worker})",
                      f"the zero line wandered {rng[c] * 1e3:.1f} g over {len(fills)} fills",
                      f"≤ {limit * 1e3:.1f} g", f"{rng[c] * 1e3:.1f} g")
    a.stats["zero_drift"] = drift


def _far_out(x: np.ndarray) -> tuple[float, float]:
    """Tukey's far-out fences: Q1 − 3·IQR and Q3 + 3·IQR (about ±4.7 σ for a Normal sample)."""
    q1, q3 = np.percentile(x, [25, 75])
    return float(q1 - OUTLIER_IQR * (q3 - q1)), float(q3 + OUTLIER_IQR * (q3 - q1))


def check_outliers(a: RunAudit) -> None:
    """Bucket masses, and first-dump CoGs of each position (per axis), far outside the bulk (Tukey's far-out
    fences): worth a look, not defects, since the dig is deliberately widely spread (paper sec. 4.2). One warning
    per quantity, naming the most extreme cycles."""
    f = a.findings
    valid = [r for r in a.records if r["valid"] and r["bucket_mass_kg"] is not None]
    if len(valid) >= 10:
        x = np.array([r["bucket_mass_kg"] for r in valid])
        lo, hi = _far_out(x)
        out = sorted((r for r in valid if not lo <= r["bucket_mass_kg"] <= hi),
                     key=lambda r: -abs(r["bucket_mass_kg"] - float(np.median(x))))
        if out:
            f.warning("mass.outlier", f"{len(out)} cycle(s)", "bucket masses outside the far-out fences of the "
                      "valid dumps: " + ", ".join(f"{r['cycle_id']} ({kg(r['bucket_mass_kg'])})" for r in out[:8])
                      + (" …" if len(out) > 8 else ""), f"{kg(lo)} … {kg(hi)}", f"{len(out)} of {len(x)} outside",
                      cycle=out[0]["cycle_id"])
    by_pos: dict[int, list[dict]] = defaultdict(list)
    for r in a.records:
        if r["valid"] and r["dump_index"] == 1 and r["cog_after_m"] is not None:
            by_pos[r["position_id"]].append(r)
    for pid, rs in sorted(by_pos.items()):
        if len(rs) < 10:
            continue
        xy = np.array([r["cog_after_m"] for r in rs])
        (xlo, xhi), (ylo, yhi) = _far_out(xy[:, 0]), _far_out(xy[:, 1])
        d = np.linalg.norm(xy - np.median(xy, axis=0), axis=1)
        beyond = (xy[:, 0] < xlo) | (xy[:, 0] > xhi) | (xy[:, 1] < ylo) | (xy[:, 1] > yhi)
        out = sorted(((r, di) for r, di, b in zip(rs, d, beyond) if b), key=lambda t: -t[1])
        if out:
            f.warning("cog.outlier", f"position {pid}", "first-dump CoGs far from the position's others: "
                      + ", ".join(f"{r['cycle_id']} ({di * 1e3:.0f} mm from the median)" for r, di in out[:8])
                      + (" …" if len(out) > 8 else ""), f"x {m(xlo)} … {m(xhi)}, y {m(ylo)} … {m(yhi)} (far-out "
                      "fences)", f"{len(out)} of {len(rs)} outside", cycle=out[0][0]["cycle_id"])


def check_sim_truth(a: RunAudit) -> None:
    """Simulated runs: the sensors against the simulator's exact truth. A cell's span error is at most
    `gain_bound`, so the box mass may differ from the truth by gain_bound·M plus the reading's uncertainty; the
    CoG by L·gain_bound/2 (first order: x/L = (m2+m3)/M moves by at most g·a(1−a)·2 ≤ g/2) plus noise; the bucket
    mass against the mass that landed (the truth's box increment). The simulator itself must conserve mass:
    what landed ≤ what left the bucket − spill."""
    f, s = a.findings, a.sensor
    se = {sc.record["cycle_id"]: sc.window_se_kg for sc in a.scans if sc.schema_ok}
    errs = {"box_mass_kg": [], "bucket_mass_kg": [], "cog_m": [], "cog_dx_m": [], "cog_dy_m": [], "spill_kg": [],
            "retained_kg": []}
    n_truth = 0
    for fid, cs in _fill_groups(a.records).items():
        prev_truth_box: float | None = 0.0
        spill_sum = 0.0
        contiguous = True
        for k, r in enumerate(cs):
            if r["dump_index"] != k + 1:
                contiguous = False
                prev_truth_box = None
            t = r.get("sim_truth")
            if not isinstance(t, dict):
                prev_truth_box, contiguous = None, False
                continue
            n_truth += 1
            trusted = loads_trusted(r)
            where = f"{CYCLES}/{r['cycle_id']}/{CYCLE_RECORD}"
            tb = t.get("box_mass_after_kg")
            tbucket, spill = t.get("bucket_mass_kg"), t.get("spill_kg")
            u_after = s.reading_u(se.get(r["cycle_id"], {}).get("after"))
            if isinstance(spill, (int, float)):
                spill_sum += spill
                errs["spill_kg"].append(spill)
            else:
                contiguous = False
            ma = r["box_mass_after_kg"]
            if ma is not None and isinstance(tb, (int, float)):
                e = ma - tb
                errs["box_mass_kg"].append(e)
                tol = s.gain_bound * abs(tb) + K * u_after
                if abs(e) > tol and trusted:
                    f.defect("sim.mass", where, "box_mass_after_kg disagrees with sim_truth.box_mass_after_kg beyond "
                             "the sensor error", f"{kg(tb)} ± {kg(tol)}", kg(ma), cycle=r["cycle_id"])
            if isinstance(tb, (int, float)) and prev_truth_box is not None:
                landed = tb - prev_truth_box
                if isinstance(tbucket, (int, float)) and isinstance(spill, (int, float)):
                    if landed > tbucket - spill + 1e-6:
                        f.defect("sim.conservation", where, "the simulator's box gained more than left the bucket "
                                 "minus spill", f"≤ {kg(tbucket - spill)}", kg(landed), cycle=r["cycle_id"])
                    elif r["bucket_mass_kg"] is not None:
                        errs["retained_kg"].append(tbucket - spill - landed)
                b = r["bucket_mass_kg"]
                if b is not None:
                    e = b - landed
                    errs["bucket_mass_kg"].append(e)
                    tol = s.gain_bound * abs(landed) + K * math.hypot(
                        u_after, s.reading_u(se.get(r["cycle_id"], {}).get("before")))
                    if abs(e) > tol and trusted:
                        f.defect("sim.mass", where, "bucket_mass_kg disagrees with the mass that landed in the "
                                 "simulated box (its sim_truth increment) beyond the sensor error",
                                 f"{kg(landed)} ± {kg(tol)}", kg(b), cycle=r["cycle_id"])
            prev_truth_box = tb if isinstance(tb, (int, float)) else None
            total_spill = t.get("spill_total_kg")
            if isinstance(total_spill, (int, float)) and contiguous and \
                    abs(total_spill - spill_sum) > 1e-6 * (1 + len(cs)):
                f.warning("sim.conservation", where, "sim_truth.spill_total_kg is not the sum of the fill's spill_kg",
                          kg(spill_sum), kg(total_spill), cycle=r["cycle_id"])
            c, tc = r["cog_after_m"], t.get("cog_after_m")
            if c is not None and isinstance(tc, list) and len(tc) == 2 and a.box and tb:
                dx, dy = c[0] - tc[0], c[1] - tc[1]
                errs["cog_dx_m"].append(dx)
                errs["cog_dy_m"].append(dy)
                errs["cog_m"].append(math.hypot(dx, dy))
                L, W = a.box
                noise = K * u_after / max(abs(tb), 1e-3)
                for d, size, axis in ((dx, L, "x"), (dy, W, "y")):
                    tol = size * (s.gain_bound / 2 * 1.2 + noise)
                    if abs(d) > tol and trusted:
                        f.defect("sim.cog", where, f"cog_after_m {axis} disagrees with sim_truth.cog_after_m beyond "
                                 "the sensor error", f"{(tc[0] if axis == 'x' else tc[1]):.4f} ± {m(tol)}",
                                 m(c[0] if axis == "x" else c[1]), cycle=r["cycle_id"])
    a.stats["sim"] = None if n_truth == 0 else {"cycles": n_truth, **{k: _summary(v) for k, v in errs.items()}}
    a.series["sim_errors"] = errs


def _summary(v: list[float]) -> dict | None:
    if not v:
        return None
    x = np.asarray(v, dtype=float)
    return {"n": len(x), "mean": float(x.mean()), "sd": float(x.std(ddof=1)) if len(x) > 1 else 0.0,
            "p95_abs": float(np.percentile(np.abs(x), 95)), "max_abs": float(np.abs(x).max())}


# --- the index -----------------------------------------------------------------------------------------------
def _null(v) -> bool:
    if v is None:
        return True
    try:
        return bool(v != v)  # NaN, pd.NA
    except (TypeError, ValueError):
        return False


def _same(x, y) -> bool:
    if _null(x) or _null(y):
        return _null(x) and _null(y)
    if isinstance(x, (bool, np.bool_)) or isinstance(y, (bool, np.bool_)):
        return bool(x) == bool(y) and type(bool(x)) is type(bool(y))
    if isinstance(x, (int, float, np.integer, np.floating)) and isinstance(y, (int, float, np.integer, np.floating)):
        return float(x) == float(y)
    return x == y


def check_index(a: RunAudit, lay: RunLayout) -> None:
    import pandas as pd

    f = a.findings
    version = a.manifest.get("format_version") if isinstance(a.manifest, dict) else None
    expected_rows = index_rows(row_for(r, version) for r in a.records)
    want = {r["cycle_id"]: r for r in expected_rows}
    n_records = len([s for s in a.scans if s.record is not None])
    if not lay.index.exists():
        f.defect("index.missing", INDEX, "missing; it is rebuilt from the records with audit --repair",
                 f"an index of {n_records} cycles", "no file")
        return
    try:
        frame = pd.read_parquet(lay.index)
    except Exception as e:  # pyarrow raises several types for a damaged file; all mean the same here
        size = lay.index.stat().st_size
        f.defect("index.unreadable", INDEX, f"unreadable ({type(e).__name__}: {str(e).splitlines()[0][:120]}); the "
                 "records under cycles/ are intact: rebuild it with audit --repair",
                 f"a Parquet index of {n_records} cycles", f"{size} bytes that do not parse")
        return
    cols = list(dict.fromkeys(c for r in expected_rows for c in r)) or list(row_for({"cycle_id": ""}, version))
    absent = [c for c in cols if c not in frame.columns]
    if absent and len(frame):
        f.defect("index.columns", INDEX, "columns missing", ", ".join(cols), "no " + ", ".join(absent))
    if "cycle_id" not in frame.columns:
        if want:
            f.defect("index.rows", INDEX, "lacks every committed cycle", f"{len(want)} rows", f"{len(frame)} rows")
        return
    ids = frame["cycle_id"].tolist()
    first_row: dict[str, int] = {}
    for row, cid in enumerate(ids):
        if cid in first_row:
            f.defect("index.duplicate", f"{INDEX} row {row}", f"cycle {cid} is indexed twice (first at row "
                     f"{first_row[cid]})", "one row per cycle", "2 rows", cycle=cid)
        else:
            first_row[cid] = row
    lacking = [cid for cid in want if cid not in first_row]
    if lacking:
        f.defect("index.rows", INDEX, f"lacks {len(lacking)} committed cycle(s): {_list(lacking, 5)} (it lags the "
                 "records: rebuild it with audit --repair)", f"{len(want)} rows", f"{len(frame)} rows")
    for cid, row in first_row.items():
        if cid not in want:
            f.defect("index.rows", f"{INDEX} row {row}", f"indexes cycle {cid}, which has no valid record under "
                     "cycles/", "a cycle directory", "none", cycle=str(cid))
    rows = [(row, cid) for cid, row in first_row.items() if cid in want]
    if not rows:
        return
    sub = frame.iloc[[r for r, _ in rows]].reset_index(drop=True)
    exp = pd.DataFrame([want[cid] for _, cid in rows])
    for col in cols:
        if col not in sub.columns:
            continue
        if sub[col].equals(exp[col]):
            continue
        bad = [(rows[i], x, y) for i, (x, y) in enumerate(zip(sub[col].tolist(), exp[col].tolist()))
               if not _same(x, y)]
        for (row, cid), found, expected in bad[:5]:
            f.defect("index.values", f"{INDEX} row {row}", f"{col} of cycle {cid} differs from its cycle.json",
                     short(expected), short(found), cycle=cid)
        if len(bad) > 5:
            f.defect("index.values", INDEX, f"{col} differs from cycle.json in {len(bad) - 5} more rows")


# --- the log against the cycles, and the stop ------------------------------------------------------------------
def check_events_vs_cycles(a: RunAudit) -> None:
    f = a.findings
    commits: dict[str, tuple[int, dict]] = {}
    starts: dict[str, tuple[int, dict]] = {}
    closed: set[str] = set()
    quarantined_at: dict[str, int] = {}
    for e in a.events.events:
        kind, cid, line = e.get("kind"), e.get("cycle"), e["_line"]
        data = e.get("data") if isinstance(e.get("data"), dict) else {}
        if kind == "cycle_committed" and isinstance(cid, str):
            if cid in commits:
                f.defect("events.cycles", f"{EVENTS}:{line}", f"cycle {cid} committed again (first at line "
                         f"{commits[cid][0]})", "one cycle_committed per cycle", "a second one", cycle=cid)
            else:
                commits[cid] = (line, data)
        elif kind == "cycle_start" and isinstance(cid, str):
            starts[cid] = (line, data)
        elif kind == "cycle_aborted" and isinstance(cid, str):
            closed.add(cid)
        elif kind == "quarantined" and isinstance(cid, str):
            quarantined_at[cid] = line
    on_disk = {}
    for s in a.scans:
        if s.record is not None and isinstance(s.record.get("cycle_id"), str) and s.name not in a.impostors:
            on_disk[s.record["cycle_id"]] = s
    for cid, s in on_disk.items():
        rec = s.record
        if cid not in commits:
            f.defect("events.cycles", f"{CYCLES}/{s.name}", "committed on disk, but events.jsonl has no "
                     "cycle_committed for it (audit --repair logs it as recovered)", "a cycle_committed event",
                     "none", cycle=cid)
            continue
        line, data = commits[cid]
        for key in ("index", "valid"):
            if key in data and key in rec and data[key] != rec[key]:
                f.defect("events.cycles", f"{EVENTS}:{line}", f"cycle_committed logged {key} {data[key]!r} for "
                         f"{cid}, its cycle.json says {rec[key]!r}", repr(rec[key]), repr(data[key]), cycle=cid)
        if cid in starts:
            sline, sdata = starts[cid]
            for key in ("position_id", "fill_id", "dump_index"):
                if key in sdata and key in rec and sdata[key] != rec[key]:
                    f.defect("events.cycles", f"{EVENTS}:{sline}", f"cycle_start logged {key} {sdata[key]!r} for "
                             f"{cid}, its cycle.json says {rec[key]!r}", repr(rec[key]), repr(sdata[key]), cycle=cid)
    for cid, (line, _) in commits.items():
        if cid in on_disk:
            continue
        if quarantined_at.get(cid, -1) > line or cid in a.quarantined["ids"]:
            continue
        f.defect("events.cycles", f"{EVENTS}:{line}", f"cycle {cid} was committed here, but {CYCLES}/{cid} is "
                 "missing (deleted?)", f"{CYCLES}/{cid}", "no such directory", cycle=cid)
    a.open_cycles = sorted(((cid, line) for cid, (line, _) in starts.items()
                            if cid not in commits and cid not in closed and cid not in on_disk),
                           key=lambda t: t[1])


def check_status(a: RunAudit) -> None:
    f, man, evs = a.findings, a.manifest, a.events.events
    status = man.get("status")
    start = next((e for e in reversed(evs) if e.get("kind") in (EventKind.SESSION_STARTED, EventKind.RUN_CREATED)), None)
    start_line = start["_line"] if start else 0
    stop = next((e for e in reversed(evs) if e.get("kind") == EventKind.RUN_STOPPED), None)
    if a.events.present and (stop is None or stop["_line"] < start_line):
        a.crashed = True
        what = (f"session {(start.get('data') or {}).get('session', '?')} started" if start and
                start.get("kind") == EventKind.SESSION_STARTED else "the run was created")
        last = evs[-1] if evs else None
        f.defect("run.stop", EVENTS, f"no run_stopped after {what} (line {start_line}): the run crashed, or it is "
                 "still being written", "a run_stopped record",
                 f"last event {last.get('kind')!r} at line {last['_line']}; manifest status {status!r}" if last
                 else "an empty log")
    elif stop is not None:
        d = stop.get("data") if isinstance(stop.get("data"), dict) else {}
        if d.get("status") != status:
            f.defect("run.status", MANIFEST, f"status disagrees with the stop record at {EVENTS}:{stop['_line']}",
                     repr(d.get("status")), repr(status))
        elif d.get("reason") != man.get("stop_reason"):
            f.defect("run.status", MANIFEST, f"stop_reason disagrees with the stop record at "
                     f"{EVENTS}:{stop['_line']}", repr(d.get("reason")), repr(man.get("stop_reason")))
        elif status in ("aborted", "failed"):
            f.warning("run.status", MANIFEST, f"the run is {status}: {man.get('stop_reason')} (collect --resume "
                      "continues it)")
    p = a.protocol
    if status == "complete":
        count = Counter(r["position_id"] for r in a.records)
        for pid in range(1, p.positions.count + 1):
            if count.get(pid, 0) < p.positions.cycles_per_position:
                f.defect("run.count", f"position {pid}", "the run is complete, but this position has fewer "
                         "cycles than the protocol asks for", p.positions.cycles_per_position, count.get(pid, 0))
    for cid, line in a.open_cycles:
        if a.crashed:
            f.info("events.open", f"{EVENTS}:{line}", f"cycle {cid} was in flight when the run stopped",
                   cycle=cid)
        else:
            f.warning("events.open", f"{EVENTS}:{line}", f"cycle {cid} started but was never committed or aborted",
                      "cycle_committed or cycle_aborted", "neither", cycle=cid)
    n_sessions = sum(e.get("kind") == EventKind.SESSION_STARTED for e in evs)
    if isinstance(man.get("sessions"), list) and len(man["sessions"]) != n_sessions and a.events.present:
        f.warning("run.sessions", MANIFEST, f"sessions lists {len(man['sessions'])}, {EVENTS} started "
                  f"{n_sessions}", n_sessions, len(man["sessions"]))


# --- the whole run -------------------------------------------------------------------------------------------
def _decode_set(n: int, all_images: bool, sample: int) -> set[int]:
    if all_images or n <= sample:
        return set(range(n))
    return {int(round(x)) for x in np.linspace(0, n - 1, sample)}


def _scan_all(dirs: list[Path], rules: CycleRules, decode: set[int], workers: int | None,
              progress: Callable[[int], None] | None, committed: dict[str, dict] | None = None) -> list[CycleScan]:
    flags = [i in decode for i in range(len(dirs))]
    hints = [(committed or {}).get(d.name) for d in dirs]
    if workers is None:
        n_workers = (os.cpu_count() or 1) if len(dirs) >= PARALLEL_MIN_CYCLES else 1
    else:
        n_workers = workers
    if n_workers <= 1 or len(dirs) < 2:
        out = []
        for i in range(0, len(dirs), SERIAL_BATCH):
            out.extend(scan_batch(dirs[i:i + SERIAL_BATCH], rules, flags[i:i + SERIAL_BATCH],
                                  hints[i:i + SERIAL_BATCH]))
            if progress:
                progress(len(out) - i)
        return out
    size = max(1, min(500, len(dirs) // (n_workers * 8)))
    batches = [([str(d) for d in dirs[i:i + size]], rules, flags[i:i + size], hints[i:i + size])
               for i in range(0, len(dirs), size)]
    out = []
    # fork is cheap, but unsafe once other threads run (the terminal's progress bar has one): then spawn.
    method = "fork" if threading.active_count() == 1 and "fork" in mp.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=mp.get_context(method)) as pool:
        for res in pool.map(scan_many, batches):
            out.extend(res)
            if progress:
                progress(len(res))
    return out


def _cap(f: Findings) -> None:
    """Keep the first MAX_PER_CHECK findings of each (check, severity) and one finding counting the rest."""
    seen: Counter = Counter()
    kept = []
    for x in f.items:
        seen[(x.check, x.severity)] += 1
        if seen[(x.check, x.severity)] <= MAX_PER_CHECK:
            kept.append(x)
    f.items[:] = kept
    for (check, sev), n in seen.items():
        if n > MAX_PER_CHECK:
            f.add(check, sev, "(run)", f"{n - MAX_PER_CHECK} more {check} findings of this kind not listed")


def audit_run(root: Path | str, *, all_images: bool = False, decode_sample: int = DEFAULT_DECODE_CYCLES,
              workers: int | None = None, progress: Callable[[int, int], None] | None = None,
              expect: str | None = None) -> RunAudit:
    """Audit one run directory. Never raises for a damaged run: unreadable runs come back with `unreadable` set.
    `expect`: the final chain hash noted when the run was collected (`audit --expect`), checked as events.expect."""
    from orchestrator.audit.stats import run_stats

    lay = RunLayout(Path(root))
    a = RunAudit(lay.root)
    try:
        a.manifest = read_manifest(lay)
    except Unreadable as e:
        a.unreadable = str(e)
        return a
    check_manifest(a, lay)
    a.events = scan_events(lay, a.findings)
    check_log_end(a.events, a.manifest, a.findings)
    if expect is not None:
        check_expect(a, expect)
    read_quarantine(a, lay)
    dirs = lay.committed_cycle_dirs()
    for p in lay.partial_cycle_dirs():
        a.findings.defect("cycles.partial", f"{CYCLES}/{p.name}", "a partial cycle directory (a commit interrupted "
                          "before its rename); audit --repair moves it to quarantine/")
    if lay.cycles.is_dir():
        for p in lay.cycles.iterdir():
            if not p.is_dir():
                a.findings.warning("cycles.stray", f"{CYCLES}/{p.name}", "a file where only cycle directories belong")
    elif a.manifest is not None:
        a.findings.defect("cycles.record", f"{CYCLES}/", "the cycles folder is missing")
    tick = None
    if progress is not None:
        done = [0]

        def tick(k: int) -> None:
            done[0] += k
            progress(done[0], len(dirs))

    a.scans = _scan_all(dirs, rules_for(a), _decode_set(len(dirs), all_images, decode_sample), workers, tick,
                        committed_hashes(a))
    for s in a.scans:
        a.findings.extend(s.findings)
    check_identity(a)
    a.records = sorted((s.record for s in a.scans if s.schema_ok and s.name not in a.impostors),
                       key=lambda r: r["index"])
    check_protocol(a)
    check_fills(a)
    check_zero_drift(a)
    check_outliers(a)
    check_sim_truth(a)
    check_index(a, lay)
    if a.events.present:
        check_events_vs_cycles(a)
        check_content(a)
    check_status(a)
    _cap(a.findings)
    a.stats.update(run_stats(a))
    return a
