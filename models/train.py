"""`train`: fit the paper's model (classifier → per-class mass and CoG regressors → BPNN) and its baselines on runs,
evaluate everything on held-out fills, and write a model directory; with `--from` retrain after a new round.

Examples:
    train runs/20261212-085102-c9273f                        # a new model at runs/models/model-<UTC time>
    MODEL=$(train runs/R1 --out runs/models --name round1)   # the model's path is all that goes to stdout
    train runs/R1 runs/R2 --name round2 --from runs/models/round1   # round 2, warm-started from round 1
    train runs/R1 runs/R2 --name round2 --from latest        # ... from the newest model in --out
    train runs/R1 --arch vgg19 --size 224x224                # the paper's VGG19 layout (wants a GPU)
    train runs/R1 runs/R2 --test-fills test.json             # test on exactly the fills listed (campaign does)
    train runs/R1 --look-training augment                    # photometric augmentation while training (issue 20)

--out is the folder the model is created in, as collect's --out is for runs: the model is OUT/NAME. A model is
trained from scratch unless --from names one; a warm start is said on stderr (which model, and why), --quiet or not.
Retraining keeps every fill where the previous model put it (its test cycles stay test cycles), assigns only the
new fills, warm-starts every network from the previous weights, evaluates old and new on the same test cycles,
appends a row to the learning curve (training samples vs error) and says whether the round helped.
--test-fills FILE fixes the test split: the fills listed there (a JSON list of "<run id>/<fill id>") are the test
fills, every one of them must be in the runs, and no other fill is tested on; the rest are split into train and
validation in the config's proportions. `campaign` uses it so every round is judged on the same fills.
--look-training makes the networks depend less on how the photographs look (models/look_training.py): `augment`
(exposure, gamma, contrast, a light ramp, noise and shifts redrawn per training batch), `normalise` (each view
standardised over its ROI, in every CNN), `equalise` (histogram equalisation in preprocessing), `inset` (the ROI
10 px inside the box's rim, so an unrecorded pose error does not bring the background into it), `register` (the
ROI moved onto the box as photographed, models/register.py), `neutral` (each pixel's neutrality, how grey-white it
is, instead of its grey level: a moved or dimmed light leaves it), `dual` (both as two channels per view), or
combined (augment+inset+register, augment+neutral+inset+register: the most robust measured, docs/model-report.md,
...); config.json's `input` records
it and `evaluate`, `predict` and `plan` feed the model as it was trained.

Output: the model directory's path on stdout and nothing else; progress, the test split's table and errors on
stderr. With fewer than 30 test cycles the metrics are printed, and recorded in metrics.json ("sample"), with a
warning that they are not meaningful. The model directory's config.json records the software that wrote it
(package version, commit, torch and Python versions).

Exit codes: 0 model written, 2 usage or bad input (nothing written), 130 interrupted (nothing written).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from models.data import SPLITS, Arrays, RunSet, Sample, fingerprint, load_runs, realised_by_key, split_fills, to_arrays
from models.errors import ModelDirError, ModelError
from models.evaluate import evaluate, take_rows
from models.look import looks_label, runs_looks
from models.look_training import APPROACHES, approach
from models.metrics import caveat
from models.model import (CONFIG, DATA, HISTORY, METRICS, ModelConfig, PSPDModel, load_model, read_config,
                          same_networks, software_info)
from models.preprocess import PreprocessConfig, state_images
from models.progress import Reporter, error
from models.stages import TrainData, train_all

DEFAULT_MODELS_HOME = Path("runs/models")
LATEST = "latest"  # --from latest: the newest model directly under --out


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
    cache: dict = field(default_factory=dict)  # state_images' stats: states decoded vs taken from the cache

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


def read_test_fills(path: Path) -> list[str]:
    """The fills of a `--test-fills` file: a JSON list of fill keys ("<run id>/<fill id>")."""
    try:
        fills = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ModelError(f"--test-fills {path}: cannot read it as JSON ({e})") from e
    if not isinstance(fills, list) or not fills or not all(isinstance(f, str) for f in fills):
        raise ModelError(f"--test-fills {path}: expected a non-empty JSON list of fill keys "
                         "(\"<run id>/<fill id>\")")
    return sorted(set(fills))


def split_with_test_fills(samples: list[Sample], fractions: tuple[float, float, float], seed: int,
                          fixed: dict[str, str] | None, test_fills: list[str]) -> dict[str, str]:
    """`split_fills` with the test split given: `test_fills` are test, the other fills train or validation (in the
    proportions of `fractions`' first two), those of `fixed` where they were. A fill the previous model tested on
    must be a test fill still, and a test fill must not be one it trained on: old and new are compared on the same
    cycles."""
    test = set(test_fills)
    missing = sorted(test - {s.fill_key for s in samples})
    if missing:
        raise ModelError(f"--test-fills: {len(missing)} fill(s) not in the runs given (or without a usable cycle), "
                         f"e.g. {missing[0]}")
    fixed = dict(fixed or {})
    moved = sorted(f for f in test if fixed.get(f, "test") != "test")
    dropped = sorted(f for f, k in fixed.items() if k == "test" and f not in test)
    if moved or dropped:
        which = moved[0] if moved else dropped[0]
        raise ModelError(f"--test-fills: the model warm-started from splits differently (e.g. {which}); its test "
                         "fills and these must be the same")
    share = fractions[0] + fractions[1]
    rest = [s for s in samples if s.fill_key not in test]
    out = split_fills(rest, (fractions[0] / share, fractions[1] / share, 0.0), seed,
                      {f: k for f, k in fixed.items() if f not in test})
    out.update({f: "test" for f in test})
    return out


def prepare(runs: list[Path], config: ModelConfig, fixed: dict[str, str] | None, cache_dir: Path | None,
            rep: Reporter, test_fills: list[str] | None = None) -> Prepared:
    runset = load_runs(runs)
    if test_fills is None:
        assignment = split_fills(runset.samples, tuple(config.split), config.seed, fixed)
    else:
        assignment = split_with_test_fills(runset.samples, tuple(config.split), config.seed, fixed, test_fills)
    train_fills = {f for f, s in assignment.items() if s == "train"}
    realised = realised_by_key(runset.records, train_fills)
    arrays = to_arrays(runset.samples, runset.box, realised)
    split = np.array([assignment[s.fill_key] for s in runset.samples])
    n_img = sum(len(s.images) for s in runset.samples)
    rep.stage("preprocess images", n_img)
    cache: dict = {}
    imgs = state_images(runset.samples, runset.box, config.pre, cache_dir,
                        progress=lambda done, total: rep.update(n_img - total + done), stats=cache)
    rep.update(n_img)
    rep.close()
    return Prepared(runset, assignment, split, arrays, torch.from_numpy(imgs), _positions(runset, realised),
                    fingerprint(runset.samples, assignment), cache)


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
    look_input, pre = approach(args.look_training)
    cfg.preprocess = asdict(PreprocessConfig(height=h, width=w, **pre))
    cfg.input = look_input.to_dict()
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


def run_training(runs: list[Path], out: Path, cfg: ModelConfig, from_model: Path | None,
                 cache_dir: Path | None, rep: Reporter, workers: int = 2, test_fills: list[str] | None = None) -> dict:
    """Train (fresh, or warm from `from_model`), evaluate, save; returns the metrics written to metrics.json.
    `test_fills`: the test split's fills, fixed (`--test-fills`); None draws it (`split_fills`)."""
    t_start = time.perf_counter()
    old = None
    fixed = None
    if from_model is not None:
        old_cfg = read_config(from_model)
        cfg_probe = ModelConfig(**{**asdict(cfg), "views": old_cfg.views, "box": old_cfg.box})
        why = same_networks(old_cfg, cfg_probe)
        if why is not None:
            raise ModelDirError(f"{from_model}: cannot warm-start from this model: {why}")
        old = load_model(from_model, expect_architecture=cfg.architecture)
        fixed = json.loads((Path(from_model) / DATA).read_text())["assignment"]
    prep = prepare(runs, cfg, fixed, cache_dir, rep, test_fills)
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
    t_prep = time.perf_counter() - t_start
    trained = train_networks(model, prep, warm=old is not None, rep=rep, workers=workers)
    test = prep.idx("test").numpy()
    test_samples = [prep.samples[i] for i in test]
    test_arrays = take_rows(prep.arrays, test)
    rep.log(f"evaluating on {len(test)} test cycles")
    metrics = evaluate(model, test_samples, test_arrays, prep.images[test], prep.runset.box)
    metrics["software"] = software_info()
    metrics["train_seconds"] = {"total": time.perf_counter() - t_start, "prepare": t_prep, **trained["seconds"]}
    metrics["preprocess_cache"] = prep.cache
    metrics["look_training"] = cfg.input_cfg.approach
    metrics["data"] = {"runs": [str(r) for r in runs], "run_ids": prep.runset.run_ids,
                       "n": {k: int((prep.split == k).sum()) for k in SPLITS}, "skipped": prep.runset.skipped,
                       "fingerprint": prep.fingerprint["all"], "test_fills_fixed": test_fills is not None}
    looks = runs_looks(prep.runset.runs)  # what the photographs it learned from look like (models/look.py)
    metrics["data"]["looks"] = looks
    metrics["data"]["look"] = looks_label(looks)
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
                                        "looks": metrics["data"].get("looks"), "fingerprint": prep.fingerprint,
                                        "assignment": prep.assignment,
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
    from orchestrator.verbs import parser

    p = parser("train", __doc__)
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run directories (every valid cycle is used)")
    p.add_argument("--out", type=Path, default=DEFAULT_MODELS_HOME, metavar="DIR",
                   help="the folder the model is created in, as DIR/NAME; its path is printed on stdout")
    p.add_argument("--name", default=None, help="the model directory's name under --out; default: model-<UTC time>, "
                   "e.g. model-20261212-101500")
    p.add_argument("--from", dest="from_model", metavar="MODEL",
                   help="warm-start from this model directory, or 'latest': the newest model directly under --out; "
                        "default: none (train from scratch)")
    p.add_argument("--fresh", action="store_true", help="train from scratch; the default (only --from warm-starts), "
                   "accepted for scripts written when train warm-started from the newest model by itself")
    p.add_argument("--test-fills", type=Path, metavar="FILE",
                   help="a JSON list of fill keys (\"<run id>/<fill id>\") that are the test split, exactly; "
                        "default: none (the split is drawn by fill, seeded; with --from, the old model's is kept)")
    p.add_argument("--arch", choices=("compact", "vgg19"), default="compact", help="CNN layout")
    p.add_argument("--size", type=_size, default=(72, 96), metavar="HxW",
                   help="preprocessed image size in pixels, height x width (default: 72x96)")
    p.add_argument("--epochs", type=int, metavar="N", help="epochs of every CNN stage; default: the config's "
                   "(classifier 40, mass 6, CoG 12, single-stage 16; a warm start: 8, 5, 5, 6); with --from, half "
                   "of N")
    p.add_argument("--bpnn-epochs", type=int, metavar="N", help="epochs of the BPNN; default: 400 (a warm start: "
                   "150); with --from, half of N")
    p.add_argument("--classifier", choices=("mass_bins", "softmax"), default="mass_bins",
                   help="mass_bins: the classifier regresses the mass and bins it; softmax: six logits "
                        "trained by cross-entropy, as the paper")
    p.add_argument("--base", type=int, metavar="CHANNELS",
                   help="channels of the compact CNN's first layer; default: 16 (ModelConfig.cnn)")
    p.add_argument("--look-training", choices=tuple(APPROACHES), default="none", metavar="APPROACH",
                   help="how training makes the model depend less on the photographs' look: "
                        f"{', '.join(APPROACHES)} (models/look_training.py; docs/model-report.md, Robustness to the "
                        "look); default: none")
    p.add_argument("--seed", type=int, default=0, help="seed of the split by fill, of the initial weights and of "
                   "the augmentation (an integer)")
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="preprocessed-image cache; default: $PSPD_CACHE_DIR or ~/.cache/pspd-lab")
    p.add_argument("--workers", type=int, default=2, metavar="N",
                   help="training processes, one torch thread each (2: the two chains side by side)")
    p.add_argument("--threads", type=int, default=2, metavar="N",
                   help="torch threads of this process (evaluation)")
    p.add_argument("--quiet", action="store_true", help="no progress output (a warm start, warnings and errors "
                   "still go to stderr, the model's path to stdout)")
    return p


