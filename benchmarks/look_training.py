"""Benchmark: which `train --look-training` approach makes a model survive photographs of a look it never saw
(issue 20, item 2).

Every approach is trained with `train` on the same run, with the same seed, split and epochs, one after the other
(each a `train` process of its own, `--workers` processes; its wall and CPU seconds are recorded), then evaluated
with `evaluate` on the same held-out runs, each on its own: an in-distribution one (the training run's look, another
seed) and runs of other looks. Prints, per approach and held-out run, classifier accuracy, mass RMSE (two-stage),
loads RMSE and loads max |error|, then the issue's bars on each unseen look against the same approach's
in-distribution run (loads and mass RMSE ≤ 1.5 ×, accuracy at most 3 points below), and writes it all as JSON.
A model already in OUT/models/<approach> with the same approach and options is reused (say so), so a stopped
benchmark resumes; `--model NAME=DIR` uses an existing model for an approach (its options are shown beside).

    python benchmarks/look_training.py --train RUN --held-out default=RUN1 --held-out randomise=RUN2 \\
        --held-out lab=RUN3 --out /tmp/look                          # none, augment, normalise, equalise
    python benchmarks/look_training.py ... --approaches none,augment+normalise --epochs 10
    python benchmarks/look_training.py --table /tmp/look/look_training.json   # print the tables again
    python benchmarks/look_training.py --train RUN_A --train RUN_B ...    # trained on both runs together
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

from models.evaluate import evaluate_runs
from models.look_training import APPROACHES

DEFAULT_APPROACHES = ("none", "augment", "normalise", "equalise")
BAR_RATIO, BAR_POINTS = 1.5, 3.0


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def options_of(model: Path) -> dict:
    """What makes two models comparable: approach, seed, epochs, size, architecture, classifier."""
    cfg = json.loads((model / "config.json").read_text())
    return {"approach": (cfg.get("input") or {}).get("approach", "none"), "seed": cfg["seed"],
            "epochs": cfg["epochs"], "size": [cfg["preprocess"]["height"], cfg["preprocess"]["width"]],
            "architecture": cfg["architecture"], "classifier": cfg["classifier"]["kind"]}


def train_one(a, name: str, model: Path) -> dict:
    """`train` for one approach, in a process of its own; its wall and CPU seconds."""
    cmd = [sys.executable, "-m", "models.train", *map(str, a.train), "--out", str(model.parent), "--name", model.name,
           "--look-training", name, "--seed", str(a.seed), "--workers", str(a.workers), "--threads", str(a.threads),
           "--quiet"]
    if a.epochs is not None:
        cmd += ["--epochs", str(a.epochs)]
    if a.bpnn_epochs is not None:
        cmd += ["--bpnn-epochs", str(a.bpnn_epochs)]
    if a.cache is not None:
        cmd += ["--cache", str(a.cache)]
    print(f"[{time.strftime('%H:%M:%S')}] training {name}: {' '.join(cmd[2:])}", file=sys.stderr, flush=True)
    cpu0, t0 = _child_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"train for {name} exited {proc.returncode}")
    return {"wall_s": time.perf_counter() - t0, "cpu_s": _child_cpu() - cpu0, "load_after": os.getloadavg()}


def figures(m: dict) -> dict:
    """The four figures the issue's table shows, from an evaluation (or a model's metrics.json)."""
    return {"n": m["n"], "accuracy": m["classifier"]["accuracy"], "mass_rmse_kg": m["mass"]["two_stage"]["all"]["rmse"],
            "loads_rmse_kg": m["loads"]["model"]["rmse"], "loads_max_abs_kg": m["loads"]["model"]["max_abs_error"],
            "cog_rmse_m": m["cog"]["two_stage"]["all"]["rmse"]}


def bars(result: dict, reference: str) -> dict:
    """Per unseen look: loads and mass RMSE as multiples of the in-distribution run's, accuracy drop in points."""
    ref = result["held_out"][reference]
    out = {}
    for name, f in result["held_out"].items():
        if name == reference:
            continue
        loads, mass = f["loads_rmse_kg"] / ref["loads_rmse_kg"], f["mass_rmse_kg"] / ref["mass_rmse_kg"]
        drop = 100 * (ref["accuracy"] - f["accuracy"])
        out[name] = {"loads_ratio": loads, "mass_ratio": mass, "accuracy_drop_points": drop,
                     "passes": bool(loads <= BAR_RATIO and mass <= BAR_RATIO and drop <= BAR_POINTS)}
    return out


