"""Measure the fused state's errors on a closed-loop run, and write the calibration `[planner] state = "fused"` uses.

The camera-only policy's filter (models/state_filter.py) needs numbers a guess would get wrong: how far the image
networks are off on closed-loop boxes (bias and spread of mass, CoG x and y, per box mass), where a dump's material
lands relative to the model's realised point (bias and spread, per box mass: a dump onto a pile slides), and the
mass a dump adds. They are measured here on a closed-loop run's records, offline, against its load cells (the
policy never reads them): the image estimate of the state after each dump (the networks on its `after_`
photographs) against the cells' reading after it; the landing point of each dump from the cells' first moments
before and after it, (M_a c_a − M_b c_b) / (M_a − M_b).

Then the filter is replayed fill by fill along the run's own dumps (the positions the run chose; tare → predict →
update with the images after each dump), for each `--inflation` factor of the image variance, and the one with the
smallest CoG error on the boxes of 4 kg or more (the ones that decide the final CoG) is kept. The replay says how
the fused state would have done on those boxes; a closed loop on the fused state chooses other dumps, so
`benchmarks/policy_eval.py` is the test.

    python benchmarks/state_calibration.py RUN --model MODEL --out CAL.json          # measure and write
    python benchmarks/state_calibration.py RUN --model MODEL --check CAL.json        # replay a calibration on RUN

Calibrate on runs that are not evaluated: the evaluation's figures would otherwise be fitted to its own boxes.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.state_filter import TARE, Calibration, load_calibration, predict, update  # noqa: E402

EDGES = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 100.0)
INFLATIONS = (1.0, 2.0, 4.0, 8.0, 16.0, 1e9)
FULL_KG = 4.0


def _mass_cog(loads, L: float, W: float):
    if loads is None:
        return None
    m = np.asarray(loads, dtype=float)
    t = float(m.sum())
    if t < 0.02:
        return t, None
    return t, (L * (m[1] + m[2]) / t, W * (m[2] + m[3]) / t)


def table(run: Path, model_dir: Path) -> tuple[list[dict], dict]:
    """Per cycle: fill, dump index, position, the cells' state before and after, the image estimate after."""
    import torch

    from models.data import state_of
    from models.model import load_model
    from models.plan import model_box
    from models.preprocess import preprocess_state
    from orchestrator.runformat.layout import RunLayout

    torch.set_num_threads(1)
    model = load_model(model_dir)
    box = model_box(model)
    L, W = box.length_m, box.width_m
    realised = {p["position_id"]: tuple(p["realised_xy_m"] or p["commanded_xy_m"]) for p in model.config.positions}
    rows = []
    for r in RunLayout(run).iter_records():
        if not r["valid"]:
            continue
        try:
            ims, _, _ = state_of(run, r["cycle_id"], after=True)
            s = model.estimate_state(torch.from_numpy(np.ascontiguousarray(
                preprocess_state(ims, box, model.config.pre))[None]))
            img = (float(s["mass"][0]), (float(s["cog"][0][0]), float(s["cog"][0][1])))
        except Exception:  # a cycle without usable photographs: no image estimate, the filter dead-reckons
            img = None
        rows.append({"fill": r["fill_id"], "k": int(r["dump_index"]), "pos": int(r["position_id"]),
                     "before": _mass_cog(r["loads_before_kg"], L, W), "after": _mass_cog(r["loads_after_kg"], L, W),
                     "img_after": img})
    return rows, {"realised": realised, "L": L, "W": W}


def measure(rows: list[dict], realised: dict) -> dict:
    """Bias and sd of the image estimate and of the landing point, per mass bin; the landed mass."""
    nb = len(EDGES) - 1

    def b(m):
        return min(max(int(np.searchsorted(EDGES, m, side="right")) - 1, 0), nb - 1)
    img, land, landed = defaultdict(list), defaultdict(list), []
    for r in rows:
        if r["before"] is None or r["after"] is None:
            continue
        (mb, cb), (ma, ca) = r["before"], r["after"]
        if r["img_after"] is not None and ca is not None:
            mi, ci = r["img_after"]
            img[b(ma)].append((mi - ma, ci[0] - ca[0], ci[1] - ca[1]))
        d = ma - mb
        if d > 0.05 and ca is not None:
            landed.append(d)
            p = ca if cb is None else ((ma * ca[0] - mb * cb[0]) / d, (ma * ca[1] - mb * cb[1]) / d)
            rp = realised[r["pos"]]
            land[b(mb)].append((p[0] - rp[0], p[1] - rp[1]))

    def stats(d, width):
        out_b, out_s, counts = [], [], []
        for i in range(nb):
            j = i
            while len(d[j]) < 10 and j > 0:  # a bin with too few samples borrows its lighter neighbour's
                j -= 1
            a = np.asarray(d[j]).reshape(-1, width)
            out_b.append(tuple(float(v) for v in a.mean(0)) if len(a) else (0.0,) * width)
            out_s.append(tuple(float(v) for v in a.std(0)) if len(a) else (1.0,) * width)
            counts.append(len(d[i]))
        return out_b, out_s, counts
    ib, isd, ic = stats(img, 3)
    lb, lsd, lc = stats(land, 2)
    return {"image_bias": ib, "image_sd": isd, "landing_bias": lb, "landing_sd": lsd,
            "landed_kg": float(np.mean(landed)), "landed_sd_kg": float(np.std(landed)),
            "counts": {"image": ic, "landing": lc, "landed": len(landed)}}


