"""`plan`'s command line: the state from a run's cycle or from PNGs, the candidates and the ranking's options, the
answer as a table or JSON. The planning itself is `models.plan`; this module is what the `plan` script runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import cv2
import torch

from drivers.description import DumpGrid
from models.data import StateImage, check_run, state_of
from models.errors import ModelError
from models.model import PSPDModel, load_model, read_software
import models.plan
from models.plan import (DEFAULT_BALANCE_WEIGHT, DEFAULT_DISTANCE_WEIGHT, MAX_LOOKAHEAD, PlanInputError, PlanResult,
                         plan)
from models.predict import images_from_files
from models.progress import error


def images_from_paths(model: PSPDModel, items: list[str]) -> tuple[StateImage, ...]:
    """`--images`: a directory holding one `<view>.png` or `after_<view>.png` (or one `*_<view>.png`) per view,
    or the files themselves, as VIEW=PNG or as PNGs whose names end in `<view>.png`. Bare PNGs are taken with the
    camera poses the model saw in training."""
    views = sorted(model.config.views)
    missing = [v for v in views if v not in model.config.cameras]
    if missing:
        raise PlanInputError(f"--images: the model recorded no camera pose for the views {missing}, which bare "
                             "PNGs need; give the state as --run RUN --cycle ID")
    pairs = []
    if len(items) == 1 and Path(items[0]).is_dir():
        d = Path(items[0])
        for v in views:
            exact = [p for p in (d / f"{v}.png", d / f"after_{v}.png") if p.is_file()]
            found = exact[:1] or sorted(d.glob(f"*_{v}.png"))
            if len(found) != 1:
                raise PlanInputError(f"--images: {d} holds {len(found)} images of view {v!r} "
                                     f"({', '.join(p.name for p in found) or 'none'}); it needs one per view {views}")
            pairs.append(f"{v}={found[0]}")
    else:
        for item in items:
            if "=" in item:
                pairs.append(item)
                continue
            name = Path(item).name
            match = [v for v in views if name.endswith(f"{v}.png")]
            if len(match) != 1:
                raise PlanInputError(f"--images: cannot tell the view of {item!r}; give VIEW=PNG (views {views})")
            pairs.append(f"{match[0]}={item}")
    try:
        return images_from_files(model, pairs)
    except ModelError as e:
        raise PlanInputError(f"--images: {e}") from e


def _floats(n: int, what: str):
    def parse(text: str) -> list[float]:
        try:
            vals = [float(v) for v in text.split(",")]
        except ValueError:
            vals = []
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"{n} comma-separated numbers ({what}), not {text!r}")
        return vals
    return parse


def _parser() -> argparse.ArgumentParser:
    from orchestrator.verbs import parser

    p = parser("plan", models.plan.__doc__)  # the planner's page is the command's help
    p.add_argument("--model", type=Path, required=True, metavar="DIR",
                   help="model directory written by `train` (required)")
    p.add_argument("--run", type=Path, metavar="RUN", help="with --cycle: a run directory; the state is the one "
                   "before that cycle's dump, and the candidates are that run's grid")
    p.add_argument("--cycle", metavar="ID", help="with --run: the cycle whose state before its dump is planned on")
    p.add_argument("--images", nargs="+", metavar="DIR_OR_PNG", help="the state's photographs instead of --run: a "
                   "directory with one <view>.png or after_<view>.png per view, or the PNGs (VIEW=PNG or named "
                   "*<view>.png); the candidates are the default grid")
    p.add_argument("--bucket-kg", type=float, required=True, metavar="KG",
                   help="the expected bucket mass of the next dump, kg (required)")
    p.add_argument("--loads", type=_floats(4, "m1..m4 in kg"), metavar="M1,M2,M3,M4",
                   help="measured tared loads of the state (kg), for a rig with cells; default: none, the state "
                        "comes from the images")
    p.add_argument("--measured", action="store_true",
                   help="with --run: use the cycle's measured loads before its dump as the state")
    p.add_argument("--target", type=_floats(2, "X,Y in m"), metavar="X,Y",
                   help="the CoG to aim for, box frame (m); default: the box's centre")
    p.add_argument("--search", action="store_true",
                   help="search landing points over the grid's rectangle instead of ranking the grid's points")
    p.add_argument("--lookahead", type=int, default=0, metavar="K",
                   help="plan K more dumps of the same mass, greedily on the predicted states")
    p.add_argument("--full-kg", type=float, metavar="KG",
                   help="instead of --lookahead: plan dumps of the same mass until the predicted box holds KG "
                        f"(at most {MAX_LOOKAHEAD}); default: no look-ahead to a full box")
    p.add_argument("--distance-weight", type=float, default=DEFAULT_DISTANCE_WEIGHT, metavar="W",
                   help="weight of the CoG's distance from the target (box units) in the score")
    p.add_argument("--balance-weight", type=float, default=DEFAULT_BALANCE_WEIGHT, metavar="W",
                   help="weight of (max cell / mean cell − 1) in the score")
    p.add_argument("--top", type=int, default=10, metavar="N", help="rows of the ranking in the text output")
    p.add_argument("--json", action="store_true", help="print the plan as one JSON document on stdout instead "
                   "of the table")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="torch and OpenCV threads (1: one decision does not gain from more)")
    return p


def _xy(v) -> str:
    return "–" if v is None else f"({v[0]:.4f}, {v[1]:.4f})"


def _print(result: PlanResult, top: int) -> None:
    s = result.state
    if s.from_images is not None:
        f = s.from_images
        print(f"state (images): class {f['class']} kg (p = {f['class_probability']:.3f}), mass {f['mass_kg']:.3f} "
              f"kg, CoG {_xy(f['cog_m'])} m")
    if s.source == "loads":
        print("state (loads): m1..m4 " + " ".join(f"{v:.3f}" for v in s.loads_kg)
              + f", mass {s.mass_kg:.3f} kg, CoG {_xy(s.cog_m)} m")
    target = "the box's centre" if result.target_is_centre else "the target"
    print(f"dump of {result.bucket_mass_kg:.3f} kg; {len(result.candidates)} candidates ({result.mode}); CoG aimed at "
          f"{target} {_xy(result.target_xy_m)} m")
    print(f"{'rank':>4} {'pos':>3} {'dump x, y (m)':>18}  {'m1..m4 after (kg)':>27} {'total':>6} "
          f"{'CoG after (m)':>18} {'dist mm':>7} {'balance':>7} {'score':>7}")
    for c in result.ranked()[:max(0, top)]:
        print(f"{c.rank:>4} {'–' if c.position_id is None else c.position_id:>3} {_xy(c.xy_m):>18}  "
              + " ".join(f"{v:6.3f}" for v in c.loads_kg) + f" {c.total_kg:6.3f} {_xy(c.cog_m):>18} "
              f"{1000 * c.distance_m:7.1f} {c.balance:7.3f} {c.score:7.4f}")
    c = result.choice
    where = f"position {c.position_id} " if c.position_id is not None else ""
    print(f"choice: {where}at {_xy(c.xy_m)} m → CoG {_xy(c.cog_m)} m, balance {c.balance:.3f}")
    for st in result.lookahead:
        c = st.choice
        where = f"position {c.position_id} " if c.position_id is not None else ""
        print(f"  dump {st.dump} (box {st.state.mass_kg:.3f} kg): {where}at {_xy(c.xy_m)} m → total "
              f"{c.total_kg:.3f} kg, CoG {_xy(c.cog_m)} m, balance {c.balance:.3f}")
    if result.lookahead_end == "cap":
        print(f"  (stopped after {len(result.lookahead)} look-ahead dumps before the box was full)")


def _named(option: str, func, *args):
    """`func(*args)`, its ModelError prefixed with the option whose value it could not use."""
    try:
        return func(*args)
    except PlanInputError:
        raise
    except ModelError as e:
        raise PlanInputError(f"{option}: {e}") from e


def plan_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    threads = max(1, min(args.threads, os.cpu_count() or 1))
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)  # decoding and resizing the photographs: the same number of threads
    try:
        if args.images is not None and (args.run is not None or args.cycle is not None):
            raise PlanInputError("--images: give the state as --images or as --run RUN --cycle ID, not both")
        if args.images is None and (args.run is None) != (args.cycle is None):
            raise PlanInputError(f"--{'cycle' if args.cycle is None else 'run'}: --run and --cycle go together")
        if args.measured and args.run is None:
            raise PlanInputError("--measured: goes with --run RUN --cycle ID")
        model = _named("--model", load_model, args.model)
        grid, loads, images = None, args.loads, None
        if args.run is not None:
            manifest = _named("--run", check_run, args.run)
            images, run_loads, _ = _named("--cycle", state_of, args.run, args.cycle)
            if args.measured:
                if loads is not None:
                    raise PlanInputError("--measured: not with --loads (which loads are the state?)")
                if run_loads is None:
                    raise PlanInputError(f"--measured: cycle {args.cycle} has no measured loads before its dump")
                loads = run_loads
            try:
                grid = DumpGrid.model_validate(manifest["rig"]["description"]["grid"])
            except (KeyError, TypeError, ValueError):
                grid = None
        elif args.images is not None:
            images = images_from_paths(model, args.images)
        result = plan(model, images, args.bucket_kg, loads_kg=loads, candidates="search" if args.search else "grid",
                      target_xy=args.target, lookahead=args.lookahead, full_kg=args.full_kg, grid=grid,
                      distance_weight=args.distance_weight, balance_weight=args.balance_weight)
    except ModelError as e:
        error("plan", str(e))
        return 2
    if args.json:
        out = result.to_json()
        out["model"] = {"dir": str(args.model), "software": read_software(args.model)}
        print(json.dumps(out, indent=1))
        return 0
    _print(result, args.top)
    return 0


if __name__ == "__main__":
    sys.exit(plan_main())
