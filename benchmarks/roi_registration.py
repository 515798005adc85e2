"""Benchmark: how well `models.register` puts the ROI on the box as photographed, against the pose the camera really
took the photograph from, and what it costs per image (issue 20).

Two sources of photographs whose true pose is known:

- rendered here (default): the simulated rig's three viewpoints, photographed through `drivers.sim.look.Look` with
  a mounting error drawn per rig seed (`--offset-mm`, `--offset-deg`: N(0, x) per camera axis; the `randomise`
  defaults are 3 mm / 0.5°, STRONG's 4 mm / 0.6°) and, with `--preset lab`, the lab look's light, exposure, white
  balance, noise and dust on top. The true pose is the commanded one moved by the look's mounting error and the
  photograph's jitter, which the `Look` knows; the box holds a heap of `--fill-kg` (relaxed to repose, off the
  centre) or is empty.
- `--run RUN` (repeatable): photographs of a collected run whose camera look recorded its mounting error
  (manifest `devices.*.camera.look.pose_offset_drawn`); the per-photograph jitter (lab: 0.3 mm / 0.05°, about 0.4 px)
  is not recorded, so it counts as error here. A run of the fixed look was photographed from the commanded pose
  (its error shows what registration adds where there is nothing to correct); a `render.randomise` run, whose pose
  errors are drawn per photograph and not recorded, gives only the fits, their fallbacks and costs.

Per view it prints the corners' distance (px) to the true projection of the rim, commanded and registered (median,
95th percentile, max), how often registration fell back to the commanded polygon and why, and the CPU cost per image
(median ms, in this process, interleaved): the plain crop (`preprocess_rgb` without registration) beside the
registered one (the same, with `register`). `--json FILE` writes it all. `--against REV` also runs the fit of
`models/register.py` as it was at git revision REV, interleaved on the same photographs, and says whether its
polygons are the same and what each fit costs (CPU ms, median), and the same of `models/preprocess.py`'s plain crop:
how a change to the fit or the crop is checked.

    python benchmarks/roi_registration.py --rigs 10 [--offset-mm 3 --offset-deg 0.5] [--preset lab]
    python benchmarks/roi_registration.py --run runs/LAB_RUN --run runs/STRONG_RUN --states 30
    python benchmarks/roi_registration.py --run runs/RUN --states 25 --against 20cae1e
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from drivers.types import project, quat_to_matrix  # noqa: E402
from models.preprocess import PreprocessConfig, preprocess_rgb, read_rgb, roi_polygon  # noqa: E402
from models.register import register_polygon  # noqa: E402


def _pose(position, quaternion) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(quaternion)
    t[:3, 3] = position
    return t


def _truth(rim_world: np.ndarray, view: np.ndarray, intrinsics: dict) -> np.ndarray:
    return project(rim_world, view[:3, 3], Rotation.from_matrix(view[:3, :3]).as_quat(), intrinsics)


#: `--against REV`: the fit as it was at that revision (a module loaded from `git show REV:models/register.py`)
_AGAINST = None


#: `--against REV`: the plain crop as it was at that revision (`models/preprocess.py` from git)
_AGAINST_CROP = None


def load_revision(rev: str, module: str = "register"):
    """`models/<module>.py` at git revision `rev`, as a module of its own."""
    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(["git", "show", f"{rev}:models/{module}.py"], cwd=root, capture_output=True, text=True)
    if src.returncode != 0:
        raise SystemExit(f"--against {rev}: {src.stderr.strip()}")
    path = Path(tempfile.mkdtemp()) / f"{module}_at_rev.py"
    path.write_text(src.stdout)
    spec = importlib.util.spec_from_file_location(f"{module}_at_rev", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod                      # dataclasses look their module up while the class is made
    spec.loader.exec_module(mod)
    return mod


def measure(rgb: np.ndarray, commanded: np.ndarray, true: np.ndarray | None) -> dict:
    """One photograph: corner errors (None without a true pose), the fit, and the two crops' CPU seconds (plain
    first, then registered); with `--against`, the old fit's CPU seconds and its largest corner difference."""
    plain, reg = PreprocessConfig(), PreprocessConfig(register=True)
    t0 = time.process_time()
    preprocess_rgb(rgb, commanded, plain)
    t1 = time.process_time()
    preprocess_rgb(rgb, commanded, reg)
    t2 = time.process_time()
    t3 = time.process_time()
    r = register_polygon(rgb, commanded)
    t4 = time.process_time()
    old = {}
    if _AGAINST is not None:
        t5 = time.process_time()
        o = _AGAINST.register_polygon(rgb, commanded)
        t6 = time.process_time()
        t7 = time.process_time()
        old_crop = _AGAINST_CROP.preprocess_rgb(rgb, commanded, _AGAINST_CROP.PreprocessConfig())
        t8 = time.process_time()
        old = {"fit_s": t4 - t3, "old_fit_s": t6 - t5, "old_difference_px": float(np.abs(o.polygon - r.polygon).max()),
               "old_fell_back_same": (o.fell_back is None) == (r.fell_back is None), "old_plain_s": t8 - t7,
               "old_crop_same": bool(np.array_equal(old_crop, preprocess_rgb(rgb, commanded, plain)))}
    err = (lambda q: None if true is None else np.linalg.norm(q - true, axis=1).tolist())
    return {"commanded_px": err(commanded), "registered_px": err(r.polygon), "fell_back": r.fell_back,
            "shift_px": list(r.shift_px), "rotation_deg": r.rotation_deg, "scale": r.scale,
            "contrast": r.contrast, "plain_s": t1 - t0, "registered_s": t2 - t1, **old}


