"""The fused state of the camera-only policy: a small Kalman filter per fill over the box's mass and CoG.

The image networks alone are off by about 7 mm in CoG on closed-loop boxes (docs/plan.md, "Why the learned policy
misses the lever rule"), and a policy that plans on a CoG off by several mm ends that far off. An operator of a
camera-only truck knows more than the last photograph: the box was empty at the tare, and every dump since went
where the policy sent it, with about the expected bucket mass. So the state the policy plans on here is a filter's:

- **tare**: the empty box, known exactly (mass 0; no CoG yet).
- **predict** (each dump): the dump's expected landed mass `b` lands at the chosen position's calibrated landing
  point `p` (the model's realised point, plus the landing bias measured on closed-loop boxes): M' = M + b,
  c' = (M c + b p) / (M + b). Its variance carries the landing scatter, the bucket mass's spread and the state's
  own (first-order, per coordinate; the mass term is small because b ≪ M once the box holds something).
- **update** (each new set of photographs): the image networks' mass and CoG, less their bias on closed-loop-like
  boxes, with their variance there (both per box mass, from the calibration), times `image_inflation`: the images'
  errors are correlated within a fill (the same pile is photographed again), which a filter that takes them as
  independent would overweight.

Every number comes from a calibration (`Calibration`, JSON) measured on a closed-loop run with the simulator's
load cells used offline (`benchmarks/state_calibration.py`), never on the evaluation's runs and never by the policy
at decision time: the policy sees the photographs, its own decisions and the calibration. The filter's state lives
in the cycle records (`planner.state`), so a resumed run restarts from them, not from process memory.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from models.errors import ModelError

CALIBRATION_FORMAT = 1


class CalibrationError(ModelError):
    """A calibration file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Calibration:
    """What the filter knows about its errors, measured (see the module's docstring).

    Per box-mass bin (`mass_edges_kg`: n + 1 edges, kg, the last one large): the image estimate's bias and standard
    deviation of (mass kg, x m, y m) and the landing point's bias and sd of (x m, y m) relative to the model's
    realised point. `landed_kg`/`landed_sd_kg`: the mass a dump adds to the box (the dig less what spills) and its
    spread. `image_inflation`: the factor on the image variance (≥ 1; 1 takes the images as independent)."""

    mass_edges_kg: tuple[float, ...]
    image_bias: tuple[tuple[float, float, float], ...]
    image_sd: tuple[tuple[float, float, float], ...]
    landing_bias: tuple[tuple[float, float], ...]
    landing_sd: tuple[tuple[float, float], ...]
    landed_kg: float
    landed_sd_kg: float
    image_inflation: float = 1.0
    #: Where the numbers came from (run, model, counts): for the reader, not used by the filter.
    provenance: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.mass_edges_kg) - 1
        if n < 1 or any(b <= a for a, b in zip(self.mass_edges_kg, self.mass_edges_kg[1:])):
            raise CalibrationError(f"mass_edges_kg: at least two increasing edges, not {self.mass_edges_kg}")
        for name, width in (("image_bias", 3), ("image_sd", 3), ("landing_bias", 2), ("landing_sd", 2)):
            rows = getattr(self, name)
            if len(rows) != n or any(len(r) != width or not all(math.isfinite(v) for v in r) for r in rows):
                raise CalibrationError(f"{name}: {n} rows (one per mass bin) of {width} finite numbers")
        if any(v < 0 for r in self.image_sd + self.landing_sd for v in r):
            raise CalibrationError("image_sd, landing_sd: standard deviations ≥ 0")
        if not (self.landed_kg > 0 and self.landed_sd_kg >= 0 and self.image_inflation > 0):
            raise CalibrationError("landed_kg > 0, landed_sd_kg ≥ 0, image_inflation > 0")

    def bin(self, mass_kg: float) -> int:
        """The mass bin of a box mass (clamped to the first and last bins)."""
        i = int(np.searchsorted(np.asarray(self.mass_edges_kg), mass_kg, side="right")) - 1
        return min(max(i, 0), len(self.mass_edges_kg) - 2)

    def to_json(self) -> dict:
        return {"format": CALIBRATION_FORMAT, **{k: (list(map(list, v)) if isinstance(v, tuple) and v and
                                                     isinstance(v[0], tuple) else v) for k, v in asdict(self).items()}}

    @classmethod
    def from_json(cls, d: dict) -> "Calibration":
        d = dict(d)
        if d.pop("format", None) != CALIBRATION_FORMAT:
            raise CalibrationError(f"format: {CALIBRATION_FORMAT} expected (a file benchmarks/state_calibration.py "
                                   "wrote)")
        try:
            return cls(mass_edges_kg=tuple(float(v) for v in d["mass_edges_kg"]),
                       **{k: tuple(tuple(float(v) for v in r) for r in d[k])
                          for k in ("image_bias", "image_sd", "landing_bias", "landing_sd")},
                       landed_kg=float(d["landed_kg"]), landed_sd_kg=float(d["landed_sd_kg"]),
                       image_inflation=float(d.get("image_inflation", 1.0)), provenance=d.get("provenance", {}))
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{e.args[0] if isinstance(e, KeyError) else e}: a field of the calibration is "
                                   "missing or not a number") from e


