"""Checks of one cycle directory on its own: the record's schema and arithmetic, its images, its raw load samples.

Each check recomputes what the record claims from what lies beside it: the per-cell readings are the means of the
stable windows in `loads.npz` minus the zero line; the box masses are their sums; the bucket mass is after − before;
the CoG is the paper's formula. A hand-edited number therefore disagrees with something it was derived from.
Every file of the directory is read whole and its SHA-256 kept (`CycleScan.files`), for the run-level check against
the hashes the commit event recorded (`content.py`); each file is read once, for its hash and its checks together.
`scan_batch` is a pure function of the directories and its arguments (no run-level state), so batches can run in
worker processes.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from orchestrator.audit.findings import Finding, Findings, kg, short
from orchestrator.processing import cog_xy, lowpass
from orchestrator.runformat.layout import CYCLE_RECORD, CYCLES, LOADS, sha256_hex
from orchestrator.runformat.loads import decode as decode_loads
from orchestrator.runformat.npz import read_npz
from orchestrator.runformat.schema import CycleRecord, InvalidReason, field_errors
from orchestrator.runformat.validity import Observed, ValidityRules, judge

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# The record's readings were computed in float64 from samples that loads.npz stores as float32: one float32 step at
# a few kg is ~2.4e-7 kg, so a window mean can differ by that much; 2e-6 kg (2 mg) is far below anything a load
# cell resolves and far above rounding.
WINDOW_TOL_KG = 2e-6
ARITH_TOL = 1e-9  # record values are float64 round-tripped through JSON: sums agree to rounding
STABLE_SLACK = 1.5  # the engine filtered the window inside a longer stretch; filtering it alone widens it slightly
BLACK_MAX, SATURATED_MIN = "image_black_max_mean", "image_saturated_min_mean"


@dataclass(frozen=True)
class CycleRules:
    """What the protocol and rig say a cycle must satisfy (picklable, for worker processes): the validity rules the
    engine judged with, and the stability settings its readings were taken with."""

    validity: ValidityRules
    window_s: float
    band_kg: float
    cutoff_hz: float

    @property
    def length_m(self) -> float | None:
        return self.validity.length_m

    @property
    def width_m(self) -> float | None:
        return self.validity.width_m


@dataclass
class CycleScan:
    """The outcome for one directory. `record` is set when cycle.json parsed; `schema_ok` when it follows the schema;
    `incomplete` says why repair should quarantine it (a file missing or broken), else None."""

    name: str
    record: dict | None = None
    schema_ok: bool = False
    findings: list[Finding] = field(default_factory=list)
    incomplete: str | None = None
    window_se_kg: dict[str, float] = field(default_factory=dict)  # standard error of each window's total mean
    overload_cells: list[int] = field(default_factory=list)
    decoded: bool = False
    image_means: dict[str, float] = field(default_factory=dict)
    samples: int = 0
    files: dict[str, str] = field(default_factory=dict)  # every regular file: name → SHA-256 of its bytes now
    other_entries: list[str] = field(default_factory=list)  # what is in the directory but not a regular file
    unreadable_files: list[str] = field(default_factory=list)  # files that could not be read (so not hashed)


def _fmt_vec(v) -> str:
    return "[" + ", ".join(f"{x:.6f}" for x in v) + "]"


class _Scanner:
    def __init__(self, cdir: Path, rules: CycleRules, decode: bool, committed: dict | None = None) -> None:
        self.cdir, self.rules, self.decode = cdir, rules, decode
        self.committed = committed if isinstance(committed, dict) else {}  # hashes of the commit event, if any
        self.rel = f"{CYCLES}/{cdir.name}"
        self.out = CycleScan(cdir.name)
        self.f = Findings(self.out.findings)
        self.cid: str | None = None
        self.totals: dict[str, np.ndarray] = {}  # each stable window's total (kg per sample), to filter
        self.rate_hz = 0.0
        self.after_views: dict[str, str] = {}  # view → file of each after-dump photograph the record lists

    def incomplete(self, why: str) -> None:
        if self.out.incomplete is None:
            self.out.incomplete = why

    def defect(self, check: str, where: str, message: str, expected=None, found=None) -> None:
        self.f.defect(check, where, message, expected, found, cycle=self.cid or self.out.name)

    def run(self) -> CycleScan:
        """Every check but the stability filter, which `scan_batch` runs for many cycles at once; then the hash of
        every file no check read."""
        self.checks()
        self.hash_the_rest()
        return self.out

    def checks(self) -> None:
        rec = self.read_record()
        if rec is None:
            return
        self.images(rec)
        loads = self.read_loads()
        if not self.out.schema_ok:
            return
        if loads is not None:
            self.windows(rec, *loads)
        self.arithmetic(rec)
        self.validity(rec)

    # --- files and their hashes ------------------------------------------------------------------------------
    def read_file(self, name: str) -> bytes:
        """A file's bytes, whole; its SHA-256 is kept for the content check. Raises OSError as open() does."""
        try:
            with open(self.cdir / name, "rb") as fh:
                data = fh.read()
        except FileNotFoundError:
            raise
        except OSError:
            self.out.unreadable_files.append(name)
            raise
        self.out.files[name] = sha256_hex(data)
        return data

    def hash_the_rest(self) -> None:
        try:
            entries = sorted(os.scandir(self.cdir), key=lambda e: e.name)
        except OSError:
            return
        for entry in entries:
            name = entry.name
            if name in self.out.files or name in self.out.unreadable_files:
                continue
            if not entry.is_file(follow_symlinks=False):
                self.out.other_entries.append(name)
                continue
            try:
                self.read_file(name)
            except OSError:
                pass

    # --- record ------------------------------------------------------------------------------------------------
    def read_record(self) -> dict | None:
        where = f"{self.rel}/{CYCLE_RECORD}"
        try:
            raw = self.read_file(CYCLE_RECORD)
        except FileNotFoundError:
            self.defect("cycles.record", where, "missing: a committed cycle always has its record")
            self.incomplete("cycle.json missing")
            return None
        except OSError as e:
            self.defect("cycles.record", where, f"cannot be read ({e.strerror})")
            self.incomplete("cycle.json unreadable")
            return None
        try:
            rec = json.loads(raw)
        except ValueError as e:
            self.defect("cycles.record", where, f"not valid JSON ({e})")
            self.incomplete("cycle.json is not valid JSON")
            return None
        if not isinstance(rec, dict):
            self.defect("cycles.record", where, "not a JSON object", "an object", type(rec).__name__)
            self.incomplete("cycle.json is not an object")
            return None
        self.out.record = rec
        self.cid = rec.get("cycle_id") if isinstance(rec.get("cycle_id"), str) else None
        errors = field_errors(CycleRecord, rec)
        for key, what, found in errors:
            self.defect("cycles.schema", where, f"{key}: not as the cycle schema says", what,
                        found if found == "the key missing" else short(found))
        if errors:
            self.incomplete(f"cycle.json does not follow the schema ({', '.join(e[0] for e in errors)})")
        self.out.schema_ok = not errors
        return rec

    # --- images ------------------------------------------------------------------------------------------------
    def images(self, rec: dict) -> None:
        entries = rec.get("images") if isinstance(rec.get("images"), list) else []
        listed = set()
        for i, e in enumerate(entries):
            if not isinstance(e, dict) or not isinstance(e.get("file"), str) or "/" in e["file"]:
                continue
            name = e["file"]
            listed.add(name)
            where = f"{self.rel}/{name}"
            what = f"cycle.json images[{i}], view {e.get('view')}, phase {e.get('phase')}"
            intr = e.get("intrinsics") if isinstance(e.get("intrinsics"), dict) else {}
            size = (intr.get("width"), intr.get("height"))
            problem = self.png_problem(self.cdir / name, size, where, what)
            if problem:
                self.incomplete(f"{name}: {problem}")
        for name in sorted(os.listdir(self.cdir)):
            if name.endswith(".png") and name not in listed:
                self.f.warning("cycles.images", f"{self.rel}/{name}", "an image not listed in cycle.json images",
                               cycle=self.cid)
        self.after_views = {e.get("view"): e["file"] for e in entries
                            if isinstance(e, dict) and e.get("phase", "after") == "after" and e.get("file") in listed}

    def png_problem(self, path: Path, size, where: str, what: str) -> str | None:
        try:
            data = self.read_file(path.name)  # whole, for its hash, even when it is not decoded
        except FileNotFoundError:
            self.defect("cycles.images", where, f"missing (listed in {what})")
            return "missing"
        except OSError as e:
            self.defect("cycles.images", where, f"cannot be read ({e.strerror})")
            return "unreadable"
        head, tail = data[:24], data[-12:]
        if head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
            self.defect("cycles.images", where, "not a PNG file", "the PNG signature and IHDR", short(head[:16]))
            return "not a PNG"
        if tail != PNG_IEND:
            self.defect("cycles.images", where, "truncated PNG: it does not end with the IEND chunk",
                        "IEND at the end", short(tail))
            return "truncated PNG"
        w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        if None not in size and (w, h) != tuple(size):
            self.defect("cycles.images", where, f"image size differs from the intrinsics in {what}",
                        f"{size[0]} × {size[1]} px", f"{w} × {h} px")
            return "size differs from its intrinsics"
        if not self.decode:
            return None
        self.out.decoded = True
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            self.defect("cycles.images", where, "does not decode (corrupt image data)")
            return "does not decode"
        mean = float(img.mean())
        self.out.image_means[path.name] = mean
        return None

    # --- load samples ----------------------------------------------------------------------------------------
    def read_loads(self) -> tuple[np.ndarray, np.ndarray] | None:
        where = f"{self.rel}/{LOADS}"
        z: dict = {}
        try:
            data = self.read_file(LOADS)
            # Bytes that match their commit-time hash are the writer's own, CRCs included: checking them again
            # would only cost time. Any other bytes get every CRC checked, to say what is broken.
            intact = self.committed.get(LOADS) == self.out.files[LOADS]
            z = read_npz(data, None, check_crc=not intact)
            t, _, x, over = decode_loads(z)
        except FileNotFoundError:
            self.defect("cycles.loads", where, "missing: a committed cycle always has its raw load samples")
            self.incomplete("loads.npz missing")
            return None
        except KeyError as e:
            self.defect("cycles.loads", where, f"lacks the raw samples (no array {e})",
                        "format 1: time_s, kg (and volts, overload); format 2: see docs/run-format.md",
                        f"arrays {sorted(z)}")
            self.incomplete("loads.npz lacks an array")
            return None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            self.defect("cycles.loads", where, f"unreadable ({type(e).__name__}: {e})")
            self.incomplete("loads.npz unreadable")
            return None
        if t.ndim != 1 or x.ndim != 2 or x.shape[0] != t.shape[0] or x.shape[1] != 4:
            self.defect("cycles.loads", where, "sample arrays of inconsistent shape", "time_s (n,), kg (n, 4)",
                        f"time_s {t.shape}, kg {x.shape}")
            self.incomplete("loads.npz arrays of inconsistent shape")
            return None
        self.out.samples = len(t)
        if len(t) > 1:
            bad = np.flatnonzero(~(np.diff(t) > 0))
            if bad.size:
                i = int(bad[0]) + 1
                self.defect("cycles.loads", where, f"time_s is not strictly increasing at sample {i}",
                            f"> {t[i - 1]:.6f} s", f"{t[i]:.6f} s")
        if not np.isfinite(x).all():
            self.defect("cycles.loads", where, "kg holds NaN or infinite samples", "finite samples",
                        f"{int((~np.isfinite(x)).sum())} non-finite")
        if over is not None and over.size and over.any():
            o = over.reshape(len(t), -1) if over.ndim == 2 else over[:, None]
            self.out.overload_cells = [i + 1 for i in range(o.shape[1]) if o[:, i].any()]
        return t, x

    # --- stable windows ----------------------------------------------------------------------------------------
    def windows(self, rec: dict, t: np.ndarray, x: np.ndarray) -> None:
        zero, spans = rec.get("zero_kg"), rec.get("stable_windows_s") or {}
        where = f"{self.rel}/{CYCLE_RECORD}"
        if len(t) < 2:
            return
        rate = self.rate_hz = 1.0 / float(np.median(np.diff(t)))
        need = int(round(self.rules.window_s * rate))
        for phase, key in (("before", "loads_before_kg"), ("after", "loads_after_kg")):
            cells, span = rec.get(key), spans.get(phase)
            if cells is None:
                if span is not None:
                    self.defect("cycles.windows", where, f"stable_windows_s.{phase} is set but {key} is null")
                continue
            if span is None or zero is None:
                continue
            # Half a period either side: format 2 derives times from the pacer rate (to ~1e-12 s of the logger's).
            i0 = int(np.searchsorted(t, span[0] - 0.5 / rate, "left"))
            i1 = int(np.searchsorted(t, span[1] + 0.5 / rate, "right"))
            n = i1 - i0
            if n < max(2, int(0.9 * need)):
                self.defect("cycles.windows", f"{self.rel}/{LOADS}",
                            f"the {phase} window [{span[0]:.3f}, {span[1]:.3f}] s holds too few samples",
                            f"≥ {int(0.9 * need)} (stability.window_s {self.rules.window_s} s at {rate:.0f} Hz)",
                            n)
                continue
            w = x[i0:i1].astype(np.float64)
            mean = w.mean(axis=0) - np.asarray(zero)
            if float(np.abs(mean - np.asarray(cells)).max()) > WINDOW_TOL_KG:
                self.defect("cycles.windows", where,
                            f"{key} is not the mean of its stable window in {LOADS} minus zero_kg",
                            _fmt_vec(mean), _fmt_vec(cells))
            total = w.sum(axis=1)
            self.out.window_se_kg[phase] = float(total.std() / math.sqrt(n))
            self.totals[phase] = total

    def stability(self, phase: str, filtered: np.ndarray) -> None:
        """A stable window's filtered total stays within the protocol's band."""
        spread = float(filtered.max() - filtered.min())
        if spread <= self.rules.band_kg * STABLE_SLACK:
            return
        msg = f"the {phase} window is not stable: its filtered total spans {spread * 1e3:.1f} g"
        if self.out.record.get("valid"):
            self.defect("cycles.stability", f"{self.rel}/{LOADS}", msg,
                        f"≤ {self.rules.band_kg * 1e3:.1f} g (stability.band_kg) × {STABLE_SLACK}",
                        f"{spread * 1e3:.1f} g")
        else:
            self.f.info("cycles.stability", f"{self.rel}/{LOADS}", msg + " (cycle already invalid)", cycle=self.cid)

    # --- arithmetic of the record ----------------------------------------------------------------------------
    def arithmetic(self, rec: dict) -> None:
        where = f"{self.rel}/{CYCLE_RECORD}"
        for cells_key, mass_key in (("loads_before_kg", "box_mass_before_kg"),
                                    ("loads_after_kg", "box_mass_after_kg")):
            cells, mass = rec[cells_key], rec[mass_key]
            if cells is None:
                if mass is not None:
                    self.defect("cycles.masses", where, f"{mass_key} is set but {cells_key} is null", "null",
                                kg(mass))
                continue
            total = float(sum(cells))
            if mass is None or abs(total - mass) > ARITH_TOL * (1 + abs(total)):
                self.defect("cycles.masses", where, f"{mass_key} is not the sum of {cells_key}", kg(total),
                            kg(mass))
        mb, ma, bucket = rec["box_mass_before_kg"], rec["box_mass_after_kg"], rec["bucket_mass_kg"]
        if mb is not None and ma is not None:
            if bucket is None or abs((ma - mb) - bucket) > ARITH_TOL * (1 + abs(ma)):
                self.defect("cycles.masses", where, "bucket_mass_kg is not box_mass_after_kg − box_mass_before_kg",
                            kg(ma - mb), kg(bucket))
        elif bucket is not None:
            self.defect("cycles.masses", where, "bucket_mass_kg is set though a box mass is null", "null",
                        kg(bucket))
        L, W = self.rules.length_m, self.rules.width_m
        if L is None or W is None:
            return
        for cells_key, cog_key in (("loads_before_kg", "cog_before_m"), ("loads_after_kg", "cog_after_m")):
            cells, cog = rec[cells_key], rec[cog_key]
            want = None if cells is None else cog_xy(np.asarray(cells), L, W)
            if want is None and cog is None:
                continue
            if want is None or cog is None or max(abs(a - b) for a, b in zip(want, cog)) > ARITH_TOL:
                self.defect("cycles.masses", where,
                            f"{cog_key} is not the CoG of {cells_key} (x = L(m2+m3)/M, y = W(m3+m4)/M)",
                            "null" if want is None else _fmt_vec(want), "null" if cog is None else _fmt_vec(cog))

    # --- validity ----------------------------------------------------------------------------------------------
    def validity(self, rec: dict) -> None:
        """The record's `valid` against the protocol's rules (`runformat.validity.judge`, the engine's own), judged
        on what the record and its files show: a valid cycle the rules reject is a defect; an invalid one missing
        a reason the rules give is only a warning (its data are not used either way)."""
        where = f"{self.rel}/{CYCLE_RECORD}"
        valid, reasons = rec["valid"], rec["invalid_reasons"]
        if valid and reasons:
            self.defect("cycles.validity", where, "valid is true but invalid_reasons is not empty", "[]",
                        short(reasons))
        if not valid and not reasons:
            self.defect("cycles.validity", where, "valid is false with no invalid_reasons",
                        "at least one reason", "[]")
        unknown = [r for r in reasons if InvalidReason.of(r) is None]
        if unknown:
            self.f.warning("cycles.validity", where, f"invalid_reasons this software does not know: {short(unknown)}",
                           cycle=self.cid)
        for phase, sec in rec["timings_s"].items():
            if sec < 0:
                self.defect("cycles.timing", where, f"timings_s.{phase} is negative", "≥ 0 s", f"{sec} s")
        views = self.after_views
        means = {v: self.out.image_means[f] for v, f in views.items() if f in self.out.image_means}
        seen = Observed(stable_before=rec["loads_before_kg"] is not None,
                        stable_after=rec["loads_after_kg"] is not None, hold_s=rec["timings_s"].get("hold"),
                        views=list(views), image_means=means, bucket_mass_kg=rec["bucket_mass_kg"],
                        cog_after_m=rec["cog_after_m"], overload=bool(self.out.overload_cells))
        failed = any(InvalidReason.of(r) is InvalidReason.STEP_FAILED for r in reasons)
        given = judge(seen, self.rules.validity, step_failed=failed)
        if valid:
            for key in ("bucket_mass_kg", "cog_after_m"):
                if rec[key] is None:
                    self.defect("cycles.validity", where, f"valid, but {key} is null", "a reading", "null")
            if rec["timings_s"].get("hold") is None:
                self.defect("cycles.timing", where, "valid, but timings_s has no hold",
                            f"≥ {self.rules.validity.hold_s} s", "no hold")
                given = [r for r in given if r != InvalidReason.HOLD_SHORT]
            for reason in given:
                self._rejected(rec, reason, views, means)
        else:
            missing = [r for r in given if r not in reasons]
            if missing:
                self.f.warning("cycles.validity", where, f"invalid, but the rules also give {short(missing)}, "
                               "which invalid_reasons lacks", cycle=self.cid)

    def _rejected(self, rec: dict, reason: str, views: dict, means: dict) -> None:
        """A valid record that the rules reject for `reason`: the defect, named where the evidence is."""
        where, r, v = f"{self.rel}/{CYCLE_RECORD}", InvalidReason.of(reason), self.rules.validity
        view = reason.split(":", 1)[1] if ":" in reason else None
        if r is InvalidReason.UNSTABLE_BEFORE:
            self.defect("cycles.validity", where, "valid, but loads_before_kg is null", "a reading", "null")
        elif r is InvalidReason.UNSTABLE_AFTER:
            self.defect("cycles.validity", where, "valid, but loads_after_kg is null", "a reading", "null")
        elif r is InvalidReason.HOLD_SHORT:
            self.defect("cycles.timing", where, "valid, but the hold was shorter than the protocol's",
                        f"≥ {v.hold_s} s (hold.duration_s)", f"{rec['timings_s']['hold']:.3f} s")
        elif r is InvalidReason.IMAGE_MISSING:
            self.defect("cycles.images", where, f"valid, but has no 'after' image of the protocol's viewpoint {view!r}",
                        f"views {list(v.viewpoints)}", f"views {sorted(map(str, views))}")
        elif r is InvalidReason.IMAGE_BLACK:
            self.defect("cycles.validity", f"{self.rel}/{views[view]}", "valid, but the image is black (mean grey "
                        "level)", f"≥ {v.black_max_mean} (validity.{BLACK_MAX})", f"{means[view]:.1f}")
        elif r is InvalidReason.IMAGE_SATURATED:
            self.defect("cycles.validity", f"{self.rel}/{views[view]}", "valid, but the image is saturated (mean "
                        "grey level)", f"≤ {v.saturated_min_mean} (validity.{SATURATED_MIN})", f"{means[view]:.1f}")
        elif r is InvalidReason.BUCKET_MASS_IMPLAUSIBLE:
            self.defect("cycles.validity", where, "valid, but the bucket mass is implausible",
                        f"{v.bucket_min_kg}…{v.bucket_max_kg} kg (validity)", kg(rec["bucket_mass_kg"]))
        elif r is InvalidReason.COG_OUTSIDE_BOX:
            self.defect("cycles.validity", where, "valid, but cog_after_m lies outside the box",
                        f"within [0, {v.length_m}] × [0, {v.width_m}] m", _fmt_vec(rec["cog_after_m"]))
        elif r is InvalidReason.OVERLOAD:
            self.defect("cycles.validity", where, f"valid, but loads.npz flags overload on cell(s) "
                        f"{self.out.overload_cells}", "invalid with reason 'overload'", "valid")
        else:
            self.defect("cycles.validity", where, f"valid, but the protocol's rules give {reason!r}")


