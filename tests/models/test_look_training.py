"""`train --look-training` (models/look_training.py): augmentation redraws training inputs and never the labels,
per-image normalisation is the same in training and prediction, equalisation is part of the preprocessing cache's
key, and a model directory records its approach, which `evaluate` and `predict` then apply."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from models import look_training as LT
from models.errors import ModelDirError
from models.evaluate import evaluate_main
from models.fit import FitConfig, fit, rms_metric
from models.model import CONFIG, ModelConfig, load_model, same_networks
from models.nets import CompactCNN, Standardised
from models.predict import predict_one
from models.preprocess import PreprocessConfig, equalise_roi, state_images
from models.train import train_main
from tests.models.conftest import TINY_TRAIN


def _states(n: int = 6, seed: int = 0) -> torch.Tensor:
    """Preprocessed-like states: ROI pixels in 20..200, a zero band outside the ROI."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(20, 200, (n, 2, 24, 32), generator=g, dtype=torch.uint8)
    x[:, :, :4] = 0
    return x


# --- augmentation ---------------------------------------------------------------------------------------------------
def test_augmentation_varies_the_input_seeded_and_keeps_the_roi():
    x = _states()
    a = LT.augment_batch(x, LT.AugmentConfig(shift_px=0), torch.Generator().manual_seed(1))
    b = LT.augment_batch(x, LT.AugmentConfig(shift_px=0), torch.Generator().manual_seed(1))
    c = LT.augment_batch(x, LT.AugmentConfig(shift_px=0), torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert (a - x.float()).abs().mean() > 5  # grey levels: a real change of the look
    assert torch.equal(a == 0, x == 0)  # outside the ROI stays 0, inside stays above it
    # Every view of every state gets its own gain: the mean ratio to the input differs between views.
    ratio = (a[:, :, 4:].mean(dim=(2, 3)) / x[:, :, 4:].float().mean(dim=(2, 3)))
    assert ratio.std() > 0.05
    shifted = LT.augment_batch(x, LT.AugmentConfig(shift_px=2), torch.Generator().manual_seed(1))
    assert not torch.equal(shifted == 0, x == 0)  # the ROI moved with the content


def test_a_views_channels_shift_together_and_get_their_own_photometric_draws():
    """With two channels per view (`dual`: grey and neutrality of one photograph) the shift is the view's, so its
    channels stay aligned; gain and the rest are drawn per channel."""
    one = _states(8, seed=4)
    x = one.repeat_interleave(2, dim=1)                                    # (8, 4, h, w): each view twice
    a = LT.augment_batch(x, LT.AugmentConfig(shift_px=2), torch.Generator().manual_seed(5), per_view=2)
    assert torch.equal(a[:, 0::2] == 0, a[:, 1::2] == 0)                   # the same ROI, moved alike
    assert not torch.equal(a[:, 0::2] == 0, x[:, 0::2] == 0)               # and it did move
    assert not torch.allclose(a[:, 0::2], a[:, 1::2])                      # photometry of its own
    b = LT.augment_batch(x, LT.AugmentConfig(shift_px=2), torch.Generator().manual_seed(5), per_view=1)
    assert not torch.equal(b[:, 0::2] == 0, b[:, 1::2] == 0)               # one channel a view: shifted apart
    with pytest.raises(ValueError, match="per view"):
        LT.augment_batch(x[:, :3], LT.AugmentConfig(), torch.Generator(), per_view=2)


def test_the_gain_approach_scales_each_image_and_keeps_its_shading():
    """`gain`: exposure and the light's strength only; a view's levels are scaled by one factor, so the ratio of
    a slope to its neighbour (the shading) is what it was."""
    from dataclasses import replace

    cfg, pre = LT.approach("gain+dual+inset+register")
    assert cfg.augment == LT.GAIN_ONLY and pre["channel"] == "gray+neutral"
    assert LT.InputConfig.from_dict(cfg.to_dict()) == cfg
    x = _states(4, seed=6)
    x[:, :, 4:] = x[:, :, 4:].clamp(20, 150)              # nothing clipped at 255 by a gain up to 1.42
    a = LT.augment_batch(x, replace(LT.GAIN_ONLY, noise=0.0), torch.Generator().manual_seed(7))
    ratio = a[:, :, 4:] / x[:, :, 4:].float()
    per_image = ratio.flatten(2)
    assert torch.allclose(per_image, per_image[:, :, :1].expand_as(per_image), rtol=1e-4)
    assert per_image[:, :, 0].std() > 0.05                   # and the factor differs between images


def test_zero_amplitudes_leave_the_images_as_they_are():
    x = _states()
    off = LT.AugmentConfig(gain=0, gamma=0, contrast=0, ramp=0, noise=0, shift_px=0)
    out = LT.augment_batch(x, off, torch.Generator().manual_seed(3))
    assert torch.allclose(out, x.float(), atol=1e-3)


def test_augmentation_amplitudes_are_checked_by_name():
    with pytest.raises(ValueError, match=r"input\.augment\.noise"):
        LT.AugmentConfig(noise=-1)
    with pytest.raises(ValueError, match=r"input\.augment\.ramp"):
        LT.AugmentConfig(ramp=1.0)
    with pytest.raises(ValueError, match=r"input\.augment\.blur: unknown key"):
        LT.InputConfig.from_dict({"approach": "augment", "augment": {"blur": 1}})
    with pytest.raises(ValueError, match=r"input\.approach"):
        LT.InputConfig.from_dict({"approach": "sharpen"})


class _Recorder(torch.nn.Module):
    """A one-weight model whose loss records the inputs and targets it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[tuple[bool, torch.Tensor, torch.Tensor]] = []


def _recording_loss(model, x, y):
    model.seen.append((model.training, x.clone(), y.clone()))
    return (model.w * x.float().mean() - y.mean()) ** 2, 0.0, len(y)


def test_fit_augments_training_batches_only_and_never_the_labels():
    x = _states(8)
    y = torch.arange(8, dtype=torch.float32)[:, None]
    train, val = torch.arange(6), torch.arange(6, 8)
    model = _Recorder()
    fit(model, x, y, train, val, _recording_loss, FitConfig(epochs=1, batch=3), higher_is_better=False,
        finish=rms_metric, augment=LT.Augmenter(LT.AugmentConfig(), seed=0))
    training = [(xb, yb) for t, xb, yb in model.seen if t]
    validation = [(xb, yb) for t, xb, yb in model.seen if not t]
    assert len(training) == 2 and validation
    for xb, yb in training:
        # the batch's rows, found by their labels: labels exactly as given, images redrawn
        rows = yb[:, 0].long()
        assert torch.equal(yb, y[rows]) and not torch.allclose(xb.float(), x[rows].float())
    for xb, yb in validation:
        rows = yb[:, 0].long()
        assert torch.equal(xb, x[rows])


def test_the_batch_order_is_the_same_with_augmentation_and_without():
    x, y = _states(8), torch.arange(8, dtype=torch.float32)[:, None]
    orders = []
    for aug in (None, LT.Augmenter(LT.AugmentConfig(), seed=0)):
        model = _Recorder()
        fit(model, x, y, torch.arange(8), torch.arange(0), _recording_loss, FitConfig(epochs=2, batch=4),
            higher_is_better=False, finish=rms_metric, augment=aug)
        orders.append([yb[:, 0].tolist() for t, _, yb in model.seen if t])
    assert orders[0] == orders[1]


# --- per-image normalisation -----------------------------------------------------------------------------------------
def test_per_image_normalisation_removes_a_gain_and_an_offset_of_a_view():
    x = _states().float()
    y = x.clone()
    y[:, 0] = torch.where(x[:, 0] > 0, 0.6 * x[:, 0] + 30, 0)  # view 0 darker and lifted, view 1 as it was
    a, b = LT.standardise_per_image(x), LT.standardise_per_image(y)
    assert torch.allclose(a, b, atol=1e-3)
    roi = x[0, 0] > 0
    assert abs(float(a[0, 0][roi].mean()) - LT.NORM_MEAN) < 1e-3 and abs(float(a[0, 0][roi].std()) - 48) < 0.5
    assert float(a[0, 0][~roi].abs().max()) == 0


@torch.no_grad()
def test_a_normalising_network_applies_it_in_training_and_in_prediction_alike():
    torch.manual_seed(0)
    net = Standardised(CompactCNN(2, 1, 24, 32, base=4), 2, 1, input_norm="image").eval()
    x = _states()
    darker = torch.where(x > 0, (x.float() * 0.7).round().clamp_min(1), 0)
    # what the loss compares (normalised) and what predict returns (forward) both see the standardised views
    expect = net.core((LT.standardise_per_image(x) - net.in_mean[None, :, None, None])
                      / net.in_std[None, :, None, None])
    assert torch.allclose(net.normalised(x), expect)
    assert torch.allclose(net(x), net(darker), atol=0.05 * float(net(x).abs().max()) + 1e-4)
    plain = Standardised(CompactCNN(2, 1, 24, 32, base=4), 2, 1).eval()
    plain.load_state_dict(net.state_dict())  # same tensors: the transform is no weight
    assert not torch.allclose(plain(x), net(x))
    with pytest.raises(ValueError, match="input.normalise"):
        Standardised(CompactCNN(2, 1, 24, 32, base=4), 2, 1, input_norm="clahe")


# --- equalisation and the cache ---------------------------------------------------------------------------------------
def test_equalisation_ignores_a_monotonic_change_of_brightness():
    rng = np.random.default_rng(0)
    g = rng.integers(1, 100, (24, 32)).astype(np.uint8)
    g[:3] = 0
    brighter = np.where(g > 0, 2 * g.astype(int) + 30, 0).astype(np.uint8)  # a gain and an offset, order kept
    e = equalise_roi(g)
    assert np.array_equal(e, equalise_roi(brighter))
    assert np.array_equal(e == 0, g == 0) and e.max() == 255 and not np.array_equal(e, g)


def test_the_cache_key_changes_with_equalisation_and_the_default_keeps_its_name():
    assert PreprocessConfig(equalise=True).key != PreprocessConfig().key
    # the key of every cache file written before equalisation was an option
    assert PreprocessConfig().key == "2b643a220a94"


def test_inset_keeps_the_background_out_of_a_roi_that_a_pose_error_moved():
    from models.preprocess import preprocess_rgb

    rgb = np.full((120, 160, 3), 250, dtype=np.uint8)  # the white background
    rgb[30:90, 40:120] = (150, 20, 20)                   # the box's opening
    # the ROI where the commanded pose puts the rim: 4 px off the rim the camera really saw
    polygon = np.array([[44, 34], [124, 34], [124, 94], [44, 94]], dtype=float)
    _, pre = LT.approach("inset")
    default = preprocess_rgb(rgb, polygon, PreprocessConfig(height=24, width=32))
    inset = preprocess_rgb(rgb, polygon, PreprocessConfig(height=24, width=32, **pre))
    assert default.max() > 200  # the background read as material at the ROI's edge
    assert inset.max() < 100 and pre["margin_px"] == LT.INSET_MARGIN_PX < 0
    assert PreprocessConfig(**pre).key != PreprocessConfig().key


def test_neutrality_ignores_a_change_of_light_and_tells_the_limestone_from_the_box():
    from models.preprocess import neutrality, preprocess_rgb

    rng = np.random.default_rng(1)
    rgb = np.zeros((60, 80, 3), dtype=np.uint8)
    rgb[:] = (150, 20, 18)                                           # the red box
    grey = rng.integers(120, 240, (30, 40))
    rgb[15:45, 20:60] = np.stack([grey, grey, grey - 4], axis=-1)    # limestone, shaded unevenly
    lit = (rgb.astype(float) * 0.6).round().astype(np.uint8)          # the light dimmed (or turned away)
    n, m = neutrality(rgb), neutrality(lit)
    assert n[20, 30] > 230 and n[5, 5] < 30                           # white reads high, red low
    assert np.abs(n - m).max() < 16    # (the damping, in the darkest limestone) where the grey level moved by 40 %
    gray = PreprocessConfig(height=12, width=16)
    gray_a, gray_b = preprocess_rgb(rgb, np.array([[0, 0], [79, 0], [79, 59], [0, 59]], float), gray), \
        preprocess_rgb(lit, np.array([[0, 0], [79, 0], [79, 59], [0, 59]], float), gray)
    assert np.abs(gray_a.astype(int) - gray_b).max() > 40
    _, pre = LT.approach("neutral+inset+register")
    assert pre["channel"] == "neutral" and PreprocessConfig(**pre).key != PreprocessConfig(**{**pre, "channel":
                                                                                              "gray"}).key
    assert "channel" not in LT.approach("augment+inset+register")[1]
    with pytest.raises(ValueError, match="preprocess.channel"):
        PreprocessConfig(channel="rgb")


# --- the model directory ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def look_models(tiny_run, cache_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("look-models")
    names = ("augment+normalise", "equalise", "augment+dual+inset+register")
    for name in names:
        assert train_main([str(tiny_run), "--out", str(out), "--name", name.replace("+", "-"), "--cache",
                           str(cache_dir), *TINY_TRAIN, "--look-training", name]) == 0
    return {name: out / name.replace("+", "-") for name in names}


def test_the_model_directory_records_the_approach(look_models, tiny_model):
    cfg = json.loads((look_models["augment+normalise"] / CONFIG).read_text())
    assert cfg["input"] == {"approach": "augment+normalise", "normalise": "image",
                            "augment": LT.InputConfig.from_dict(cfg["input"]).to_dict()["augment"]}
    assert cfg["input"]["augment"] is not None and cfg["preprocess"]["equalise"] is False
    assert json.loads((look_models["augment+normalise"] / "metrics.json").read_text())["look_training"] == \
        "augment+normalise"
    assert "Look training: augment+normalise" in (look_models["augment+normalise"] / "report.html").read_text()
    eq = json.loads((look_models["equalise"] / CONFIG).read_text())
    assert eq["preprocess"]["equalise"] is True and eq["input"]["approach"] == "equalise"
    assert json.loads((tiny_model / CONFIG).read_text())["input"] == {"approach": "none", "normalise": "none",
                                                                     "augment": None}
    model = load_model(look_models["augment+normalise"])
    assert {m.input_norm for m in model.modules() if isinstance(m, Standardised)} == {"image"}
    assert {m.input_norm for m in load_model(tiny_model).modules() if isinstance(m, Standardised)} == {"none"}


def test_evaluate_and_predict_feed_the_model_as_it_was_trained(look_models, tiny_run, cache_dir, capsys):
    from models.data import load_runs

    path = look_models["equalise"]
    assert evaluate_main(["--model", str(path), str(tiny_run), "--json", "--cache", str(cache_dir)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"]["look_training"]["approach"] == "equalise" and out["model"]["equalise"] is True
    rs = load_runs([tiny_run])
    assert list(cache_dir.glob(f"{rs.run_ids[0]}-{PreprocessConfig(height=32, width=48, equalise=True).key}.npz"))
    model = load_model(path)
    s = rs.samples[0]
    x = torch.from_numpy(state_images([s], rs.box, model.config.pre, cache_dir))
    assert x[0, 0][x[0, 0] > 0].max() == 255  # equalised: the ROI's brightest pixel at the top of the range
    expect = model.estimate_state(x)
    got = predict_one(model, s.images, s.bucket_mass_kg, s.commanded_xy_m)
    assert got["state_from_images"]["mass_kg"] == pytest.approx(float(expect["mass"][0]), abs=1e-5)


def test_a_bad_input_section_and_a_warm_start_across_normalisations_are_refused(look_models, tmp_path):
    cfg = json.loads((look_models["equalise"] / CONFIG).read_text())
    cfg["input"]["normalise"] = "per-pixel"
    with pytest.raises(ModelDirError, match=r"input\.normalise"):
        ModelConfig.from_json(cfg, tmp_path)
    a = load_model(look_models["augment+normalise"]).config
    b = load_model(look_models["equalise"]).config
    b_probe = ModelConfig(**{**a.__dict__, "input": b.input})
    assert "normalisation differs" in same_networks(a, b_probe)
    aug_only = ModelConfig(**{**a.__dict__, "input": LT.approach("augment")[0].to_dict()})
    assert "normalisation differs" in same_networks(a, aug_only)
    assert same_networks(a, ModelConfig(**{**a.__dict__, "input": {**a.input, "augment": None}})) is None


def test_a_dual_model_takes_two_channels_a_view_everywhere_it_is_fed(look_models, tiny_run, cache_dir, capsys):
    """`augment+dual+inset+register`: config.json records the channel, the first layers take views × 2 channels,
    and `evaluate`, `predict` and the planner's preprocessed input feed it the same two channels per view."""
    from models.data import load_runs
    from models.plan import PlanInputError, state_from_images

    path = look_models["augment+dual+inset+register"]
    cfg = json.loads((path / CONFIG).read_text())
    assert cfg["preprocess"]["channel"] == "gray+neutral" and cfg["preprocess"]["register"] is True
    model = load_model(path)
    views = len(model.config.views)
    cnns = [m for m in model.modules() if isinstance(m, Standardised)]
    first = [next(c for c in m.core.modules() if isinstance(c, torch.nn.Conv2d)) for m in cnns]
    assert len(cnns) == 14 and {c.in_channels for c in first} == {m.in_mean.numel() for m in cnns} == {2 * views}
    assert evaluate_main(["--model", str(path), str(tiny_run), "--json", "--cache", str(cache_dir)]) == 0
    assert json.loads(capsys.readouterr().out)["model"]["look_training"]["approach"] == "augment+dual+inset+register"
    rs = load_runs([tiny_run])
    s = rs.samples[0]
    x = torch.from_numpy(state_images([s], rs.box, model.config.pre, cache_dir))
    assert x.shape[1] == 2 * views
    got = predict_one(model, s.images, s.bucket_mass_kg, s.commanded_xy_m)
    assert got["state_from_images"]["mass_kg"] == pytest.approx(float(model.estimate_state(x)["mass"][0]), abs=1e-5)
    said, _ = state_from_images(model, x[0].numpy(), rs.box)
    assert said is not None
    with pytest.raises(PlanInputError, match="channels per view"):
        state_from_images(model, x[0, :views].numpy(), rs.box)
