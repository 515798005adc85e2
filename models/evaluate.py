"""`evaluate`: a trained model's metrics on runs, counting only cycles it never trained or validated on.

Examples:
    evaluate --model runs/models/model-20261212-101500 runs/20261213-090000-ab12cd
    evaluate --model runs/models/round2 runs/R3 runs/R4 --json > metrics.json

Cycles of a run the model was trained on are left out (its test cycles stay in), and the output says how many.
Dump coordinates are the model's realised positions (from its training fills); a commanded point it never saw
falls back to the realised position computed from the runs given.

`evaluate()` here is the one place the paper's metrics are computed for a model and its baselines: `train` calls it
on its test split, this command on the cycles of the runs given.

Output: the metrics on stdout (a table and a line), or with --json one JSON document and nothing else; progress and
errors on stderr. With fewer than 30 cycles the metrics carry a warning that they are not meaningful (on stderr, in
the text, and as "sample" in the JSON). The text and the JSON ("model") name the software that wrote the model.

What it was tested against: every report says the training runs' look (`train` records it in data.json; for an
older model it is read from the training runs' manifests, or "training look unknown") and each run's look, from
its manifest (models/look.py: renderer, `render.look` preset and parameters, or `render.randomise`). With several
runs it gives the metrics per run and per look beside the pooled ones, each marked same look as training or not
(JSON: "training_look", "runs": [{run, run_id, look, same_look_as_training, n, metrics, sample}], "by_look"), and
how the model was trained to depend less on the look (`train --look-training`; JSON: "model"."look_training"). The
model's own input transform (equalisation, per-image normalisation) is applied here as in training.

Exit codes: 0 evaluated, 2 usage or bad input (not a model directory, views the model does not take, no cycle the
model has not seen).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from models import metrics as M
from models.data import N_CLASSES, Arrays, Sample, check_run, load_runs, mass_class, realised_by_key, to_arrays
from models.errors import ModelError, NoValidCyclesError
from models.look import looks_label, run_look, runs_looks
from models.model import DATA, PSPDModel, load_model, read_software, software_text
from models.physics import physics_after
from models.preprocess import preprocess_state, state_images
from models.progress import Reporter, error


# --- the metrics (also what `train` reports on its test split) --------------------------------------------------------
def _ms_per_prediction(fn, n: int) -> float:
    fn(0)
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return 1000 * (time.perf_counter() - t0) / max(1, n)


def evaluate(model: PSPDModel, samples: list[Sample], a: Arrays, images: torch.Tensor, box,
             timing: int = 200) -> dict:
    """The paper's metrics for the model and each baseline on the given rows, and which stage beats its baseline."""
    model.eval()
    two = model.estimate_state(images)
    one = model.estimate_state_single(images)
    inclass = model.regress_in_class(images, a.cls)
    cog_t = np.where(a.has_cog[:, None], a.cog, np.nan)
    out: dict = {"n": len(samples), "sample": M.sample_size(len(samples))}
    majority = np.bincount(a.cls, minlength=N_CLASSES).argmax()
    out["classifier"] = M.classification(two["probs"], two["cls"], a.cls)
    out["classifier_baselines"] = {
        "single_stage_binned": M.classification(None, _bin(one["mass"]), a.cls),
        "majority_class": M.classification(None, np.full(len(a.cls), majority), a.cls)}
    out["mass"] = {"regressors_true_class": M.per_class_regression(inclass["mass"], a.mass, a.cls, True),
                   "two_stage": M.per_class_regression(two["mass"], a.mass, a.cls, True),
                   "single_stage": M.per_class_regression(one["mass"], a.mass, a.cls, True)}
    out["cog"] = {"regressors_true_class": M.per_class_regression(inclass["cog"], cog_t, a.cls, False),
                  "two_stage": M.per_class_regression(two["cog"], cog_t, a.cls, False),
                  "single_stage": M.per_class_regression(one["cog"], cog_t, a.cls, False)}
    bpnn_gt = model.loads_after(a.mass, a.cog, a.bucket, a.dump_xy)
    phys = physics_after(a.loads_before, a.bucket, a.dump_xy, box.length_m, box.width_m)
    pipe = model.loads_after(two["mass"], two["cog"], a.bucket, a.dump_xy)
    single = model.loads_after(one["mass"], one["cog"], a.bucket, a.dump_xy)
    out["loads"] = {"bpnn_measured_state": M.loads(bpnn_gt, a.loads_after),
                    "physics_measured_state": M.loads(phys, a.loads_after),
                    "model": M.loads(pipe, a.loads_after),
                    "single_stage_bpnn": M.loads(single, a.loads_after)}
    out["errors"] = {"model": (pipe - a.loads_after).ravel().round(5).tolist(),
                     "single_stage_bpnn": (single - a.loads_after).ravel().round(5).tolist(),
                     "physics_measured_state": (phys - a.loads_after).ravel().round(5).tolist(),
                     "bpnn_measured_state": (bpnn_gt - a.loads_after).ravel().round(5).tolist()}
    out["scatter"] = {"target": a.loads_after.round(5).tolist(), "model": pipe.round(5).tolist(),
                      "mass_target": a.mass.round(5).tolist(), "mass_model": two["mass"].round(5).tolist()}
    if timing:
        out["ms_per_prediction"] = timings(model, samples, images, a, box, timing)
    out["stages"] = stage_table(out)
    return out


