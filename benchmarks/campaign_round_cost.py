"""Benchmark: what a campaign round's warm-started `train` costs against a fresh `train` on the same data.

A small campaign (sim rig, fills of about 0.6 kg so a few cycles make several fills, small networks) runs to round 1
with `campaign`; then round 1's training is timed again, side by side with a fresh one: `train` on round 0's and
round 1's runs with the campaign's --test-fills and options, once `--from` round 0's model (what the campaign does)
and once from scratch, interleaved (the order alternating), `--reps` times each. Both find every state in the
preprocessing cache (the campaign's train decoded them already), so the figures compare training, not decoding.
Prints each pair's wall seconds, the medians and their ratio (warm / fresh), and the epochs each ran per stage.

    python benchmarks/campaign_round_cost.py                        # 2 positions, 12 then 6 cycles, 3 pairs
    python benchmarks/campaign_round_cost.py --positions 1 --reps 1 # a quicker look
    python benchmarks/campaign_round_cost.py --epochs 4             # train --epochs 4 (a warm start: 2)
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

from models.campaign import STAGES, round_cost
from models.campaign_config import load_config

PROTOCOL = """name = "round-cost"
[fill]
target_kg = 0.6
max_kg = 2.0
[stability]
timeout_s = 3.0
"""


def campaign_file(tmp: Path, a) -> Path:
    (tmp / "proto.toml").write_text(PROTOCOL)
    epochs = "" if a.epochs is None else f"epochs = {a.epochs}\n"
    text = f"""name = "round-cost"
[collect]
protocol = "{tmp / 'proto.toml'}"
positions = {a.positions}
initial_cycles = {a.initial}
round_cycles = {a.round}
[train]
size = "{a.size}"
base = {a.base}
{epochs}workers = 1
threads = 1
cache = "{tmp / 'cache'}"
[stop]
patience = 10
max_rounds = 1
"""
    path = tmp / "campaign.toml"
    path.write_text(text)
    return path


def timed_train(argv: list[str], model: Path) -> dict:
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "models.train", *argv], capture_output=True, text=True)
    wall = time.monotonic() - t0
    if done.returncode != 0:
        sys.exit(f"train exited {done.returncode}:\n{done.stderr}")
    cost = round_cost(model, None, wall)
    seconds = json.loads((model / "metrics.json").read_text())["train_seconds"]
    return {"wall_s": wall, "fit_s": sum(v for k, v in seconds.items() if k in STAGES), "epochs": cost["epochs"],
            "decoded": cost["decoded_states"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--positions", type=int, default=2)
    p.add_argument("--initial", type=int, default=12, help="cycles per position of round 0")
    p.add_argument("--round", type=int, default=6, help="cycles per position of round 1")
    p.add_argument("--size", default="32x32")
    p.add_argument("--base", type=int, default=4)
    p.add_argument("--epochs", type=int, default=None, help="train --epochs; default: train's schedules")
    p.add_argument("--reps", type=int, default=3, help="pairs (warm, fresh) timed")
    p.add_argument("--keep", type=Path, help="work here (and keep it) instead of a temporary folder")
    a = p.parse_args()
    tmp = Path(a.keep or tempfile.mkdtemp(prefix="round-cost-"))
    tmp.mkdir(parents=True, exist_ok=True)
    cfg = campaign_file(tmp, a)
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "models.campaign", str(cfg), "--out", str(tmp / "campaigns")],
                          capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"campaign exited {done.returncode}:\n{done.stderr}")
    camp = Path(done.stdout.strip())
    state = json.loads((camp / "state.json").read_text())
    print(f"campaign: {time.monotonic() - t0:.0f} s; {camp}")
    print((camp / "log.txt").read_text().rstrip())
    runs = [str(camp / r["run"]) for r in state["rounds"]]
    base = [*runs, "--out", str(tmp / "models"), "--quiet", "--test-fills", str(camp / "test-fills.json"),
            *load_config(cfg)[0].train.args()]
    warm_from = str(camp / state["rounds"][0]["model"])
    rows = {"warm": [], "fresh": []}
    for i in range(a.reps):
        for kind in (("warm", "fresh") if i % 2 == 0 else ("fresh", "warm")):
            name = f"{kind}-{i}"
            argv = base + ["--name", name] + (["--from", warm_from] if kind == "warm" else [])
            r = timed_train(argv, tmp / "models" / name)
            rows[kind].append(r)
            print(f"pair {i}: {kind:5s} train {r['wall_s']:6.1f} s wall ({r['fit_s']:6.1f} s fitting), epochs "
                  f"{r['epochs']}, {r['decoded']} states decoded", flush=True)
    med = {k: statistics.median(r["wall_s"] for r in v) for k, v in rows.items()}
    fit = {k: statistics.median(r["fit_s"] for r in v) for k, v in rows.items()}
    n = sum(json.loads((camp / state["rounds"][1]["model"] / "metrics.json").read_text())["data"]["n"].values())
    print(f"size: {a.positions} position(s), {a.initial} + {a.round} cycles per position ({n} states), "
          f"{a.size} px, base {a.base}, epochs {'train defaults' if a.epochs is None else a.epochs}; "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"median of {a.reps}: warm start {med['warm']:.1f} s, fresh {med['fresh']:.1f} s, ratio "
          f"{med['warm'] / med['fresh']:.2f} (fitting alone: {fit['warm']:.1f} s vs {fit['fresh']:.1f} s, ratio "
          f"{fit['warm'] / fit['fresh']:.2f}); the campaign's own round 1 train: "
          f"{state['rounds'][1]['cost']['train_s']:.1f} s")


if __name__ == "__main__":
    main()
