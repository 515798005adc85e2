"""The networks, written out layer by layer (no torchvision, no pretrained weights).

- `CompactCNN`: the default trunk for the classifier, the per-class regressors and the single-stage baseline; small
  enough (≈ 21 M multiply-adds at 72 × 96 px) to train all fourteen CNNs on two CPU cores in minutes.
- `VGG19Classifier` / `VGG19Regressor`: the paper's VGG19-based layouts (Figs. 7 and 8: 16 convolutions, 5 poolings,
  3 fully connected layers, dropout 0.3 for the classifier; 12 convolutions, 5 poolings, a cross-channel
  normalisation, 5 fully connected layers, dropout 0.7 for the regressors), for users with a GPU.
- `MassBinClassifier`: the default classifier. A CNN regresses the current mass and the class is the mass range it
  falls in; the six class probabilities are those of a Normal(predicted mass, σ) over the ranges, σ the regression's
  validation RMSE. The classes are ordered bins of one continuous quantity, so a regression target tells the network
  how far a state is from a class edge, where cross-entropy on the class alone only says which side it is on.
- `BPNN`: 6 inputs (current mass, CoG x, y, bucket mass, dump X, Y) → two hidden layers → 4 loads after the dump.

Every network carries its own normalisation as buffers (input mean/std, output mean/std), so the weights file alone
is enough to use it and nothing is recomputed when a model is loaded or warm-started. With `input_norm="image"`
(`train --look-training normalise`) each view is first standardised over its own ROI
(`models.look_training.standardise_per_image`), in training and prediction alike since it is part of the network.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from models.look_training import NORMALISE, standardise_per_image
from models.physics import lever_loads

ARCHITECTURES = ("compact", "vgg19")
#: How the classifier is trained: "mass_bins" (a mass regressor, binned: `MassBinClassifier`) or "softmax" (six
#: logits trained by cross-entropy, paper Eq. 3; the only kind before it was an option).
CLASSIFIER_KINDS = ("mass_bins", "softmax")


class Standardised(nn.Module):
    """Wraps a core network: standardises the input per channel and un-standardises the output per dimension.

    Images enter as uint8 (or float) in 0..255; `in_mean`/`in_std` are per channel, of the images after
    `prepare` (which is the identity unless `input_norm` is "image": each view standardised over its ROI). For
    classifiers the output buffers stay at 0/1 (logits pass through).
    """

    def __init__(self, core: nn.Module, in_channels: int, out_dim: int, input_norm: str = "none") -> None:
        super().__init__()
        if input_norm not in NORMALISE:
            raise ValueError(f"input.normalise {input_norm!r}; known: {', '.join(NORMALISE)}")
        self.core = core
        self.input_norm = input_norm
        self.register_buffer("in_mean", torch.zeros(in_channels))
        self.register_buffer("in_std", torch.ones(in_channels))
        self.register_buffer("out_mean", torch.zeros(out_dim))
        self.register_buffer("out_std", torch.ones(out_dim))

    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        """The images as the network's first layer sees them before its per-channel standardisation."""
        return standardise_per_image(x) if self.input_norm == "image" else x.float()

    def normalised(self, x: torch.Tensor) -> torch.Tensor:
        """The core's raw output (standardised targets): what training losses compare."""
        x = (self.prepare(x) - self.in_mean[None, :, None, None]) / self.in_std[None, :, None, None]
        return self.core(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalised(x) * self.out_std + self.out_mean

    def set_input_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.in_mean.copy_(mean)
        self.in_std.copy_(std.clamp_min(1e-3))

    def set_output_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.out_mean.copy_(mean)
        self.out_std.copy_(std.clamp_min(1e-6))


def _conv(c_in: int, c_out: int, k: int = 3, stride: int = 1, bn: bool = True) -> list[nn.Module]:
    layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=not bn)]
    if bn:
        layers.append(nn.BatchNorm2d(c_out))
    layers.append(nn.ReLU(inplace=True))
    return layers