def _bin(mass: np.ndarray) -> np.ndarray:
    return mass_class(mass).astype(np.int64)


def timings(model: PSPDModel, samples: list[Sample], images: torch.Tensor, a: Arrays, box, n: int) -> dict:
    """Milliseconds per single prediction (batch of one), networks only and from the PNG files on, on one thread.

    A batch of one gains little from a second thread, and on shared cores a second thread makes it far slower
    (each layer's parallel region waits for a thread the scheduler has parked), so predictions run on one.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _timings(model, samples, images, a, box, min(n, len(samples)))
    finally:
        torch.set_num_threads(threads)


def _timings(model: PSPDModel, samples: list[Sample], images: torch.Tensor, a: Arrays, box, n: int) -> dict:
    pre = model.config.pre

    def nets(i: int) -> None:
        s = model.estimate_state(images[i:i + 1])
        model.loads_after(s["mass"], s["cog"], a.bucket[i:i + 1], a.dump_xy[i:i + 1])

    def single(i: int) -> None:
        s = model.estimate_state_single(images[i:i + 1])
        model.loads_after(s["mass"], s["cog"], a.bucket[i:i + 1], a.dump_xy[i:i + 1])

    def from_png(i: int) -> None:
        x = torch.from_numpy(preprocess_state(samples[i].images, box, pre)[None])
        s = model.estimate_state(x)
        model.loads_after(s["mass"], s["cog"], a.bucket[i:i + 1], a.dump_xy[i:i + 1])

    def physics(i: int) -> None:
        physics_after(a.loads_before[i:i + 1], a.bucket[i:i + 1], a.dump_xy[i:i + 1], box.length_m, box.width_m)

    return {"model": _ms_per_prediction(nets, n), "model_from_png": _ms_per_prediction(from_png, min(n, 50)),
            "single_stage_bpnn": _ms_per_prediction(single, n), "physics": _ms_per_prediction(physics, n),
            "threads": torch.get_num_threads()}


def stage_table(m: dict) -> list[dict]:
    """Each learned stage against its baseline, on the same rows."""
    rows = []

    def row(stage, metric, model, baseline, baseline_name, higher=False):
        better = None if model is None or baseline is None else (model > baseline if higher else model < baseline)
        rows.append({"stage": stage, "metric": metric, "model": model, "baseline": baseline,
                     "baseline_name": baseline_name, "better": better})

    row("classifier", "accuracy", m["classifier"]["accuracy"],
        m["classifier_baselines"]["single_stage_binned"]["accuracy"], "single-stage CNN mass, binned", True)
    row("mass regressors", "RMSE kg", m["mass"]["two_stage"]["all"]["rmse"],
        m["mass"]["single_stage"]["all"]["rmse"], "single-stage CNN")
    row("CoG regressors", "RMSE m", m["cog"]["two_stage"]["all"]["rmse"],
        m["cog"]["single_stage"]["all"]["rmse"], "single-stage CNN")
    for key, label in (("rmse", "RMSE kg"), ("max_abs_error", "max abs error kg")):
        row("BPNN (measured state)", label, m["loads"]["bpnn_measured_state"].get(key),
            m["loads"]["physics_measured_state"].get(key), "physics: lever rule on the measured loads")
    for key, label in (("rmse", "RMSE kg"), ("max_abs_error", "max abs error kg")):
        row("whole model (images)", label, m["loads"]["model"].get(key),
            m["loads"]["single_stage_bpnn"].get(key), "single-stage CNN + BPNN")
    return rows


def take_rows(a: Arrays, idx: np.ndarray) -> Arrays:
    """The rows `idx` of every column: the cycles a model is evaluated on."""
    return Arrays(**{k: getattr(a, k)[idx] for k in a.__dataclass_fields__})


# --- the command ---------------------------------------------------------------------------------------------------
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
    arrays = take_rows(to_arrays(runset.samples, runset.box, realised), np.array(keep))
    n_img = sum(len(s.images) for s in samples)
    rep.stage("preprocess images", n_img)
    imgs = state_images(samples, runset.box, model.config.pre, cache_dir,
                        progress=lambda done, total: rep.update(n_img - total + done))
    rep.close()
    images = torch.from_numpy(imgs)
    out = evaluate(model, samples, arrays, images, runset.box)
    out["model"] = {"dir": str(model_dir), "software": read_software(model_dir),
                    "look_training": model.config.input_cfg.to_dict(), "equalise": model.config.pre.equalise}
    out["data"] = {"runs": [str(r) for r in runs], "run_ids": runset.run_ids, "n": len(samples),
                   "left_out_seen_in_training": len(runset.samples) - len(keep), "skipped": runset.skipped,
                   "positions_realised_from_these_runs": fallback}
    trained = training_looks(model_dir)
    out["training_look"] = {"known": trained is not None,
                            "label": "training look unknown" if trained is None else looks_label(trained),
                            "looks": trained}
    kept = set(keep)
    seen = Counter(s.run_id for i, s in enumerate(runset.samples) if i not in kept)
    out["runs"], out["by_look"] = robustness(model, runs, runset, samples, arrays, images, trained, seen, out)
    return out


# --- robustness: the metrics per run and per look, each run's look said and set against the training runs' ------------
def training_looks(model_dir: Path) -> list[dict] | None:
    """The looks of the runs the model was trained on: as `train` recorded them in data.json, else read from those
    runs' manifests if every one is still where data.json says; None when neither (the training look is unknown)."""
    data_file = Path(model_dir) / DATA
    try:
        data = json.loads(data_file.read_text())
    except (OSError, ValueError):
        return None
    if data.get("looks"):
        return data["looks"]
    paths = [Path(r) for r in data.get("runs", [])]
    if not paths:
        return None
    try:
        return runs_looks(paths)
    except ModelError:
        return None


