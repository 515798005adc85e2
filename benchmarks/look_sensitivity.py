"""Benchmark: which part of a look moves a model's mass estimate, one effect at a time (issue 20).

The held-out runs of docs/model-report.md mix every effect of a look in each photograph, so their figures say how
much a look costs, not what in it does. Here the same heaps are photographed by the sim rig's three viewpoints once
with the fixed look and then through `drivers.sim.look.Look` with one effect on at a time (each at STRONG's
amplitude, `rigs/sim-strong-look.toml`), and with all of them; the model estimates the mass from each set of three
photographs, and per effect the benchmark prints how far the estimate moved from the fixed look's on the same heap:
RMS and mean of the change (kg) and the share of heaps whose mass class changed. Pose effects are rendered from the
moved camera and preprocessed at the commanded pose, as a rig records it.

The heaps are not a run's: `--heaps` fills of 0.5–5 kg, each made of dumps of about a bucket deposited at seeded
places of the dump grid's span and relaxed to repose (no pour: a dump's heap is steeper), so the absolute estimates
mean less than a run's; the changes compare the effects with each other, and one model with another on the same
photographs (`--model` repeated).

    python benchmarks/look_sensitivity.py --model M_NONE --model M_AIR [--heaps 8 --draws 3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from drivers.types import project  # noqa: E402
from models.data import mass_class  # noqa: E402
from models.model import load_model  # noqa: E402
from models.preprocess import preprocess_rgb, stack_views  # noqa: E402

#: STRONG's amplitudes (rigs/sim-strong-look.toml), one effect per row; "all" is the whole look.
EFFECTS: dict[str, dict] = {
    "light direction (cone 35°)": {"light_cone_deg": 35.0},
    "light intensity (±40 %)": {"light_intensity": 0.4},
    "exposure (±1 EV)": {"exposure_ev": 1.0},
    "white balance (±40 mired)": {"white_balance_mired": 40.0},
    "tint (±0.06)": {"tint": 0.06},
    "sensor noise": {"noise": True},
    "dust (15 spots, 0.12)": {"dust_spots": 15, "dust_opacity": 0.12},
    "mounting error (4 mm, 0.6°)": {"pose_offset_mm": 4.0, "pose_offset_deg": 0.6},
    "pose jitter (0.3 mm, 0.05°)": {"pose_jitter_mm": 0.3, "pose_jitter_deg": 0.05},
    "all (STRONG)": {"light_cone_deg": 35.0, "light_intensity": 0.4, "exposure_ev": 1.0, "white_balance_mired": 40.0,
                     "tint": 0.06, "noise": True, "dust_spots": 15, "dust_opacity": 0.12, "pose_offset_mm": 4.0,
                     "pose_offset_deg": 0.6, "pose_jitter_mm": 0.3, "pose_jitter_deg": 0.05},
}


def scenes(n_heaps: int):
    """(world, mass kg) per heap: one SimWorld whose pile is refilled for each heap."""
    from drivers.description import RigDescription
    from drivers.sim.render import RenderConfig
    from drivers.sim.world import SimWorld

    rig = RigDescription()
    rc = RenderConfig()
    world = SimWorld(rig, seed=0, render_config=rc)
    rng = np.random.default_rng(0)
    masses = np.linspace(0.5, 5.0, n_heaps)
    for m in rng.permutation(masses):
        world.pile.empty()
        # a fill: dumps of about a bucket (0.45 kg) at places of the dump grid's span, each relaxed before the next
        n = max(1, int(round(m / 0.45)))
        for _ in range(n):
            centre = rng.uniform([0.2, 0.2], [0.8, 0.8]) * [rig.box.length_m, rig.box.width_m]
            xy = rng.normal(centre, 0.025, (600, 2))
            world.pile.deposit(xy, np.full(len(xy), m / n / len(xy)), np.full(len(xy), 0.008))
            world.pile.relax()
        world._write_heightfield()
        yield rig, rc, world, float(m)


def photographs(rig, rc, world, cfg: dict | None, seed: int) -> tuple[dict, dict]:
    """The three views' photographs (view → rgb) and their commanded rim polygons, through a Look of `cfg` (None:
    the fixed look, the renderer's image as it is)."""
    from drivers.sim.look import Look, LookConfig
    from drivers.sim.render import look_at
    from drivers.types import pinhole_from_vfov

    k = pinhole_from_vfov(640, 480, 58.0)
    look = None if cfg is None else Look(LookConfig(**cfg), seed, "camera")
    rim = rig.box.rim_corners_world()
    rgbs, polys = {}, {}
    for n, vp in enumerate(rig.viewpoints):
        commanded = look_at(rig.box_to_world(vp.eye_box_m), rig.box_to_world(vp.target_box_m))
        if look is None:
            rgb = world.render(commanded, k)
        else:
            shot = look.shot(n, rc.light_direction, rc.diffuse)
            rgb = look.develop(world.render(look.view(commanded, shot), k, light_direction=shot.light_direction,
                                            diffuse=shot.diffuse), shot)
        rgbs[vp.name] = rgb
        polys[vp.name] = project(rim, commanded[:3, 3], Rotation.from_matrix(commanded[:3, :3]).as_quat(),
                                 k.as_dict())
    return rgbs, polys


