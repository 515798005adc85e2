"""Paired renders of the same world state: today's renderer (TinyRenderer, whole image) against the candidates
(TinyRenderer redrawing only what changed, `render.incremental`; PyBullet's EGL plugin, `render.renderer = "egl"`).

A simulated rig runs whole cycles through the real engine with TinyRenderer, as `collect` does. At every photograph
the world's visible state (every body's pose and joints, the pile) is copied into one mirror world per candidate,
and each renderer draws that state `--reps` times, interleaved (ref, A, B; then A, B, ref; ...), so a loaded machine
slows all of them alike. The incremental mirror starts each repetition from the same view cache, so each repetition
redraws what this photograph changed. Per renderer it prints the median ms per render and the median paired ratio
to today's; per image the mean absolute difference, per-channel means, the pixels that differ, and what the
networks see (models/preprocess.py: the trapezoid ROI, grayscale, 72 x 96): the mean absolute difference of that
input, the limestone pixels inside the ROI (count and overlap with today's), and the pile's shading contrast (the
grey level spread over the pile pixels both images share). The last photograph of each view is written to --out:
`<view>_<renderer>.png`, `<view>_pair_<renderer>.png` (today's left) and `<view>_diff_<renderer>.png` (|difference|
x 8).

    python benchmarks/render_compare.py [--cycles 8] [--seed 0] [--reps 3] [--out DIR] [--no-egl]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


class CountingSink:
    """Drop the cycles; ask the engine to stop after `n` committed cycles."""

    def __init__(self, n: int) -> None:
        self.n, self.done, self.engine = n, 0, None

    def event(self, kind, state, cycle, data) -> None:
        pass

    def commit(self, record, images, loads) -> None:
        self.done += 1
        if self.done >= self.n:
            self.engine.flags.soft.set()


def run_cycles(rig, cycles: int, seed: int) -> int:
    """Work `cycles` cycles of the paper's protocol on `rig` through the real engine, dropping them; the count done."""
    from orchestrator.engine import CycleEngine, WorkPlan
    from orchestrator.rigs import payload_estimator
    from protocols.schema import Protocol

    sink = CountingSink(cycles)
    protocol = Protocol().with_overrides(positions=1, cycles=10_000)
    engine = CycleEngine(rig, protocol, sink, WorkPlan(1, 1, 1, seed, {1: 10_000}),
                         payload_estimator=payload_estimator(rig.models["dump"]))
    sink.engine = engine
    engine.run()
    return sink.done


def mirror(src, dst) -> None:
    """Make `dst` show what `src` shows: every body but the pooled particles posed alike, the same pile."""
    import pybullet as pb
    parts = set(src._all_particles)
    assert sum(len(v) for v in src._pool.values()) == len(src._all_particles), "a dump is in flight"
    cs, cd = src.client_id, dst.client_id
    for i in range(pb.getNumBodies(physicsClientId=cs)):
        b = pb.getBodyUniqueId(i, physicsClientId=cs)
        if b in parts:
            continue
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=cs)
        pb.resetBasePositionAndOrientation(b, pos, orn, physicsClientId=cd)
        for j in range(pb.getNumJoints(b, physicsClientId=cs)):
            pb.resetJointState(b, j, pb.getJointState(b, j, physicsClientId=cs)[0], physicsClientId=cd)
    if not (dst.pile.mass == src.pile.mass).all():
        dst.pile.mass[:] = src.pile.mass
        dst._write_heightfield()


def grey_mask(rgb):
    """Limestone pixels: near-neutral and light (the box is red, the bin black)."""
    import numpy as np
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return (np.abs(r - g) < 30) & (np.abs(g - b) < 30) & (r > 90)