def _summary(m: dict) -> dict:
    """The headline metrics of one evaluation, and its stage table: what a per-run or per-look row carries."""
    return {"loads_rmse_kg": m["loads"]["model"].get("rmse"),
            "loads_max_abs_error_kg": m["loads"]["model"].get("max_abs_error"),
            "classifier_accuracy": m["classifier"]["accuracy"],
            "mass_rmse_kg": m["mass"]["two_stage"]["all"]["rmse"],
            "cog_rmse_m": m["cog"]["two_stage"]["all"]["rmse"],
            "loads": m["loads"]["model"], "stages": m["stages"]}


def robustness(model: PSPDModel, runs: list[Path], runset, samples: list[Sample], a: Arrays, images: torch.Tensor,
               trained: list[dict] | None, seen_per_run: Counter, pooled: dict) -> tuple[list[dict], list[dict]]:
    """The metrics on each run's cycles and on each look's, each labelled with its look (from the run's manifest)
    and whether the training runs were of the same look (None when their look is unknown). `pooled`: the metrics on
    every row, reused where a run or a look holds them all."""
    train_keys = None if trained is None else {lk["key"] for lk in trained}

    def metrics_on(rows: list[int]) -> dict | None:
        if not rows:
            return None
        if len(rows) == len(samples):
            return _summary(pooled)
        idx = np.array(rows)
        return _summary(evaluate(model, [samples[i] for i in rows], take_rows(a, idx), images[idx], runset.box,
                                 timing=0))

    per_run, groups = [], {}
    for run, rid in zip(runs, runset.run_ids):
        look = run_look(check_run(run))
        same = None if train_keys is None else look["key"] in train_keys
        rows = [i for i, s in enumerate(samples) if s.run_id == rid]
        per_run.append({"run": str(run), "run_id": rid, "look": look, "same_look_as_training": same,
                        "n": len(rows), "left_out_seen_in_training": seen_per_run.get(rid, 0),
                        "metrics": metrics_on(rows), "sample": M.sample_size(len(rows))})
        g = groups.setdefault(look["key"], {"look": look, "same_look_as_training": same, "run_ids": [], "rows": []})
        g["run_ids"].append(rid)
        g["rows"].extend(rows)
    by_look = [{"look": g["look"], "same_look_as_training": g["same_look_as_training"], "run_ids": g["run_ids"],
                "n": len(g["rows"]), "metrics": metrics_on(g["rows"]), "sample": M.sample_size(len(g["rows"]))}
               for g in groups.values()]
    return per_run, by_look


