"""A campaign's configuration: what to collect each round, how to train, which fills to hold out, when to stop.

A campaign file is TOML, validated the way a protocol is (`protocols.schema`): every key is checked, and an unknown
key or a bad value is an error that names the key. Keys, defaults and units: docs/campaign.md.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from models.look_training import APPROACHES
from protocols.schema import describe_errors

#: The metrics a stop rule can watch: the test split's classifier accuracy (higher is better) and the RMSE of the
#: two-stage mass estimate and of the whole model's loads after the dump (kg, lower is better).
METRICS = {"accuracy": "higher", "mass_rmse_kg": "lower", "loads_rmse_kg": "lower"}
SIM_RIGS = ("sim", "sim-kst")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Collect(_Section):
    """What `collect` is asked for: the initial collection, then one run per round."""

    rig: str = Field("sim", description="'sim', 'sim-kst' or a rig file (TOML), as collect --rig")
    protocol: str | None = Field(None, description="a protocol file (TOML), as collect --protocol; default: the "
                                 "paper's")
    positions: int = Field(9, ge=1, description="dump positions")
    initial_cycles: int = Field(500, ge=1, description="labelled cycles per position of the initial collection")
    round_cycles: int = Field(100, ge=1, description="labelled cycles per position of each later round")
    workers: int = Field(1, ge=1, description="collect --workers")
    seed: int = Field(0, description="seed of the initial collection; round r is collected with seed + r")


class TestSet(_Section):
    """The fixed test set: fills of the initial collection, drawn once, never trained on."""

    fraction: float = Field(0.15, gt=0, lt=1, description="share of each position's initial fills held out")
    seed: int = Field(0, description="seed of the draw (models.data.split_fills)")


class Train(_Section):
    """`train`'s options for every round (the first from scratch, the others --from the previous round's model)."""

    arch: Literal["compact", "vgg19"] = "compact"
    size: str = Field("72x96", pattern=r"^\d+x\d+$", description="preprocessed image size, HEIGHTxWIDTH pixels")
    epochs: int | None = Field(None, ge=1, description="epochs of every CNN stage; default: train's")
    bpnn_epochs: int | None = Field(None, ge=1, description="epochs of the BPNN; default: train's")
    base: int | None = Field(None, ge=1, description="channels of the compact CNN's first layer; default: train's")
    classifier: Literal["mass_bins", "softmax"] = "mass_bins"
    seed: int = Field(0, description="seed of the train/validation split and of the initial weights")
    workers: int = Field(2, ge=1, description="training processes")
    threads: int = Field(2, ge=1, description="torch threads of the train process")
    cache: str | None = Field(None, description="preprocessed-image cache folder; default: train's")
    look_training: str = Field("none", description="train --look-training: how the networks are made to depend "
                               "less on the photographs' look (models/look_training.py)")

    @field_validator("look_training")
    @classmethod
    def _known_approach(cls, v: str) -> str:
        if v not in APPROACHES:
            raise ValueError(f"{v!r} is no approach; known: {', '.join(APPROACHES)}")
        return v

    def args(self) -> list[str]:
        """These settings as `train` options."""
        out = ["--arch", self.arch, "--size", self.size, "--classifier", self.classifier, "--seed", str(self.seed),
               "--workers", str(self.workers), "--threads", str(self.threads)]
        if self.look_training != "none":
            out += ["--look-training", self.look_training]
        for key in ("epochs", "bpnn_epochs", "base", "cache"):
            value = getattr(self, key)
            if value is not None:
                out += [f"--{key.replace('_', '-')}", str(value)]
        return out


class Stop(_Section):
    """When the rounds end: the first rule that fires. The paper's "until no noticeable performance improvement" is
    `min_improvement` on `metric` with `patience`; the budgets bound the campaign whatever the metric does."""

    metric: Literal["accuracy", "mass_rmse_kg", "loads_rmse_kg"] = "loads_rmse_kg"
    min_improvement: float = Field(0.0005, ge=0, description="a round helps when it improves the metric on the best "
                                   "so far by at least this much, in the metric's units (kg, or a fraction)")
    patience: int = Field(2, ge=1, description="stop after this many rounds in a row that did not help")
    max_rounds: int | None = Field(20, ge=0, description="rounds after the initial collection; none: no bound")
    max_cycles: int | None = Field(None, ge=1, description="labelled cycles in all, all positions and the initial "
                                   "collection included; a round that would pass it is not started")
    max_hours: float | None = Field(None, gt=0, description="the campaign's working hours (time spent collecting "
                                    "and training, over every session); no round starts past it")


class CampaignConfig(_Section):
    """The whole campaign."""

    name: str = Field("campaign", pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                      description="the campaign directory is <out>/<name>-<UTC time>")
    collect: Collect = Collect()
    test_set: TestSet = TestSet()
    train: Train = Train()
    stop: Stop = Stop()

    @model_validator(mode="after")
    def _check(self) -> "CampaignConfig":
        h, w = (int(v) for v in self.train.size.split("x"))
        if h < 16 or w < 16:
            raise ValueError("train.size must be at least 16x16")
        return self

    def resolved(self) -> "CampaignConfig":
        """File paths made absolute (relative ones are relative to the current folder, as on collect's and train's
        command lines), so a resumed campaign finds them from anywhere."""
        data = self.model_dump()
        c = data["collect"]
        if c["rig"] not in SIM_RIGS:
            c["rig"] = str(Path(c["rig"]).resolve())
        if c["protocol"] is not None:
            c["protocol"] = str(Path(c["protocol"]).resolve())
        if data["train"]["cache"] is not None:
            data["train"]["cache"] = str(Path(data["train"]["cache"]).resolve())
        return CampaignConfig.model_validate(data)


class CampaignConfigError(ValueError):
    """A campaign file that cannot be used; the message names the file, the key and the fix."""


def parse_config(text: str, source: str) -> CampaignConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CampaignConfigError(f"{source}: not valid TOML: {e}") from e
    return validate_config(data, source)


def validate_config(data: dict, source: str) -> CampaignConfig:
    try:
        return CampaignConfig.model_validate(data)
    except ValidationError as e:
        raise CampaignConfigError(describe_errors(e, source, what="campaign")) from e


def load_config(path: str | Path) -> tuple[CampaignConfig, str]:
    """The validated config of a campaign file, and the file's text (kept in the campaign directory)."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise CampaignConfigError(f"{path}: cannot read campaign file ({e.strerror})") from e
    return parse_config(text, str(path)), text