def compare(ref, cand, polygon) -> dict:
    """Image and ROI statistics of `cand` against `ref` (uint8 RGB, same size)."""
    import cv2
    import numpy as np
    from models.preprocess import PreprocessConfig, preprocess_rgb
    cfg = PreprocessConfig()
    d = np.abs(ref.astype(int) - cand.astype(int))
    roi = np.zeros(ref.shape[:2], np.uint8)
    cv2.fillPoly(roi, [np.round(polygon * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    roi = roi.astype(bool)
    pr, pc = grey_mask(ref) & roi, grey_mask(cand) & roi
    both = pr & pc
    gray = lambda im: im.astype(float) @ np.array(cfg.gray_weights)
    net_r, net_c = preprocess_rgb(ref, polygon, cfg), preprocess_rgb(cand, polygon, cfg)
    return {
        "mad": float(d.mean()), "px_differ": int(d.max(axis=2).astype(bool).sum()), "max_diff": int(d.max()),
        "mean_rgb_ref": ref.reshape(-1, 3).mean(axis=0), "mean_rgb": cand.reshape(-1, 3).mean(axis=0),
        "roi_mad": float(d[roi].mean()), "net_mad": float(np.abs(net_r.astype(int) - net_c).mean()),
        "pile_px_ref": int(pr.sum()), "pile_px": int(pc.sum()),
        "pile_iou": float(both.sum() / (pr | pc).sum()) if (pr | pc).any() else 1.0,
        "relief_ref": float(gray(ref)[both].std()) if both.any() else 0.0,
        "relief": float(gray(cand)[both].std()) if both.any() else 0.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-egl", action="store_true")
    args = ap.parse_args()
    os.sched_setaffinity(0, {int(os.environ.get("PSPD_CORE", min(os.sched_getaffinity(0))))})  # one core

    import cv2
    import numpy as np
    from drivers.robot.model import load_pybullet
    from drivers.rigs.sim import SimRigConfig, build_sim_rig
    from drivers.sim.render import RenderConfig, egl_status
    from drivers.sim.world import SimWorld
    from models.preprocess import project, rim_corners_world
    from drivers.types import Pose

    today = RenderConfig(renderer="tiny", incremental=False)
    config = SimRigConfig(render=today)
    rig = build_sim_rig(config, seed=args.seed)
    world = rig.sim.world
    d = config.description
    names = {"tiny": "TinyRenderer, whole image (today)"}
    worlds = {"tiny": world}

    def candidate(key: str, rc: RenderConfig, label: str) -> None:
        w = SimWorld(d, config.material, seed=args.seed, render_config=rc)
        for m in rig.models.values():  # the arms, in build_sim_rig's order, so body ids agree
            load_pybullet(w.client_id, m)
        worlds[key], names[key] = w, label

    candidate("incremental", today.model_copy(update={"incremental": True}),
              "TinyRenderer, only what changed")
    if not args.no_egl:
        status = egl_status()
        if status["ok"]:
            candidate("egl", today.model_copy(update={"renderer": "egl"}),
                      f"EGL plugin ({status.get('gl_renderer', '?')})")
        else:
            print(f"EGL not compared: {status['reason']}")
    keys = list(worlds)

    def view_name(T) -> str:
        eyes = {vp.name: d.box_to_world(vp.eye_box_m) for vp in d.viewpoints}
        return min(eyes, key=lambda n: float(np.linalg.norm(np.asarray(eyes[n]) - T[:3, 3])))

    times: dict[str, list[float]] = {k: [] for k in keys}
    ratios: dict[str, list[float]] = {k: [] for k in keys if k != "tiny"}
    stats: dict[str, list[dict]] = {k: [] for k in keys if k != "tiny"}
    last: dict[str, dict] = {}
    own_render = world.render

    def render(T, k, near=0.05, far=3.0):
        T = np.asarray(T, dtype=float)
        for key in keys[1:]:
            mirror(world, worlds[key])
        inc = worlds["incremental"]
        cache0 = dict(inc._view_cache)
        imgs: dict[str, np.ndarray] = {}
        per: dict[str, list[float]] = {key: [] for key in keys}
        for r in range(args.reps):
            order = keys[r % len(keys):] + keys[:r % len(keys)]
            for key in order:
                if key == "incremental":
                    inc._view_cache = dict(cache0)
                fn = own_render if key == "tiny" else worlds[key].render
                t0 = time.perf_counter()
                imgs[key] = fn(T, k, near, far)
                per[key].append(time.perf_counter() - t0)
        for key in keys:
            times[key].append(statistics.median(per[key]))
        pose = Pose.from_matrix(T)
        polygon = project(rim_corners_world(d.box), pose.position, pose.quaternion, k.as_dict())
        name = view_name(T)
        for key in keys[1:]:
            ratios[key].append(statistics.median(per[key]) / statistics.median(per["tiny"]))
            stats[key].append(dict(compare(imgs["tiny"], imgs[key], polygon), view=name))
        last[name] = imgs
        return imgs["tiny"]

    world.render = render
    done = run_cycles(rig, args.cycles, args.seed)

    n = len(times["tiny"])
    print(f"{done} cycles, {n} photographs (640 x 480), {args.reps} interleaved renders of each by each renderer")
    print(f"{'renderer':<44} {'median ms':>9} {'ratio':>6}")
    for key in keys:
        ratio = "1" if key == "tiny" else f"{statistics.median(ratios[key]):.2f}"
        print(f"{names[key]:<44} {statistics.median(times[key]) * 1000:9.1f} {ratio:>6}")
    if "incremental" in worlds:
        s = worlds["incremental"].render_stats
        print(f"incremental: {s['full']} whole renders, {s['partial']} partial "
              f"(mean {s['partial_px'] / max(1, s['partial']) / (640 * 480):.0%} of the image)")
    for key in keys[1:]:
        print(f"\n{names[key]} against today's, per photograph (median / max over {n}):")
        for field, fmt in (("mad", ".2f"), ("px_differ", ".0f"), ("max_diff", ".0f"), ("roi_mad", ".2f"),
                           ("net_mad", ".2f"), ("pile_iou", ".3f")):
            vals = [s[field] for s in stats[key]]
            print(f"  {field:<12} {statistics.median(vals):{fmt}} / {max(vals):{fmt}}"
                  + (f"  (min {min(vals):{fmt}})" if field == "pile_iou" else ""))
        for view in [vp.name for vp in d.viewpoints]:
            vs = [s for s in stats[key] if s["view"] == view]
            if not vs:
                continue
            s = vs[-1]
            print(f"  {view:<10} last: mean RGB {np.round(s['mean_rgb_ref'], 1).tolist()} -> "
                  f"{np.round(s['mean_rgb'], 1).tolist()}; pile px {s['pile_px_ref']} -> {s['pile_px']}; "
                  f"pile shading spread {s['relief_ref']:.1f} -> {s['relief']:.1f} grey levels")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for view, imgs in last.items():
            for key, img in imgs.items():
                cv2.imwrite(str(args.out / f"{view}_{key}.png"), img[:, :, ::-1])
                if key != "tiny":
                    cv2.imwrite(str(args.out / f"{view}_pair_{key}.png"), np.hstack([imgs["tiny"], img])[:, :, ::-1])
                    diff = np.clip(np.abs(imgs["tiny"].astype(int) - img) * 8, 0, 255).astype(np.uint8)
                    cv2.imwrite(str(args.out / f"{view}_diff_{key}.png"), diff[:, :, ::-1])
        print(f"\nimages: {args.out}")
    for w in worlds.values():
        w.close()


if __name__ == "__main__":
    main()
