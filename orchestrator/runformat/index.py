"""`cycles.parquet`: every scalar of every cycle record in one table, so a user can work with a run from pandas alone.

Column names carry their unit (`loads_after_1_kg`, `cog_after_x_m`, `timing_hold_s`); ids and counts have none.
Each view's photographs of the state before and after the dump are given as paths relative to the run directory:
the state before dump k > 1 of a fill is what the camera saw after dump k − 1, so that path points into the previous
cycle's directory (`state_before`, the rule `models` trains by). The table is derived from the records (they are the
truth) and rebuilt from them at any time. Format-1 runs keep the columns they were written with (`legacy_row`).
docs/run-format.md lists every column; a test holds the two to each other.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

from orchestrator.runformat.layout import CYCLES, FORMAT_VERSION, TMP_PREFIX, RunLayout, fsync_dir

_IDS = ("cycle_id", "index", "round", "position_id", "fill_id", "dump_index", "worker", "session", "valid")
_SCALARS_KG = ("box_mass_before_kg", "box_mass_after_kg", "bucket_mass_kg", "payload_from_torques_kg")
_VECTORS = (("commanded_xy_m", "commanded", "xy", "m"), ("cog_before_m", "cog_before", "xy", "m"),
            ("cog_after_m", "cog_after", "xy", "m"), ("loads_before_kg", "loads_before", "1234", "kg"),
            ("loads_after_kg", "loads_after", "1234", "kg"), ("zero_kg", "zero", "1234", "kg"),
            ("hold_torques_nm", "hold_torque", "1234567", "nm"))
_UNITS = ("kg", "m", "s", "nm", "hz", "px", "deg", "rad", "v")


def _split(row: dict, name: str, parts: str, unit: str, value) -> None:
    for i, p in enumerate(parts):
        row[f"{name}_{p}_{unit}"] = None if value is None or i >= len(value) else value[i]


def _truth_columns(row: dict, truth: dict | None) -> None:
    """`truth_<key>` for every key of the simulator's truth; a vector key (…_m) is split into x, y(, z)."""
    for key, value in sorted((truth or {}).items()):
        if isinstance(value, (list, tuple)):
            base, _, unit = key.rpartition("_")
            if unit not in _UNITS:
                base, unit = key, "value"
            parts = "xyz"[:len(value)] if len(value) <= 3 else "".join(str(i + 1) for i in range(len(value)))
            _split(row, f"truth_{base}", parts, unit, value)
        else:
            row[f"truth_{key}" if key.rpartition("_")[2] in _UNITS else f"truth_{key}_value"] = value


def image_path(cycle_id: str, file: str) -> str:
    """A cycle's file as a path relative to the run directory."""
    return f"{CYCLES}/{cycle_id}/{file}"


def cycle_row(r: dict) -> dict[str, Any]:
    """One row of a format-2 `cycles.parquet`: every scalar of record `r`, vectors split into columns with units.
    The before-dump image paths of dump k > 1 live in another cycle's directory: `index_rows` fills them in."""
    row: dict[str, Any] = {key: r.get(key) for key in _IDS}
    row["invalid_reasons"] = ";".join(r.get("invalid_reasons") or [])
    for key in _SCALARS_KG:
        row[key] = r.get(key)
    for key, name, parts, unit in _VECTORS:
        _split(row, name, parts, unit, r.get(key))
    windows = r.get("stable_windows_s") or {}
    for phase in ("before", "after"):
        span = windows.get(phase)
        row[f"stable_{phase}_start_s"] = None if span is None else span[0]
        row[f"stable_{phase}_end_s"] = None if span is None else span[1]
    for phase, sec in sorted((r.get("timings_s") or {}).items()):
        row[f"timing_{phase}_s"] = sec
    for phase, sec in sorted((r.get("wall_s") or {}).items()):
        row[f"wall_{phase}_s"] = sec
    row["n_images"] = len(r.get("images") or [])
    for im in r.get("images") or []:
        row[f"image_{im.get('phase', 'after')}_{im['view']}_path"] = image_path(r["cycle_id"], im["file"])
    _truth_columns(row, r.get("sim_truth"))
    if r.get("planner") is not None:
        _planner_columns(row, r["planner"])
    return row


