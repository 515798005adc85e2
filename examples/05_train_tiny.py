"""Train the paper's model on a run, as small and fast as `train`'s options allow, and read what it wrote.

`train` splits the run's cycles by fill (train / validation / test, stratified by position), trains the two-stage
CNN (classifier → per-class mass and CoG regressors) and the BPNN, with their baselines, evaluates everything on
the held-out fills and writes a model directory: weights.safetensors, config.json, data.json (which cycle went
where), metrics.json, history.json and report.html. Here every network is at its smallest (16 × 16 px inputs, a
first layer of one channel, one epoch, one process): the point is the plumbing and the files, not accuracy.

    python examples/05_train_tiny.py [RUN] [--out MODEL_DIR]

RUN defaults to the newest run under runs/examples/runs/ (examples/04_audit_a_run.py collects one). About 10 s.
The last line printed is the model directory.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _common import DEFAULT_OUT, newest_run, run

SMALLEST = ["--size", "16x16", "--base", "1", "--epochs", "1", "--bpnn-epochs", "1", "--workers", "1",
            "--threads", "1"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", nargs="?", type=Path, help="a run directory (default: the newest under runs/examples/runs)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT / "models" / "tiny", help="the model directory to write")
    args = p.parse_args()
    run_dir = args.run or newest_run(DEFAULT_OUT / "runs")

    # train's --out is the folder the model is created in (as collect's is for runs), --name the model's folder in
    # it; a model is trained from scratch unless --from names one to warm-start from.
    if run("train", run_dir, "--out", args.out.parent, "--name", args.out.name, "--quiet", *SMALLEST,
           capture=True).returncode != 0:
        return 1

    m = json.loads((args.out / "metrics.json").read_text())
    n = m["data"]["n"]
    print(f"cycles: {n['train']} train, {n['val']} validation, {n['test']} test (split by fill)")
    print(f"test split: classifier accuracy {m['classifier']['accuracy']:.3f}, loads after the dump RMSE "
          f"{m['loads']['model']['rmse']:.4f} kg (model) vs {m['loads']['physics_measured_state']['rmse']:.4f} kg "
          f"(physics on the measured loads)")
    for row in m["stages"]:
        print(f"  {row['stage']:>22}, {row['metric']}: {row['model']:.4g} against {row['baseline']:.4g} "
              f"({row['baseline_name']})")
    print("files:", ", ".join(sorted(p.name for p in args.out.iterdir())))
    print(f"model: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
