"""What the camera's look (`render.look`, drivers/sim/look.py) costs per photograph, side by side with today's.

A simulated rig runs whole cycles through the real engine as `collect` does (look off, incremental rendering). At
every photograph the world's visible state is copied into one mirror world per candidate (as
benchmarks/render_compare.py does), and each candidate's camera takes the photograph `--reps` times, interleaved in
a rotating order on one core, each repetition from the same kept views. Candidates:

  today      look off, only what changed redrawn (the rig's own world: what every run so far paid)
  camera     `preset = "camera"`: exposure, white balance, noise, dust, mounting error; views repeat, so still
             incremental
  lab        `preset = "lab"`: the camera's effects plus a light and a pose jitter per photograph: a whole render each
  whole      look off, whole renders (what `lab` pays for its rendering alone)
  shadows    look off, whole renders with TinyRenderer's shadows on (what shadows of the arms would cost)

It prints the median ms per photograph and the median paired ratio to today's, and the develop step alone
(`Look.develop`: dust, gains, noise, clipping, response) per 640 x 480 image, median and fastest.

    python benchmarks/look_cost.py [--cycles 8] [--seed 0] [--reps 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    os.sched_setaffinity(0, {int(os.environ.get("PSPD_CORE", min(os.sched_getaffinity(0))))})  # one core

    from render_compare import mirror, run_cycles   # benchmarks/ is this script's own folder
    from drivers.camera.sim import SimCamera
    from drivers.rigs.sim import SimRigConfig, build_sim_rig
    from drivers.robot.model import load_pybullet
    from drivers.sim.look import LookConfig
    from drivers.sim.render import RenderConfig
    from drivers.sim.world import SimWorld

    config = SimRigConfig()
    rig = build_sim_rig(config, seed=args.seed)
    world, cam = rig.sim.world, rig.camera
    d = config.description
    candidates = {
        "camera": RenderConfig(look=LookConfig(preset="camera")),
        "lab": RenderConfig(look=LookConfig(preset="lab")),
        "whole": RenderConfig(incremental=False),
        "shadows": RenderConfig(incremental=False, shadow=True),
    }
    worlds, cams = {"today": world}, {}
    for key, rc in candidates.items():
        w = SimWorld(d, config.material, seed=args.seed, render_config=rc)
        for m in rig.models.values():  # the arms, in build_sim_rig's order, so body ids agree
            load_pybullet(w.client_id, m)
        worlds[key] = w
        cams[key] = SimCamera(w, cam.pose_provider, d.camera, name=cam.name)
        cams[key].connect()
    keys = list(worlds)
    develop_s: dict[str, list[float]] = {"camera": [], "lab": []}
    for key in develop_s:
        look = cams[key].look

        def timed(rgb, shot, look=look, key=key, own=cams[key].look.develop):
            t0 = time.perf_counter()
            out = own(rgb, shot)
            develop_s[key].append(time.perf_counter() - t0)
            return out

        look.develop = timed

    times: dict[str, list[float]] = {k: [] for k in keys}
    ratios: dict[str, list[float]] = {k: [] for k in keys[1:]}
    own_capture = cam.capture

    def capture(timeout_s: float = 2.0):
        for key in keys[1:]:
            mirror(world, worlds[key])
        kept = {k: dict(w._view_cache) for k, w in worlds.items()}
        per: dict[str, list[float]] = {k: [] for k in keys}
        frame = None
        for r in range(args.reps):
            for key in keys[r % len(keys):] + keys[:r % len(keys)]:
                worlds[key]._view_cache = dict(kept[key])
                t0 = time.perf_counter()
                if key == "today":
                    frame = own_capture(timeout_s)
                else:
                    cams[key].capture(timeout_s)
                per[key].append(time.perf_counter() - t0)
        for key in keys:
            times[key].append(statistics.median(per[key]))
        for key in keys[1:]:
            ratios[key].append(statistics.median(per[key]) / statistics.median(per["today"]))
        return frame

    cam.capture = capture
    done = run_cycles(rig, args.cycles, args.seed)

    n = len(times["today"])
    g = d.camera
    print(f"{done} cycles, {n} photographs ({g.width_px} x {g.height_px}), {args.reps} interleaved captures "
          f"of each by each candidate")
    print(f"{'candidate':<10} {'median ms':>9} {'ratio':>6}")
    for key in keys:
        ratio = "1" if key == "today" else f"{statistics.median(ratios[key]):.2f}"
        print(f"{key:<10} {statistics.median(times[key]) * 1000:9.1f} {ratio:>6}")
    for key, ts in develop_s.items():
        print(f"develop ({key}): median {statistics.median(ts) * 1000:.2f} ms, fastest {min(ts) * 1000:.2f} ms "
              f"over {len(ts)} images")
    for w in worlds.values():
        if w is not world:
            w.close()
    rig.close()


if __name__ == "__main__":
    main()
