"""Benchmark: how many epochs a campaign round's warm start needs, measured against a fresh train on the same data.

A campaign's round r trains `--from` round r − 1's model on every run so far, for `ModelConfig.warm_epochs`
(classifier 8, mass 5, CoG 5, single stage 6, BPNN 150) instead of `epochs` (40, 6, 12, 16, 400). Whether that
schedule is enough is a measurement: this benchmark warm-starts a round-0 model on round 0's and round 1's runs
under several schedules, trains a fresh model on the same runs, and tests every one on the same test cycles (the
warm starts keep the old model's split and draw the new run's fills with the same seed; the fresh train gets exactly
their test fills), so the figures differ only by the schedule.

A schedule is `current` (the config's warm epochs), `fX` (X × the fresh epochs of every stage, rounded, at least 1)
or `fresh` (a fresh train); a warm one trains at the config's `warm_lr_scale` of the learning rates (0.25), or at Y
with `@lrY` (`current@lr1`: the full rates, the warm start before that scale). Each variant is trained in this
process, one after another, with `--workers` processes and `--threads` torch threads; CPU is this process's and its
finished children's user + system time.

    python benchmarks/warm_schedule.py --round0 RUN0 --model MODEL0 --round1 RUN1 --out DIR \\
        --variants current,f0.5,fresh --cache CACHE

MODEL0 must be a model `train` made on RUN0 alone (`train RUN0`); RUN1 another run of the same rig and protocol.
Writes DIR/<variant>/ (a model directory each) and DIR/warm_schedule.json, and prints one line per variant.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from models.model import DATA, read_config
from models.progress import Reporter
from models.train import run_training


def cpu_s() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def schedule(name: str, fresh: dict, current: dict, current_scale: float) -> tuple[dict | None, float]:
    """(warm epochs or None for a fresh train, the warm start's learning-rate scale) of a variant's name."""
    base, _, lr = name.partition("@lr")
    scale = float(lr) if lr else current_scale
    if base == "fresh":
        if lr:
            raise SystemExit(f"--variants: {name}: a learning-rate scale applies to warm starts only")
        return None, 1.0
    if base == "current":
        return dict(current), scale
    if base.startswith("f"):
        try:
            f = float(base[1:])
        except ValueError:
            f = -1.0
        if f > 0:
            return {k: max(1, int(round(f * v))) for k, v in fresh.items()}, scale
    raise SystemExit(f"--variants: {name!r} is not current, fresh or fX (X > 0), optionally with @lrY")


def test_fills(model_dir: Path) -> list[str]:
    assignment = json.loads((model_dir / DATA).read_text())["assignment"]
    return sorted(k for k, split in assignment.items() if split == "test")


def figures(m: dict) -> dict:
    return {"accuracy": m["classifier"]["accuracy"], "mass_rmse_kg": m["mass"]["two_stage"]["all"]["rmse"],
            "cog_rmse_m": m.get("cog", {}).get("two_stage", {}).get("all", {}).get("rmse"),
            "loads_rmse_kg": m["loads"]["model"]["rmse"], "loads_max_abs_error_kg": m["loads"]["model"]["max_abs_error"],
            "n_train": m["data"]["n"]["train"], "n_test": m["data"]["n"]["test"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--round0", type=Path, required=True, help="the run MODEL0 was trained on")
    p.add_argument("--model", type=Path, required=True, help="a model `train` made on --round0 alone")
    p.add_argument("--round1", type=Path, required=True, help="the new round's run")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--variants", default="current,f0.5,fresh",
                   help="comma-separated: current, fX, fresh, a warm one optionally @lrY (default: %(default)s)")
    p.add_argument("--cache", type=Path, help="train --cache")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    base_cfg = read_config(a.model)
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    plans = {v: schedule(v, base_cfg.epochs, base_cfg.warm_epochs, base_cfg.warm_lr_scale) for v in variants}
    a.out.mkdir(parents=True, exist_ok=True)
    results, fills = [], None
    # warm variants first: the fresh train takes their test fills
    for v in sorted(variants, key=lambda v: plans[v][0] is None):
        warm, lr_scale = plans[v]
        out = a.out / v.replace("@", "_")
        cfg = replace(base_cfg, views=[], box={}, positions=[], cameras={})
        if warm is not None:
            cfg = replace(cfg, warm_epochs=warm, warm_lr_scale=lr_scale)
        elif fills is None:
            raise SystemExit("--variants: a fresh train needs at least one warm variant before it (its test fills)")
        t0, c0 = time.perf_counter(), cpu_s()
        m = run_training([a.round0, a.round1], out, cfg, a.model if warm is not None else None, a.cache,
                         Reporter(quiet=True), a.workers, None if warm is not None else fills)
        wall, cpu = time.perf_counter() - t0, cpu_s() - c0
        if warm is not None and fills is None:
            fills = test_fills(out)
        row = {"variant": v, "warm": warm is not None, "epochs": warm or base_cfg.epochs, "lr_scale": lr_scale,
               "wall_s": wall, "cpu_s": cpu, "fit_s": {k: s for k, s in m["train_seconds"].items()
                                                       if k not in ("total", "prepare")},
               "test_fingerprint": json.loads((out / DATA).read_text())["fingerprint"]["test"]["sha256"],
               "old": (m.get("retrain") or {}).get("old"), **figures(m)}
        results.append(row)
        e = row["epochs"]
        print(f"{v}: epochs {e['classifier']}/{e['mass']}/{e['single_stage']}/{e['cog']}/{e['bpnn']}, "
              f"wall {wall:.0f} s, CPU {cpu:.0f} s; test {row['n_test']}: accuracy {row['accuracy']:.4f}, "
              f"mass RMSE {row['mass_rmse_kg']:.4f} kg, loads RMSE {row['loads_rmse_kg']:.4f} kg, "
              f"max |error| {row['loads_max_abs_error_kg']:.3f} kg", flush=True)
        (a.out / "warm_schedule.json").write_text(json.dumps({"round0": str(a.round0), "round1": str(a.round1),
                                                              "model": str(a.model), "results": results}, indent=1))
    prints = {r["test_fingerprint"] for r in results}
    if len(prints) != 1:
        print(f"warning: the variants were tested on {len(prints)} different test sets", file=sys.stderr)
    if results and not math.isnan(results[0]["accuracy"]):
        old = next((r["old"] for r in results if r["old"]), None)
        if old:
            print(f"round-0 model on the same test cycles: accuracy {old['accuracy']:.4f}, "
                  f"loads RMSE {old['rmse']:.4f} kg, max |error| {old['max_abs_error']:.3f} kg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
