"""`predict`: the next PSPD — the four loads, their total and the CoG after a candidate dump — from the box's
current state.

Examples:
    predict --model M --image long_side=now_long.png --image short_side=now_short.png --bucket 0.45 --position 5
    predict --model M --cycle runs/R c00492f4b7526 --after --bucket 0.45 --at 0.20 0.10
    predict --model M --cycle runs/R c00492f4b7526            # the state before that dump; compares with what happened

The state is a set of images (one per view the model was trained on). Bare PNGs are preprocessed with the camera
poses the model saw in training; a cycle of a run brings its own poses. With `--loads` (a rig that has its cells)
the BPNN is also fed the measured state, and the physics baseline is shown beside it.

Units: masses and loads in kg (m1..m4: load cells 1..4), points and CoG in m in the box frame (origin at load cell 1,
x along the box's long side, y along its short side).

Output: the prediction on stdout (a few lines, or with --json one JSON document and nothing else, which also names
the model and the software that wrote it); errors on stderr.

Exit codes: 0 predicted, 2 usage or bad input (not a model directory, images or views the model does not take, an
unknown position, no bucket mass or dump point).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

from drivers.description import BoxGeometry
from models.data import CLASS_NAMES, StateImage, state_of
from models.errors import ModelError
from models.model import PSPDModel, load_model, read_software
from models.physics import cog_from_loads, physics_after
from models.preprocess import preprocess_state
from models.progress import error


def _box(model: PSPDModel) -> BoxGeometry:
    return BoxGeometry(length_m=model.config.box["length_m"], width_m=model.config.box["width_m"],
                       depth_m=model.config.box["depth_m"])


def images_from_files(model: PSPDModel, pairs: list[str]) -> tuple[StateImage, ...]:
    files = {}
    for p in pairs:
        view, sep, path = p.partition("=")
        if not sep:
            raise ModelError(f"--image wants VIEW=PNG, not {p!r}")
        files[view] = Path(path)
    views = list(model.config.views)
    if sorted(files) != sorted(views):
        raise ModelError(f"the model takes the views {views}; given {sorted(files)}")
    out = []
    for v in sorted(views):
        cam = model.config.cameras[v]
        if not files[v].is_file():
            raise ModelError(f"{files[v]}: no such image")
        out.append(StateImage(v, files[v], tuple(cam["position"]), tuple(cam["quaternion"]), cam["intrinsics"]))
    return tuple(out)


def position_xy(model: PSPDModel, position: int) -> list[float]:
    for p in model.config.positions:
        if p["position_id"] == position:
            return p["realised_xy_m"] or p["commanded_xy_m"]
    known = [p["position_id"] for p in model.config.positions]
    raise ModelError(f"position {position} unknown to this model (it knows {known}); give --at X Y instead")


def predict_one(model: PSPDModel, images: tuple[StateImage, ...], bucket_kg: float, dump_xy, loads=None) -> dict:
    box = _box(model)
    if tuple(im.view for im in images) != tuple(sorted(model.config.views)):
        raise ModelError(f"the model takes views {model.config.views}; the state has {[im.view for im in images]}")
    x = torch.from_numpy(preprocess_state(images, box, model.config.pre)[None])
    s = model.estimate_state(x)
    after = model.loads_after(s["mass"], s["cog"], [bucket_kg], [dump_xy])[0]
    out = {"state_from_images": {"class": CLASS_NAMES[int(s["cls"][0])],
                                 "class_probability": float(s["probs"][0].max()),
                                 "mass_kg": float(s["mass"][0]), "cog_m": s["cog"][0].tolist()},
           "dump": {"bucket_mass_kg": bucket_kg, "xy_m": list(dump_xy)},
           "after": _pspd(after, box)}
    if loads is not None:
        lb = np.asarray(loads, float).reshape(1, 4)
        cog, _ = cog_from_loads(lb, box.length_m, box.width_m)
        out["state_measured"] = {"loads_kg": lb[0].tolist(), "mass_kg": float(lb.sum()), "cog_m": cog[0].tolist()}
        out["after_from_measured_state"] = _pspd(model.loads_after(lb.sum(1), cog, [bucket_kg], [dump_xy])[0], box)
        out["after_physics"] = _pspd(physics_after(lb, [bucket_kg], [dump_xy], box.length_m, box.width_m)[0], box)
    return out


def _pspd(loads: np.ndarray, box: BoxGeometry) -> dict:
    cog, ok = cog_from_loads(loads[None], box.length_m, box.width_m)
    return {"loads_kg": [float(v) for v in loads], "total_kg": float(loads.sum()),
            "cog_m": cog[0].tolist() if ok[0] else None}


def _parser() -> argparse.ArgumentParser:
    from orchestrator.verbs import parser

    p = parser("predict", __doc__)
    p.add_argument("--model", type=Path, required=True, metavar="DIR",
                   help="model directory written by `train` (required)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", action="append", metavar="VIEW=PNG",
                     help="the current state's photograph from VIEW, one per view of the model")
    src.add_argument("--cycle", nargs=2, metavar=("RUN", "CYCLE_ID"), help="the state before this cycle's dump")
    p.add_argument("--after", action="store_true", help="with --cycle: the state after that cycle's dump instead")
    p.add_argument("--loads", nargs=4, type=float, metavar=("M1", "M2", "M3", "M4"),
                   help="measured tared loads of the current state (kg); with --cycle they come from the run; "
                        "default: none (no measured-state rows)")
    p.add_argument("--bucket", type=float, metavar="KG", help="bucket mass of the candidate dump (kg); default with "
                   "--cycle (and not --after): that cycle's bucket mass")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--position", type=int, metavar="N", help="dump at position N (its realised point); default "
                       "with --cycle (and not --after): that cycle's position")
    where.add_argument("--at", nargs=2, type=float, metavar=("X", "Y"), help="dump at this box-frame point (m)")
    p.add_argument("--json", action="store_true", help="print the prediction as one JSON document on stdout "
                   "instead of the text")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="torch threads (1: a single prediction does not gain from more)")
    return p


def predict_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, min(args.threads, os.cpu_count() or 1)))
    try:
        model = load_model(args.model)
        record, loads = None, args.loads
        if args.cycle:
            images, run_loads, record = state_of(Path(args.cycle[0]), args.cycle[1], after=args.after)
            loads = loads if loads is not None else run_loads
        else:
            if args.after:
                raise ModelError("--after goes with --cycle")
            images = images_from_files(model, args.image)
        use_record = record is not None and not args.after
        bucket = args.bucket if args.bucket is not None else (record["bucket_mass_kg"] if use_record else None)
        if bucket is None:
            raise ModelError("give the candidate dump's --bucket KG")
        if args.at is not None:
            xy = list(args.at)
        elif args.position is not None:
            xy = position_xy(model, args.position)
        elif use_record:
            xy = position_xy(model, int(record["position_id"]))
        else:
            raise ModelError("give the dump point: --position N or --at X Y")
        out = predict_one(model, images, float(bucket), xy, loads)
        if use_record and args.bucket is None and args.at is None and args.position is None:
            out["what_happened"] = {"loads_kg": record["loads_after_kg"], "total_kg": record["box_mass_after_kg"],
                                    "cog_m": record["cog_after_m"]}
    except ModelError as e:
        error("predict", str(e))
        return 2
    if args.json:
        out["model"] = {"dir": str(args.model), "software": read_software(args.model)}
        print(json.dumps(out, indent=1))
        return 0
    s = out["state_from_images"]
    print(f"state (images): class {s['class']} kg (p = {s['class_probability']:.3f}), mass {s['mass_kg']:.3f} kg, "
          f"CoG ({s['cog_m'][0]:.4f}, {s['cog_m'][1]:.4f}) m")
    rows = [("predicted", out["after"])]
    if "after_from_measured_state" in out:
        rows += [("BPNN on measured state", out["after_from_measured_state"]), ("physics", out["after_physics"])]
    if "what_happened" in out:
        rows.append(("measured after", out["what_happened"]))
    for name, r in rows:
        cog = r["cog_m"]
        print(f"{name:>24}: m1..m4 " + " ".join(f"{v:7.3f}" for v in r["loads_kg"]) + f"  total {r['total_kg']:.3f} kg"
              + ("" if cog is None else f"  CoG ({cog[0]:.4f}, {cog[1]:.4f}) m"))
    return 0


if __name__ == "__main__":
    sys.exit(predict_main())