def load_calibration(path: str | Path) -> Calibration:
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise CalibrationError(f"{path}: cannot read a calibration ({e})") from e
    try:
        return Calibration.from_json(d)
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from e


@dataclass(frozen=True)
class Belief:
    """The filter's state: the box's mass (kg) and CoG (m, box frame) with their variances. `cog_m` is None on the
    empty box (the tare), where no CoG exists."""

    mass_kg: float
    var_mass: float
    cog_m: tuple[float, float] | None
    var_cog: tuple[float, float]

    def record(self) -> dict:
        """As the decision record keeps it (`planner.state.prior` and the fused state's `var`)."""
        return {"mass_kg": float(self.mass_kg), "cog_m": None if self.cog_m is None else [float(v) for v in self.cog_m],
                "var": [float(self.var_mass), *(float(v) for v in self.var_cog)]}

    @classmethod
    def from_record(cls, d: dict) -> "Belief":
        """From a record's `planner.state` (or its `prior`); a variance written as null (not finite: the tare's
        CoG) is infinite again."""
        v = [math.inf if x is None else float(x) for x in d["var"]]
        return cls(float(d["mass_kg"]), v[0], None if d.get("cog_m") is None else
                   (float(d["cog_m"][0]), float(d["cog_m"][1])), (v[1], v[2]))


#: The empty box after the tare: its mass is known (0), its CoG does not exist yet.
TARE = Belief(0.0, 0.0, None, (math.inf, math.inf))


def predict(b: Belief, landing_xy, cal: Calibration, landed_kg: float | None = None) -> Belief:
    """The belief after one dump whose material lands about `landing_xy` (the chosen position's realised point;
    the calibration's landing bias for the box's mass is added here). `landed_kg`: the mass it adds (default the
    calibration's mean)."""
    i = cal.bin(b.mass_kg)
    p = np.asarray(landing_xy, dtype=float) + np.asarray(cal.landing_bias[i])
    sp2 = np.asarray(cal.landing_sd[i]) ** 2
    m = float(cal.landed_kg if landed_kg is None else landed_kg)
    sb2 = cal.landed_sd_kg ** 2
    total = b.mass_kg + m
    if b.cog_m is None or b.mass_kg <= 0:
        return Belief(total, b.var_mass + sb2, (float(p[0]), float(p[1])), tuple(float(v) for v in sp2))
    c = np.asarray(b.cog_m)
    w = m / total
    cog = (1 - w) * c + w * p
    # first order in each uncertain input: the state's CoG, the landing point, the landed mass, the state's mass
    var = ((1 - w) ** 2 * np.asarray(b.var_cog) + w ** 2 * sp2 + ((p - c) * b.mass_kg / total ** 2) ** 2 * sb2
           + ((c - p) * m / total ** 2) ** 2 * b.var_mass)
    return Belief(total, b.var_mass + sb2, (float(cog[0]), float(cog[1])), tuple(float(v) for v in var))


def update(prior: Belief, image_mass_kg: float, image_cog_m, cal: Calibration) -> Belief:
    """The belief after the image networks said (mass, CoG) of the box: each of mass, x and y a scalar Kalman
    update with the image's bias removed and its variance (× `image_inflation`) for the prior's mass bin. An
    image's CoG is the CoG wherever the prior has none (the first photographs of a box that holds something)."""
    i = cal.bin(prior.mass_kg)
    bias = np.asarray(cal.image_bias[i])
    r = cal.image_inflation * np.asarray(cal.image_sd[i]) ** 2
    z = np.array([image_mass_kg, *image_cog_m], dtype=float) - bias
    x = np.array([prior.mass_kg, *(prior.cog_m or (np.nan, np.nan))])
    v = np.array([prior.var_mass, *prior.var_cog])
    post, pv = x.copy(), v.copy()
    for j in range(3):
        if not math.isfinite(v[j]) or not math.isfinite(x[j]):
            post[j], pv[j] = z[j], r[j]
        elif v[j] + r[j] > 0:
            k = v[j] / (v[j] + r[j])
            post[j], pv[j] = x[j] + k * (z[j] - x[j]), (1 - k) * v[j]
    return Belief(float(post[0]), float(pv[0]), (float(post[1]), float(post[2])), (float(pv[1]), float(pv[2])))