def _warm_start(args, out: Path) -> Path | None:
    """The model to warm-start from, said on stderr (which one and why); None to train from scratch."""
    if args.from_model is None:
        return None
    if args.fresh:
        raise ModelError("--fresh and --from: give one (a warm start needs --from, from scratch is the default)")
    if args.from_model == LATEST:
        latest = find_latest(args.out, exclude=out)
        if latest is None:
            raise ModelError(f"--from latest: no model directory under {args.out}; drop --from to train from "
                             "scratch, or give --from MODEL")
        why = f"--from latest: the newest model under {args.out}"
        from_model = latest
    else:
        from_model = Path(args.from_model)
        why = "named by --from"
    if from_model.resolve() == out.resolve():
        raise ModelError(f"{out} is the model to warm-start from; give another --name for the new model")
    error("train", f"warm start from {from_model} ({why})", level="note")
    return from_model


def _model_dir(args) -> Path:
    """OUT/NAME; refused (exit 2) when --out is itself a model directory (what --out meant before it was the folder
    models are created in) or NAME is not a plain folder name."""
    if (args.out / CONFIG).is_file():
        raise ModelError(f"--out {args.out} is a model directory; --out is the folder models are created in (as "
                         f"collect's --out is for runs): give --out {args.out.parent} --name <new name> (and --from "
                         f"{args.out} to warm-start from it)")
    name = args.name or f"model-{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')}"
    if not name or Path(name).name != name or name in (".", ".."):
        raise ModelError(f"--name {name!r}: a folder name, without '/' (the folder it goes in is --out)")
    return args.out / name


