"""The paper's metrics (section 5), computed the same way for the model and for each baseline.

- classification: accuracy (Eq. 4) and cross-entropy loss (Eq. 3), with the confusion matrix;
- regression per mass class: RMSE (Eq. 7), relative RMSE (RMSE over the class range's median, Table 3) and the
  loss as the paper's tables give it, half the mean squared error (Table 3: 0.0486² / 2 = 0.00118);
- loads after the dump, per cell m1..m4: slope, intercept and R of predicted against target (Fig. 17), the error
  distribution's fitted Cauchy x0 and γ (Fig. 18, `scipy.stats.cauchy.fit`), maximum and minimum error (Table 6).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import stats

from models.data import CLASS_MEDIANS_KG, CLASS_NAMES, N_CLASSES


#: Fewer test cycles than this and the metrics are not meaningful: one cycle more or less moves an accuracy by more
#: than 3 percentage points, and a line fitted through a handful of points gives R near 1 whatever the model (two
#: points always give R = ±1). Below it, every report and command prints the metrics with a warning.
MIN_MEANINGFUL_N = 30


def sample_size(n: int, what: str = "test cycles") -> dict:
    """Whether `n` samples are enough for the metrics to mean something: n, the minimum, and the warning text (None
    when there are enough), as metrics.json and `evaluate --json` hold it under "sample"."""
    meaningful = n >= MIN_MEANINGFUL_N
    return {"n": int(n), "minimum": MIN_MEANINGFUL_N, "meaningful": meaningful,
            "warning": None if meaningful else f"{n} {what}, fewer than {MIN_MEANINGFUL_N}: these metrics are not "
                                              "meaningful"}


def caveat(m: dict) -> str:
    """What follows a printed metric: "" with enough samples, else " (2 test cycles: not meaningful)"."""
    s = m.get("sample") or sample_size(int(m.get("n", 0)))
    return "" if s["meaningful"] else f" ({s['n']} test cycles: not meaningful)"


def _f(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def classification(probs: np.ndarray | None, pred: np.ndarray, target: np.ndarray) -> dict:
    out = {"n": int(len(target)), "accuracy": _f(np.mean(pred == target)) if len(target) else None}
    if probs is not None and len(target):
        p = np.clip(probs[np.arange(len(target)), target], 1e-12, 1.0)
        out["loss"] = _f(-np.log(p).mean())
    conf = np.zeros((N_CLASSES, N_CLASSES), dtype=int)
    np.add.at(conf, (target, pred), 1)
    out["confusion"] = conf.tolist()
    return out


def per_class_regression(pred: np.ndarray, target: np.ndarray, cls: np.ndarray, relative: bool) -> dict:
    """RMSE, half-MSE loss (and relative RMSE for mass) per class and over all rows; `pred`/`target` (n,) or (n, d),
    rows with NaN targets left out."""
    pred = np.asarray(pred, float).reshape(len(pred), -1)
    target = np.asarray(target, float).reshape(len(target), -1)
    ok = ~np.isnan(target).any(axis=1)
    rows = []
    for c in range(N_CLASSES):
        sel = ok & (cls == c)
        e = pred[sel] - target[sel]
        rmse = _f(np.sqrt(np.mean(e ** 2))) if sel.any() else None
        row = {"class": CLASS_NAMES[c], "n": int(sel.sum()), "rmse": rmse,
               "loss": None if rmse is None else rmse ** 2 / 2}
        if e.shape[1] > 1 and sel.any():
            row["rmse_axes"] = [_f(v) for v in np.sqrt(np.mean(e ** 2, axis=0))]
        if relative:
            row["relative_rmse"] = None if rmse is None else rmse / CLASS_MEDIANS_KG[c]
        rows.append(row)
    e = pred[ok] - target[ok]
    total = {"n": int(ok.sum()), "rmse": _f(np.sqrt(np.mean(e ** 2))) if ok.any() else None,
             "max_abs": _f(np.abs(e).max()) if ok.any() else None}
    return {"per_class": rows, "all": total}


def regression_line(pred: np.ndarray, target: np.ndarray) -> dict:
    """Least-squares line pred ≈ slope · target + intercept, Pearson R and the error's standard deviation."""
    if len(target) < 2 or np.ptp(target) == 0:
        return {"slope": None, "intercept": None, "r": None, "std": None}
    slope, intercept = np.polyfit(target, pred, 1)
    r = np.corrcoef(target, pred)[0, 1]
    return {"slope": _f(slope), "intercept": _f(intercept), "r": _f(r), "std": _f(np.std(pred - target))}


def cauchy(errors: np.ndarray) -> dict:
    """Location x0 and scale γ of a Cauchy distribution fitted to the errors by maximum likelihood."""
    errors = np.asarray(errors, float).ravel()
    if len(errors) < 3 or np.ptp(errors) == 0:
        return {"x0": None, "gamma": None}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        x0, gamma = stats.cauchy.fit(errors)
    return {"x0": _f(x0), "gamma": _f(gamma)}


def loads(pred: np.ndarray, target: np.ndarray) -> dict:
    """The loads after a dump (n, 4): errors per cell and pooled, as in Figs. 17–18 and Table 6."""
    pred = np.asarray(pred, float).reshape(-1, 4)
    target = np.asarray(target, float).reshape(-1, 4)
    e = pred - target
    if len(e) == 0:
        return {"n": 0}
    total_e = pred.sum(axis=1) - target.sum(axis=1)
    return {
        "n": int(len(e)),
        "rmse": _f(np.sqrt(np.mean(e ** 2))),
        "mae": _f(np.mean(np.abs(e))),
        "max_error": _f(e.max()), "min_error": _f(e.min()), "max_abs_error": _f(np.abs(e).max()),
        "p99_abs_error": _f(np.percentile(np.abs(e), 99)),
        "cells": [dict(regression_line(pred[:, i], target[:, i]), cell=f"m{i + 1}",
                       rmse=_f(np.sqrt(np.mean(e[:, i] ** 2)))) for i in range(4)],
        "cauchy": cauchy(e),
        "total_rmse": _f(np.sqrt(np.mean(total_e ** 2))),
        "total_max_abs_error": _f(np.abs(total_e).max()),
    }
