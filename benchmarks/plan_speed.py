"""One `plan` decision over the rig's grid on one CPU thread, images included: decoding and preprocessing the state's
PNGs, the image networks (classifier → that class's mass and CoG regressors), the BPNN over every grid point, the
scores and the ranking. One thread: torch's and OpenCV's. Bar (issue 18): ≤ 50 ms, median of at least 20 decisions.

    python benchmarks/plan_speed.py [--model DIR] [--run RUN] [--repeats 30] [--search] [--out bench-out/plan-speed]

Without `--run` it collects a small run first (`collect --positions 1 --cycles 3`, a few seconds) for real
640 × 480 photographs. Without `--model` it builds a model of `train`'s default size (72 × 96 px, the compact CNNs
of 16 base channels, BPNN 6 → 64 → 64 → 4) with untrained weights for that run's views and box: the time of a
decision does not depend on the weights' values, only on their shapes (the classifier picks which regressors run;
each class's are the same size). Decisions cycle over the run's states so the PNGs are decoded each time, as they
would be on a truck (the OS's file cache holds them: reading from a camera is not part of the decision).

Prints the median, the 95th percentile and the parts (preprocessing, image networks, BPNN and scoring), with the
load average before and after, and writes them as JSON. Other processes on the machine count against the result.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BAR_MS = 50.0


def _collect(out: Path) -> Path:
    subprocess.run([sys.executable, "-m", "orchestrator.cli", "--quiet", "--positions", "1", "--cycles", "3",
                    "--out", str(out)], check=True, capture_output=True, text=True)
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    return run


def _default_model(run: Path, where: Path) -> Path:
    """A model of `train`'s default configuration for this run's views and box, untrained, saved and reloaded."""
    import torch

    from models.data import load_runs
    from models.model import ModelConfig, PSPDModel

    rs = load_runs([run])
    cameras = {im.view: {"position": list(im.position), "quaternion": list(im.quaternion),
                         "intrinsics": im.intrinsics} for im in rs.samples[0].images}
    cfg = ModelConfig(views=list(rs.views), box={"length_m": rs.box.length_m, "width_m": rs.box.width_m,
                                                  "depth_m": rs.box.depth_m}, cameras=cameras)
    torch.manual_seed(0)
    PSPDModel(cfg).save(where)
    return where


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, help="a model directory (default: train's default size, untrained)")
    ap.add_argument("--run", type=Path, help="a run whose states are planned on (default: collect a small one)")
    ap.add_argument("--repeats", type=int, default=30, help="timed decisions (default: 30; at least 20)")
    ap.add_argument("--search", action="store_true", help="also time the continuous search")
    ap.add_argument("--out", type=Path, default=Path("bench-out/plan-speed"), help="where the JSON goes")
    args = ap.parse_args(argv)
    if args.repeats < 20:
        ap.error("--repeats: at least 20")

    import cv2
    import torch

    from models.data import load_runs
    from models.model import load_model
    from models.plan import plan

    # One thread for everything: torch's and OpenCV's pools (OpenCV decodes and resizes on every core otherwise).
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run or _collect(Path(tmp) / "runs")
        model_dir = args.model or _default_model(run, Path(tmp) / "model")
        model = load_model(model_dir)
        states = [s.images for s in load_runs([run]).samples]
        out = {"bar_ms": BAR_MS, "threads": {"torch": torch.get_num_threads(), "opencv": cv2.getNumThreads()},
               "cpu_count": os.cpu_count(),
               "model": str(args.model) if args.model else "train's default size, untrained weights",
               "run": str(run), "states": len(states), "load_before": load_before}
        for mode in ("grid", "search") if args.search else ("grid",):
            for i in range(5):
                plan(model, states[i % len(states)], 0.44, candidates=mode)
            total, parts = [], []
            for i in range(args.repeats):
                t0 = time.perf_counter()
                r = plan(model, states[i % len(states)], 0.44, candidates=mode)
                total.append(1000 * (time.perf_counter() - t0))
                parts.append(r.timing_ms)
            ms = sorted(total)
            out[mode] = {"candidates": len(r.candidates), "n": len(ms), "median_ms": statistics.median(ms),
                         "p95_ms": ms[int(0.95 * (len(ms) - 1))], "min_ms": ms[0],
                         "parts_median_ms": {k: statistics.median(p[k] for p in parts)
                                             for k in ("preprocess", "images", "bpnn_and_scoring")}}
        out["load_after"] = os.getloadavg()
    out["met"] = out["grid"]["median_ms"] <= BAR_MS
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "plan_speed.json").write_text(json.dumps(out, indent=1) + "\n")
    for mode in ("grid", "search"):
        if mode in out:
            g = out[mode]
            p = g["parts_median_ms"]
            print(f"{mode}: {g['candidates']} candidates, median {g['median_ms']:.1f} ms, p95 {g['p95_ms']:.1f} ms "
                  f"over {g['n']} decisions (preprocessing {p['preprocess']:.1f}, image networks {p['images']:.1f}, "
                  f"BPNN + scoring {p['bpnn_and_scoring']:.1f})")
    print(f"bar {BAR_MS:.0f} ms (grid): {'met' if out['met'] else 'NOT met'}; one thread; load average "
          f"{load_before[0]:.2f} before, {out['load_after'][0]:.2f} after, {os.cpu_count()} cores")
    return 0 if out["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
