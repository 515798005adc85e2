"""Data quality: what the numbers of a run that holds together say. The protocol's positions, each fill's mass
balance, zero drift, outliers of bucket mass and first-dump CoG, and the simulator's truth against the sensors.
"""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from typing import Callable

import numpy as np

from orchestrator.audit.findings import kg, m, short
from orchestrator.runformat.layout import CYCLE_RECORD, CYCLES, MANIFEST
from orchestrator.audit.integrity import _list
from orchestrator.audit.model import K, RunAudit

OUTLIER_IQR = 3.0  # Tukey's far-out fences for bucket masses and first-dump CoGs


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
    closed_loop = p.planner is not None
    for r in a.records:
        d = r.get("planner")
        where = f"{CYCLES}/{r['cycle_id']}/{CYCLE_RECORD}"
        if closed_loop and not isinstance(d, dict):
            f.defect("cycles.planner", where, "a closed-loop run's cycle has no planner decision",
                     "planner: {policy, choice, …}", d, cycle=r["cycle_id"])
        elif closed_loop and (d.get("policy") != p.planner.policy or d.get("choice") != r["position_id"]):
            f.defect("cycles.planner", where, "the planner decision is not the protocol's policy choosing this "
                     "cycle's position", f"policy {p.planner.policy!r}, choice {r['position_id']}",
                     f"policy {d.get('policy')!r}, choice {d.get('choice')!r}", cycle=r["cycle_id"])
        elif not closed_loop and d is not None:
            f.defect("cycles.planner", where, "a planner decision in a run whose protocol has no [planner]",
                     "no planner key", short(d), cycle=r["cycle_id"])
    if closed_loop:
        return  # the policy chose the positions: no per-position quota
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
    """Each fill: one position (per_fill, unless a closed-loop policy chose each dump), one session/worker/round,
    one tare; dumps 1, 2, ... in commit order; an empty box at the start; and its mass balance: Σ bucket masses =
    the final box mass (telescoping over the readings between dumps, where nothing should change)."""
    f, p, sensor = a.findings, a.protocol, a.sensor
    se = {s.record["cycle_id"]: s.window_se_kg for s in a.scans if s.schema_ok}

    def u(r: dict, phase: str) -> float:
        return sensor.reading_u(se.get(r["cycle_id"], {}).get(phase))

    for fid, cs in _fill_groups(a.records).items():
        where = f"fill {fid}"
        summary = {"fill_id": fid, "position_id": cs[0]["position_id"], "n": len(cs), "checked": False}
        a.fills.append(summary)
        positions = sorted({r["position_id"] for r in cs})
        if len(positions) > 1 and p.positions.schedule == "per_fill" and p.planner is None:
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


