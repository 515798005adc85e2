"""The PSPD model as one object, and its directory: safetensors weights (no pickle), a JSON config, data and metrics.

Inference (paper Fig. 4): the classifier sorts the current state's images into one of six mass classes; that
class's mass regressor and CoG regressor estimate the current payload and its centre of gravity; the BPNN takes
those with the bucket's mass and the dump point and gives the four loads after the dump. The single-stage CNN (the
baseline of paper section 5.2) lives in the same object so every metric of the model has its baseline beside it.

Model directory:
```
config.json            model_format, software (the package version, the commit, torch and Python versions that
                       wrote it), architecture, networks, preprocessing, views, box, positions, cameras, input
                       (the look-training approach: models.look_training)
weights.safetensors    every tensor of every network (parameters and normalisation buffers)
data.json              runs, fill → split assignment, the cycle keys of each split, their fingerprint, each
                       training run's look (models.look.run_look)
metrics.json           the paper's metrics for the model and each baseline on the test split, learning curve
history.json           per stage and epoch: loss and metric, training and validation
report.html, plots/    the figures
```
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from models.data import CLASS_EDGES_KG, MIN_COG_MASS_KG, N_CLASSES
from models.errors import ModelDirError
from models.look_training import InputConfig
from models.nets import ARCHITECTURES, BPNN, CLASSIFIER_KINDS, make_classifier, make_cnn
from models.preprocess import PreprocessConfig

MODEL_FORMAT = 1
CONFIG, WEIGHTS, DATA, METRICS, HISTORY, REPORT = ("config.json", "weights.safetensors", "data.json",
                                                   "metrics.json", "history.json", "report.html")
STAGES = ("classifier", "mass", "cog", "bpnn", "single_stage")


@dataclass
class ModelConfig:
    """Everything needed to rebuild the networks and to feed them; saved as config.json."""

    architecture: str = "compact"
    cnn: dict = field(default_factory=lambda: {"base": 16, "hidden": 128, "dropout": 0.2})
    #: `kind` "mass_bins" (a mass regressor, binned) or "softmax" (cross-entropy on six logits); `cnn` options that
    #: differ from the shared ones (no dropout: it adds noise to a regression's output that costs precision).
    classifier: dict = field(default_factory=lambda: {"kind": "mass_bins", "cnn": {"dropout": 0.0}})
    preprocess: dict = field(default_factory=lambda: asdict(PreprocessConfig()))
    views: list[str] = field(default_factory=list)
    box: dict = field(default_factory=dict)
    bpnn: dict = field(default_factory=lambda: {"hidden": 64, "prior": True})
    #: The classifier's mass regression keeps improving to 40 epochs (validation RMSE 0.087 kg at 20, 0.076 at 40);
    #: the mass regressors start from the whole classifier and need fewer epochs than before, which keeps `train`
    #: within 20 minutes.
    epochs: dict = field(default_factory=lambda: {"classifier": 40, "mass": 6, "cog": 12, "single_stage": 16,
                                                  "bpnn": 400})
    warm_epochs: dict = field(default_factory=lambda: {"classifier": 8, "mass": 5, "cog": 5, "single_stage": 6,
                                                       "bpnn": 150})
    batch: int = 32
    lr: float = 2e-3
    bpnn_lr: float = 3e-3
    #: A warm start (`train --from`, a campaign's rounds) trains at this fraction of `lr` and `bpnn_lr`: at the full
    #: rate its first epoch took a converged classifier from 93.4 to 80.1 % validation accuracy, and a quarter of
    #: it was better on both round-1 runs measured (docs/campaign.md, "A round's train against a fresh one").
    warm_lr_scale: float = 0.25
    seed: int = 0
    split: list[float] = field(default_factory=lambda: [0.7, 0.15, 0.15])
    regressors_from_classifier: bool = True
    regressor_margin_kg: float = 0.3
    positions: list[dict] = field(default_factory=list)
    cameras: dict = field(default_factory=dict)
    #: How training made the networks depend less on the photographs' look (`train --look-training`,
    #: models.look_training.InputConfig): the approach, the per-image normalisation, the augmentation.
    input: dict = field(default_factory=lambda: InputConfig().to_dict())

    @property
    def pre(self) -> PreprocessConfig:
        p = dict(self.preprocess)
        p["gray_weights"] = tuple(p["gray_weights"])
        return PreprocessConfig(**p)

    @property
    def input_channels(self) -> int:
        """The image networks' input channels: each view gives `PreprocessConfig.channels_per_view` arrays."""
        return len(self.views) * self.pre.channels_per_view

    @property
    def input_cfg(self) -> InputConfig:
        return InputConfig.from_dict(self.input)

    def to_json(self) -> dict:
        return {"model_format": MODEL_FORMAT, **asdict(self)}

    @classmethod
    def from_json(cls, d: dict, where: Path) -> "ModelConfig":
        if d.get("model_format") != MODEL_FORMAT:
            raise ModelDirError(f"{where}: model format {d.get('model_format')!r}; this code reads {MODEL_FORMAT}")
        if d.get("architecture") not in ARCHITECTURES:
            raise ModelDirError(f"{where}: architecture {d.get('architecture')!r} is none of "
                                f"{', '.join(ARCHITECTURES)}")
        known = set(cls.__dataclass_fields__)
        # Model directories written before the classifier kind was an option hold a softmax classifier.
        classifier = d.get("classifier", {"kind": "softmax", "cnn": {}})
        if classifier.get("kind") not in CLASSIFIER_KINDS:
            raise ModelDirError(f"{where}: classifier kind {classifier.get('kind')!r} is none of "
                                f"{', '.join(CLASSIFIER_KINDS)}")
        scale = d.get("warm_lr_scale", cls.warm_lr_scale)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 10 \
                or not math.isfinite(scale):
            raise ModelDirError(f"{where}: config.json warm_lr_scale: {scale!r}; a number in (0, 10], the fraction "
                                f"of the learning rates a warm start trains at (default {cls.warm_lr_scale})")
        try:
            look_input = InputConfig.from_dict(d.get("input")).to_dict()
        except ValueError as e:
            raise ModelDirError(f"{where}: config.json {e}") from e
        return cls(**{**{k: v for k, v in d.items() if k in known}, "classifier": classifier, "input": look_input})