def scan_batch(dirs: list[Path], rules: CycleRules, decode: list[bool], committed: list[dict | None] | None = None
               ) -> list[CycleScan]:
    """All checks of these committed cycle directories; `decode[i]` decodes the images of dirs[i] (else their PNG
    framing only); `committed[i]`, the `files` hashes of dirs[i]'s commit event where there is one, only spares
    re-checking CRCs of intact load samples (the comparison itself is run-level, `content.py`). The stability
    filter runs once per window length over all the batch's windows: one call on a matrix costs about what one call
    on a single window does."""
    committed = committed or [None] * len(dirs)
    scanners = [_Scanner(Path(d), rules, dec, com) for d, dec, com in zip(dirs, decode, committed)]
    groups: dict[tuple[int, float], list[tuple[_Scanner, str]]] = {}
    for s in scanners:
        s.run()
        for phase, total in s.totals.items():
            groups.setdefault((len(total), round(s.rate_hz, 3)), []).append((s, phase))
    for (_, rate), members in groups.items():
        stacked = np.column_stack([s.totals[phase] for s, phase in members])
        filtered = lowpass(stacked, rate, rules.cutoff_hz)
        for k, (s, phase) in enumerate(members):
            s.stability(phase, filtered[:, k])
    return [s.out for s in scanners]


def scan_many(args: tuple[list[str], CycleRules, list[bool], list[dict | None]]) -> list[CycleScan]:
    """A batch for a worker process."""
    dirs, rules, decode, committed = args
    return scan_batch([Path(d) for d in dirs], rules, decode, committed)
