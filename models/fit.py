"""One training loop for every network: minibatches from in-memory tensors, Adam, cosine learning rate, the best
validation epoch kept.

The data of one run fits in memory (9000 states × 2 views × 72 × 96 px is 124 MB as uint8), so batches are index
slices of one tensor: no DataLoader workers to start on two cores, and a seeded generator makes every epoch's order
reproducible.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import nn

from models.data import CLASS_EDGES_KG


@dataclass
class FitConfig:
    epochs: int = 10
    batch: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    #: Score the starting weights on validation too, so a fine-tuned network never ends worse there than it began
    #: (`History.start_val_metric`; `best_epoch` is -1 when the start stays best).
    keep_start: bool = False


@dataclass
class History:
    """Per epoch: training and validation loss and metric (accuracy or RMSE in the target's unit), and seconds."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    train_metric: list[float] = field(default_factory=list)
    val_metric: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    best_epoch: int = -1
    start_val_metric: float | None = None
    #: the learning rate the schedule started from
    lr: float | None = None

    def as_dict(self) -> dict:
        return {"train_loss": self.train_loss, "val_loss": self.val_loss, "train_metric": self.train_metric,
                "val_metric": self.val_metric, "seconds": self.seconds, "best_epoch": self.best_epoch,
                "start_val_metric": self.start_val_metric, "lr": self.lr}


Batch = tuple[torch.Tensor, ...]
#: loss(model, inputs, targets) → (loss tensor, metric numerator summed over the batch, count)
LossFn = Callable[[nn.Module, torch.Tensor, torch.Tensor], tuple[torch.Tensor, float, int]]


def fit(model: nn.Module, x: torch.Tensor, y: torch.Tensor, train_idx: torch.Tensor, val_idx: torch.Tensor,
        loss_fn: LossFn, cfg: FitConfig, *, higher_is_better: bool, finish: Callable[[float, int], float],
        on_epoch: Callable[[int, History], None] | None = None,
        augment: Callable[[torch.Tensor], torch.Tensor] | None = None) -> History:
    """Train `model` on rows `train_idx` of (x, y); after each epoch score rows `val_idx`; restore the best epoch.

    `finish(numerator, count)` turns a summed metric into the reported one (mean for accuracy, √mean for RMSE).
    Without validation rows the last epoch is kept. `augment` (models.look_training.Augmenter), if given, redraws
    each training minibatch's inputs (never the targets, never validation); it has its own random stream, so the
    batches' order is the same with it and without.
    """
    hist = History(lr=cfg.lr)
    if len(train_idx) == 0 or cfg.epochs <= 0:
        return hist
    gen = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = cfg.epochs * math.ceil(len(train_idx) / cfg.batch)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
    best, best_state = None, None
    if cfg.keep_start and len(val_idx):
        best = evaluate_loss(model, x, y, val_idx, loss_fn, finish)[1]
        hist.start_val_metric, best_state = best, copy.deepcopy(model.state_dict())
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        order = train_idx[torch.randperm(len(train_idx), generator=gen)]
        tot_loss, num, cnt = 0.0, 0.0, 0
        for i in range(0, len(order), cfg.batch):
            idx = order[i:i + cfg.batch]
            if len(idx) < 2 and len(order) > 1:
                continue
            xb = x[idx] if augment is None else augment(x[idx])
            loss, m, c = loss_fn(model, xb, y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            tot_loss += float(loss.detach()) * len(idx)
            num, cnt = num + m, cnt + c
        hist.train_loss.append(tot_loss / max(1, len(order)))
        hist.train_metric.append(finish(num, cnt))
        vl, vm = evaluate_loss(model, x, y, val_idx, loss_fn, finish)
        hist.val_loss.append(vl)
        hist.val_metric.append(vm)
        hist.seconds.append(time.perf_counter() - t0)
        score = vm if len(val_idx) else -float(epoch)
        if len(val_idx) == 0:
            better = True
        elif best is None:
            better = True
        else:
            better = score > best if higher_is_better else score < best
        if better:
            best, best_state, hist.best_epoch = score, copy.deepcopy(model.state_dict()), epoch
        if on_epoch is not None:
            on_epoch(epoch, hist)
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return hist


@torch.no_grad()
def evaluate_loss(model: nn.Module, x: torch.Tensor, y: torch.Tensor, idx: torch.Tensor, loss_fn: LossFn,
                  finish: Callable[[float, int], float], batch: int = 256) -> tuple[float, float]:
    """(mean loss, metric) of `model` on rows `idx`, in eval mode; NaN for no rows."""
    if len(idx) == 0:
        return float("nan"), float("nan")
    model.eval()
    tot, num, cnt = 0.0, 0.0, 0
    for i in range(0, len(idx), batch):
        j = idx[i:i + batch]
        loss, m, c = loss_fn(model, x[j], y[j])
        tot += float(loss) * len(j)
        num, cnt = num + m, cnt + c
    return tot / len(idx), finish(num, cnt)


@torch.no_grad()
def predict(model: nn.Module, x: torch.Tensor, batch: int = 256) -> torch.Tensor:
    """Outputs of `model` for every row of `x`, in eval mode and in batches."""
    model.eval()
    if len(x) == 0:
        return torch.empty(0)
    return torch.cat([model(x[i:i + batch]) for i in range(0, len(x), batch)])


# --- losses ---------------------------------------------------------------------------------------------------
def classification_loss(model, x, y):
    """Cross-entropy (paper Eq. 3); metric = number correct."""
    logits = model(x)
    loss = nn.functional.cross_entropy(logits, y)
    return loss, float((logits.argmax(1) == y).sum()), len(y)


def regression_loss(model, x, y):
    """Least squares on standardised targets (paper Eqs. 5–6 reduce to it); metric = squared error in the
    target's own unit, summed, for an RMSE (Eq. 7). Rows whose target has NaN (no CoG of an empty box) are left
    out of both."""
    z = model.normalised(x)
    t = (y - model.out_mean) / model.out_std
    ok = ~torch.isnan(t)
    if not ok.any():
        return (z * 0).sum(), 0.0, 0
    loss = ((z - torch.nan_to_num(t)) ** 2)[ok].mean()
    err = (z.detach() - torch.nan_to_num(t)) * model.out_std
    return loss, float((err[ok] ** 2).sum()), int(ok.sum())


def mass_bin_loss(model, x, y):
    """A classifier trained as a mass regressor (`models.nets.MassBinClassifier`'s CNN): least squares on the
    standardised mass, as `regression_loss`; metric = number of states whose predicted mass falls in the class of
    their mass (the classifier's accuracy). `y` (n, 1) kg."""
    z = model.normalised(x)
    t = (y - model.out_mean) / model.out_std
    loss = ((z - t) ** 2).mean()
    edges = torch.tensor(CLASS_EDGES_KG, dtype=z.dtype)
    pred = z.detach() * model.out_std + model.out_mean
    right = torch.bucketize(pred[:, 0], edges) == torch.bucketize(y[:, 0], edges)
    return loss, float(right.sum()), len(y)


def mean_metric(num: float, cnt: int) -> float:
    return num / cnt if cnt else float("nan")


def rms_metric(num: float, cnt: int) -> float:
    return math.sqrt(num / cnt) if cnt else float("nan")
