"""The training stages, in two independent chains that can run side by side on two cores.

Chain A: the classifier (by default a mass regressor whose prediction is binned into the classes), then the six mass
regressors, each starting from the classifier's convolutional trunk.
Chain B: the single-stage baseline CNN, then the six CoG regressors, each starting from its trunk (it has learned
where the pile is), then the BPNN. The paper started its networks from ImageNet weights; here the per-class
networks start from a network of the same model trained on every class, which is the same idea without downloads.

Small convolutions do not scale well over threads, so two processes with one thread each train about twice as fast
as one process with two threads (and degrade more gently when other work shares the cores). `workers=1` runs both
chains in this process, in order, with the same results up to floating-point summation order.
"""

from __future__ import annotations

import math
import queue as queue_mod
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from models.data import CLASS_EDGES_KG, N_CLASSES
from models.fit import (FitConfig, History, classification_loss, evaluate_loss, fit, mass_bin_loss, mean_metric,
                        predict, regression_loss, rms_metric)
from models.look_training import Augmenter
from models.model import ModelConfig, PSPDModel
from models.nets import MassBinClassifier, classifier_cnn

CHAINS = {"A": ("classifier", "mass"), "B": ("single_stage", "cog", "bpnn")}
#: progress(chain, steps done in this chain, info) and log(chain, text)
Progress = Callable[[str, int, str], None]


@dataclass
class TrainData:
    """What the stages need, all tensors (so it crosses to a worker process as shared memory)."""

    images: torch.Tensor
    cls: torch.Tensor
    mass: torch.Tensor
    cog: torch.Tensor
    single: torch.Tensor
    bpnn_x: torch.Tensor
    bpnn_y: torch.Tensor
    train: torch.Tensor
    val: torch.Tensor


def chain_steps(config: ModelConfig, warm: bool) -> dict[str, int]:
    """Progress steps (epochs) per chain, for the bars."""
    e = config.warm_epochs if warm else config.epochs
    n = {"classifier": e["classifier"], "mass": N_CLASSES * e["mass"], "single_stage": e["single_stage"],
         "cog": N_CLASSES * e["cog"], "bpnn": e["bpnn"]}
    return {c: int(sum(n[s] for s in stages)) for c, stages in CHAINS.items()}