class CompactCNN(nn.Module):
    """A 5 × 5 stride-2 stem, three 3 × 3 convolution + pooling stages, then two fully connected layers.

    The feature map is flattened, not globally pooled: where the pile sits in the image is what the CoG regressors
    need. `trunk` and `head` are separate attributes so a regressor can start from the classifier's trunk.
    """

    def __init__(self, in_channels: int, out_dim: int, height: int, width: int, base: int = 16,
                 hidden: int = 128, dropout: float = 0.2) -> None:
        super().__init__()
        c1, c2, c3, c4 = base, 2 * base, 4 * base, 4 * base
        self.trunk = nn.Sequential(
            *_conv(in_channels, c1, 5, 2),
            *_conv(c1, c2), nn.MaxPool2d(2),
            *_conv(c2, c3), nn.MaxPool2d(2),
            *_conv(c3, c4), nn.MaxPool2d(2),
            nn.Flatten())
        with torch.no_grad():
            n = self.trunk(torch.zeros(1, in_channels, height, width)).shape[1]
        self.head = nn.Sequential(nn.Linear(n, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                  nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x))


def _vgg_blocks(in_channels: int, convs: tuple[int, ...], widths: tuple[int, ...],
                lrn_after: int | None) -> nn.Sequential:
    layers: list[nn.Module] = []
    c = in_channels
    for i, (n, w) in enumerate(zip(convs, widths)):
        for _ in range(n):
            layers += _conv(c, w, bn=False)
            c = w
        if lrn_after == i:
            layers.append(nn.LocalResponseNorm(5))
        layers.append(nn.MaxPool2d(2, ceil_mode=True))
    layers.append(nn.Flatten())
    return nn.Sequential(*layers)


def _fc_stack(n_in: int, sizes: tuple[int, ...], out_dim: int, dropout: float,
              dropout_after: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, s in enumerate(sizes):
        layers += [nn.Linear(n_in, s), nn.ReLU(inplace=True)]
        if i in dropout_after:
            layers.append(nn.Dropout(dropout))
        n_in = s
    layers.append(nn.Linear(n_in, out_dim))
    return nn.Sequential(*layers)


class VGG19Classifier(nn.Module):
    """Paper Fig. 7: VGG19's 16 convolutions in five blocks (2, 2, 4, 4, 4), five max-poolings, fully connected
    4096 → 4096 → classes with dropout 0.3 after the first two (the input normalisation is `Standardised`'s).
    `scale` narrows every layer (tests use it to keep the network small)."""

    def __init__(self, in_channels: int, out_dim: int, height: int, width: int, scale: float = 1.0) -> None:
        super().__init__()
        widths = tuple(max(4, int(w * scale)) for w in (64, 128, 256, 512, 512))
        self.trunk = _vgg_blocks(in_channels, (2, 2, 4, 4, 4), widths, None)
        with torch.no_grad():
            n = self.trunk(torch.zeros(1, in_channels, height, width)).shape[1]
        fc = max(8, int(4096 * scale))
        self.head = _fc_stack(n, (fc, fc), out_dim, 0.3, (0, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x))


class VGG19Regressor(nn.Module):
    """Paper Fig. 8: 12 convolutions in five blocks (2, 2, 3, 3, 2) with a cross-channel (local response)
    normalisation after the first block, five max-poolings, five fully connected layers (4096, 4096, 1024, 256,
    outputs) with dropout 0.7 after the first."""

    def __init__(self, in_channels: int, out_dim: int, height: int, width: int, scale: float = 1.0) -> None:
        super().__init__()
        widths = tuple(max(4, int(w * scale)) for w in (64, 128, 256, 512, 512))
        self.trunk = _vgg_blocks(in_channels, (2, 2, 3, 3, 2), widths, 0)
        with torch.no_grad():
            n = self.trunk(torch.zeros(1, in_channels, height, width)).shape[1]
        sizes = tuple(max(8, int(s * scale)) for s in (4096, 4096, 1024, 256))
        self.head = _fc_stack(n, sizes, out_dim, 0.7, (0,))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x))


def make_cnn(architecture: str, role: str, in_channels: int, out_dim: int, height: int, width: int,
             options: dict, input_norm: str = "none") -> Standardised:
    """A CNN for `role` ('classifier' or 'regressor') in the given architecture, wrapped with its normalisation
    (`input_norm`: see `Standardised`)."""
    if architecture == "compact":
        core: nn.Module = CompactCNN(in_channels, out_dim, height, width, base=int(options.get("base", 16)),
                                     hidden=int(options.get("hidden", 128)),
                                     dropout=float(options.get("dropout", 0.2)))
    elif architecture == "vgg19":
        cls = VGG19Classifier if role == "classifier" else VGG19Regressor
        core = cls(in_channels, out_dim, height, width, scale=float(options.get("scale", 1.0)))
    else:
        raise ValueError(f"unknown architecture {architecture!r}; known: {', '.join(ARCHITECTURES)}")
    return Standardised(core, in_channels, out_dim, input_norm)