def estimate(model, rgbs: dict, polys: dict) -> float:
    x = stack_views([preprocess_rgb(rgbs[v], polys[v], model.config.pre) for v in sorted(model.config.views)])
    return float(model.estimate_state(torch.from_numpy(x[None]))["mass"][0])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, action="append", required=True, help="a model directory (repeatable)")
    p.add_argument("--heaps", type=int, default=8, help="heaps of 0.5–5 kg (default 8)")
    p.add_argument("--draws", type=int, default=3, help="looks drawn per effect and heap (default 3)")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    models = {str(m): load_model(m) for m in a.model}
    rows: dict[str, dict[str, list]] = {str(m): {e: [] for e in EFFECTS} for m in a.model}
    t0 = time.perf_counter()
    for h, (rig, rc, world, mass) in enumerate(scenes(a.heaps)):
        fixed_rgb, polys = photographs(rig, rc, world, None, 0)
        ref = {name: estimate(m, fixed_rgb, polys) for name, m in models.items()}
        for effect, cfg in EFFECTS.items():
            for d in range(a.draws):
                rgbs, _ = photographs(rig, rc, world, cfg, 1000 * h + d)
                for name, m in models.items():
                    rows[name][effect].append((mass, ref[name], estimate(m, rgbs, polys)))
    doc = {"heaps": a.heaps, "draws": a.draws, "seconds": time.perf_counter() - t0, "models": {}}
    for name, per in rows.items():
        print(f"{name}:")
        fixed = np.array([r[1] for r in per[next(iter(EFFECTS))]])
        truth = np.array([r[0] for r in per[next(iter(EFFECTS))]])
        print(f"  fixed look: mass RMSE against the deposited mass {np.sqrt(np.mean((fixed - truth) ** 2)):.3f} kg "
              f"(heaps, not a run's: see the docstring)")
        doc["models"][name] = {}
        for effect, r in per.items():
            r = np.array(r)
            change = r[:, 2] - r[:, 1]
            flips = float(np.mean(mass_class(r[:, 2]) != mass_class(r[:, 1])))
            f = {"rms_change_kg": float(np.sqrt(np.mean(change ** 2))), "mean_change_kg": float(change.mean()),
                 "class_changed": flips, "n": len(r)}
            doc["models"][name][effect] = f
            print(f"  {effect:30s} RMS change {f['rms_change_kg']:.3f} kg, mean {f['mean_change_kg']:+.3f} kg, "
                  f"class changed {100 * flips:.0f} % ({len(r)})")
    if a.json:
        a.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