def train_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, min(args.threads, os.cpu_count() or 1)))
    rep = Reporter(args.quiet)
    try:
        out = _model_dir(args)
        from_model = _warm_start(args, out)
        cfg = _config_from_args(args)
        test_fills = None if args.test_fills is None else read_test_fills(args.test_fills)
        metrics = run_training(args.runs, out, cfg, from_model, args.cache, rep, args.workers, test_fills)
    except ModelError as e:
        rep.close()
        error("train", str(e))
        return 2
    except KeyboardInterrupt:
        rep.close()
        error("train", "interrupted; nothing written")
        return 130
    summary(metrics, out, rep)
    print(out, flush=True)
    return 0


def summary(m: dict, out: Path, rep: Reporter) -> None:
    """The figures that matter, as a table on stderr; a warning (also with --quiet) when they are not meaningful."""
    note = (m.get("sample") or {}).get("warning")
    if note:
        error("train", f"test split: {note}", level="warning")
    if rep.quiet:
        return
    from rich.table import Table

    c = caveat(m)
    t = Table(title=f"test split ({m['n']} cycles{': not meaningful' if c else ''}) — model written to {out}",
              caption=f"{note}" if c else None)
    for col in ("stage", "metric", "model", "baseline", "better"):
        t.add_column(col)
    for r in m["stages"]:
        t.add_row(r["stage"], r["metric"], _fmt(r["model"]), f"{_fmt(r['baseline'])} ({r['baseline_name']})",
                  {True: "yes", False: "NO", None: "–"}[r["better"]])
    rep.console.print(t)
    ms = m.get("ms_per_prediction", {})
    rep.log(f"whole model: max |error| {_fmt(m['loads']['model']['max_abs_error'])} kg{c}, "
            f"accuracy {_fmt(m['classifier']['accuracy'])}{c}, {ms.get('model', float('nan')):.2f} ms per prediction "
            f"({ms.get('model_from_png', float('nan')):.2f} ms from PNG); trained in "
            f"{m['train_seconds']['total'] / 60:.1f} min")
    if "retrain" in m:
        r = m["retrain"]
        rep.log(f"round {'helped' if r['helped'] else 'did not help'}{c}: test RMSE {r['old']['rmse']:.4f} → "
                f"{r['new']['rmse']:.4f} kg on the same {r['same_test_cycles']} test cycles")


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.4g}"


if __name__ == "__main__":
    sys.exit(train_main())
