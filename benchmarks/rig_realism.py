"""Is a faster simulated rig still the same rig? Two rig configs on the same seeds, side by side (issue 16).

Each config runs whole fills through the real engine (nothing written: a sink keeps the cycle records) for every
seed, A and B interleaved seed by seed so a change in the machine's load falls on both, on one core. Printed per
config and as B / A:

- cost: CPU s per cycle (the engine's process time over its cycles, tares and emptying included), physics steps per
  pour, and dump 12 / dump 1 (median pour CPU s of a fill's 12th dump over its 1st);
- sensor vs simulator truth: |box mass after − truth| p95 (g), |CoG after − truth| p95 (mm), valid cycles only;
- the angle of repose of each settled fill (drivers.sim.pile.median_flank_slope_deg, just before the box is emptied);
- bucket mass, spill per dump (g), mean / p5 / p50 / p95;
- realised vs commanded dump position: the landed material's CoG (truth: the pile's moment after the dump less the
  one before, over the landed mass) against the commanded point, distance mm mean / p50 / p95.

A figure is flagged `!` when B / A leaves 1 ± 5 % (the issue's bar; the angle of repose must stay in 35–40°). To
tell a real change from noise, A's 90 % bootstrap interval (its cycles resampled, 200 times) is printed beside it: a
B outside it has moved by more than A's own sampling spread. `--save F` keeps both configs' runs (JSON).

    python benchmarks/rig_realism.py --b-set physics.solver_iterations=5 [--seeds 0 1 2] [--fills 2]
    python benchmarks/rig_realism.py --a rigs/sim.toml --b my-fast-rig.toml

`--a` / `--b` take a rig file or `sim` (the defaults); `--a-set` / `--b-set KEY=VALUE` (repeatable; the value is
TOML) change one key of the rig config, e.g. `material.particle_radius_m=0.009`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import tomllib
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


class KeepSink:
    def __init__(self) -> None:
        self.records: list[dict] = []

    def event(self, kind, state, cycle, data) -> None:
        pass

    def commit(self, record, images, loads) -> None:
        self.records.append(record)


def rig_config(choice: str, sets: list[str]):
    """The SimRigConfig of a rig file (or `sim`) with KEY=VALUE overrides; a bad key or value names itself."""
    from drivers.rigs.sim import SimRigConfig
    from orchestrator.rigs import load_rig_config

    data = load_rig_config(choice)
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--a-set/--b-set {item!r}: expected KEY=VALUE, e.g. physics.solver_iterations=5")
        try:
            parsed = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value
        node = data
        *path, last = key.split(".")
        for part in path:
            node = node.setdefault(part, {})
        node[last] = parsed
    return SimRigConfig.model_validate(data)


def run_one(config, seed: int, fills: int, positions: int) -> dict:
    """Whole fills of one config and seed: records, pours (dump index, CPU s, steps), settled-fill slopes, CPU s."""
    from drivers.rigs.sim import build_sim_rig
    from drivers.sim.pile import median_flank_slope_deg
    from orchestrator.engine import CycleEngine, WorkPlan
    from orchestrator.rigs import payload_estimator
    from protocols.schema import Protocol

    rig = build_sim_rig(config, seed=seed)
    world = rig.sim.world
    pours: list[tuple[int, float, int]] = []
    slopes: list[float] = []
    inner_pour = world.pour

    def pour(*a, **kw):
        c0 = time.process_time()
        res = inner_pour(*a, **kw)
        pours.append((world.truth()["dumps_in_fill"], time.process_time() - c0, res.steps))
        return res

    world.pour = pour
    done = {"n": 0}

    class Stopper:
        """Measure the settled pile, then stop after `fills` fills (when a fill's box is to be emptied)."""

        def __init__(self, op):
            self.op = op

        def request(self, step, message, timeout_s=None):
            slopes.append(median_flank_slope_deg(world.pile))
            done["n"] += 1
            if done["n"] >= fills:
                engine.flags.soft.set()
            return self.op.request(step, message, timeout_s)

    rig.operator = Stopper(rig.operator)
    sink = KeepSink()
    protocol = Protocol().with_overrides(positions=positions, cycles=10_000)
    engine = CycleEngine(rig, protocol, sink, WorkPlan(1, 1, 1, seed, {p: 10_000 for p in range(1, positions + 1)}),
                         payload_estimator=payload_estimator(rig.models["dump"]))
    c0 = time.process_time()
    engine.run()
    cpu = time.process_time() - c0
    rig.close()
    return {"records": sink.records, "pours": pours, "slopes": slopes, "cpu_s": cpu}


def bootstrap(runs: list[dict], n: int = 200, seed: int = 0) -> dict[str, tuple[float, float]]:
    """5th and 95th percentiles of each figure over `n` resamples of each run's fills (with replacement)."""
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(n):
        sample = []
        for run in runs:
            fills = sorted({r["fill_id"] for r in run["records"]})
            pick = [fills[i] for i in rng.integers(0, len(fills), len(fills))]
            recs = [dict(r, fill_id=f"{r['fill_id']}#{k}") for k, f in enumerate(pick)
                    for r in run["records"] if r["fill_id"] == f]
            sample.append({**run, "records": recs})
        draws.append(figures(sample))
    return {k: (float(np.nanpercentile([d[k] for d in draws], 5)), float(np.nanpercentile([d[k] for d in draws], 95)))
            for k in draws[0]}


def figures(runs: list[dict]) -> dict[str, float]:
    """The realism and cost figures of a config's runs (all seeds pooled)."""
    recs = [r for run in runs for r in run["records"]]
    valid = [r for r in recs if r["valid"] and r.get("sim_truth")]
    mass_err = [abs(r["box_mass_after_kg"] - r["sim_truth"]["box_mass_after_kg"]) * 1000 for r in valid]
    cog_err = [1000 * float(np.hypot(*np.subtract(r["cog_after_m"], r["sim_truth"]["cog_after_m"])))
               for r in valid if r["cog_after_m"] and r["sim_truth"]["cog_after_m"]]
    bucket = [r["sim_truth"]["bucket_mass_kg"] * 1000 for r in recs if (r.get("sim_truth") or {}).get("bucket_mass_kg")]
    spill = [r["sim_truth"]["spill_kg"] * 1000 for r in recs if (r.get("sim_truth") or {}).get("spill_kg") is not None]
    offsets = []
    for run in runs:
        prev = {}
        for r in run["records"]:
            t = r.get("sim_truth") or {}
            m1, c1 = t.get("box_mass_after_kg"), t.get("cog_after_m")
            m0, c0 = prev.get(r["fill_id"], (0.0, None))
            landed = t.get("landed_kg")
            if landed and landed > 0.02 and c1 is not None:
                moment = np.multiply(m1, c1) - (np.multiply(m0, c0) if c0 is not None else 0.0)
                offsets.append(1000 * float(np.hypot(*(moment / (m1 - m0) - np.asarray(r["commanded_xy_m"])))))
            if m1 is not None:
                prev[r["fill_id"]] = (m1, c1)
    pours = [p for run in runs for p in run["pours"]]
    cpu1 = [c for d, c, _ in pours if d == 1]
    cpu12 = [c for d, c, _ in pours if d == 12]
    slopes = [s for run in runs for s in run["slopes"] if s == s]
    out = {
        "CPU s / cycle": sum(run["cpu_s"] for run in runs) / max(1, len(recs)),
        "steps / pour": statistics.mean(s for _, _, s in pours) if pours else float("nan"),
        "dump 12 / dump 1": statistics.median(cpu12) / statistics.median(cpu1) if cpu1 and cpu12 else float("nan"),
        "mass err p95 g": _pct(mass_err, 95),
        "CoG err p95 mm": _pct(cog_err, 95),
        "repose deg (median)": statistics.median(slopes) if slopes else float("nan"),
    }
    for name, vals in (("bucket g", bucket), ("spill g", spill), ("landed-commanded mm", offsets)):
        out[f"{name} mean"] = statistics.mean(vals) if vals else float("nan")
        for q in (5, 50, 95):
            out[f"{name} p{q}"] = _pct(vals, q)
    out["cycles"] = len(recs)
    return out


def _pct(vals, q) -> float:
    return float(np.percentile(vals, q)) if len(vals) else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: --b-set physics.solver_iterations=5 --seeds 0 1 2 --fills 2")
    ap.add_argument("--a", default="sim", help="rig file or 'sim' (default: sim)")
    ap.add_argument("--b", default="sim", help="rig file or 'sim' (default: sim)")
    ap.add_argument("--a-set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--b-set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--fills", type=int, default=2, help="whole fills per seed (each about 14 dumps)")
    ap.add_argument("--positions", type=int, default=9, help="positions of the protocol (one per fill, in turn)")
    ap.add_argument("--save", type=Path, help="write both configs' runs here (JSON)")
    a = ap.parse_args(argv)
    os.sched_setaffinity(0, {int(os.environ.get("PSPD_CORE", min(os.sched_getaffinity(0))))})  # one core
    cfg = {"A": rig_config(a.a, a.a_set), "B": rig_config(a.b, a.b_set)}
    print(f"A: {a.a} {' '.join(a.a_set)}\nB: {a.b} {' '.join(a.b_set)}\nseeds {a.seeds}, {a.fills} fills each; "
          f"load {os.getloadavg()[0]:.2f}")
    runs: dict[str, list[dict]] = {"A": [], "B": []}
    for seed in a.seeds:
        for name in ("A", "B"):
            runs[name].append(run_one(cfg[name], seed, a.fills, a.positions))
    if a.save:
        a.save.write_text(json.dumps({"a": [a.a, a.a_set], "b": [a.b, a.b_set], "runs": runs}))
    fa, fb = figures(runs["A"]), figures(runs["B"])
    spread = bootstrap(runs["A"])
    print(f"load {os.getloadavg()[0]:.2f} at the end\n")
    print(f"{'figure':<26}{'A':>10}{'B':>10}{'B / A':>8}   A's 90 % interval (fills resampled)")
    for k in fa:
        ratio = 1.0 if fb[k] == fa[k] else fb[k] / fa[k] if fa[k] else float("nan")
        flag = ""
        if k.startswith("repose"):
            flag = " !" if not 35.0 <= fb[k] <= 40.0 else ""
        elif not k.startswith(("CPU", "steps", "cycles", "dump 12")) and abs(ratio - 1) > 0.05:
            flag = " !"
        elif k == "dump 12 / dump 1" and fb[k] > 1.2:
            flag = " !"
        lo, hi = spread[k]
        print(f"{k:<26}{fa[k]:>10.3f}{fb[k]:>10.3f}{ratio:>8.3f}{flag:<2} {lo:.3f}..{hi:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
