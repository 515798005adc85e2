"""The experiments of docs/model-report.md's table "What else was tried on the three-view run", one named experiment
per row, rebuilt on the model package so that each row reruns from a clone with one command.

Every row trains the classifier's mass network alone, as `train` does in its first stage: the data through
`models.train.prepare` (the same split by fill, preprocessing and cache), the network from `ModelConfig` and
`models.nets`, its statistics by `models.stages.set_stats`, trained by `models.fit.fit` with `mass_bin_loss` and the
config's optimiser, batch, learning rate and cosine schedule (40 epochs, the best validation epoch kept), and the
test states' predicted mass read into the classes (`models.data.mass_class`). What the package has no option for
(another stem, one trunk for the views, per-pixel standardisation, a weight average, restarts, fewer fills, ridge
regression) is built here from its pieces, each in the experiment that needs it.

    python benchmarks/model_experiments.py --list
    python benchmarks/model_experiments.py runs/20261212-145000-ae51f6 --experiment no_weight_decay
    python benchmarks/model_experiments.py runs/20261212-145000-ae51f6 --experiment all
    python benchmarks/model_experiments.py RUN --experiment all --smoke        # every row at a toy size

At full size a network row takes its "s per epoch" × 40 on one core (12–25 min on the 9 × 1000 run; the report ran
two rows at a time, one thread each: start two commands side by side). `--smoke` shrinks every row (input 32 × 48,
first layer 4 channels, 2 epochs) to check that it runs; its figures mean nothing. Each experiment prints its table
row and writes <out>/<name>.json (default bench-out/model-experiments/): the figures, what it was run with, and its
test predictions (kg), so ensembles of rows can be computed afterwards.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]

from models.data import MIN_COG_MASS_KG, mass_class
from models.fit import FitConfig, History, fit, mass_bin_loss, mean_metric, predict
from models.model import ModelConfig
from models.nets import CompactCNN, Standardised, make_cnn
from models.progress import Reporter
from models.stages import set_stats
from models.train import Prepared, prepare


@dataclass
class Setup:
    """What every row shares: the runs, the sizes (full or smoke) and where results go."""

    runs: list[Path]
    out: Path
    cache: Path | None = None
    smoke: bool = False
    seed: int = 0
    epochs: int = 40
    size: tuple[int, int] = (72, 96)
    base: int = 16
    _data: dict = field(default_factory=dict)

    def config(self, scale: int = 1) -> ModelConfig:
        """`train`'s defaults at this setup's size (`scale` × the input size) and first-layer width."""
        cfg = ModelConfig(seed=self.seed)
        cfg.preprocess = dict(cfg.preprocess, height=self.size[0] * scale, width=self.size[1] * scale)
        cfg.cnn = dict(cfg.cnn, base=self.base)
        cfg.epochs = dict(cfg.epochs, classifier=self.epochs)
        return cfg

    def data(self, scale: int = 1) -> Prepared:
        """The runs prepared at `scale` × the input size (once per size and process)."""
        if scale not in self._data:
            self._data[scale] = prepare(self.runs, self.config(scale), None, self.cache, Reporter(quiet=True))
        return self._data[scale]

    def labels(self) -> Prepared:
        """Prepared data of any size: the split and the labels do not depend on it."""
        return next(iter(self._data.values())) if self._data else self.data()


@dataclass
class Result:
    """One line of a row: the test states' mass RMSE and binned accuracy, the validation RMSE, seconds per epoch."""

    label: str
    test_pred: np.ndarray
    val_pred: np.ndarray
    n_train: int
    s_per_epoch: float | None = None
    notes: dict = field(default_factory=dict)


# --- the pieces every network row uses ------------------------------------------------------------------------------
def mass_net(cfg: ModelConfig, views: int) -> Standardised:
    """The classifier's CNN as `PSPDModel` builds it: the shared CNN options overridden by the classifier's own."""
    pre = cfg.pre
    return make_cnn(cfg.architecture, "classifier", views, 1, pre.height, pre.width,
                    {**cfg.cnn, **cfg.classifier.get("cnn", {})})


def new_net(cfg: ModelConfig, prep: Prepared, init_seed: int | None = None,
            build: Callable[[ModelConfig, int], nn.Module] = mass_net) -> nn.Module:
    """A network initialised as `train` initialises its classifier (torch seeded with the config's seed just before
    the classifier is built), or from `init_seed`."""
    torch.manual_seed(cfg.seed if init_seed is None else init_seed)
    return build(cfg, prep.images.shape[1])


