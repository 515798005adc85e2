"""The README's two pictures, drawn by the project's own code (run it again after the rig or the renderer changes):

- `sim-rig.png`: the simulated lab as `collect --rig sim` builds it (drivers.rigs.sim.build_sim_rig, in its home
  poses, the box empty), rendered from outside by the world's own renderer, each part labelled where it stands;
- `fill-states.png`: one fill of a run, as the camera photographed it: the empty box before the first dump, then
  after several dumps up to the last of the fill, in two of the protocol's views, each with the box's mass after it
  (the load cells' reading) from the cycle's record.

    python docs/img/readme_images.py [--run RUN] [--out docs/img]

Without --run it first collects one fill with the real verb, `collect --positions 1 --cycles 15 --seed 7 --quiet`
(the paper's protocol; its first fill takes 15 dumps), in a temporary folder that is removed afterwards: about 30 s.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
FILL_VIEWS = ("long_side", "overhead")
FILL_TILE = (288, 216)  # width, height in px of each photograph in fill-states.png (the camera's 640 × 480, scaled)
FILL_STATES = 6         # the empty box and five states after a dump, the last of the fill included


def _project(T_cam_world: np.ndarray, k, xyz) -> tuple[int, int]:
    """Pixel of world point `xyz` for the OpenCV camera at pose `T_cam_world` with intrinsics `k`."""
    p = np.linalg.inv(T_cam_world) @ np.append(np.asarray(xyz, float), 1.0)
    return int(k.fx * p[0] / p[2] + k.cx), int(k.fy * p[1] / p[2] + k.cy)


def _label(img: np.ndarray, text: str, at: tuple[int, int]) -> None:
    x, y = at
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    x = min(max(4, x - w // 2), img.shape[1] - w - 4)
    cv2.rectangle(img, (x - 3, y - h - 4), (x + w + 3, y + 5), (255, 255, 255), -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)


def rig_image(path: Path) -> None:
    from drivers.rigs.sim import build_sim_rig
    from drivers.sim.render import look_at
    from drivers.types import pinhole_from_vfov

    with build_sim_rig(seed=0) as rig:
        d = rig.description
        k = pinhole_from_vfov(900, 600, 34.0)
        T = look_at((-1.3, 1.75, 1.55), (0.5, -0.3, 0.35))
        img = np.ascontiguousarray(rig.sim.world.render(T, k, far=6.0)[:, :, ::-1])  # RGB → BGR for OpenCV
        box = d.box
        box_floor = (box.box_to_world() @ [box.length_m / 2, box.width_m / 2, 0.0, 1.0])[:3]
        labels = [("dumping arm (bucket)", d.dump_arm.base_xyz_m, 30),
                  ("camera arm", np.add(d.camera_arm.base_xyz_m, (0.0, 0.0, 0.6)), 0),
                  ("truck box on four load cells", box_floor, 62),
                  ("bin of limestone", (*d.bin.center_xyz_m[:2], d.bin.center_xyz_m[2] + d.bin.depth_m), -24)]
        for text, xyz, dy in labels:
            u, v = _project(T, k, xyz)
            _label(img, text, (u, v + dy))
    ys, xs = np.nonzero((img < 250).any(axis=2))
    pad = 12
    img = img[max(0, ys.min() - pad):ys.max() + pad, max(0, xs.min() - pad):xs.max() + pad]
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def fill_image(run: Path, path: Path) -> None:
    from orchestrator.runformat.layout import RunLayout

    lay = RunLayout(run)
    records = sorted(lay.iter_records(), key=lambda r: (str(r["fill_id"]), int(r["dump_index"])))
    first_fill = records[0]["fill_id"]
    fill = [r for r in records if r["fill_id"] == first_fill and r["valid"]]
    picks = np.unique(np.linspace(0, len(fill) - 1, FILL_STATES - 1).round().astype(int))
    w, h = FILL_TILE
    band, gap = 22, 4
    cols = [("before", fill[0], f"empty, {fill[0]['box_mass_before_kg']:.2f} kg")]
    cols += [("after", fill[i], f"dump {fill[i]['dump_index']}, {fill[i]['box_mass_after_kg']:.2f} kg")
             for i in picks]
    sheet = np.full((band + len(FILL_VIEWS) * (h + gap), len(cols) * (w + gap) - gap, 3), 255, np.uint8)
    for c, (phase, rec, caption) in enumerate(cols):
        x = c * (w + gap)
        _label(sheet, caption, (x + w // 2, band - 7))
        for j, view in enumerate(FILL_VIEWS):
            photo = cv2.imread(str(lay.cycle_dir(rec["cycle_id"]) / f"{phase}_{view}.png"))
            y = band + j * (h + gap)
            sheet[y:y + h, x:x + w] = cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(path), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def collect_one_fill(into: Path) -> Path:
    collect = Path(sys.executable).with_name("collect")
    out = subprocess.run([str(collect), "--positions", "1", "--cycles", "15", "--seed", "7", "--quiet", "--out",
                          str(into)], stdout=subprocess.PIPE, text=True, check=True).stdout
    return Path(out.strip())  # collect's stdout is the run's path and nothing else


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, help="a run to take the fill from (default: collect one, about 30 s)")
    p.add_argument("--out", type=Path, default=HERE, help="where the PNGs go (default: docs/img)")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rig_image(args.out / "sim-rig.png")
    tmp = None
    try:
        if args.run is None:
            tmp = Path(tempfile.mkdtemp(prefix="readme-images-"))
        fill_image(args.run or collect_one_fill(tmp), args.out / "fill-states.png")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    for name in ("sim-rig.png", "fill-states.png"):
        print(f"{args.out / name}: {(args.out / name).stat().st_size / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