def set_stats(net, x: torch.Tensor, idx: torch.Tensor, y: torch.Tensor | None) -> None:
    """Input mean/std per view from (a spread of up to 4096) training images; output mean/std per target."""
    sub = idx[::max(1, len(idx) // 4096)] if len(idx) else torch.arange(min(1, len(x)))
    xs = net.prepare(x[sub])
    net.set_input_stats(xs.mean(dim=(0, 2, 3)), xs.std(dim=(0, 2, 3)) if len(xs) > 1 else torch.ones(x.shape[1]))
    if y is None:
        return
    t = y[idx].numpy().astype(np.float64)
    mean, std = np.zeros(y.shape[1]), np.ones(y.shape[1])
    for j in range(y.shape[1]):
        col = t[:, j][~np.isnan(t[:, j])]
        if len(col):
            mean[j] = col.mean()
        if len(col) > 1 and col.std() > 0:
            std[j] = col.std()
    net.set_output_stats(torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32))


def _copy_trunk(src, dst) -> None:
    dst.core.trunk.load_state_dict(src.core.trunk.state_dict())
    dst.in_mean.copy_(src.in_mean)
    dst.in_std.copy_(src.in_std)


def _bpnn_loss(model, x, y):
    pred = model(x)
    loss = (((pred - y) / model.out_std.clamp_min(1e-3)) ** 2).mean()
    return loss, float(((pred.detach() - y) ** 2).sum()), int(y.numel())


def _set_bpnn_stats(bpnn, x: torch.Tensor, y: torch.Tensor, idx: torch.Tensor) -> None:
    xs, ys = x[idx], y[idx]
    bpnn.in_mean.copy_(xs.mean(0))
    bpnn.in_std.copy_(xs.std(0).clamp_min(1e-4))
    with torch.no_grad():
        r = ys - bpnn.base(xs)
    if not bpnn.prior:
        bpnn.out_mean.copy_(r.mean(0))
    bpnn.out_std.copy_(r.std(0).clamp_min(1e-4))


def _in_class(mass: torch.Tensor, c: int, margin: float, idx: torch.Tensor) -> torch.Tensor:
    """Rows of class `c` widened by `margin` kg into the neighbouring classes.

    A state near a class edge that the classifier sends to the neighbouring class is then one that class's
    regressor has seen, so it answers with the state's own mass instead of one inside its class (without the margin
    a 4.8 kg pile routed to (5, 7] comes out above 5 kg, and that error is the largest of the whole model).
    """
    edges = (-math.inf, *CLASS_EDGES_KG, math.inf)
    return idx[(mass > edges[c] - margin) & (mass <= edges[c + 1] + margin)]


def _best(h: dict) -> float:
    if h["best_epoch"] < 0:
        return float("nan") if h.get("start_val_metric") is None else h["start_val_metric"]
    return h["val_metric"][h["best_epoch"]] if h["val_metric"] else float("nan")


def run_chain(chain: str, model: PSPDModel, d: TrainData, warm: bool, progress: Progress,
              log: Callable[[str, str], None]) -> tuple[dict, dict]:
    """Train the chain's stages in order; returns (histories, seconds) per stage."""
    cfg = model.config
    epochs = cfg.warm_epochs if warm else cfg.epochs
    rate = float(cfg.warm_lr_scale) if warm else 1.0      # a warm start's learning rates (ModelConfig.warm_lr_scale)
    share = cfg.regressors_from_classifier and cfg.architecture == "compact"
    hist: dict = {}
    seconds: dict[str, float] = {}
    done = 0

    def fcfg(stage: str, seed_offset: int = 0, lr_scale: float = 1.0, keep_start: bool = False) -> FitConfig:
        return FitConfig(epochs=int(epochs[stage]), batch=cfg.batch, lr=cfg.lr * rate * lr_scale,
                         seed=cfg.seed + seed_offset, keep_start=keep_start)

    augment_cfg = cfg.input_cfg.augment

    def aug(seed_offset: int) -> Augmenter | None:
        """The image stages' augmentation (`train --look-training augment`), a stream of its own per network."""
        return None if augment_cfg is None else Augmenter(augment_cfg, 7_000_003 + cfg.seed + seed_offset,
                                                         cfg.pre.channels_per_view)

    def tick(label: str, unit: str, scale: float = 1.0):
        def cb(epoch: int, h: History) -> None:
            nonlocal done
            done += 1
            v = h.val_metric[-1] * scale
            progress(chain, done, f"{label}: val {v:.4g}{unit}, train loss {h.train_loss[-1]:.3g}")
        return cb

    torch.manual_seed(cfg.seed + (0 if chain == "A" else 1))
    for stage in CHAINS[chain]:
        t0 = time.perf_counter()
        if stage == "classifier" and isinstance(model.classifier, MassBinClassifier):
            net = model.classifier.reg
            if not warm:
                set_stats(net, d.images, d.train, d.mass)
            h = fit(net, d.images, d.mass, d.train, d.val, mass_bin_loss, fcfg(stage),
                    higher_is_better=True, finish=mean_metric, on_epoch=tick("classifier accuracy", " %", 100),
                    augment=aug(0))
            hist[stage] = h.as_dict()
            rows = d.val if len(d.val) else d.train
            rmse = float(((predict(net, d.images[rows])[:, 0] - d.mass[rows, 0]) ** 2).mean().sqrt()) if len(rows) else 0.1
            model.classifier.sigma.fill_(max(rmse, 1e-3))
            hist[stage]["sigma_kg"] = float(model.classifier.sigma)
            text = (f"classifier (mass regression, binned): validation accuracy {100 * _best(hist[stage]):.2f} %, "
                    f"mass RMSE {rmse:.4f} kg")
        elif stage == "classifier":
            if not warm:
                set_stats(model.classifier, d.images, d.train, None)
            h = fit(model.classifier, d.images, d.cls, d.train, d.val, classification_loss, fcfg(stage),
                    higher_is_better=True, finish=mean_metric, on_epoch=tick("classifier accuracy", " %", 100),
                    augment=aug(0))
            hist[stage] = h.as_dict()
            text = f"classifier: validation accuracy {100 * _best(hist[stage]):.2f} %"
        elif stage == "single_stage":
            if not warm:
                set_stats(model.single_stage, d.images, d.train, d.single)
            h = fit(model.single_stage, d.images, d.single, d.train, d.val, regression_loss, fcfg(stage, 7),
                    higher_is_better=False, finish=rms_metric, on_epoch=tick("single-stage RMSE", ""),
                    augment=aug(7))
            hist[stage] = h.as_dict()
            text = f"single-stage baseline CNN: validation RMSE {_best(hist[stage]):.4f}"
        elif stage in ("mass", "cog"):
            nets = model.mass if stage == "mass" else model.cog
            source = classifier_cnn(model.classifier) if stage == "mass" else model.single_stage
            y, unit = (d.mass, " kg") if stage == "mass" else (d.cog, " m")
            hist[stage] = []
            margin = float(cfg.regressor_margin_kg)
            # A classifier that regresses the mass is already a mass regressor for every class: each class's
            # regressor starts as a copy of all of it and is fine-tuned on its class at a quarter of the learning
            # rate, never ending worse on its validation states than that start. In a warm start the start is the
            # better, on the class's validation states, of the regressor the last round left and a copy of the
            # classifier just retrained on every run so far: the fine-tuning rarely beats its start (every class of
            # a 9 × 300 train kept it, docs/campaign.md), so without the copy a round's new data never reached the
            # two-stage mass.
            whole = stage == "mass" and share and isinstance(model.classifier, MassBinClassifier)
            for c in range(N_CLASSES):
                tr_c = _in_class(d.mass[d.train, 0], c, margin, d.train)
                va_c = _in_class(d.mass[d.val, 0], c, margin, d.val)
                start = "classifier"
                if not warm and whole:
                    nets[c].load_state_dict(source.state_dict())
                elif warm and whole:
                    start = "previous"
                    if len(va_c):
                        own = evaluate_loss(nets[c], d.images, y, va_c, regression_loss, rms_metric)[1]
                        new = evaluate_loss(source, d.images, y, va_c, regression_loss, rms_metric)[1]
                        if new < own:
                            nets[c].load_state_dict(source.state_dict())
                            start = "classifier"
                elif not warm:
                    set_stats(nets[c], d.images, tr_c, y)
                    if share:
                        _copy_trunk(source, nets[c])
                h = fit(nets[c], d.images, y, tr_c, va_c, regression_loss,
                        fcfg(stage, 11 + c, 0.25 if whole else 1.0, keep_start=whole),
                        higher_is_better=False, finish=rms_metric, on_epoch=tick(f"{stage} class {c + 1} RMSE", unit),
                        augment=aug(11 + c + (0 if stage == "mass" else 100)))
                if len(tr_c) == 0:
                    done += int(epochs[stage])
                hist[stage].append(h.as_dict() | ({"start": start} if whole else {}))
            vals = [_best(x) for x in hist[stage]]
            text = (f"{stage} regressors: validation RMSE per class "
                    + ", ".join("–" if not math.isfinite(v) else f"{v:.4f}" for v in vals) + unit)
        else:
            if not warm:
                _set_bpnn_stats(model.bpnn, d.bpnn_x, d.bpnn_y, d.train)
            h = fit(model.bpnn, d.bpnn_x, d.bpnn_y, d.train, d.val, _bpnn_loss,
                    FitConfig(epochs=int(epochs["bpnn"]), batch=128, lr=cfg.bpnn_lr * rate, weight_decay=0.0,
                              seed=cfg.seed),
                    higher_is_better=False, finish=rms_metric, on_epoch=tick("BPNN RMSE", " kg"))
            hist[stage] = h.as_dict()
            text = f"BPNN: validation RMSE {_best(hist[stage]):.4f} kg"
        seconds[stage] = time.perf_counter() - t0
        log(chain, f"{text}  ({seconds[stage]:.0f} s)")
    return hist, seconds


def _worker(chain: str, config: dict, state: dict, d: TrainData, warm: bool, threads: int, q) -> tuple:
    """A chain in a spawned process; returns the state of the chain's networks, histories and seconds."""
    torch.set_num_threads(threads)
    model = PSPDModel(ModelConfig.from_json(config, "worker"))
    model.load_state_dict(state)
    hist, seconds = run_chain(chain, model, d, warm, lambda c, n, info: q.put(("progress", c, n, info)),
                              lambda c, text: q.put(("log", c, text)))
    keep = {k: v for k, v in model.state_dict().items() if k.split(".")[0] in CHAINS[chain]}
    return keep, hist, seconds


def train_all(model: PSPDModel, d: TrainData, warm: bool, workers: int, rep) -> tuple[dict, dict]:
    """Both chains, in `workers` processes (1: here, in order); the trained weights end up in `model`."""
    totals = chain_steps(model.config, warm)
    names = {"A": "classifier → mass regressors", "B": "single-stage → CoG regressors → BPNN"}
    rep.tasks({names[c]: n for c, n in totals.items()})
    hist: dict = {}
    seconds: dict = {}
    if workers <= 1:
        for c in CHAINS:
            h, s = run_chain(c, model, d, warm, lambda ch, n, info: rep.task(names[ch], n, info),
                             lambda ch, text: rep.note(text))
            hist.update(h)
            seconds.update(s)
        rep.close()
        return hist, seconds
    import torch.multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    for t in vars(d).values():
        t.share_memory_()
    state = model.state_dict()
    with ctx.Manager() as manager:
        q = manager.Queue()
        with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
            futures = {c: pool.submit(_worker, c, model.config.to_json(), state, d, warm, 1, q) for c in CHAINS}
            while not all(f.done() for f in futures.values()) or not q.empty():
                try:
                    kind, c, *rest = q.get(timeout=0.2)
                except queue_mod.Empty:
                    continue
                if kind == "progress":
                    rep.task(names[c], rest[0], rest[1])
                else:
                    rep.note(rest[0])
            results = {c: f.result() for c, f in futures.items()}
    for c, (keep, h, s) in results.items():
        model.load_state_dict(keep, strict=False)
        hist.update(h)
        seconds.update(s)
    model.eval()
    rep.close()
    return hist, seconds
