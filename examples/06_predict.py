"""Predict the next PSPD: the four loads, their total and the CoG after a dump, from the box's current images.

`predict` takes the state of the box (one image per view; here the state before a cycle of a run, so the run
brings the camera poses), the bucket's mass and the dump point, and returns the model's loads after the dump. On a
cycle of a run it also shows what happened, so the prediction can be judged. The cycle is one of the model's test
cycles (data.json names them), one it never trained or validated on.

    python examples/06_predict.py [MODEL_DIR] [RUN]

The defaults are what examples 05 and 04 wrote (runs/examples/models/tiny and the newest run). About 5 s. A model
as tiny as example 05's predicts poorly; the numbers show the interface, not the model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _common import DEFAULT_OUT, newest_run, run


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", nargs="?", type=Path, default=DEFAULT_OUT / "models" / "tiny", help="model directory")
    p.add_argument("run", nargs="?", type=Path, help="the run the cycle comes from (default: the newest example run)")
    args = p.parse_args()
    run_dir = args.run or newest_run(DEFAULT_OUT / "runs")

    data = json.loads((args.model / "data.json").read_text())
    test = [k.split("/", 1)[1] for k in data["cycles"]["test"] if k.startswith(f"{run_dir.name}/")]
    if not test:
        raise SystemExit(f"{args.model} holds no test cycle of {run_dir.name}")
    cycle = test[0]

    out = run("predict", "--model", args.model, "--cycle", run_dir, cycle, "--json", capture=True)
    if out.returncode != 0:
        return 1
    r = json.loads(out.stdout)
    s = r["state_from_images"]
    print(f"cycle {cycle}, state before its dump, from the images: class {s['class']} kg, mass {s['mass_kg']:.3f} kg")
    print(f"dump: {r['dump']['bucket_mass_kg']:.3f} kg at ({r['dump']['xy_m'][0]:.3f}, {r['dump']['xy_m'][1]:.3f}) m")
    for name, key in (("predicted", "after"), ("physics on the measured loads", "after_physics"),
                      ("what happened", "what_happened")):
        loads = r[key]["loads_kg"]
        print(f"  {name:>30}: m1..m4 " + " ".join(f"{v:7.3f}" for v in loads) + f"  total {r[key]['total_kg']:.3f} kg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
