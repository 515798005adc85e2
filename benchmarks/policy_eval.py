"""Where to dump next, judged: boxes filled under each closed-loop policy with the same seeds and the same digs.

Each policy's run is an ordinary `collect` run of the default protocol with a `[planner]` section (the product path:
protocols/schema.py's `Planner`, docs/plan.md "Closed-loop collection"), one worker, the same `--seed`: the same rig
seed, so the same dig stream. A fill counts when it ended full (box ≥ fill.target_kg, or the next dump could take it
past fill.max_kg), not when the run's budget cut it short; once a run holds `--fills` full fills it is stopped as
Ctrl+C stops it (the cycle in flight is finished; the fill it belongs to is not counted). Per policy, over those fills:

- the final CoG offset from the box's centre (mm, the load cells' reading after the fill's last dump; the simulator's
  truth beside it), its mean with a 95 % percentile-bootstrap interval (10 000 resamples, seeded);
- max cell / mean cell of the final loads (1 is even);
- the fraction of fills outside the balance tolerance: CoG offset > 20 mm or max/mean > 1.25 (docs/plan.md says why);
- whether the digs were the same: each fill's dig masses (the simulator's truth) compared, fill by fill, with the
  first policy's.

    python benchmarks/policy_eval.py --fills 50 --model /tmp/s7/models/base --out /tmp/policy-eval --jobs 2
    python benchmarks/policy_eval.py --analyse lever=RUN1 random=RUN2 ...      # figures of runs collected before

Writes the figures as JSON (`--json`, default docs/img/policy_eval.json) and a plot (`--plot`, default
docs/img/policy_eval.png): the fills' final CoGs in the box per policy, and each policy's mean offset with its
interval.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

POLICIES = ("model", "lever", "fixed", "random")
TOL_OFFSET_M = 0.020
TOL_BALANCE = 1.25
DUMPS_PER_FILL = 17  # cycles asked per wanted fill: a default fill takes 14-16 dumps of the sim's digs
FULL_KG = 5.0  # the boxes whose state decides the final CoG (the last dumps of a 6.5 kg fill start above it)


def protocol_text(policy: str, model: Path | None, bucket_kg: float, state: str = "images",
                  calibration: Path | None = None) -> str:
    lines = ['name = "policy-eval"', "[planner]", f'policy = "{policy}"', f"bucket_kg = {bucket_kg}"]
    if policy == "model":
        lines.append(f'model = "{model}"')
        if state != "images":
            lines += [f'state = "{state}"', f'state_calibration = "{Path(calibration).resolve()}"']
    return "\n".join(lines) + "\n"


def collect(policy: str, args) -> subprocess.Popen:
    out = args.out / policy
    out.mkdir(parents=True, exist_ok=True)
    proto = out / "protocol.toml"
    proto.write_text(protocol_text(policy, args.model, args.bucket_kg, args.state, args.state_calibration))
    total = args.fills * DUMPS_PER_FILL
    per_position = math.ceil(total / 9)
    exe = Path(sys.executable).with_name("collect")
    log = open(out / "collect.log", "w")
    return subprocess.Popen([str(exe), "--protocol", str(proto), "--positions", "9", "--cycles", str(per_position),
                             "--seed", str(args.seed), "--out", str(out), "--quiet"], stdout=subprocess.PIPE,
                            stderr=log, text=True)


def full_fills(out: Path, seen: dict) -> int:
    """Full fills so far in the run under `out` (each cycle.json read once: `seen` keeps them)."""
    runs = [p for p in out.iterdir() if p.is_dir()]
    if len(runs) != 1 or not (runs[0] / "manifest.json").is_file():
        return 0
    for p in (runs[0] / "cycles").glob("c*/cycle.json"):
        if p not in seen:
            try:
                seen[p] = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
    manifest = json.loads((runs[0] / "manifest.json").read_text())
    return sum(f["full"] for f in fills_of(manifest, sorted(seen.values(), key=lambda r: r["index"])))


def read_run(run: Path) -> tuple[dict, list[dict]]:
    manifest = json.loads((run / "manifest.json").read_text())
    recs = [json.loads(p.read_text()) for p in (run / "cycles").glob("*/cycle.json")]
    recs.sort(key=lambda r: r["index"])
    return manifest, recs


def fills_of(manifest: dict, recs: list[dict]) -> list[dict]:
    """The run's fills in order, each with its dumps and whether it ended full."""
    proto = manifest["protocol"]
    box = manifest["rig"]["description"]["box"] if "description" in manifest["rig"] else {}
    L, W = box.get("length_m", 0.40), box.get("width_m", 0.25)
    target, cap = proto["fill"]["target_kg"], proto["fill"]["max_kg"] - proto["validity"]["bucket_mass_max_kg"]
    by_fill: dict[str, list[dict]] = {}
    for r in recs:
        by_fill.setdefault(r["fill_id"], []).append(r)
    out = []
    for fid, cs in by_fill.items():
        cs.sort(key=lambda r: r["dump_index"])
        last = cs[-1]
        box_kg = last.get("box_mass_after_kg")
        full = box_kg is not None and (box_kg >= target or box_kg > cap)
        loads = last.get("loads_after_kg")
        cog = last.get("cog_after_m")
        truth = (last.get("sim_truth") or {}).get("cog_after_m")
        offset = None if cog is None else math.hypot(cog[0] - L / 2, cog[1] - W / 2)
        out.append({"fill_id": fid, "n": int(fid.rsplit(".", 1)[1]), "dumps": len(cs), "full": full,
                    "box_kg": box_kg, "cog_m": cog, "offset_m": offset,
                    "truth_offset_m": None if truth is None else math.hypot(truth[0] - L / 2, truth[1] - W / 2),
                    "balance": None if not loads or sum(loads) <= 0 else 4 * max(loads) / sum(loads),
                    "digs_kg": [round((c.get("sim_truth") or {}).get("bucket_mass_kg") or 0.0, 6) for c in cs],
                    "positions": [c["position_id"] for c in cs],
                    "valid": all(c["valid"] for c in cs)})
    out.sort(key=lambda f: f["n"])
    return out