def _parser() -> argparse.ArgumentParser:
    from orchestrator.verbs import parser

    p = parser("evaluate", __doc__)
    p.add_argument("--model", type=Path, required=True, metavar="DIR",
                   help="model directory written by `train` (required)")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run directories (cycles the model trained or "
                   "validated on are left out)")
    p.add_argument("--json", action="store_true", help="print every metric as one JSON document on stdout instead "
                   "of the table")
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="preprocessed-image cache; default: $PSPD_CACHE_DIR or ~/.cache/pspd-lab")
    p.add_argument("--threads", type=int, default=2, metavar="N", help="torch threads of this process")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr (--json implies it)")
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
    note = m["sample"]["warning"]
    if note:
        error("evaluate", note, level="warning")
    if args.json:
        slim = {k: v for k, v in m.items() if k not in ("errors", "scatter")}
        print(json.dumps(slim, indent=1))
        return 0
    from rich.console import Console
    from rich.table import Table

    con = Console()
    d = m["data"]
    c = M.caveat(m)
    con.print(f"model {args.model} ({software_text(m['model']['software'])})", highlight=False)
    tl = m["training_look"]
    con.print((f"trained on: {tl['label']}" if tl["known"] else tl["label"])
              + f"; look training: {m['model']['look_training']['approach']}", highlight=False)
    con.print(f"{d['n']} cycles of {', '.join(d['run_ids'])} ({d['left_out_seen_in_training']} left out: the model "
              f"trained or validated on them)", highlight=False)
    t = Table(caption=note)
    for col in ("stage", "metric", "model", "baseline", "better"):
        t.add_column(col)
    for r in m["stages"]:
        t.add_row(r["stage"], r["metric"], _f(r["model"]), f"{_f(r['baseline'])} ({r['baseline_name']})",
                  {True: "yes", False: "NO", None: "–"}[r["better"]])
    con.print(t)
    L = m["loads"]["model"]
    con.print(f"loads after the dump: RMSE {_f(L['rmse'])} kg, max error {_f(L['max_error'])} kg, min error "
              f"{_f(L['min_error'])} kg, Cauchy x0 {_f(L['cauchy']['x0'])} γ {_f(L['cauchy']['gamma'])}{c}; "
              f"classifier accuracy {_f(m['classifier']['accuracy'])}{c}; "
              f"{m['ms_per_prediction']['model']:.2f} ms per prediction", highlight=False)
    _print_robustness(con, m)
    return 0


_SAME = {True: "yes", False: "no", None: "unknown"}


def _print_robustness(con, m: dict) -> None:
    """What the model was tested against: each run's look and whether it is the training runs', with its headline
    metrics when there are several runs, and the same per look when a look has several runs."""
    runs = m["runs"]
    if len(runs) == 1:
        r = runs[0]
        con.print(f"tested on: {r['look']['label']} (same look as training: {_SAME[r['same_look_as_training']]})",
                  highlight=False)
        return
    con.print("per run:", highlight=False)
    for r in runs:
        con.print(f"  {r['run_id']}: {_robust_line(r)}", highlight=False)
    if len(m["by_look"]) < len(runs):
        con.print("per look:", highlight=False)
        for g in m["by_look"]:
            con.print(f"  {', '.join(g['run_ids'])}: {_robust_line(g)}", highlight=False)


def _robust_line(r: dict) -> str:
    """"lab look, same look as training: no; 2 cycles: loads RMSE … (2 test cycles: not meaningful)"."""
    head = f"{r['look']['label']}, same look as training: {_SAME[r['same_look_as_training']]}; {r['n']} cycles"
    x = r["metrics"]
    if x is None:
        return f"{head} (every one seen in training)"
    c = M.caveat(r)
    return (f"{head}: loads RMSE {_f(x['loads_rmse_kg'])} kg, max abs error {_f(x['loads_max_abs_error_kg'])} kg, "
            f"classifier accuracy {_f(x['classifier_accuracy'])}{c}")


def _f(v) -> str:
    return "–" if v is None else f"{v:.4g}"


if __name__ == "__main__":
    sys.exit(evaluate_main())
