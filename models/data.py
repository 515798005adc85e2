"""Reading runs into labelled samples, splitting them by fill, and fingerprinting exactly what a model saw.

One sample per valid cycle: the state *before* its dump (the images and the tared loads the box shows then), the
bucket's mass, the realised dump position (paper Eq. 2) and the loads after the dump. The state before dump 1 is the
empty box photographed at tare (`before_` images of that cycle); the state before dump k > 1 is what the camera saw
after dump k − 1 of the same fill (its `after_` images), so a sample needs that previous cycle committed with usable
images (`orchestrator.runformat.index.state_before`, the rule `cycles.parquet` follows too). Runs are read through
`orchestrator.runformat`: its layout for paths, its record model for what a usable record is (a record that does not
follow it is skipped and counted, never trained on: `audit` says what is wrong with it).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.description import BoxGeometry
from models.errors import ModelError, NoValidCyclesError, RunFormatError
from orchestrator.processing import MIN_COG_MASS_KG, realised_positions
from orchestrator.runformat.index import state_before
from orchestrator.runformat.layout import READ_VERSIONS, RunLayout
from orchestrator.runformat.schema import CycleRecord, InvalidReason, field_errors

#: Upper edges of the paper's mass classes (0,1], (1,2], (2,3], (3,4], (4,5], (5,7] kg (of the box's current mass).
CLASS_EDGES_KG = (1.0, 2.0, 3.0, 4.0, 5.0)
CLASS_NAMES = ("(0,1]", "(1,2]", "(2,3]", "(3,4]", "(4,5]", "(5,7]")
#: The median of each class's range, the paper's denominator of relative RMSE (Table 3).
CLASS_MEDIANS_KG = (0.5, 1.5, 2.5, 3.5, 4.5, 6.0)
N_CLASSES = len(CLASS_NAMES)
SPLITS = ("train", "val", "test")
_IMAGE_REASONS = (InvalidReason.IMAGE_MISSING.value, InvalidReason.IMAGE_BLACK.value,
                  InvalidReason.IMAGE_SATURATED.value)


def mass_class(mass_kg) -> np.ndarray:
    """Class index 0..5 of a box mass; an empty box (≤ 0) is class 0 and anything above 7 kg class 5."""
    return np.searchsorted(np.asarray(CLASS_EDGES_KG), np.asarray(mass_kg, dtype=float), side="left")


@dataclass(frozen=True)
class StateImage:
    """One view of a state: the PNG and the camera that took it (pose in the world, pinhole intrinsics)."""

    view: str
    path: Path
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    intrinsics: dict

    @property
    def key(self) -> str:
        """Stable name of the image inside its run: `<cycle dir>/<file>`, what the preprocessing cache is keyed by."""
        return f"{self.path.parent.name}/{self.path.name}"


@dataclass(frozen=True)
class Sample:
    """One labelled cycle: current state → (bucket mass, dump point) → loads after."""

    run_id: str
    cycle_id: str
    fill_key: str
    position_key: str
    dump_index: int
    images: tuple[StateImage, ...]
    loads_before_kg: tuple[float, float, float, float]
    loads_after_kg: tuple[float, float, float, float]
    bucket_mass_kg: float
    commanded_xy_m: tuple[float, float]

    @property
    def key(self) -> str:
        return f"{self.run_id}/{self.cycle_id}"

    @property
    def mass_before_kg(self) -> float:
        return float(sum(self.loads_before_kg))


@dataclass
class RunSet:
    """The samples of one or more runs, with what they share: box geometry and camera views."""

    runs: list[Path]
    run_ids: list[str]
    box: BoxGeometry
    views: tuple[str, ...]
    samples: list[Sample]
    records: list[dict] = field(repr=False)
    skipped: dict[str, int]


def position_key(commanded_xy_m) -> str:
    """Positions of different runs are the same when their commanded points agree to the millimetre."""
    x, y = (float(v) for v in commanded_xy_m)
    return f"{x * 1000:.0f},{y * 1000:.0f}"


def check_run(run: Path) -> dict:
    """The manifest of a run this package can read; a clear error for anything else."""
    layout = RunLayout(Path(run))
    if not layout.manifest.is_file():
        raise RunFormatError(f"{run}: not a run directory (no {layout.manifest.name})")
    try:
        manifest = layout.read_manifest()
    except (OSError, ValueError) as e:
        raise RunFormatError(f"{run}: unreadable manifest: {e}") from e
    version = manifest.get("format_version")
    if version not in READ_VERSIONS:
        raise RunFormatError(f"{run}: run format version {version!r}; this model package reads versions "
                             f"{', '.join(map(str, READ_VERSIONS))} (docs/run-format.md)")
    return manifest


def _box(manifest: dict, run: Path) -> BoxGeometry:
    try:
        return BoxGeometry.model_validate(manifest["rig"]["description"]["box"])
    except (KeyError, TypeError, ValueError) as e:
        raise RunFormatError(f"{run}: manifest has no usable rig.description.box ({e})") from e


def _images(record: dict, phase: str, cycle_dir: Path) -> tuple[StateImage, ...] | None:
    out = []
    for im in record.get("images", []):
        if im.get("phase", "after") != phase:
            continue
        path = cycle_dir / im["file"]
        if not path.is_file():
            return None
        pose = im["camera_pose"]
        out.append(StateImage(im["view"], path, tuple(pose["position"]), tuple(pose["quaternion"]),
                              dict(im["intrinsics"])))
    return tuple(sorted(out, key=lambda s: s.view)) or None


def _images_ok(record: dict) -> bool:
    return not any(r.startswith(_IMAGE_REASONS) for r in record.get("invalid_reasons", []))


def read_run(run: Path) -> tuple[dict, list[dict], list[Sample], dict[str, int]]:
    """Manifest, every record, the usable samples and the count of valid cycles skipped per reason."""
    run = Path(run)
    manifest = check_run(run)
    layout = RunLayout(run)
    run_id = manifest.get("run_id", run.name)
    records = list(layout.iter_records())
    by_fill: dict[tuple[str, int], dict] = {(r["fill_id"], int(r["dump_index"])): r for r in records}
    samples, skipped = [], {"invalid": 0, "no_state_images": 0, "no_loads": 0, "not_a_record": 0}
    for r in records:
        if field_errors(CycleRecord, r):
            skipped["not_a_record"] += 1
            continue
        if not r.get("valid"):
            skipped["invalid"] += 1
            continue
        if r.get("loads_before_kg") is None or r.get("loads_after_kg") is None or r.get("bucket_mass_kg") is None:
            skipped["no_loads"] += 1
            continue
        k = int(r["dump_index"])
        state = state_before(r, by_fill)
        owner = None if state is None else state[0]
        images = None if state is None else _images(owner, state[1], layout.cycle_dir(owner["cycle_id"]))
        if images is None or not _images_ok(owner):
            skipped["no_state_images"] += 1
            continue
        samples.append(Sample(
            run_id=run_id, cycle_id=r["cycle_id"], fill_key=f"{run_id}/{r['fill_id']}",
            position_key=position_key(r["commanded_xy_m"]), dump_index=k, images=images,
            loads_before_kg=tuple(float(v) for v in r["loads_before_kg"]),
            loads_after_kg=tuple(float(v) for v in r["loads_after_kg"]),
            bucket_mass_kg=float(r["bucket_mass_kg"]), commanded_xy_m=tuple(float(v) for v in r["commanded_xy_m"])))
    return manifest, records, samples, skipped


def load_runs(runs: list[Path]) -> RunSet:
    """Read every run; they must share the box and the camera views, and together hold at least one sample."""
    if not runs:
        raise ModelError("no runs given")
    box = views = None
    all_samples: list[Sample] = []
    all_records: list[dict] = []
    ids: list[str] = []
    skipped: dict[str, int] = {}
    for run in runs:
        manifest, records, samples, skip = read_run(Path(run))
        run_id = manifest.get("run_id", Path(run).name)
        if run_id in ids:
            raise ModelError(f"{run}: run {run_id} given twice")
        ids.append(run_id)
        if not samples:
            raise NoValidCyclesError(f"{run}: no valid cycles with usable state images and loads "
                                     f"({len(records)} committed; skipped: {skip})")
        b = _box(manifest, Path(run))
        if box is None:
            box = b
        elif (b.length_m, b.width_m, b.depth_m) != (box.length_m, box.width_m, box.depth_m):
            raise ModelError(f"{run}: box {b.length_m} × {b.width_m} × {b.depth_m} m differs from the other runs'")
        v = tuple(im.view for im in samples[0].images)
        if views is None:
            views = v
        elif v != views:
            raise ModelError(f"{run}: camera views {v} differ from the other runs' {views}")
        bad = [s.cycle_id for s in samples if tuple(im.view for im in s.images) != views]
        if bad:
            raise ModelError(f"{run}: cycles {bad[:3]} have views other than {views}")
        all_samples.extend(samples)
        all_records.extend(dict(r, _position_key=position_key(r["commanded_xy_m"]), _run_id=run_id) for r in records)
        for k, n in skip.items():
            skipped[k] = skipped.get(k, 0) + n
    return RunSet([Path(r) for r in runs], ids, box, views, all_samples, all_records, skipped)


def realised_by_key(records: list[dict], fills: set[str] | None = None) -> dict[str, list[float]]:
    """Paper Eq. 2 per position key (mean CoG after the first dump of each fill), over `fills` only when given.

    The model computes it from its training fills, so no test cycle informs the dump coordinates it is fed.
    """
    keys = sorted({r["_position_key"] for r in records})
    ids = {k: i + 1 for i, k in enumerate(keys)}
    chosen = [dict(r, position_id=ids[r["_position_key"]]) for r in records
              if fills is None or f"{r['_run_id']}/{r['fill_id']}" in fills]
    out = realised_positions(chosen)
    return {k: out[ids[k]]["xy_m"] for k in keys if ids[k] in out}


# --- splits ---------------------------------------------------------------------------------------------------
def split_fills(samples: list[Sample], fractions: tuple[float, float, float] = (0.7, 0.15, 0.15), seed: int = 0,
                fixed: dict[str, str] | None = None) -> dict[str, str]:
    """Assign every fill to train/val/test: no fill in two splits, each position's fills in the given proportions.

    `fixed` (fill → split, from the model being retrained) is kept as it is, so a retrained model is tested on the
    cycles its predecessor was tested on and never trains on them; only new fills are drawn, seeded, to bring each
    position towards its targets.
    """
    fixed = dict(fixed or {})
    fills_by_pos: dict[str, list[str]] = {}
    for s in samples:
        lst = fills_by_pos.setdefault(s.position_key, [])
        if s.fill_key not in lst:
            lst.append(s.fill_key)
    out: dict[str, str] = {}
    for pos in sorted(fills_by_pos):
        fills = sorted(fills_by_pos[pos])
        n = len(fills)
        target = {"val": round(fractions[1] * n), "test": round(fractions[2] * n)}
        target["train"] = n - target["val"] - target["test"]
        have = {k: sum(1 for f in fills if fixed.get(f) == k) for k in SPLITS}
        digest = hashlib.sha256(f"{seed}:{pos}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        new = [f for f in fills if f not in fixed]
        for f in (new[i] for i in rng.permutation(len(new))):
            split = max(SPLITS, key=lambda k: (target[k] - have[k], -SPLITS.index(k)))
            out[f] = split
            have[split] += 1
        out.update({f: fixed[f] for f in fills if f in fixed})
    # Small runs: every split with a share gets at least one fill, the last new training fill in name order.
    for k, frac in zip(SPLITS[1:], fractions[1:]):
        if frac > 0 and k not in out.values():
            movable = [f for f in sorted(out) if out[f] == "train" and f not in fixed]
            if len(movable) < 2:
                raise ModelError(f"too few fills ({len(out)}) to hold out a {k} split; collect more cycles")
            out[movable[-1]] = k
    return out


def fingerprint(samples: list[Sample], assignment: dict[str, str]) -> dict:
    """Which cycles each split holds, as SHA-256 of the sorted sample keys, plus counts; `all` hashes the three."""
    keys = {k: sorted(s.key for s in samples if assignment[s.fill_key] == k) for k in SPLITS}
    out = {k: {"n": len(v), "sha256": hashlib.sha256("\n".join(v).encode()).hexdigest()} for k, v in keys.items()}
    out["all"] = hashlib.sha256(json.dumps({k: out[k]["sha256"] for k in SPLITS}).encode()).hexdigest()
    out["n_fills"] = {k: sum(1 for v in assignment.values() if v == k) for k in SPLITS}
    return out


# --- arrays ---------------------------------------------------------------------------------------------------
@dataclass
class Arrays:
    """Numeric columns of a list of samples (the labels and the BPNN's inputs), one row per sample."""

    loads_before: np.ndarray   # (n, 4) kg
    loads_after: np.ndarray    # (n, 4) kg
    mass: np.ndarray           # (n,) kg, current box mass
    cog: np.ndarray            # (n, 2) m, current CoG (the box centre where the box is empty)
    has_cog: np.ndarray        # (n,) bool
    bucket: np.ndarray         # (n,) kg
    dump_xy: np.ndarray        # (n, 2) m, realised dump position
    cls: np.ndarray            # (n,) int64 mass class


def to_arrays(samples: list[Sample], box: BoxGeometry, realised: dict[str, list[float]]) -> Arrays:
    """Labels and inputs of `samples`; a position without a realised point (no valid first dump among the fills
    used) falls back to its commanded point."""
    from models.physics import cog_from_loads

    lb = np.array([s.loads_before_kg for s in samples], dtype=np.float64).reshape(-1, 4)
    la = np.array([s.loads_after_kg for s in samples], dtype=np.float64).reshape(-1, 4)
    mass = lb.sum(axis=1)
    cog, has = cog_from_loads(lb, box.length_m, box.width_m, MIN_COG_MASS_KG)
    dump = np.array([realised.get(s.position_key, s.commanded_xy_m) for s in samples], dtype=np.float64)
    return Arrays(lb, la, mass, cog, has, np.array([s.bucket_mass_kg for s in samples]), dump.reshape(-1, 2),
                  mass_class(mass).astype(np.int64))


def state_of(run: Path, cycle_id: str, after: bool = False) -> tuple[tuple[StateImage, ...], list[float] | None, dict]:
    """The state before (or with `after`, after) one cycle's dump: its images, its tared loads, and the record.

    What `predict` shows the model when asked about a cycle of a run: before its dump, the state is the tare
    images (dump 1) or the previous dump's after images, as in training.
    """
    run = Path(run)
    check_run(run)
    layout = RunLayout(run)
    d = layout.cycle_dir(cycle_id)
    if not d.is_dir():
        raise ModelError(f"{run}: no committed cycle {cycle_id}")
    r = layout.read_cycle(d)
    if after:
        images, loads = _images(r, "after", d), r.get("loads_after_kg")
    else:
        by_fill = {} if int(r["dump_index"]) == 1 else {
            (p["fill_id"], int(p["dump_index"])): p for p in layout.iter_records() if p["fill_id"] == r["fill_id"]}
        state = state_before(r, by_fill)
        if state is None:
            raise ModelError(f"{run}: cycle {cycle_id} has no committed previous dump, so no state images")
        owner, phase = state
        images, loads = _images(owner, phase, layout.cycle_dir(owner["cycle_id"])), r.get("loads_before_kg")
    if images is None:
        raise ModelError(f"{run}: the state {'after' if after else 'before'} cycle {cycle_id} has no usable images")
    return images, loads, r
