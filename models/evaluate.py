"""`evaluate`: a trained model's metrics on runs, counting only cycles it never trained or validated on.

Examples:
    evaluate --model runs/models/model-20261212-101500 runs/20261213-090000-ab12cd
    evaluate --model runs/models/round2 runs/R3 runs/R4 --json > metrics.json

Cycles of a run the model was trained on are left out (its test cycles stay in), and the output says how many.
Dump coordinates are the model's realised positions (from its training fills); a commanded point it never saw
falls back to the realised position computed from the runs given.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

from models.data import load_runs, realised_by_key, to_arrays
from models.errors import ModelError, NoValidCyclesError
from models.model import DATA, load_model
from models.preprocess import state_images
from models.progress import Reporter, error
from models.train import _rows, evaluate


def evaluate_runs(model_dir: Path, runs: list[Path], cache_dir: Path | None = None,
                  rep: Reporter | None = None) -> dict:
    rep = rep or Reporter(quiet=True)
    model = load_model(model_dir)
    runset = load_runs(runs)
    if tuple(model.config.views) != runset.views:
        raise ModelError(f"{model_dir}: the model takes views {model.config.views}; the runs have {list(runset.views)}")
    seen: set[str] = set()
    data_file = Path(model_dir) / DATA
    if data_file.is_file():
        cycles = json.loads(data_file.read_text()).get("cycles", {})
        seen = set(cycles.get("train", [])) | set(cycles.get("val", []))
    keep = [i for i, s in enumerate(runset.samples) if s.key not in seen]
    if not keep:
        raise NoValidCyclesError("every usable cycle of these runs was used to train or validate this model")
    realised = {p["key"]: p["realised_xy_m"] for p in model.config.positions if p.get("realised_xy_m")}
    own = realised_by_key(runset.records)
    fallback = sorted(k for k in {s.position_key for s in runset.samples} if k not in realised)
    realised.update({k: own[k] for k in fallback if k in own})
    samples = [runset.samples[i] for i in keep]
    arrays = _rows(to_arrays(runset.samples, runset.box, realised), np.array(keep))
    n_img = sum(len(s.images) for s in samples)
    rep.stage("preprocess images", n_img)
    imgs = state_images(samples, runset.box, model.config.pre, cache_dir,
                        progress=lambda done, total: rep.update(n_img - total + done))
    rep.close()
    out = evaluate(model, samples, arrays, torch.from_numpy(imgs), runset.box)
    out["data"] = {"runs": [str(r) for r in runs], "run_ids": runset.run_ids, "n": len(samples),
                   "left_out_seen_in_training": len(runset.samples) - len(keep), "skipped": runset.skipped,
                   "positions_realised_from_these_runs": fallback}
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, metavar="DIR", help="model directory written by `train`")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    p.add_argument("--json", action="store_true", help="print every metric as JSON on stdout")
    p.add_argument("--cache", type=Path, help="preprocessed-image cache directory")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--quiet", action="store_true")
    return p


def evaluate_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, min(args.threads, os.cpu_count() or 1)))
    rep = Reporter(args.quiet or args.json)
    try:
        m = evaluate_runs(args.model, args.runs, args.cache, rep)
    except ModelError as e:
        rep.close()
        error("evaluate", str(e))
        return 2
    if args.json:
        slim = {k: v for k, v in m.items() if k not in ("errors", "scatter")}
        print(json.dumps(slim, indent=1))
        return 0
    from rich.console import Console
    from rich.table import Table

    con = Console()
    d = m["data"]
    con.print(f"{d['n']} cycles of {', '.join(d['run_ids'])} ({d['left_out_seen_in_training']} left out: the model "
              f"trained or validated on them)", highlight=False)
    t = Table()
    for c in ("stage", "metric", "model", "baseline", "better"):
        t.add_column(c)
    for r in m["stages"]:
        t.add_row(r["stage"], r["metric"], _f(r["model"]), f"{_f(r['baseline'])} ({r['baseline_name']})",
                  {True: "yes", False: "NO", None: "–"}[r["better"]])
    con.print(t)
    L = m["loads"]["model"]
    con.print(f"loads after the dump: RMSE {_f(L['rmse'])} kg, max error {_f(L['max_error'])} kg, min error "
              f"{_f(L['min_error'])} kg, Cauchy x0 {_f(L['cauchy']['x0'])} γ {_f(L['cauchy']['gamma'])}; "
              f"classifier accuracy {_f(m['classifier']['accuracy'])}; "
              f"{m['ms_per_prediction']['model']:.2f} ms per prediction", highlight=False)
    return 0


def _f(v) -> str:
    return "–" if v is None else f"{v:.4g}"


if __name__ == "__main__":
    sys.exit(evaluate_main())