class MassBinClassifier(nn.Module):
    """Classifies by regressing the mass: `forward` gives log-probabilities of the classes bounded by `edges`.

    `reg` is a one-output regressor (`Standardised`, so it carries the mass's mean and std); the probability of
    class c is P(lo_c < M ≤ hi_c) for M ~ Normal(predicted mass, `sigma`), whose largest value is always the class
    the predicted mass falls in (every class is far wider than σ). `sigma` is set after training to the validation
    RMSE, so the probabilities (and the cross-entropy reported for the paper's Eq. 3) are calibrated.
    """

    def __init__(self, reg: Standardised, edges: tuple[float, ...]) -> None:
        super().__init__()
        self.reg = reg
        self.register_buffer("edges", torch.tensor(edges, dtype=torch.float32))
        self.register_buffer("sigma", torch.tensor(0.1))

    def mass(self, x: torch.Tensor) -> torch.Tensor:
        return self.reg(x)[:, 0]

    def log_probs(self, mass: torch.Tensor) -> torch.Tensor:
        z = (self.edges[None, :] - mass[:, None]) / self.sigma.clamp_min(1e-4)
        cdf = 0.5 * (1 + torch.erf(z / math.sqrt(2)))
        ends = torch.zeros(len(mass), 1, dtype=cdf.dtype, device=cdf.device)
        p = torch.diff(torch.cat([ends, cdf, ends + 1], dim=1), dim=1)
        return torch.log(p.clamp_min(1e-12))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.log_probs(self.mass(x))


def make_classifier(kind: str, architecture: str, in_channels: int, n_classes: int, height: int, width: int,
                    options: dict, edges: tuple[float, ...], input_norm: str = "none") -> nn.Module:
    """The classifier of `kind` (see `CLASSIFIER_KINDS`); `options` are the CNN's."""
    if kind == "mass_bins":
        return MassBinClassifier(make_cnn(architecture, "classifier", in_channels, 1, height, width, options,
                                          input_norm), edges)
    if kind == "softmax":
        return make_cnn(architecture, "classifier", in_channels, n_classes, height, width, options, input_norm)
    raise ValueError(f"unknown classifier kind {kind!r}; known: {', '.join(CLASSIFIER_KINDS)}")


def classifier_cnn(classifier: nn.Module) -> Standardised:
    """The CNN inside a classifier of either kind (what the per-class regressors take their trunk from)."""
    return classifier.reg if isinstance(classifier, MassBinClassifier) else classifier


class BPNN(nn.Module):
    """6 → hidden → hidden → 4, tanh hidden units (a classic back-propagation network, paper section 3.4).

    With `prior=True` the network learns the residual over the lever rule: its output is added to the loads of the
    current pile and of the bucket, each treated as a point mass at its CoG (`models.physics.lever_loads`). The
    residual is what physics alone misses — where the dumped material really comes to rest on the pile already
    there — and starts at zero, so training begins from the physics answer instead of from nothing.
    """

    def __init__(self, hidden: int = 64, prior: bool = True, length_m: float = 0.4, width_m: float = 0.25) -> None:
        super().__init__()
        self.prior = prior
        self.length_m, self.width_m = length_m, width_m
        self.net = nn.Sequential(nn.Linear(6, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 4))
        if prior:
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)
        self.register_buffer("in_mean", torch.zeros(6))
        self.register_buffer("in_std", torch.ones(6))
        self.register_buffer("out_mean", torch.zeros(4))
        self.register_buffer("out_std", torch.ones(4))

    def base(self, x: torch.Tensor) -> torch.Tensor:
        """The physics part of the output (zero without the prior)."""
        if not self.prior:
            return torch.zeros(x.shape[0], 4, dtype=x.dtype, device=x.device)
        return (lever_loads(x[:, 0], x[:, 1:3], self.length_m, self.width_m)
                + lever_loads(x[:, 3], x[:, 4:6], self.length_m, self.width_m))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`x` (n, 6): mass kg, CoG x, y m, bucket kg, dump X, Y m → loads after (n, 4) kg."""
        z = (x - self.in_mean) / self.in_std
        return self.base(x) + self.net(z) * self.out_std + self.out_mean