def rendered(a) -> list[tuple[str, dict]]:
    """Photographs of the sim rig's viewpoints through a Look with a mounting error, one rig per seed."""
    from drivers.description import RigDescription
    from drivers.sim.look import Look, LookConfig
    from drivers.sim.render import RenderConfig, look_at
    from drivers.sim.world import SimWorld
    from drivers.types import pinhole_from_vfov

    rig = RigDescription()
    k = pinhole_from_vfov(640, 480, 58.0)
    rc = RenderConfig()
    world = SimWorld(rig, seed=0, render_config=rc)
    if a.fill_kg > 0:   # a heap off the centre, as a dump leaves it: particles of 8 mm, relaxed to repose
        xy = np.random.default_rng(0).normal([rig.box.length_m * 0.4, rig.box.width_m * 0.5], 0.03, (2000, 2))
        world.pile.deposit(xy, np.full(len(xy), a.fill_kg / len(xy)), np.full(len(xy), 0.008))
        world.pile.relax()
        world._write_heightfield()
    rim = rig.box.rim_corners_world()
    out = []
    for seed in range(a.rigs):
        cfg = LookConfig(preset=a.preset, pose_offset_mm=a.offset_mm, pose_offset_deg=a.offset_deg,
                         pose_jitter_mm=0.0, pose_jitter_deg=0.0)
        look = Look(cfg, seed, "camera")
        for n, vp in enumerate(rig.viewpoints):
            commanded = look_at(rig.box_to_world(vp.eye_box_m), rig.box_to_world(vp.target_box_m))
            shot = look.shot(n, rc.light_direction, rc.diffuse)
            view = look.view(commanded, shot)
            rgb = look.develop(world.render(view, k, light_direction=shot.light_direction, diffuse=shot.diffuse),
                               shot)
            intr = k.as_dict()
            cmd = project(rim, commanded[:3, 3], Rotation.from_matrix(commanded[:3, :3]).as_quat(), intr)
            out.append((vp.name, measure(rgb, cmd, _truth(rim, view, intr))))
    return out


def from_run(run: Path, states: int) -> list[tuple[str, dict]]:
    """Photographs of a collected run, against the mounting error its manifest recorded."""
    from models.data import _box, read_run

    manifest, _, samples, _ = read_run(run)
    box = _box(manifest, run)
    cams = [d["camera"] for d in manifest.get("devices", {}).values() if isinstance(d, dict) and "camera" in d]
    drawn = ((cams[0].get("look") or {}).get("pose_offset_drawn") if cams else None)
    from models.look import run_look

    offset = np.eye(4) if run_look(manifest)["kind"] == "fixed" else None     # a fixed look: taken as commanded
    if drawn is not None:
        offset = np.eye(4)
        offset[:3, :3] = Rotation.from_rotvec(drawn["rotation_vector_deg"], degrees=True).as_matrix()
        offset[:3, 3] = np.asarray(drawn["position_mm"]) * 1e-3
    rim = box.rim_corners_world()
    pick = np.random.default_rng(0).choice(len(samples), size=min(states, len(samples)), replace=False)
    out = []
    for i in pick:
        for im in samples[i].images:
            true = None if offset is None else _truth(rim, _pose(im.position, im.quaternion) @ offset, im.intrinsics)
            out.append((im.view, measure(read_rgb(im.path), roi_polygon(im, box), true)))
    return out