def bootstrap_ci(x: np.ndarray, n: int = 10_000, seed: int = 18) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    means = rng.choice(x, size=(n, len(x)), replace=True).mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def figures(fills: list[dict]) -> dict:
    done = [f for f in fills if f["full"] and f["offset_m"] is not None]
    off = np.array([f["offset_m"] for f in done])
    bal = np.array([f["balance"] for f in done])
    truth = np.array([f["truth_offset_m"] for f in done if f["truth_offset_m"] is not None])
    lo, hi = bootstrap_ci(off)
    outside = (off > TOL_OFFSET_M) | (bal > TOL_BALANCE)
    return {"fills": len(done), "fills_cut_short": len(fills) - len(done),
            "offset_mm": {"mean": 1000 * float(off.mean()), "ci95": [1000 * lo, 1000 * hi],
                          "median": 1000 * float(np.median(off)), "max": 1000 * float(off.max())},
            "truth_offset_mm_mean": 1000 * float(truth.mean()) if len(truth) else None,
            "balance": {"mean": float(bal.mean()), "max": float(bal.max())},
            "outside_tolerance": {"fraction": float(outside.mean()), "count": int(outside.sum()),
                                  "by_offset": int((off > TOL_OFFSET_M).sum()),
                                  "by_balance": int((bal > TOL_BALANCE).sum())},
            "dumps_per_fill": float(np.mean([f["dumps"] for f in done])),
            "invalid_cycles_in_counted_fills": int(sum(not f["valid"] for f in done))}


def prediction_errors(recs: list[dict]) -> dict | None:
    """How far the policy's view of the box was from the load cells' (scored policies only): the state's mass and
    CoG before each dump against the measured loads before it (the model sees only photographs), and the CoG it
    predicted after the chosen dump against the one measured after it. mm and g: RMSE of the error's length, its mean,
    and for a CoG the RMSE over both coordinates, sqrt(mean(e²)), as `train`'s metrics.json gives it."""
    state_cog, state_mass, after_cog = [], [], []
    full_cog, images_cog, images_full_cog = [], [], []
    for r in recs:
        d = r.get("planner") or {}
        st = d.get("state") or {}
        if st.get("source") in (None, "none") or not r["valid"]:
            continue
        before = r.get("box_mass_before_kg") or 0
        if st.get("cog_m") and r.get("cog_before_m") and before > 0.3:
            state_cog.append(np.subtract(st["cog_m"], r["cog_before_m"]))
            if before >= FULL_KG:
                full_cog.append(state_cog[-1])
        # a fused state keeps what the image networks said beside it: their error on the same boxes
        seen = st.get("images") if st.get("source") == "fused" else None
        if seen and seen.get("cog_m") and r.get("cog_before_m") and before > 0.3:
            images_cog.append(np.subtract(seen["cog_m"], r["cog_before_m"]))
            if before >= FULL_KG:
                images_full_cog.append(images_cog[-1])
        if st.get("mass_kg") is not None and r.get("box_mass_before_kg") is not None:
            state_mass.append(st["mass_kg"] - r["box_mass_before_kg"])
        chosen = next((c for c in d.get("candidates") or [] if c["position_id"] == d.get("choice")), {})
        if chosen.get("cog_after_m") and r.get("cog_after_m"):
            after_cog.append(np.subtract(chosen["cog_after_m"], r["cog_after_m"]))
    if not state_mass:
        return None
    plan_ms = np.array([1000 * r["wall_s"]["plan"] for r in recs if "plan" in (r.get("wall_s") or {})])

    def stats(e, scale):
        e = np.asarray(e, dtype=float)
        norm = np.linalg.norm(e, axis=1) if e.ndim == 2 else np.abs(e)
        out = {"rmse": scale * float(np.sqrt(np.mean(norm ** 2))), "mean_abs": scale * float(norm.mean()), "n": len(e)}
        if e.ndim == 2:  # train's metrics.json convention too: the RMSE over both coordinates, sqrt(mean(e²))
            out["rmse_per_axis"] = scale * float(np.sqrt(np.mean(e ** 2)))
            out["bias_xy"] = [scale * float(v) for v in e.mean(axis=0)]
        return out

    return {"state_cog_mm (box over 0.3 kg)": stats(state_cog, 1000) if state_cog else None,
            f"state_cog_mm (box {FULL_KG:g} kg or more)": stats(full_cog, 1000) if full_cog else None,
            **({"images_cog_mm (box over 0.3 kg)": stats(images_cog, 1000),
                f"images_cog_mm (box {FULL_KG:g} kg or more)": stats(images_full_cog, 1000) if images_full_cog
                else None} if images_cog else {}),
            "state_mass_g": stats(state_mass, 1000),
            "cog_after_chosen_mm": stats(after_cog, 1000) if after_cog else None,
            "decision_ms": {"median": float(np.median(plan_ms)), "p95": float(np.percentile(plan_ms, 95))}
            if len(plan_ms) else None}