class PSPDModel(nn.Module):
    """Classifier, six mass and six CoG regressors, the BPNN, and the single-stage baseline CNN."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        pre = c.pre
        v = c.input_channels
        norm = c.input_cfg.normalise
        self.classifier = make_classifier(c.classifier["kind"], c.architecture, v, N_CLASSES, pre.height, pre.width,
                                          {**c.cnn, **c.classifier.get("cnn", {})}, CLASS_EDGES_KG, norm)
        self.mass = nn.ModuleList(make_cnn(c.architecture, "regressor", v, 1, pre.height, pre.width, c.cnn, norm)
                                  for _ in range(N_CLASSES))
        self.cog = nn.ModuleList(make_cnn(c.architecture, "regressor", v, 2, pre.height, pre.width, c.cnn, norm)
                                 for _ in range(N_CLASSES))
        self.single_stage = make_cnn(c.architecture, "regressor", v, 3, pre.height, pre.width, c.cnn, norm)
        self.bpnn = BPNN(hidden=int(c.bpnn.get("hidden", 64)), prior=bool(c.bpnn.get("prior", True)),
                         length_m=float(c.box.get("length_m", 0.4)), width_m=float(c.box.get("width_m", 0.25)))
        self.eval()

    @property
    def centre(self) -> tuple[float, float]:
        return float(self.config.box["length_m"]) / 2, float(self.config.box["width_m"]) / 2

    @torch.inference_mode()
    def estimate_state(self, images: torch.Tensor, batch: int = 256) -> dict[str, np.ndarray]:
        """Two-stage CNN on preprocessed states (n, views, h, w): class probabilities, class, mass kg, CoG m.
        The model must be in eval mode (it is after loading and after training)."""
        if len(images) == 1:
            p = torch.softmax(self.classifier(images), dim=1)
            c = int(p.argmax())
            return self._finish(self.mass[c](images)[:, 0], self.cog[c](images), probs=p,
                                cls=torch.tensor([c]))
        probs, cls, mass, cog = [], [], [], []
        for i in range(0, len(images), batch):
            x = images[i:i + batch]
            p = torch.softmax(self.classifier(x), dim=1)
            k = p.argmax(dim=1)
            m = torch.empty(len(x))
            g = torch.empty(len(x), 2)
            for c in k.unique().tolist():
                sel = k == c
                m[sel] = self.mass[c](x[sel])[:, 0]
                g[sel] = self.cog[c](x[sel])
            probs.append(p), cls.append(k), mass.append(m), cog.append(g)
        return self._finish(torch.cat(mass), torch.cat(cog), probs=torch.cat(probs), cls=torch.cat(cls))

    @torch.inference_mode()
    def estimate_state_single(self, images: torch.Tensor, batch: int = 256) -> dict[str, np.ndarray]:
        """The single-stage baseline: one CNN regresses mass and CoG directly."""
        out = torch.cat([self.single_stage(images[i:i + batch]) for i in range(0, len(images), batch)])
        return self._finish(out[:, 0], out[:, 1:3])

    @torch.no_grad()
    def regress_in_class(self, images: torch.Tensor, cls: np.ndarray) -> dict[str, np.ndarray]:
        """Mass and CoG from the regressors of the given (true) classes: the regressors alone, as in Tables 3–4."""
        m = np.empty(len(images))
        g = np.empty((len(images), 2))
        for c in np.unique(cls):
            sel = np.flatnonzero(cls == c)
            for i in range(0, len(sel), 256):
                j = torch.as_tensor(sel[i:i + 256])
                m[sel[i:i + 256]] = self.mass[int(c)](images[j])[:, 0].numpy()
                g[sel[i:i + 256]] = self.cog[int(c)](images[j]).numpy()
        return {"mass": m, "cog": g}

    def _finish(self, mass: torch.Tensor, cog: torch.Tensor, **extra) -> dict[str, np.ndarray]:
        out = {"mass": mass.numpy().astype(np.float64), "cog": cog.numpy().astype(np.float64)}
        empty = out["mass"] < MIN_COG_MASS_KG
        out["cog"][empty] = self.centre
        out.update({k: v.numpy() for k, v in extra.items()})
        return out

    @torch.inference_mode()
    def loads_after(self, mass, cog, bucket, dump_xy) -> np.ndarray:
        """BPNN: (n,) current mass, (n, 2) CoG, (n,) bucket kg, (n, 2) dump point → (n, 4) loads after, kg."""
        x = np.empty((len(mass), 6), dtype=np.float32)
        x[:, 0] = mass
        x[:, 1:3] = np.asarray(cog).reshape(-1, 2)
        x[:, 3] = bucket
        x[:, 4:6] = np.asarray(dump_xy).reshape(-1, 2)
        return self.bpnn(torch.from_numpy(x)).numpy().astype(np.float64)

    # --- directory ----------------------------------------------------------------------------------------------
    def save(self, model_dir: Path) -> None:
        model_dir = Path(model_dir)
        model_dir.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().contiguous().clone() for k, v in self.state_dict().items()}
        sw = software_info()
        save_file(state, str(model_dir / WEIGHTS), metadata={"model_format": str(MODEL_FORMAT),
                                                             "architecture": self.config.architecture,
                                                             "software_version": sw["version"],
                                                             "software_commit": sw["commit"] or "",
                                                             "torch": sw["torch"]})
        config = self.config.to_json()
        config = {"model_format": config.pop("model_format"), "software": sw, **config}
        (model_dir / CONFIG).write_text(json.dumps(config, indent=1) + "\n")


def software_info() -> dict:
    """Which software writes a model: the package version and commit (orchestrator.version), torch and Python."""
    import platform

    from orchestrator.version import software

    return {**software(), "torch": torch.__version__, "python": platform.python_version()}


def read_software(model_dir: Path) -> dict | None:
    """config.json's `software` (None for a model written before it was recorded, or an unreadable config)."""
    try:
        return json.loads((Path(model_dir) / CONFIG).read_text()).get("software")
    except (OSError, ValueError, AttributeError):
        return None