def targets(prep: Prepared) -> torch.Tensor:
    return torch.as_tensor(prep.arrays.mass[:, None], dtype=torch.float32)


def fit_config(cfg: ModelConfig, epochs: int | None = None, **changes) -> FitConfig:
    """The classifier stage's FitConfig (`models.stages.run_chain`), with `changes`."""
    return FitConfig(**{"epochs": cfg.epochs["classifier"] if epochs is None else epochs, "batch": cfg.batch,
                        "lr": cfg.lr, "seed": cfg.seed, **changes})


def train_mass(net: nn.Module, prep: Prepared, cfg: ModelConfig, fcfg: FitConfig,
               train: torch.Tensor | None = None, stats: bool = True) -> History:
    """The classifier stage: statistics from the training rows, torch seeded as the stage seeds it, `fit`."""
    train = prep.idx("train") if train is None else train
    y = targets(prep)
    if stats:
        set_stats(net, prep.images, train, y)
    torch.manual_seed(cfg.seed)
    return fit(net, prep.images, y, train, prep.idx("val"), mass_bin_loss, fcfg, higher_is_better=True,
               finish=mean_metric)


def masses(net: nn.Module, prep: Prepared, split: str) -> np.ndarray:
    idx = prep.idx(split)
    if len(idx) == 0:
        return np.empty(0)
    return predict(net, prep.images[idx])[:, 0].numpy().astype(np.float64)


def network_result(label: str, net: nn.Module, prep: Prepared, hists: list[History], n_train: int,
                   **notes) -> Result:
    seconds = [s for h in hists for s in h.seconds]
    return Result(label, masses(net, prep, "test"), masses(net, prep, "val"), n_train,
                  float(np.mean(seconds)) if seconds else None, notes)


def plain(setup: Setup, label: str, scale: int = 1, init_seed: int | None = None,
          cnn: dict | None = None, **fit_changes) -> list[Result]:
    """A row that only changes `train`'s options: CNN options, the initialisation, the fit's settings."""
    cfg = setup.config(scale)
    if cnn:
        cfg.classifier = dict(cfg.classifier, cnn=dict(cfg.classifier.get("cnn", {}), **cnn))
    prep = setup.data(scale)
    net = new_net(cfg, prep, init_seed)
    h = train_mass(net, prep, cfg, fit_config(cfg, **fit_changes))
    return [network_result(label, net, prep, [h], len(prep.idx("train")))]


# --- the rows -------------------------------------------------------------------------------------------------------
def train_classifier(setup: Setup) -> list[Result]:
    """`train`'s classifier network with `train`'s defaults (the model of the report: issue6-r3)."""
    return plain(setup, "train's classifier")


def another_init(setup: Setup) -> list[Result]:
    """The same layout and training, the weights initialised from another seed (the split stays seed 0's)."""
    return plain(setup, "another initialisation", init_seed=setup.seed + 1)


def _with_stem(net: Standardised, stem: list[nn.Module], views: int, height: int, width: int) -> Standardised:
    """`net` with its 5 × 5 / 2 stem (convolution, BatchNorm, ReLU) replaced by `stem`, the head resized to match."""
    core = net.core
    core.trunk = nn.Sequential(*stem, *list(core.trunk)[3:])
    with torch.no_grad():
        n = core.trunk(torch.zeros(1, views, height, width)).shape[1]
    core.head[0] = nn.Linear(n, core.head[0].out_features)
    return net


def _conv_bn(c_in: int, c_out: int, k: int, stride: int, pad: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, k, stride, pad, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]


def _stem_row(setup: Setup, label: str, stem: Callable[[int, int], list[nn.Module]]) -> list[Result]:
    cfg = setup.config(scale=2)
    prep = setup.data(scale=2)
    pre = cfg.pre

    def build(c: ModelConfig, views: int) -> nn.Module:
        return _with_stem(mass_net(c, views), stem(views, c.cnn["base"]), views, pre.height, pre.width)

    net = new_net(cfg, prep, build=build)
    h = train_mass(net, prep, cfg, fit_config(cfg))
    return [network_result(label, net, prep, [h], len(prep.idx("train")))]


def stem_8x8_stride4_2x(setup: Setup) -> list[Result]:
    """Twice the input size (144 × 192), an 8 × 8 stride-4 stem: the feature map after it is the default's size."""
    return _stem_row(setup, "2x input, 8x8 stride-4 stem", lambda v, base: _conv_bn(v, base, 8, 4, 2))


