"""Training that depends less on how the photographs look (issue 20, item 2): the approaches `train --look-training`
offers, and the image operations they add.

A model trained on one look (TinyRenderer at one light, exact poses, no noise) lost 23 points of accuracy on runs
whose light and colours varied a little. Three ways to make the networks care less about the look, one at a time or
combined (and `inset` and `register`, for pose errors), are options of `train`, recorded in the model's config.json
(`input`, and `preprocess`: `equalise`, `margin_px`, `register`):

- `augment`: at training time only, every CNN's minibatch is redrawn photometrically, per state and view, from a
  seeded stream: exposure (a gain), gamma, contrast about the ROI's mean, a linear brightness ramp across the image
  (a key light moved: one side of the floor lit more than the other), sensor noise, and a shift of a pixel or two
  (a pose error). The labels are untouched: none of these changes the pile. Validation and prediction see the images
  as they are.
- `normalise`: each view of each state is standardised over its ROI pixels (mean 128, s.d. 48 grey levels; outside
  stays 0) as the first thing every CNN does, in training and in prediction alike: it lives in the network
  (`models.nets.Standardised`), so `evaluate`, `predict` and `plan` apply it because they call the network. It
  removes a gain and an offset of the whole view.
- `equalise`: histogram equalisation of the ROI's pixels in preprocessing (`models.preprocess`): the input is each
  pixel's rank among the view's ROI pixels, which no monotonic change of brightness (exposure, gamma, contrast)
  alters. It changes the cached array, so it is part of the preprocessing cache's key.
- `inset`: the ROI drawn 10 px inside the box's rim (`PreprocessConfig.margin_px` −10 instead of +3), so that a
  pose error the run does not record (the image moved, the ROI where the commanded pose puts it) does not bring
  the white background and the box's outer rim into the ROI's edge, where they read as material. Also in the key.
- `neutral`: each ROI pixel holds how grey-white it is instead of its grey level (`models.preprocess.neutrality`,
  255 × min / max of its channels): the key light's direction, which moved the `augment+inset+register` model's
  mass estimate most of every effect of a look (`benchmarks/look_sensitivity.py`), shades the pile's slopes, and
  shading scales a pixel's three channels together. What it gives up is that shading. In the key.
- `gain`: the augmentation's gain and sensor noise only (`GAIN_ONLY`): exposure and the light's strength, which
  scale the levels and leave the shading's ratios.
- `dual`: both, the grey level and the neutrality, as two input channels per view (grey first): the networks may
  take the pile's shading from the one and the material's outline, whatever the light, from the other. It doubles
  the networks' input channels (their first layers only) and the cache. In the key.

`none` is the default, today's training, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch

#: The ROI margin of `inset` (px of the photograph; negative: inside the rim). A pose error the run does not record
#: (the `randomise` defaults: 3 mm and 0.5° per axis, about 4.5 px s.d. at 640 × 480) moves the box in the image
#: while the ROI stays where the commanded pose puts it, so the white background and the box's outer rim slide into
#: the ROI's edge and read as material; 10 px is about two s.d. of that.
INSET_MARGIN_PX = -10.0
#: approach name → (per-image input normalisation, augmentation: False, True or "gain" (`GAIN_ONLY`), histogram
#: equalisation in preprocessing?,
#: ROI margin in px, None: the preprocessing's default; ROI registered on the photograph?; the pixel's channel)
APPROACHES: dict[str, tuple[str, bool | str, bool, float | None, bool, str]] = {
    "none": ("none", False, False, None, False, "gray"),
    "augment": ("none", True, False, None, False, "gray"),
    "normalise": ("image", False, False, None, False, "gray"),
    "equalise": ("none", False, True, None, False, "gray"),
    "inset": ("none", False, False, INSET_MARGIN_PX, False, "gray"),
    "register": ("none", False, False, None, True, "gray"),
    "neutral": ("none", False, False, None, False, "neutral"),
    "augment+normalise": ("image", True, False, None, False, "gray"),
    "augment+equalise": ("none", True, True, None, False, "gray"),
    "augment+inset": ("none", True, False, INSET_MARGIN_PX, False, "gray"),
    "augment+register": ("none", True, False, None, True, "gray"),
    "inset+register": ("none", False, False, INSET_MARGIN_PX, True, "gray"),
    "augment+neutral+register": ("none", True, False, None, True, "neutral"),
    "augment+inset+register": ("none", True, False, INSET_MARGIN_PX, True, "gray"),
    "neutral+inset+register": ("none", False, False, INSET_MARGIN_PX, True, "neutral"),
    "augment+neutral+inset+register": ("none", True, False, INSET_MARGIN_PX, True, "neutral"),
    "dual+inset+register": ("none", False, False, INSET_MARGIN_PX, True, "gray+neutral"),
    "augment+dual+inset+register": ("none", True, False, INSET_MARGIN_PX, True, "gray+neutral"),
    "gain+dual+inset+register": ("none", "gain", False, INSET_MARGIN_PX, True, "gray+neutral"),
}
NORMALISE = ("none", "image")
#: Per-image standardisation's target: ROI pixels get this mean and s.d. (grey levels), so the input keeps the
#: 0..255 scale the networks' own input statistics are computed on.
NORM_MEAN, NORM_STD = 128.0, 48.0


@dataclass(frozen=True)
class AugmentConfig:
    """Amplitudes of the photometric augmentation, each drawn uniformly per state and view within ±amplitude.

    `gain` and `gamma` and `contrast` are natural-log amplitudes (0.35: a factor 0.70..1.42, about ±0.5 EV in
    sRGB grey levels); `ramp` is the brightness change from the image's centre to its edge (0.25: ±25 % at the
    edge, along a random direction); `noise` the largest noise s.d. in grey levels; `shift_px` the largest shift
    in pixels of the network's input (72 × 96 by default), per axis: 1 px there is about 4 px of a 640 × 480
    photograph, what a 0.5° pose error moves the image by (a larger shift blurs where the pile is, which the CoG
    regressors need)."""

    gain: float = 0.35
    gamma: float = 0.3
    contrast: float = 0.25
    ramp: float = 0.25
    noise: float = 4.0
    shift_px: int = 1

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0 or not math.isfinite(v):
                raise ValueError(f"input.augment.{f.name}: {v!r}; an amplitude is a finite number ≥ 0")
        if self.ramp >= 1:
            raise ValueError(f"input.augment.ramp: {self.ramp}; below 1 (a ramp of 1 blacks out an edge)")


#: `gain`: the augmentation's gain and noise only. A change of exposure or of the light's strength scales a pixel's
#: level; the ratio of a slope's level to its neighbour's survives it, where gamma, contrast and the ramp change
#: it. Measured (docs/model-report.md, session 11): it still costs most of the in-distribution precision the grey
#: level gives, as the absolute level under one known light tells a slope's inclination too.
GAIN_ONLY = AugmentConfig(gamma=0.0, contrast=0.0, ramp=0.0, shift_px=0)


@dataclass(frozen=True)
class InputConfig:
    """What `train --look-training` chose, as config.json's `input` records it: the approach's name, the per-image
    normalisation (part of every CNN) and the augmentation (training only; None: off)."""

    approach: str = "none"
    normalise: str = "none"
    augment: AugmentConfig | None = None

    @classmethod
    def from_dict(cls, d: dict | None) -> "InputConfig":
        """From config.json (None: a model from before the option, trained as `none`); errors name the key."""
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise ValueError(f"input: {d!r}; expected a table with approach, normalise, augment")
        unknown = sorted(set(d) - {"approach", "normalise", "augment"})
        if unknown:
            raise ValueError(f"input.{unknown[0]}: unknown key; known: approach, normalise, augment")
        approach = d.get("approach", "none")
        if approach not in APPROACHES:
            raise ValueError(f"input.approach: {approach!r}; known: {', '.join(APPROACHES)}")
        normalise = d.get("normalise", "none")
        if normalise not in NORMALISE:
            raise ValueError(f"input.normalise: {normalise!r}; known: {', '.join(NORMALISE)}")
        aug = d.get("augment")
        if aug is not None:
            if not isinstance(aug, dict):
                raise ValueError(f"input.augment: {aug!r}; expected a table of amplitudes or null")
            bad = sorted(set(aug) - {f.name for f in fields(AugmentConfig)})
            if bad:
                raise ValueError(f"input.augment.{bad[0]}: unknown key; known: "
                                 f"{', '.join(f.name for f in fields(AugmentConfig))}")
            aug = AugmentConfig(**aug)
        return cls(approach, normalise, aug)

    def to_dict(self) -> dict:
        return {"approach": self.approach, "normalise": self.normalise,
                "augment": None if self.augment is None else asdict(self.augment)}


def approach(name: str) -> tuple[InputConfig, dict]:
    """The input configuration of a named approach, and what it changes in `PreprocessConfig` (keyword arguments:
    `equalise`, `margin_px`, `register`, `channel`; `register` and `channel` only when not their defaults, so the
    other approaches' configs read as before)."""
    if name not in APPROACHES:
        raise ValueError(f"--look-training {name!r}: known approaches: {', '.join(APPROACHES)}")
    normalise, aug, equalise, margin, register, channel = APPROACHES[name]
    augment = GAIN_ONLY if aug == "gain" else AugmentConfig() if aug else None
    pre = {"equalise": equalise, **({} if margin is None else {"margin_px": margin}),
           **({"register": True} if register else {}), **({"channel": channel} if channel != "gray" else {})}
    return InputConfig(name, normalise, augment), pre


# --- the operations ---------------------------------------------------------------------------------------------------
def standardise_per_image(x: torch.Tensor) -> torch.Tensor:
    """(n, views, h, w) grey levels → the same with each view's ROI pixels (those > 0: preprocessing sets everything
    outside the box's opening to 0) at mean `NORM_MEAN`, s.d. `NORM_STD`; outside stays 0."""
    x = x.float()
    roi = (x > 0).float()
    n = roi.sum(dim=(2, 3), keepdim=True).clamp_min(1.0)
    mean = (x * roi).sum(dim=(2, 3), keepdim=True) / n
    var = (((x - mean) * roi) ** 2).sum(dim=(2, 3), keepdim=True) / n
    return ((x - mean) / var.sqrt().clamp_min(1.0) * NORM_STD + NORM_MEAN) * roi


def _shift(x: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Each image of (n, v, h, w) moved by its own whole pixels (dy, dx: (n, v) ints), zeros let in at the edge."""
    out = torch.zeros_like(x)
    h, w = x.shape[2:]
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            sy, sx = int(dy[i, j]), int(dx[i, j])
            out[i, j, max(0, sy):h + min(0, sy), max(0, sx):w + min(0, sx)] = \
                x[i, j, max(0, -sy):h + min(0, -sy), max(0, -sx):w + min(0, -sx)]
    return out


def augment_batch(x: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator, per_view: int = 1) -> torch.Tensor:
    """A photometrically redrawn copy of a minibatch of preprocessed states (n, views × per_view, h, w), float
    levels.

    Every parameter is drawn for every image in a fixed order whatever the amplitudes (an amplitude of 0 changes
    nothing and leaves the other draws as they were), from `gen` alone. The photometric ones are drawn per channel;
    the shift per view, so that a view's `per_view` channels (grey and neutrality: `dual`) move together, as the
    photograph they come from does. The ROI (pixels > 0) moves with the shift; outside it stays 0 and inside it
    stays at least 1, so a later per-image normalisation finds the same ROI."""
    x = x.float()
    n, v, h, w = x.shape
    if v % per_view:
        raise ValueError(f"augment: {v} channels are not {per_view} per view")

    def u(amp: float) -> torch.Tensor:
        return (2 * torch.rand(n, v, 1, 1, generator=gen) - 1) * amp

    gain, gamma, contrast, ramp = u(cfg.gain).exp(), u(cfg.gamma).exp(), u(cfg.contrast).exp(), u(cfg.ramp).abs()
    theta = torch.rand(n, v, 1, 1, generator=gen) * 2 * math.pi
    noise_sd = torch.rand(n, v, 1, 1, generator=gen) * cfg.noise
    shifts = torch.randint(-cfg.shift_px, cfg.shift_px + 1, (2, n, v // per_view), generator=gen)
    shifts = shifts.repeat_interleave(per_view, dim=2)
    noise = torch.randn(n, v, h, w, generator=gen)
    if cfg.shift_px > 0:
        x = _shift(x, shifts[0], shifts[1])
    roi = x > 0
    yy = torch.linspace(-1, 1, h).view(1, 1, h, 1)
    xx = torch.linspace(-1, 1, w).view(1, 1, 1, w)
    light = 1 + ramp * (theta.cos() * xx + theta.sin() * yy)
    g = (x / 255).clamp(0, 1) ** gamma * gain * light
    m = (g * roi).sum(dim=(2, 3), keepdim=True) / roi.sum(dim=(2, 3), keepdim=True).clamp_min(1)
    g = m + contrast * (g - m)
    out = (g * 255 + noise_sd * noise).clamp(1, 255)
    return torch.where(roi, out, torch.zeros_like(out))


class Augmenter:
    """`augment_batch` with its own seeded stream: what `models.fit.fit` calls on each training minibatch."""

    def __init__(self, cfg: AugmentConfig, seed: int, per_view: int = 1) -> None:
        self.cfg = cfg
        self.per_view = int(per_view)
        self.gen = torch.Generator().manual_seed(int(seed))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return augment_batch(x, self.cfg, self.gen, self.per_view)
