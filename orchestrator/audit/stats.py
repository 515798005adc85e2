"""The statistics the paper reports for its data set, computed from a run's records.

- bucket mass: the distribution of valid bucket masses with a Normal fit (paper Fig. 12 reports N(0.4379, 0.06866)
  with the fit's SSE and RMSE over the histogram's bin fractions);
- realised dump positions: per position, the mean CoG after the first dump of each fill and its spread (Eq. 2);
- validity: valid and invalid counts, by reason and by position;
- hold times, overloads, mass balance per fill, and (sim runs) sensor-vs-truth errors (`quality.check_sim_truth`).

`run_stats` returns the statistics and the per-cycle series the report plots; it changes nothing.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from typing import TYPE_CHECKING

import numpy as np

from orchestrator.processing import realised_positions

if TYPE_CHECKING:
    from orchestrator.audit.model import RunAudit


def normal_fit(x: np.ndarray) -> dict:
    """Maximum-likelihood Normal fit, with the paper's goodness of fit: SSE and RMSE between the histogram's bin
    fractions and the fitted bin probabilities (RMSE over bins − 2 degrees of freedom), and a KS test."""
    from scipy import stats

    mu, sd = float(x.mean()), float(x.std())
    bins = int(np.clip(round(math.sqrt(len(x))), 5, 50))
    counts, edges = np.histogram(x, bins=bins)
    frac = counts / len(x)
    out = {"n": len(x), "mean_kg": mu, "sd_kg": sd, "min_kg": float(x.min()), "max_kg": float(x.max()),
           "bins": bins, "sse": None, "rmse": None, "ks_statistic": None, "ks_p": None}
    if sd > 0:
        prob = np.diff(stats.norm.cdf(edges, mu, sd))
        sse = float(((frac - prob) ** 2).sum())
        ks = stats.kstest(x, "norm", args=(mu, sd))
        out.update(sse=sse, rmse=math.sqrt(sse / max(bins - 2, 1)), ks_statistic=float(ks.statistic),
                   ks_p=float(ks.pvalue))
    return out


def run_stats(a: "RunAudit") -> tuple[dict, dict]:
    """(statistics, series) of an audited run: what --json prints, and the arrays the report plots."""
    recs = a.records
    valid = [r for r in recs if r["valid"]]
    reasons = Counter(x for r in recs for x in r["invalid_reasons"])
    kinds = Counter(x.split(":")[0] for r in recs for x in r["invalid_reasons"])
    by_pos: dict[int, Counter] = defaultdict(Counter)
    for r in recs:
        by_pos[r["position_id"]]["valid" if r["valid"] else "invalid"] += 1
    out: dict = {
        "counts": {"cycles": len(recs), "valid": len(valid), "invalid": len(recs) - len(valid),
                   "fills": len({r["fill_id"] for r in recs}),
                   "sessions": len({r.get("session") for r in recs}),
                   "by_reason": dict(reasons.most_common()), "by_reason_kind": dict(kinds.most_common()),
                   "by_position": {str(p): dict(c) for p, c in sorted(by_pos.items())},
                   "directories": len(a.scans), "quarantined": a.quarantined.get("entries", 0)},
    }
    masses = np.array([r["bucket_mass_kg"] for r in valid if r["bucket_mass_kg"] is not None], dtype=float)
    out["bucket_mass"] = normal_fit(masses) if len(masses) >= 3 else None
    series: dict = {"bucket_mass_kg": masses}
    realised = realised_positions(recs)
    pts = a.manifest.get("commanded_positions_xy_m") or []
    for pid, v in realised.items():
        if 1 <= pid <= len(pts) and isinstance(pts[pid - 1], list):
            v["commanded_xy_m"] = pts[pid - 1]
            v["offset_m"] = [v["xy_m"][0] - pts[pid - 1][0], v["xy_m"][1] - pts[pid - 1][1]]
    out["realised_positions"] = {str(k): v for k, v in realised.items()}
    series["first_dump_cog"] = {pid: np.array([r["cog_after_m"] for r in valid if r["position_id"] == pid
                                                 and r["dump_index"] == 1 and r["cog_after_m"] is not None])
                                  for pid in realised}
    holds = np.array([r["timings_s"]["hold"] for r in recs if "hold" in r["timings_s"]], dtype=float)
    out["hold_s"] = None if not len(holds) else {"min": float(holds.min()), "median": float(np.median(holds)),
                                                 "max": float(holds.max())}
    out["overload_cycles"] = sum(bool(s.overload_cells) for s in a.scans)
    checked = [f for f in a.fills if f.get("checked")]
    out["mass_balance"] = {
        "fills": len(a.fills), "checked": len(checked),
        "max_abs_residual_kg": max((abs(f["residual_kg"]) for f in checked), default=None),
        "median_tolerance_kg": float(np.median([f["tolerance_kg"] for f in checked])) if checked else None,
    }
    out["images"] = {"cycles_decoded": sum(s.decoded for s in a.scans),
                     "images_listed": sum(len(s.record.get("images") or []) for s in a.scans
                                          if s.record is not None and isinstance(s.record.get("images"), list))}
    return out, series