def _planner_columns(row: dict, d: dict) -> None:
    """A closed-loop cycle's decision (`planner`), flat: docs/run-format.md, "Closed-loop cycles"."""
    state = d.get("state") or {}
    chosen = next((c for c in d.get("candidates") or [] if c.get("position_id") == d.get("choice")), {})
    row["planner_policy"] = d.get("policy")
    row["planner_choice"] = d.get("choice")
    row["planner_candidates"] = len(d.get("candidates") or [])
    row["planner_bucket_kg"] = d.get("bucket_kg")
    _split(row, "planner_target", "xy", "m", d.get("target_xy_m"))
    row["planner_state_source"] = state.get("source")
    row["planner_state_stale"] = state.get("stale")
    row["planner_state_mass_kg"] = state.get("mass_kg")
    _split(row, "planner_state_cog", "xy", "m", state.get("cog_m"))
    row["planner_score"] = chosen.get("score")
    _split(row, "planner_cog_after", "xy", "m", chosen.get("cog_after_m"))
    row["planner_balance"] = chosen.get("balance")
    for c in d.get("candidates") or []:
        row[f"planner_score_{c['position_id']}"] = c.get("score")


def state_before(r: dict, by_fill: dict[tuple[str, int], dict]) -> tuple[dict, str] | None:
    """Whose images show the box before record `r`'s dump, and which phase of them: the tare's (`before`, in the
    cycle itself) for dump 1, the previous dump's `after` otherwise (None when that cycle was never committed).
    `by_fill` maps (fill_id, dump_index) to records."""
    k = int(r["dump_index"])
    if k == 1:
        return r, "before"
    prev = by_fill.get((r["fill_id"], k - 1))
    return None if prev is None else (prev, "after")


def index_rows(rows: Iterable[dict]) -> list[dict]:
    """Rows sorted by `index`, each with its `image_before_<view>_path` set from the cycle whose photographs show the
    state before its dump."""
    rows = sorted(rows, key=lambda x: x["index"])
    by_fill = {(x["fill_id"], int(x["dump_index"])): x for x in rows if x.get("dump_index") is not None}
    out = []
    for x in rows:
        x = dict(x)
        if x.get("dump_index") is not None and int(x["dump_index"]) > 1:
            owner = state_before(x, by_fill)
            for col in [c for c in x if c.startswith("image_after_")] if owner else []:
                view_col = col.replace("image_after_", "image_before_", 1)
                x[view_col] = owner[0].get(col)
        out.append(x)
    return out


def legacy_row(r: dict) -> dict:
    """A row of a format-1 run's `cycles.parquet`, as that software wrote it (audit compares such a run's file with
    the columns it was written with)."""
    row: dict[str, Any] = {}
    for key in ("cycle_id", "index", "round", "position_id", "fill_id", "dump_index", "box_mass_before_kg",
                "box_mass_after_kg", "bucket_mass_kg", "valid", "worker"):
        row[key] = r.get(key)
    row["invalid_reasons"] = ";".join(r.get("invalid_reasons", []))
    for key, names in (("commanded_xy_m", "xy"), ("cog_before_m", "xy"), ("cog_after_m", "xy"),
                       ("loads_before_kg", "1234"), ("loads_after_kg", "1234")):
        value = r.get(key)
        for i, n in enumerate(names):
            row[f"{key.removesuffix('_m').removesuffix('_kg')}_{n}"] = None if value is None else value[i]
    row["hold_s"] = (r.get("timings_s") or {}).get("hold")
    row["n_images"] = len(r.get("images", []))
    truth = r.get("sim_truth")
    for key in ("bucket_mass_kg", "box_mass_after_kg", "spill_kg"):
        row[f"truth_{key}"] = None if truth is None else truth.get(key)
    cog = None if truth is None else truth.get("cog_after_m")
    row["truth_cog_after_x"] = None if cog is None else cog[0]
    row["truth_cog_after_y"] = None if cog is None else cog[1]
    return row


def row_for(r: dict, format_version: int) -> dict:
    """The row a run of `format_version` holds for record `r`."""
    return legacy_row(r) if format_version == 1 else cycle_row(r)


def write_index(path: Path, rows: Iterable[dict]) -> int:
    """Replace `cycles.parquet` at `path` atomically with `rows` (`index_rows` order and before-image paths);
    returns the row count."""
    import pandas as pd

    frame = pd.DataFrame(index_rows(rows))
    tmp = path.with_name(TMP_PREFIX + path.name)
    frame.to_parquet(tmp, index=False)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
    return len(frame)


def rebuild_index(layout: RunLayout) -> int:
    """Rebuild a run's cycles.parquet from its cycle records (the records are the truth), in the columns of the
    run's format version; returns the row count."""
    version = layout.read_manifest().get("format_version", FORMAT_VERSION) if layout.manifest.exists() \
        else FORMAT_VERSION
    return write_index(layout.index, [row_for(r, version) for r in layout.iter_records()])