def software_text(sw: dict | None) -> str:
    """`pspd-lab 0.1.0, commit 8b07d35c1f2a, torch 2.13.0+cpu`, or that it was not recorded."""
    if not sw:
        return "software not recorded (a model written before pspd-lab recorded it)"
    commit = f", commit {sw['commit'][:12]}" if sw.get("commit") else ", commit unknown"
    return f"pspd-lab {sw.get('version')}{commit}, torch {sw.get('torch')}"


def read_config(model_dir: Path) -> ModelConfig:
    model_dir = Path(model_dir)
    path = model_dir / CONFIG
    if not path.is_file() or not (model_dir / WEIGHTS).is_file():
        raise ModelDirError(f"{model_dir}: not a model directory (needs {CONFIG} and {WEIGHTS})")
    try:
        d = json.loads(path.read_text())
    except ValueError as e:
        raise ModelDirError(f"{path}: not JSON: {e}") from e
    return ModelConfig.from_json(d, model_dir)


def load_model(model_dir: Path, expect_architecture: str | None = None) -> PSPDModel:
    """Rebuild the networks from config.json and load the weights without pickle; every tensor's name and shape must
    match the architecture, else a `ModelDirError` that names the first difference."""
    model_dir = Path(model_dir)
    config = read_config(model_dir)
    if expect_architecture is not None and config.architecture != expect_architecture:
        raise ModelDirError(f"{model_dir}: a model of architecture {config.architecture!r}, not "
                            f"{expect_architecture!r}: warm-starting needs the same architecture")
    model = PSPDModel(config)
    try:
        weights = load_file(str(model_dir / WEIGHTS))
    except Exception as e:  # safetensors raises its own error types for damaged files
        raise ModelDirError(f"{model_dir / WEIGHTS}: unreadable weights: {e}") from e
    expected = model.state_dict()
    missing = sorted(set(expected) - set(weights))
    extra = sorted(set(weights) - set(expected))
    if missing or extra:
        raise ModelDirError(f"{model_dir}: weights are not those of a {config.architecture!r} model "
                            f"(missing {missing[:3]}, unexpected {extra[:3]})")
    for k, v in expected.items():
        if tuple(weights[k].shape) != tuple(v.shape) or weights[k].dtype != v.dtype:
            raise ModelDirError(f"{model_dir}: tensor {k} is {tuple(weights[k].shape)} {weights[k].dtype}, the "
                                f"{config.architecture!r} architecture in config.json needs {tuple(v.shape)} {v.dtype}")
    model.load_state_dict(weights, strict=True)
    model.eval()
    return model


def same_networks(a: ModelConfig, b: ModelConfig) -> str | None:
    """Why a model of config `a` cannot warm-start one of config `b` (None when it can)."""
    for name in ("architecture", "cnn", "classifier", "views", "bpnn"):
        if getattr(a, name) != getattr(b, name):
            return f"{name} differs ({getattr(a, name)!r} vs {getattr(b, name)!r})"
    if a.pre != b.pre:
        return f"preprocessing differs ({a.preprocess} vs {b.preprocess})"
    if a.input_cfg.normalise != b.input_cfg.normalise:
        return (f"the per-image input normalisation differs ({a.input_cfg.normalise!r} vs "
                f"{b.input_cfg.normalise!r}: --look-training {a.input_cfg.approach} vs {b.input_cfg.approach})")
    return None