def same_digs(per_policy: dict[str, list[dict]]) -> dict:
    """Are the digs (the simulator's bucket masses) the first policy's? In dig order over the whole run (the rig's
    dig stream), and fill by fill (a fill ends when the box is full, so a policy that spills more, dumping by the
    walls, ends its fills a dump later or earlier and the later fills' digs shift)."""
    names = list(per_policy)
    seq = {k: [d for f in v for d in f["digs_kg"]] for k, v in per_policy.items()}
    ref = {f["n"]: f["digs_kg"] for f in per_policy[names[0]]}
    out = {}
    for name in names[1:]:
        n = min(len(seq[name]), len(seq[names[0]]))
        common = [f for f in per_policy[name] if f["n"] in ref and f["full"]]
        out[name] = {"against": names[0], "digs_compared": n,
                     "identical_digs_in_order": int(sum(a == b for a, b in zip(seq[name][:n], seq[names[0]][:n]))),
                     "fills_compared": len(common),
                     "identical_fills": int(sum(f["digs_kg"] == ref[f["n"]] for f in common))}
    return out


def plot(result: dict, per_policy: dict[str, list[dict]], path: Path, box=(0.40, 0.25)) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(per_policy)
    colours = {"model": "tab:blue", "lever": "tab:green", "fixed": "tab:red", "random": "tab:orange",
               "model+cl": "tab:purple", "model+mixed": "tab:cyan", "model+fused": "tab:brown",
               "model+mixed+fused": "tab:pink"}
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [1.2, 1.3]})
    L, W = box
    ax.add_patch(plt.Rectangle((0, 0), L, W, fill=False, lw=1.5))
    ax.add_patch(plt.Circle((L / 2, W / 2), TOL_OFFSET_M, fill=False, ls="--", color="grey"))
    for name in names:
        pts = np.array([f["cog_m"] for f in per_policy[name] if f["full"] and f["cog_m"] is not None])
        ax.scatter(pts[:, 0], pts[:, 1], s=12, alpha=0.7, color=colours.get(name), label=name)
    ax.set_xlim(-0.01, L + 0.01)
    ax.set_ylim(-0.01, W + 0.01)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, box frame)")
    ax.set_ylabel("y (m)")
    ax.set_title("final CoG of each fill (dashed: 20 mm of the centre)")
    ax.legend(loc="upper right", fontsize=8)
    for i, name in enumerate(names):
        r = result["policies"][name]
        m, (lo, hi) = r["offset_mm"]["mean"], r["offset_mm"]["ci95"]
        bx.errorbar(i, m, yerr=[[m - lo], [hi - m]], fmt="o", capsize=5, color=colours.get(name))
        bx.text(i + 0.08, m, f"{m:.1f} mm\n{100 * r['outside_tolerance']['fraction']:.0f} % out", fontsize=8,
                va="center")
    bx.set_xticks(range(len(names)), names, rotation=25, ha="right", fontsize=8)
    bx.set_yscale("log")
    bx.set_ylabel("final CoG offset from centre, mm (mean, 95 % CI)")
    bx.set_xlim(-0.5, len(names) - 0.2)
    bx.set_title(f"{min(r['fills'] for r in result['policies'].values())}+ fills per policy, seed "
                 f"{result['seed']}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fills", type=int, default=50, help="fills wanted per policy (the run asks for 17 dumps each)")
    ap.add_argument("--policies", default=",".join(POLICIES), help="comma-separated, from " + ", ".join(POLICIES))
    ap.add_argument("--model", type=Path, help="the model directory for the model policy")
    ap.add_argument("--bucket-kg", type=float, default=0.44, help="the expected bucket mass policies plan with")
    ap.add_argument("--state", choices=("images", "fused"), default="images",
                    help="the model policy's state ([planner] state): the image networks alone, or fused with the "
                         "policy's own dumps (needs --state-calibration)")
    ap.add_argument("--state-calibration", type=Path, metavar="FILE",
                    help="--state fused: the filter's calibration (benchmarks/state_calibration.py --out)")
    ap.add_argument("--seed", type=int, default=18)
    ap.add_argument("--out", type=Path, default=Path("bench-out/policy-eval"), help="where the runs go")
    ap.add_argument("--jobs", type=int, default=2, help="collects at once (one worker each)")
    ap.add_argument("--analyse", nargs="+", metavar="NAME=RUN", help="only the figures of runs collected before; "
                    "a NAME starting with 'model' is held to the bars (a third of random's offset, the lever's CI)")
    ap.add_argument("--json", type=Path, default=Path("docs/img/policy_eval.json"))
    ap.add_argument("--plot", type=Path, default=Path("docs/img/policy_eval.png"))
    a = ap.parse_args(argv)
    runs: dict[str, Path] = {}
    seed = a.seed
    if a.analyse:
        for item in a.analyse:
            name, _, run = item.partition("=")
            runs[name] = Path(run)
    else:
        names = [p for p in a.policies.split(",") if p]
        bad = [p for p in names if p not in POLICIES]
        if bad or ("model" in names and a.model is None):
            ap.error(f"--policies: unknown {bad}" if bad else "--model: the model policy needs a model directory")
        if (a.state == "fused") != (a.state_calibration is not None):
            ap.error("--state-calibration: goes with --state fused, and --state fused needs it")
        pending, running, stopped, seen = list(names), {}, set(), {}
        t0 = time.monotonic()
        while pending or running:
            while pending and len(running) < max(1, a.jobs):
                name = pending.pop(0)
                running[name] = collect(name, a)
            for name, proc in list(running.items()):
                if proc.poll() is None and name not in stopped and full_fills(a.out / name, seen.setdefault(name, {})) >= a.fills:
                    proc.send_signal(signal.SIGINT)  # enough full fills: finish the cycle in flight, then stop
                    stopped.add(name)
                if proc.poll() is not None:
                    out = proc.stdout.read().strip()
                    print(f"{name}: exit {proc.returncode} after {time.monotonic() - t0:.0f} s: {out}", flush=True)
                    runs[name] = Path(out)
                    del running[name]
            time.sleep(5.0)
    per_policy, errors = {}, {}
    for name, run in runs.items():
        manifest, recs = read_run(run)
        seed = manifest["seed"]
        per_policy[name] = fills_of(manifest, recs)
        errors[name] = prediction_errors(recs)
    result = {"seed": seed, "tolerance": {"offset_mm": 1000 * TOL_OFFSET_M, "balance": TOL_BALANCE},
              "runs": {k: str(v) for k, v in runs.items()},
              "policies": {k: figures(v) for k, v in per_policy.items()}, "same_digs": same_digs(per_policy),
              "prediction_errors": {k: v for k, v in errors.items() if v is not None}}
    pol = result["policies"]
    for name in [k for k in pol if k.startswith("model")]:  # the bars, for each learned policy's run
        bars = {}
        if "random" in pol:
            bars["over_random"] = pol[name]["offset_mm"]["mean"] / pol["random"]["offset_mm"]["mean"]
            bars["at_most_a_third_of_random"] = bars["over_random"] <= 1 / 3
        if "lever" in pol:
            bars["within_or_below_lever_ci"] = pol[name]["offset_mm"]["mean"] <= pol["lever"]["offset_mm"]["ci95"][1]
        result.setdefault("bars", {})[name] = bars
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(result, indent=1) + "\n")
    plot(result, per_policy, a.plot)
    for name, r in result["policies"].items():
        o = r["offset_mm"]
        print(f"{name:>7}: {r['fills']} fills, offset {o['mean']:.1f} mm [{o['ci95'][0]:.1f}, {o['ci95'][1]:.1f}], "
              f"max/mean {r['balance']['mean']:.3f}, outside {100 * r['outside_tolerance']['fraction']:.0f} %")
    print(json.dumps({k: result[k] for k in result if k not in ("policies", "runs")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