def two_conv_stem_2x(setup: Setup) -> list[Result]:
    """Twice the input size (144 × 192), a stem of two convolutions: 3 × 3 stride 2, then 5 × 5 stride 2."""
    return _stem_row(setup, "2x input, two-convolution stem",
                     lambda v, base: _conv_bn(v, base, 3, 2, 1) + _conv_bn(base, base, 5, 2, 2))


class SharedTrunk(nn.Module):
    """One compact trunk applied to each view alone (one channel), the views' features concatenated into one head."""

    def __init__(self, views: int, height: int, width: int, base: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.trunk = CompactCNN(1, 1, height, width, base=base, hidden=hidden, dropout=dropout).trunk
        with torch.no_grad():
            n = self.trunk(torch.zeros(1, 1, height, width)).shape[1]
        self.head = nn.Sequential(nn.Linear(views * n, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                  nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, v, h, w = x.shape
        return self.head(self.trunk(x.reshape(n * v, 1, h, w)).reshape(n, -1))


def shared_trunk(setup: Setup) -> list[Result]:
    """One trunk shared by the three views, width 10 where `train`'s is 16 (so about as many multiply-adds)."""
    cfg = setup.config()
    prep = setup.data()
    width = max(2, round(setup.base * 10 / 16))

    def build(c: ModelConfig, views: int) -> nn.Module:
        o = {**c.cnn, **c.classifier.get("cnn", {})}
        core = SharedTrunk(views, c.pre.height, c.pre.width, width, int(o["hidden"]), float(o["dropout"]))
        return Standardised(core, views, 1)

    net = new_net(cfg, prep, build=build)
    h = train_mass(net, prep, cfg, fit_config(cfg))
    return [network_result("one trunk shared by the views", net, prep, [h], len(prep.idx("train")), width=width)]


class PixelStandardised(Standardised):
    """`Standardised` with a mean and a spread per pixel instead of per view."""

    def __init__(self, core: nn.Module, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__(core, mean.shape[0], 1)
        self.register_buffer("px_mean", mean)
        self.register_buffer("px_std", std)

    def normalised(self, x: torch.Tensor) -> torch.Tensor:
        return self.core((x.float() - self.px_mean) / self.px_std)


def per_pixel_standardisation(setup: Setup) -> list[Result]:
    """Each pixel standardised: the empty scene (the mean image of the training states with an empty box)
    subtracted, divided by the pixel's spread over the training states (at least 1 grey level)."""
    cfg = setup.config()
    prep = setup.data()
    train = prep.idx("train")
    imgs = prep.images[train].float()
    empty = train[torch.as_tensor(prep.arrays.mass[train.numpy()] < MIN_COG_MASS_KG)]
    scene = prep.images[empty].float().mean(0) if len(empty) else imgs.mean(0)
    spread = imgs.std(0).clamp_min(1.0) if len(imgs) > 1 else torch.ones_like(scene)

    def build(c: ModelConfig, views: int) -> nn.Module:
        return PixelStandardised(mass_net(c, views).core, scene, spread)

    net = new_net(cfg, prep, build=build)
    h = train_mass(net, prep, cfg, fit_config(cfg))
    return [network_result("per-pixel standardisation", net, prep, [h], len(train), empty_states=len(empty))]


def ema_weights(setup: Setup) -> list[Result]:
    """An exponential moving average of the weights (and BatchNorm statistics), 0.999 per optimiser step; the
    average after the last epoch is scored."""
    from torch.optim.optimizer import register_optimizer_step_post_hook
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    cfg = setup.config()
    prep = setup.data()
    train = prep.idx("train")
    net = new_net(cfg, prep)
    set_stats(net, prep.images, train, targets(prep))
    ema = AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(0.999), use_buffers=True)
    hook = register_optimizer_step_post_hook(lambda opt, args, kwargs: ema.update_parameters(net))
    try:
        h = train_mass(net, prep, cfg, fit_config(cfg), stats=False)
    finally:
        hook.remove()
    return [network_result("weight average (EMA 0.999 per step)", ema.module, prep, [h], len(train))]


def _cycles(setup: Setup, n: int) -> tuple[ModelConfig, Prepared, nn.Module, list[tuple[History, nn.Module]]]:
    """`n` cosine cycles of epochs / n each (a fresh schedule and optimiser per cycle: `fit` once per cycle), each
    cycle's result (its best validation epoch) kept as a snapshot."""
    cfg = setup.config()
    prep = setup.data()
    net = new_net(cfg, prep)
    per = max(1, setup.epochs // n)
    snaps = []
    for i in range(n):
        h = train_mass(net, prep, cfg, fit_config(cfg, epochs=per), stats=i == 0)
        snaps.append((h, copy.deepcopy(net)))
    return cfg, prep, net, snaps


def warm_restart(setup: Setup) -> list[Result]:
    """Two cosine cycles of half the epochs each (a warm restart between them)."""
    _, prep, net, snaps = _cycles(setup, 2)
    return [network_result("two cosine cycles (warm restart)", net, prep, [h for h, _ in snaps],
                           len(prep.idx("train")))]


def snapshots(setup: Setup) -> list[Result]:
    """Four cosine cycles of a quarter of the epochs each: the last snapshot, and the mean of the last two."""
    _, prep, net, snaps = _cycles(setup, 4)
    hists = [h for h, _ in snaps]
    last = network_result("four cycles, last snapshot", net, prep, hists, len(prep.idx("train")))
    a, b = (s for _, s in snaps[-2:])
    mean = Result("four cycles, mean of the last two", (masses(a, prep, "test") + masses(b, prep, "test")) / 2,
                  (masses(a, prep, "val") + masses(b, prep, "val")) / 2, last.n_train, last.s_per_epoch)
    return [last, mean]


def wider(setup: Setup) -> list[Result]:
    """A wider network: the first layer 24 channels instead of 16 (as `train --base 24` gives the classifier; 2.25 ×
    the multiply-adds)."""
    base = round(setup.base * 1.5)
    return plain(setup, f"wider network (base {base})", cnn={"base": base})


def more_regularisation(setup: Setup) -> list[Result]:
    """Dropout 0.3 in the head (the classifier has none in `train`) and weight decay 5e-4 instead of 1e-4."""
    return plain(setup, "more regularisation", cnn={"dropout": 0.3}, weight_decay=5e-4)


def no_weight_decay(setup: Setup) -> list[Result]:
    """No weight decay (`models.fit.FitConfig` uses 1e-4)."""
    return plain(setup, "no weight decay", weight_decay=0.0)


def _fill_subset(prep: Prepared, fraction: float, part: int, seed: int) -> torch.Tensor:
    """The training rows of one `fraction` of the training fills (whole fills, `part` of a seeded shuffle)."""
    train = prep.idx("train").numpy()
    fills = sorted({prep.samples[i].fill_key for i in train})
    order = np.random.default_rng(seed).permutation(len(fills))
    k = max(1, round(len(fills) * fraction))
    chosen = {fills[j] for j in order[part * k:(part + 1) * k]}
    return torch.as_tensor([i for i in train if prep.samples[i].fill_key in chosen], dtype=torch.long)


def _subset_rows(setup: Setup, fraction: float, parts: int, label: str) -> list[Result]:
    cfg = setup.config()
    prep = setup.data()
    out = []
    for part in range(parts):
        rows = _fill_subset(prep, fraction, part, setup.seed)
        if len(rows) == 0:
            continue
        net = new_net(cfg, prep)
        h = train_mass(net, prep, cfg, fit_config(cfg), train=rows)
        out.append(network_result(f"{label}, part {part + 1}", net, prep, [h], len(rows)))
    return out


def half_fills(setup: Setup) -> list[Result]:
    """Half the training fills, two disjoint halves (the validation and test states unchanged)."""
    return _subset_rows(setup, 0.5, 2, "half the training fills")


def quarter_fills(setup: Setup) -> list[Result]:
    """A quarter of the training fills."""
    return _subset_rows(setup, 0.25, 1, "a quarter of the training fills")


def _pixels(prep: Prepared) -> dict[str, np.ndarray]:
    """Every state's pixels scaled to 0..1, centred on the training states' mean, by split."""
    x = {s: prep.images[prep.idx(s)].reshape(len(prep.idx(s)), -1).numpy().astype(np.float32) / 255
         for s in ("train", "val", "test")}
    mean = x["train"].mean(0)
    return {s: v - mean for s, v in x.items()}


def ridge_pixels(setup: Setup) -> list[Result]:
    """Linear ridge regression of the mass on the pixels, λ = 10 (solved in its dual form: fewer states than
    pixels)."""
    prep = setup.data()
    x = _pixels(prep)
    y = prep.arrays.mass[prep.idx("train").numpy()]
    lam = 10.0
    k = (x["train"] @ x["train"].T).astype(np.float64)
    alpha = np.linalg.solve(k + lam * np.eye(len(k)), y - y.mean())
    pred = {s: (x[s] @ x["train"].T).astype(np.float64) @ alpha + y.mean() for s in ("val", "test")}
    return [Result("ridge on the pixels", pred["test"], pred["val"], len(y), notes={"lambda": lam})]


def kernel_ridge_pixels(setup: Setup) -> list[Result]:
    """Kernel ridge regression on the pixels with a Gaussian kernel, exp(−γ‖a − b‖²), γ one over the median squared
    distance between training states, λ the best on validation of 10⁻³ … 1."""
    prep = setup.data()
    x = _pixels(prep)
    y = prep.arrays.mass[prep.idx("train").numpy()]
    sq = {s: (v.astype(np.float64) ** 2).sum(1) for s, v in x.items()}

    def d2(s: str) -> np.ndarray:
        return np.maximum(sq[s][:, None] + sq["train"][None, :] - 2 * (x[s] @ x["train"].T), 0.0)

    d_train = d2("train")
    gamma = 1.0 / max(float(np.median(d_train[np.triu_indices(len(y), 1)])) if len(y) > 1 else 1.0, 1e-12)
    k = {s: np.exp(-gamma * (d_train if s == "train" else d2(s))) for s in ("train", "val", "test")}
    best = None
    for lam in (1e-3, 1e-2, 1e-1, 1.0):
        alpha = np.linalg.solve(k["train"] + lam * np.eye(len(y)), y - y.mean())
        pred = {s: k[s] @ alpha + y.mean() for s in ("val", "test")}
        val = _rmse(pred["val"], prep.arrays.mass[prep.idx("val").numpy()])
        if best is None or val < best[0]:
            best = (val, lam, pred)
    _, lam, pred = best
    return [Result("kernel ridge on the pixels", pred["test"], pred["val"], len(y),
                   notes={"lambda": lam, "gamma": gamma})]


#: name → (the report's row, the experiment); in the report's order.
EXPERIMENTS: dict[str, tuple[str, Callable[[Setup], list[Result]]]] = {
    "train_classifier": ("`train`'s classifier (`issue6-r3`, the model above)", train_classifier),
    "another_init": ("the same layout, another initialisation", another_init),
    "stem_8x8_stride4_2x": ("144 × 192 input, an 8 × 8 stride-4 stem (the rest as at 72 × 96)", stem_8x8_stride4_2x),
    "two_conv_stem_2x": ("144 × 192 input, a two-convolution stem (3 × 3 / 2, then 5 × 5 / 2)", two_conv_stem_2x),
    "shared_trunk": ("one trunk shared by the three views (width 10), per-view features concatenated", shared_trunk),
    "per_pixel_standardisation": ("per-pixel input standardisation (the empty scene subtracted)",
                                  per_pixel_standardisation),
    "ema_weights": ("weight average (EMA, 0.999 per step)", ema_weights),
    "warm_restart": ("two cosine cycles of 20 epochs (warm restart)", warm_restart),
    "snapshots": ("four cycles of 10, last snapshot / mean of the last two", snapshots),
    "wider": ("a wider network (base width 24 instead of 16: 2.25 × the multiply-adds)", wider),
    "more_regularisation": ("more regularisation (dropout 0.3 in the head, weight decay 5 · 10⁻⁴ instead of 10⁻⁴)",
                            more_regularisation),
    "no_weight_decay": ("no weight decay (10⁻⁴ in `train`)", no_weight_decay),
    "half_fills": ("half the training fills, two different halves", half_fills),
    "quarter_fills": ("a quarter of the training fills", quarter_fills),
    "ridge_pixels": ("ridge regression on the pixels (linear, λ = 10)", ridge_pixels),
    "kernel_ridge_pixels": ("kernel ridge on the pixels (Gaussian kernel)", kernel_ridge_pixels),
}


# --- scoring and output ---------------------------------------------------------------------------------------------
def _rmse(pred: np.ndarray, target: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - target) ** 2))) if len(target) else float("nan")


def figures(r: Result, prep: Prepared) -> dict:
    """The table's columns for one result: test RMSE and accuracy (predicted mass binned), validation RMSE."""
    a = prep.arrays
    test, val = prep.idx("test").numpy(), prep.idx("val").numpy()
    acc = float(np.mean(mass_class(r.test_pred) == a.cls[test])) if len(test) else float("nan")
    return {"label": r.label, "test_rmse_kg": _rmse(r.test_pred, a.mass[test]), "test_accuracy": acc,
            "val_rmse_kg": _rmse(r.val_pred, a.mass[val]), "s_per_epoch": r.s_per_epoch, "n_train": r.n_train,
            "n_val": len(val), "n_test": len(test), **r.notes}


def run_one(name: str, setup: Setup) -> dict:
    row, experiment = EXPERIMENTS[name]
    t0 = time.perf_counter()
    results = experiment(setup)
    prep = setup.labels()
    out = {"experiment": name, "row": row, "smoke": setup.smoke, "runs": [str(r) for r in setup.runs],
           "setup": {"seed": setup.seed, "epochs": setup.epochs, "size": list(setup.size), "base": setup.base,
                     "threads": torch.get_num_threads()},
           "seconds": time.perf_counter() - t0, "results": [figures(r, prep) for r in results],
           "test_keys": [prep.samples[i].key for i in prep.idx("test").tolist()],
           "test_predictions_kg": {r.label: np.round(r.test_pred, 5).tolist() for r in results}}
    setup.out.mkdir(parents=True, exist_ok=True)
    (setup.out / f"{name}.json").write_text(json.dumps(out, indent=1) + "\n")
    return out


def table_row(out: dict) -> str:
    """The experiment's line as the report's table has it (several results joined by ' / ')."""
    rs = out["results"]

    def col(key: str, fmt: Callable[[float], str]) -> str:
        vals = [r[key] for r in rs]
        return " / ".join("–" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt(v) for v in vals)

    secs = {r["s_per_epoch"] for r in rs}
    sec = "–" if secs == {None} else " / ".join(sorted({f"{s:.3g}" for s in secs if s is not None}))
    return (f"| {out['row']} | {col('test_rmse_kg', lambda v: f'{v:.4f}')} | "
            f"{col('test_accuracy', lambda v: f'{100 * v:.2f} %')} | {col('val_rmse_kg', lambda v: f'{v:.4f}')} | "
            f"{sec} |")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="*", type=Path, metavar="RUN", help="run directories (the report: the 9 × 1000 run)")
    p.add_argument("--experiment", nargs="+", default=[], metavar="NAME",
                   help="experiments to run, in order, or 'all' (see --list)")
    p.add_argument("--list", action="store_true", help="name and row of every experiment")
    p.add_argument("--smoke", action="store_true",
                   help="a toy size (input 32 x 48, base 4, 2 epochs): checks that a row runs, nothing more")
    p.add_argument("--epochs", type=int, help="epochs of a network row (default 40; --smoke: 2)")
    p.add_argument("--out", type=Path, help="where each experiment writes its JSON (default "
                                             "bench-out/model-experiments, with --smoke its smoke/ folder)")
    p.add_argument("--cache", type=Path, help="preprocessed-image cache (default as train's)")
    p.add_argument("--seed", type=int, default=0, help="split and initialisation seed (default 0, as the report)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the report)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.list:
        for name, (row, fn) in EXPERIMENTS.items():
            print(f"{name:28s} {row}")
        return 0
    names = list(EXPERIMENTS) if args.experiment == ["all"] else args.experiment
    unknown = [n for n in names if n not in EXPERIMENTS]
    if not args.runs or not names or unknown:
        print(f"model_experiments: give RUN and --experiment NAME ... or all"
              f"{'; unknown: ' + ', '.join(unknown) if unknown else ''} (--list names them)", file=sys.stderr)
        return 2
    torch.set_num_threads(max(1, min(args.threads, os.cpu_count() or 1)))
    out = args.out or ROOT / "bench-out" / "model-experiments" / ("smoke" if args.smoke else "")
    setup = Setup(args.runs, out, args.cache, args.smoke, args.seed,
                  args.epochs or (2 if args.smoke else 40), (32, 48) if args.smoke else (72, 96),
                  4 if args.smoke else 16)
    print("| variant | test mass RMSE (kg) | test accuracy | val RMSE (kg) | s per epoch |\n|---|---|---|---|---|",
          flush=True)
    for name in names:
        print(table_row(run_one(name, setup)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