def replay(rows: list[dict], realised: dict, cal: Calibration) -> dict:
    """Fill by fill along the run's dumps: the fused and the image state before each dump against the cells."""
    fills = defaultdict(list)
    for r in rows:
        fills[r["fill"]].append(r)
    err = {"fused": [], "images": []}
    for recs in fills.values():
        recs.sort(key=lambda r: r["k"])
        if recs[0]["k"] != 1:
            continue
        belief, prev_img, k_prev = TARE, None, 0
        for r in recs:
            if r["k"] != k_prev + 1:
                break  # a gap (an invalid dump): its landing is unknown here
            if prev_img is not None:
                belief = update(belief, prev_img[0], prev_img[1], cal)
            truth = r["before"]
            if truth is not None and truth[1] is not None and truth[0] >= 0.3 and belief.cog_m is not None:
                err["fused"].append((truth[0], belief.mass_kg - truth[0], *np.subtract(belief.cog_m, truth[1])))
                if prev_img is not None:
                    err["images"].append((truth[0], prev_img[0] - truth[0], *np.subtract(prev_img[1], truth[1])))
            belief = predict(belief, realised[r["pos"]], cal)
            prev_img, k_prev = r["img_after"], r["k"]
    out = {}
    for name, e in err.items():
        a = np.asarray(e).reshape(-1, 4)
        for label, sel in (("all", a[:, 0] >= 0.3), ("full", a[:, 0] >= FULL_KG)):
            s = a[sel]
            n = np.hypot(s[:, 2], s[:, 3])
            out[f"{name}_{label}"] = {"n": int(len(s)), "cog_rmse_mm": float(1000 * np.sqrt(np.mean(n ** 2))),
                                      "bias_mm": [float(1000 * s[:, 2].mean()), float(1000 * s[:, 3].mean())],
                                      "mass_rmse_g": float(1000 * np.sqrt(np.mean(s[:, 1] ** 2)))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a closed-loop run (not one that is evaluated)")
    ap.add_argument("--model", type=Path, required=True, help="the model directory the policy uses")
    ap.add_argument("--out", type=Path, help="write the calibration here (JSON)")
    ap.add_argument("--check", type=Path, help="instead: replay this calibration on the run and report")
    ap.add_argument("--inflation", type=float, nargs="+", default=list(INFLATIONS),
                    help="image-variance factors tried (default %(default)s; 1e9 is dead reckoning)")
    args = ap.parse_args(argv)
    if (args.out is None) == (args.check is None):
        ap.error("--out or --check: one of them")
    rows, geo = table(args.run, args.model)
    if args.check is not None:
        print(json.dumps(replay(rows, geo["realised"], load_calibration(args.check)), indent=1))
        return 0
    m = measure(rows, geo["realised"])
    counts = m.pop("counts")
    tried = {}
    for a in args.inflation:
        cal = Calibration(mass_edges_kg=EDGES, image_inflation=a, **m)
        tried[a] = replay(rows, geo["realised"], cal)
    best = min(tried, key=lambda a: tried[a]["fused_full"]["cog_rmse_mm"])
    cal = Calibration(mass_edges_kg=EDGES, image_inflation=best, **m, provenance={
        "run": str(args.run.resolve()), "model": str(args.model.resolve()), "counts": counts,
        "replay": {str(a): {k: v["cog_rmse_mm"] for k, v in r.items()} for a, r in tried.items()}})
    args.out.write_text(json.dumps(cal.to_json(), indent=1) + "\n")
    print(json.dumps({"inflation": best, **tried[best]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