def summary(rows: list[tuple[str, dict]]) -> dict:
    by: dict[str, list[dict]] = {}
    for view, m in rows:
        by.setdefault(view, []).append(m)
    by["all"] = [m for _, m in rows]
    out = {}
    def pct(ms, key):
        if ms[0][key] is None:
            return None
        v = np.concatenate([m[key] for m in ms])
        return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}

    for view, ms in by.items():
        reasons: dict[str, int] = {}
        for m in ms:
            if m["fell_back"]:
                key = m["fell_back"].split(" below")[0].split(" 0.")[0]
                reasons[key] = reasons.get(key, 0) + 1
        shift = np.hypot(*np.array([m["shift_px"] for m in ms]).T)
        out[view] = {"images": len(ms), "commanded_px": pct(ms, "commanded_px"),
                     "registered_px": pct(ms, "registered_px"),
                     "shift_px": {"median": float(np.median(shift)), "max": float(shift.max())},
                     "fell_back": sum(reasons.values()), "fell_back_reasons": reasons,
                     "plain_ms": 1e3 * float(np.median([m["plain_s"] for m in ms])),
                     "registered_ms": 1e3 * float(np.median([m["registered_s"] for m in ms]))}
        if "old_fit_s" in ms[0]:
            d = np.array([m["old_difference_px"] for m in ms])
            out[view]["against"] = {"same_polygon": int((d == 0).sum()), "max_difference_px": float(d.max()),
                                    "same_fallback": sum(m["old_fell_back_same"] for m in ms),
                                    "fit_ms": 1e3 * float(np.median([m["fit_s"] for m in ms])),
                                    "old_fit_ms": 1e3 * float(np.median([m["old_fit_s"] for m in ms])),
                                    "same_plain_crop": sum(m["old_crop_same"] for m in ms),
                                    "old_plain_ms": 1e3 * float(np.median([m["old_plain_s"] for m in ms]))}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, action="append", help="a collected run with a recorded mounting error "
                   "(repeatable); without it, photographs are rendered here")
    p.add_argument("--states", type=int, default=30, help="states per --run (3 photographs each; default 30)")
    p.add_argument("--rigs", type=int, default=10, help="rendered: rig seeds, one mounting error each (default 10)")
    p.add_argument("--offset-mm", type=float, default=3.0, help="rendered: mounting error, mm s.d. per axis")
    p.add_argument("--offset-deg", type=float, default=0.5, help="rendered: mounting error, deg s.d. per axis")
    p.add_argument("--preset", choices=("none", "camera", "lab"), default="none",
                   help="rendered: the look's preset for everything but the pose (default none)")
    p.add_argument("--fill-kg", type=float, default=3.0, help="rendered: material in the box, kg (default 3; 0: "
                   "the empty box)")
    p.add_argument("--json", type=Path, help="write the figures and every photograph's row here")
    p.add_argument("--against", metavar="REV", help="also run the fit as it was at this git revision, interleaved")
    a = p.parse_args(argv)
    global _AGAINST, _AGAINST_CROP
    _AGAINST = load_revision(a.against) if a.against else None
    _AGAINST_CROP = load_revision(a.against, "preprocess") if a.against else None
    sources = {str(r): from_run(r, a.states) for r in a.run} if a.run else \
        {f"rendered, {a.rigs} rigs, {a.offset_mm} mm / {a.offset_deg} deg, look {a.preset}": rendered(a)}
    doc = {}
    for name, rows in sources.items():
        s = summary(rows)
        doc[name] = {"summary": s, "rows": [{"view": v, **m} for v, m in rows]}
        print(name)
        for view, f in s.items():
            c, r = f["commanded_px"], f["registered_px"]
            err = "no true pose recorded" if c is None else (
                f"corner error px commanded median {c['median']:.2f} p95 {c['p95']:.2f} max {c['max']:.2f}, "
                f"registered median {r['median']:.2f} p95 {r['p95']:.2f} max {r['max']:.2f}")
            print(f"  {view}: {f['images']} images; {err}; shift median {f['shift_px']['median']:.1f} px; fell back "
                  f"{f['fell_back']} {f['fell_back_reasons'] or ''}; CPU ms per image (median): plain crop "
                  f"{f['plain_ms']:.1f}, registered {f['registered_ms']:.1f}")
            if "against" in f:
                g = f["against"]
                print(f"    against {a.against}: the same polygon {g['same_polygon']} of {f['images']} (largest "
                      f"difference {g['max_difference_px']:.3g} px), the same fallback {g['same_fallback']}; fit CPU "
                      f"ms (median) {g['fit_ms']:.1f} against {g['old_fit_ms']:.1f} ({g['fit_ms'] / g['old_fit_ms']:.2f} ×); "
                      f"the same plain crop {g['same_plain_crop']}, CPU ms {f['plain_ms']:.2f} against "
                      f"{g['old_plain_ms']:.2f}")
    if a.json:
        a.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
