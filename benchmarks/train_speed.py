"""Full `train` on a run, on two CPU cores, from a cold preprocessing cache; then inference latency per prediction.

Bars (issue 6): the whole training (decoding every PNG, all fourteen CNNs, the BPNN, evaluation, report) ≤ 20 min;
one prediction (classifier → regressors → BPNN, batch of one, one thread) ≤ 10 ms. Prints the wall time per stage and the
latency's median and 95th percentile, networks only and from the PNG files on; writes them as JSON.

    python benchmarks/train_speed.py runs/20261212-085102-c9273f [--out bench-out/train-speed] [--warm-cache] \
        [-- more train arguments, e.g. --epochs 10]

The other processes on the machine count against the result: run it on an otherwise idle machine, and look at
`load_before` in the output to see how idle it was.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

TRAIN_BAR_S = 20 * 60
INFERENCE_BAR_MS = 10.0


def _latency(model_dir: Path, run: Path, cache: Path, n: int) -> dict:
    import torch

    from models.data import load_runs
    from models.model import load_model
    from models.preprocess import preprocess_state, state_images

    torch.set_num_threads(1)
    model = load_model(model_dir)
    rs = load_runs([run])
    test = set(json.loads((model_dir / "data.json").read_text())["cycles"]["test"])
    samples = [s for s in rs.samples if s.key in test][:n]
    x = torch.from_numpy(state_images(samples, rs.box, model.config.pre, cache))
    xy = [[0.2, 0.125]]

    def once(i: int, from_png: bool) -> float:
        t0 = time.perf_counter()
        xi = torch.from_numpy(preprocess_state(samples[i].images, rs.box, model.config.pre)[None]) if from_png \
            else x[i:i + 1]
        s = model.estimate_state(xi)
        model.loads_after(s["mass"], s["cog"], [0.45], xy)
        return 1000 * (time.perf_counter() - t0)

    out = {}
    for name, png in (("networks", False), ("from_png", True)):
        for i in range(5):
            once(i % len(samples), png)
        ms = sorted(once(i, png) for i in range(len(samples)))
        out[name] = {"median_ms": statistics.median(ms), "p95_ms": ms[int(0.95 * (len(ms) - 1))], "n": len(ms)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, default=Path("bench-out/train-speed"))
    ap.add_argument("--warm-cache", action="store_true", help="reuse the default preprocessing cache (not cold)")
    ap.add_argument("--latency-n", type=int, default=300)
    args, extra = ap.parse_known_args()
    cores = sorted(os.sched_getaffinity(0))[:2]
    os.sched_setaffinity(0, set(cores))

    import torch

    from models.train import train_main

    torch.set_num_threads(2)
    load_before = os.getloadavg()
    tmp = None
    if args.warm_cache:
        cache = None
    else:
        tmp = Path(tempfile.mkdtemp(prefix="pspd-cache-"))
        cache = tmp
    if args.out.exists():
        shutil.rmtree(args.out)
    extra = [a for a in extra if a != "--"]
    t0 = time.perf_counter()
    cmd = [str(args.run), "--out", str(args.out.parent), "--name", args.out.name] + (
        ["--cache", str(cache)] if cache else []) + extra
    rc = train_main(cmd)
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"train failed with exit status {rc}")
    metrics = json.loads((args.out / "metrics.json").read_text())
    from models.preprocess import default_cache_dir

    lat = _latency(args.out, args.run, cache or default_cache_dir(), args.latency_n)
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    result = {"cores": cores, "threads": torch.get_num_threads(), "load_before": load_before,
              "load_after": os.getloadavg(), "cold_cache": not args.warm_cache, "train_wall_s": wall,
              "stages_s": metrics["train_seconds"], "latency": lat,
              "train_ok": wall <= TRAIN_BAR_S, "inference_ok": lat["networks"]["median_ms"] <= INFERENCE_BAR_MS}
    (args.out / "train_speed.json").write_text(json.dumps(result, indent=1) + "\n")
    print(f"train: {wall / 60:.1f} min (bar {TRAIN_BAR_S / 60:.0f} min) — "
          + ", ".join(f"{k} {v:.0f} s" for k, v in metrics["train_seconds"].items()))
    print(f"inference: {lat['networks']['median_ms']:.2f} ms median, {lat['networks']['p95_ms']:.2f} ms p95 "
          f"(networks); {lat['from_png']['median_ms']:.2f} ms from PNG (bar {INFERENCE_BAR_MS:.0f} ms)")
    print(f"load average before {load_before[0]:.2f}, after {result['load_after'][0]:.2f}")


if __name__ == "__main__":
    main()