def print_tables(doc: dict) -> None:
    print(f"trained on {doc['train']} ({doc['n_train']} training states); held out: "
          + ", ".join(f"{k} = {v}" for k, v in doc["held_out_runs"].items()))
    print("\n| approach | held-out run | n | accuracy | mass RMSE kg | loads RMSE kg | loads max abs kg |")
    print("|---|---|---|---|---|---|---|")
    for name, r in doc["approaches"].items():
        rows = [("own test split", r["own_test"])] + list(r["held_out"].items())
        for run, f in rows:
            print(f"| {name} | {run} | {f['n']} | {100 * f['accuracy']:.1f} % | {f['mass_rmse_kg']:.3f} | "
                  f"{f['loads_rmse_kg']:.3f} | {f['loads_max_abs_kg']:.3f} |")
    ref = doc["reference"]
    print(f"\nbars on each unseen look against the same approach's '{ref}' run: loads and mass RMSE "
          f"≤ {BAR_RATIO} ×, accuracy at most {BAR_POINTS:g} points below")
    print("| approach | look | loads RMSE × | mass RMSE × | accuracy drop, points | passes |")
    print("|---|---|---|---|---|---|")
    for name, r in doc["approaches"].items():
        for look, b in r["bars"].items():
            print(f"| {name} | {look} | {b['loads_ratio']:.2f} | {b['mass_ratio']:.2f} | "
                  f"{b['accuracy_drop_points']:.1f} | {'yes' if b['passes'] else 'no'} |")
    print("\n| approach | options | train wall s | train CPU s |")
    print("|---|---|---|---|")
    for name, r in doc["approaches"].items():
        o = r["options"]
        t = r.get("train") or {}
        cpu = "–" if t.get("cpu_s") is None else f"{t['cpu_s']:.0f}"
        print(f"| {name} | seed {o['seed']}, epochs {o['epochs']}, {o['size'][0]}x{o['size'][1]} | "
              f"{t.get('wall_s', float('nan')):.0f} | {cpu} |" + (" (train's own figure)" if t.get("from") else ""))


def _pairs(items: list[str], flag: str) -> dict[str, Path]:
    out = {}
    for it in items or []:
        name, sep, path = it.partition("=")
        if not sep or not name:
            raise SystemExit(f"{flag} wants NAME=PATH, not {it!r}")
        out[name] = Path(path)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train", type=Path, action="append", help="the run every approach is trained on (repeat for "
                   "several: trained on all of them together, as `train RUN1 RUN2` does)")
    p.add_argument("--held-out", action="append", metavar="NAME=RUN", help="a held-out run, evaluated on its own; "
                   "the first (or --reference) is the in-distribution one")
    p.add_argument("--reference", help="the held-out run the bars compare with (default: the first)")
    p.add_argument("--approaches", default=",".join(DEFAULT_APPROACHES),
                   help=f"comma-separated, of {', '.join(APPROACHES)} (default: {','.join(DEFAULT_APPROACHES)})")
    p.add_argument("--model", action="append", metavar="NAME=DIR", help="use this trained model for approach NAME")
    p.add_argument("--epochs", type=int, help="train --epochs (default: the config's)")
    p.add_argument("--bpnn-epochs", type=int, help="train --bpnn-epochs (default: the config's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="train --workers")
    p.add_argument("--threads", type=int, default=2, help="train --threads, and the torch threads of the "
                   "evaluations here (default 2)")
    p.add_argument("--cache", type=Path, help="preprocessed-image cache (default: train's)")
    p.add_argument("--out", type=Path, help="folder for the models and look_training.json")
    p.add_argument("--table", type=Path, metavar="JSON", help="only print the tables of an earlier result")
    a = p.parse_args(argv)
    if a.table:
        print_tables(json.loads(a.table.read_text()))
        return 0
    if a.train is None or a.out is None or not a.held_out:
        p.error("--train, --out and at least one --held-out are needed (or --table)")
    held = _pairs(a.held_out, "--held-out")
    given = _pairs(a.model, "--model")
    names = [n for n in a.approaches.split(",") if n]
    unknown = [n for n in names + list(given) if n not in APPROACHES]
    if unknown:
        raise SystemExit(f"--approaches/--model: unknown approach {unknown[0]!r}; known: {', '.join(APPROACHES)}")
    reference = a.reference or next(iter(held))
    if reference not in held:
        raise SystemExit(f"--reference {reference!r} is none of the held-out runs {list(held)}")
    torch.set_num_threads(max(1, a.threads))
    out_json = a.out / "look_training.json"
    doc = json.loads(out_json.read_text()) if out_json.is_file() else {}
    doc.update({"train": ", ".join(map(str, a.train)), "held_out_runs": {k: str(v) for k, v in held.items()},
                "reference": reference, "load_at_start": os.getloadavg()})
    doc.setdefault("approaches", {})
    for name in names:
        model = given.get(name, a.out / "models" / name.replace("+", "-"))
        train = None
        if name in given:
            print(f"{name}: the given model {model}", file=sys.stderr)
        elif (model / "metrics.json").is_file() and options_of(model)["approach"] == name:
            print(f"{name}: reusing {model} (already trained)", file=sys.stderr)
            train = (doc["approaches"].get(name) or {}).get("train")
        else:
            train = train_one(a, name, model)
        metrics = json.loads((model / "metrics.json").read_text())
        if train is None:  # trained elsewhere or by an earlier benchmark whose record is lost: train's own figure
            train = {"wall_s": metrics["train_seconds"]["total"], "cpu_s": None, "from": "metrics.json"}
        r = {"model": str(model), "options": options_of(model), "train": train, "own_test": figures(metrics),
             "held_out": {}}
        doc["n_train"] = metrics["data"]["n"]["train"]
        for run_name, run in held.items():
            print(f"[{time.strftime('%H:%M:%S')}] evaluating {name} on {run_name}", file=sys.stderr, flush=True)
            r["held_out"][run_name] = figures(evaluate_runs(model, [run], a.cache))
        r["bars"] = bars(r, reference)
        doc["approaches"][name] = r
        a.out.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(doc, indent=1) + "\n")
    print_tables(doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
