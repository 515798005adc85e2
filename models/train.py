"""`train`: fit the paper's model (classifier → per-class mass and CoG regressors → BPNN) and its baselines on runs,
evaluate everything on held-out fills, and write a model directory; with `--from` retrain after a new round.

Examples:
    train runs/20261212-085102-c9273f                        # fresh model under runs/models/
    train runs/R1 runs/R2 --out runs/models/round2 --from runs/models/round1
    train runs/R1 --arch vgg19 --size 224x224                # the paper's VGG19 layout (wants a GPU)

Retraining keeps every fill where the previous model put it (its test cycles stay test cycles), assigns only the
new fills, warm-starts every network from the previous weights, evaluates old and new on the same test cycles,
appends a row to the learning curve (training samples vs error) and says whether the round helped.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from models.data import SPLITS, Arrays, RunSet, Sample, fingerprint, load_runs, realised_by_key, split_fills, to_arrays
from models.errors import ModelDirError, ModelError
from models.evaluate import evaluate, take_rows
from models.model import (CONFIG, DATA, HISTORY, METRICS, ModelConfig, PSPDModel, load_model, read_config,
                          same_networks)
from models.preprocess import PreprocessConfig, state_images
from models.progress import Reporter, error
from models.stages import TrainData, train_all

DEFAULT_MODELS_HOME = Path("runs/models")


@dataclass
class Prepared:
    """Samples of the runs with their split, labels, preprocessed images and the realised dump positions."""

    runset: RunSet
    assignment: dict[str, str]
    split: np.ndarray              # (n,) "train" | "val" | "test"
    arrays: Arrays
    images: torch.Tensor           # (n, views, h, w) uint8
    positions: list[dict]
    fingerprint: dict

    def idx(self, name: str) -> torch.Tensor:
        return torch.as_tensor(np.flatnonzero(self.split == name))

    @property
    def samples(self) -> list[Sample]:
        return self.runset.samples


def _positions(runset: RunSet, realised: dict[str, list[float]]) -> list[dict]:
    seen: dict[str, dict] = {}
    for r in runset.records:
        key = r["_position_key"]
        if key not in seen:
            seen[key] = {"key": key, "position_id": int(r["position_id"]),
                         "commanded_xy_m": [float(v) for v in r["commanded_xy_m"]]}
    for p in seen.values():
        p["realised_xy_m"] = realised.get(p["key"])
    return sorted(seen.values(), key=lambda p: p["position_id"])


def _cameras(samples: list[Sample]) -> dict:
    """Per view, the pose nearest the median over the samples: what `predict` uses for bare PNGs."""
    out = {}
    for j, view in enumerate(im.view for im in samples[0].images):
        pos = np.array([s.images[j].position for s in samples])
        i = int(np.argmin(np.linalg.norm(pos - np.median(pos, axis=0), axis=1)))
        im = samples[i].images[j]
        out[view] = {"position": list(im.position), "quaternion": list(im.quaternion), "intrinsics": im.intrinsics}
    return out


def prepare(runs: list[Path], config: ModelConfig, fixed: dict[str, str] | None, cache_dir: Path | None,
            rep: Reporter) -> Prepared:
    runset = load_runs(runs)
    assignment = split_fills(runset.samples, tuple(config.split), config.seed, fixed)
    train_fills = {f for f, s in assignment.items() if s == "train"}
    realised = realised_by_key(runset.records, train_fills)
    arrays = to_arrays(runset.samples, runset.box, realised)
    split = np.array([assignment[s.fill_key] for s in runset.samples])
    n_img = sum(len(s.images) for s in runset.samples)
    rep.stage("preprocess images", n_img)
    imgs = state_images(runset.samples, runset.box, config.pre, cache_dir,
                        progress=lambda done, total: rep.update(n_img - total + done))
    rep.update(n_img)
    rep.close()
    return Prepared(runset, assignment, split, arrays, torch.from_numpy(imgs), _positions(runset, realised),
                    fingerprint(runset.samples, assignment))


# --- training -----------------------------------------------------------------------------------------------------
def train_networks(model: PSPDModel, prep: Prepared, warm: bool, rep: Reporter, workers: int = 2) -> dict:
    """Every stage (see `models.stages`); returns the per-stage histories and seconds."""
    a = prep.arrays
    cog = np.where(a.has_cog[:, None], a.cog, np.nan)
    d = TrainData(images=prep.images, cls=torch.as_tensor(a.cls),
                  mass=torch.as_tensor(a.mass[:, None], dtype=torch.float32),
                  cog=torch.as_tensor(cog, dtype=torch.float32),
                  single=torch.as_tensor(np.column_stack([a.mass, cog]), dtype=torch.float32),
                  bpnn_x=torch.as_tensor(np.column_stack([a.mass, a.cog, a.bucket, a.dump_xy]), dtype=torch.float32),
                  bpnn_y=torch.as_tensor(a.loads_after, dtype=torch.float32),
                  train=prep.idx("train"), val=prep.idx("val"))
    hist, seconds = train_all(model, d, warm, workers, rep)
    return {"histories": hist, "seconds": seconds}


# --- the command ----------------------------------------------------------------------------------------------------
def find_latest(home: Path, exclude: Path | None = None) -> Path | None:
    """The most recently written model directory directly under `home` (one with a config.json)."""
    if not home.is_dir():
        return None
    cands = [p for p in home.iterdir()
             if (p / CONFIG).is_file() and (exclude is None or p.resolve() != exclude.resolve())]
    return max(cands, key=lambda p: (p / CONFIG).stat().st_mtime, default=None)


def _config_from_args(args, runset_views: tuple[str, ...] | None = None) -> ModelConfig:
    cfg = ModelConfig(architecture=args.arch, seed=args.seed)
    if args.arch == "vgg19":
        cfg.cnn = {"scale": 1.0}
    h, w = args.size
    cfg.preprocess = asdict(PreprocessConfig(height=h, width=w))
    if args.epochs is not None:
        cfg.epochs = {k: (args.epochs if k != "bpnn" else v) for k, v in cfg.epochs.items()}
        cfg.warm_epochs = {k: (max(1, args.epochs // 2) if k != "bpnn" else v) for k, v in cfg.warm_epochs.items()}
    if args.bpnn_epochs is not None:
        cfg.epochs["bpnn"] = args.bpnn_epochs
        cfg.warm_epochs["bpnn"] = max(1, args.bpnn_epochs // 2)
    if args.base is not None:
        cfg.cnn["base"] = args.base
    if args.classifier == "softmax":
        cfg.classifier = {"kind": "softmax", "cnn": {}}
    return cfg


def run_training(runs: list[Path], out: Path, cfg: ModelConfig, from_model: Path | None, explicit_from: bool,
                 cache_dir: Path | None, rep: Reporter, workers: int = 2) -> dict:
    """Train (fresh or warm), evaluate, save; returns the metrics written to metrics.json."""
    t_start = time.perf_counter()
    old = None
    fixed = None
    if from_model is not None:
        old_cfg = read_config(from_model)
        cfg_probe = ModelConfig(**{**asdict(cfg), "views": old_cfg.views, "box": old_cfg.box})
        why = same_networks(old_cfg, cfg_probe)
        if why is not None:
            if explicit_from:
                raise ModelDirError(f"{from_model}: cannot warm-start from this model: {why}")
            rep.log(f"latest model {from_model} does not match ({why}): training from scratch")
            from_model = None
        else:
            old = load_model(from_model, expect_architecture=cfg.architecture)
            fixed = json.loads((Path(from_model) / DATA).read_text())["assignment"]
    prep = prepare(runs, cfg, fixed, cache_dir, rep)
    cfg.views = list(prep.runset.views)
    cfg.box = {"length_m": prep.runset.box.length_m, "width_m": prep.runset.box.width_m,
               "depth_m": prep.runset.box.depth_m}
    cfg.positions = prep.positions
    cfg.cameras = _cameras([s for s, k in zip(prep.samples, prep.split) if k == "train"] or prep.samples)
    if old is not None and (old.config.views != cfg.views or old.config.box != cfg.box):
        raise ModelDirError(f"{from_model}: trained on views {old.config.views} and box {old.config.box}; "
                            f"these runs have {cfg.views} and {cfg.box}")
    torch.manual_seed(cfg.seed)  # the networks' initial weights: a fresh model is reproducible from its config
    model = PSPDModel(cfg)
    if old is not None:
        model.load_state_dict(old.state_dict())
        rep.log(f"warm start from {from_model}")
    t_prep = time.perf_counter() - t_start
    trained = train_networks(model, prep, warm=old is not None, rep=rep, workers=workers)
    test = prep.idx("test").numpy()
    test_samples = [prep.samples[i] for i in test]
    test_arrays = take_rows(prep.arrays, test)
    rep.log(f"evaluating on {len(test)} test cycles")
    metrics = evaluate(model, test_samples, test_arrays, prep.images[test], prep.runset.box)
    metrics["train_seconds"] = {"total": time.perf_counter() - t_start, "prepare": t_prep, **trained["seconds"]}
    metrics["data"] = {"runs": [str(r) for r in runs], "run_ids": prep.runset.run_ids,
                       "n": {k: int((prep.split == k).sum()) for k in SPLITS}, "skipped": prep.runset.skipped,
                       "fingerprint": prep.fingerprint["all"]}
    curve = []
    if old is not None:
        old_metrics = json.loads((Path(from_model) / METRICS).read_text())
        curve = list(old_metrics.get("learning_curve", []))
        old_eval = evaluate(old, test_samples, test_arrays, prep.images[test], prep.runset.box, timing=0)
        new_l, old_l = metrics["loads"]["model"], old_eval["loads"]["model"]
        metrics["retrain"] = {
            "from": str(from_model), "same_test_cycles": len(test),
            "old": {"rmse": old_l["rmse"], "max_abs_error": old_l["max_abs_error"],
                    "accuracy": old_eval["classifier"]["accuracy"]},
            "new": {"rmse": new_l["rmse"], "max_abs_error": new_l["max_abs_error"],
                    "accuracy": metrics["classifier"]["accuracy"]},
            "criterion": "RMSE of the predicted loads after the dump (whole model, from images), same test cycles",
            "helped": bool(new_l["rmse"] < old_l["rmse"])}
    curve.append({"round": len(curve) + 1, "time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "runs": prep.runset.run_ids, "n_train": int((prep.split == "train").sum()),
                  "n_test": len(test), "warm_start": old is not None,
                  "test_rmse_kg": metrics["loads"]["model"]["rmse"],
                  "test_max_abs_error_kg": metrics["loads"]["model"]["max_abs_error"],
                  "test_accuracy": metrics["classifier"]["accuracy"]})
    metrics["learning_curve"] = curve
    save_model_dir(out, model, prep, metrics, trained["histories"])
    return metrics


def save_model_dir(out: Path, model: PSPDModel, prep: Prepared, metrics: dict, histories: dict) -> None:
    from models.report import write_report

    out.mkdir(parents=True, exist_ok=True)
    model.save(out)
    keys = {k: sorted(s.key for s, sp in zip(prep.samples, prep.split) if sp == k) for k in SPLITS}
    (out / DATA).write_text(json.dumps({"runs": metrics["data"]["runs"], "run_ids": prep.runset.run_ids,
                                        "fingerprint": prep.fingerprint, "assignment": prep.assignment,
                                        "cycles": keys}, indent=1) + "\n")
    (out / METRICS).write_text(json.dumps(metrics, indent=1) + "\n")
    (out / HISTORY).write_text(json.dumps(histories) + "\n")
    write_report(out, metrics, histories, model.config)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 72x96 (height x width), not {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError("size must be at least 16x16")
    return h, w


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run directories (every valid cycle is used)")
    p.add_argument("--out", type=Path, help="model directory to write (default: runs/models/model-<UTC time>)")
    p.add_argument("--from", dest="from_model", type=Path, metavar="MODEL",
                   help="warm-start from this model (default: the latest model next to --out, if it matches)")
    p.add_argument("--fresh", action="store_true", help="train from scratch even if an earlier model exists")
    p.add_argument("--arch", choices=("compact", "vgg19"), default="compact", help="CNN layout (default compact)")
    p.add_argument("--size", type=_size, default=(72, 96), help="preprocessed image size HxW (default 72x96)")
    p.add_argument("--epochs", type=int, help="epochs of every CNN stage (warm start: half)")
    p.add_argument("--bpnn-epochs", type=int, help="epochs of the BPNN")
    p.add_argument("--classifier", choices=("mass_bins", "softmax"), default="mass_bins",
                   help="mass_bins (default): the classifier regresses the mass and bins it; softmax: six logits "
                        "trained by cross-entropy, as the paper")
    p.add_argument("--base", type=int, help="channels of the compact CNN's first layer (default 16)")
    p.add_argument("--seed", type=int, default=0, help="split and initialisation seed")
    p.add_argument("--cache", type=Path, help="preprocessed-image cache (default $PSPD_CACHE_DIR or ~/.cache/pspd-lab)")
    p.add_argument("--workers", type=int, default=2,
                   help="training processes, one thread each (default 2: the two chains side by side)")
    p.add_argument("--threads", type=int, default=2, help="torch threads of this process (evaluation; default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def train_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, min(args.threads, os.cpu_count() or 1)))
    rep = Reporter(args.quiet)
    out = args.out or DEFAULT_MODELS_HOME / f"model-{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')}"
    explicit = args.from_model is not None
    from_model = args.from_model
    if from_model is None and not args.fresh:
        from_model = find_latest(out.parent, exclude=out)
    try:
        if from_model is not None and Path(from_model).resolve() == out.resolve():
            raise ModelError(f"--out {out} is the model to warm-start from; write the new model elsewhere")
        cfg = _config_from_args(args)
        metrics = run_training(args.runs, out, cfg, from_model, explicit, args.cache, rep, args.workers)
    except ModelError as e:
        rep.close()
        error("train", str(e))
        return 2
    except KeyboardInterrupt:
        rep.close()
        error("train", "interrupted; nothing written")
        return 130
    summary(metrics, out, rep)
    return 0


def summary(m: dict, out: Path, rep: Reporter) -> None:
    """The figures that matter, as a table on the terminal."""
    if rep.quiet:
        return
    from rich.table import Table

    t = Table(title=f"test split ({m['n']} cycles) — model written to {out}")
    for c in ("stage", "metric", "model", "baseline", "better"):
        t.add_column(c)
    for r in m["stages"]:
        t.add_row(r["stage"], r["metric"], _fmt(r["model"]), f"{_fmt(r['baseline'])} ({r['baseline_name']})",
                  {True: "yes", False: "NO", None: "–"}[r["better"]])
    rep.console.print(t)
    ms = m.get("ms_per_prediction", {})
    rep.log(f"whole model: max |error| {_fmt(m['loads']['model']['max_abs_error'])} kg, "
            f"accuracy {_fmt(m['classifier']['accuracy'])}, {ms.get('model', float('nan')):.2f} ms per prediction "
            f"({ms.get('model_from_png', float('nan')):.2f} ms from PNG); trained in "
            f"{m['train_seconds']['total'] / 60:.1f} min")
    if "retrain" in m:
        r = m["retrain"]
        rep.log(f"round {'helped' if r['helped'] else 'did not help'}: test RMSE {r['old']['rmse']:.4f} → "
                f"{r['new']['rmse']:.4f} kg on the same {r['same_test_cycles']} test cycles")


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.4g}"


if __name__ == "__main__":
    sys.exit(train_main())
