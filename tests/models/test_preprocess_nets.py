"""The ROI is the projected rim of the box; grayscale follows Eq. 1; the cache spares decoding; the networks have
the layouts they claim."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from drivers.description import BoxGeometry
from models import preprocess as P
from models.data import StateImage, load_runs
from models.nets import BPNN, MassBinClassifier, make_classifier, make_cnn
from models.physics import lever_loads

INTR = {"width": 640, "height": 480, "fx": 400.0, "fy": 400.0, "cx": 319.5, "cy": 239.5}


def _down_camera(box: BoxGeometry, height: float) -> tuple[tuple, tuple]:
    """A camera straight above the rim's centre, looking down, image x along the box's x."""
    centre = box.box_to_world() @ np.array([box.length_m / 2, box.width_m / 2, box.depth_m, 1.0])
    pos = tuple(centre[:3] + [0, 0, height])
    r_box = box.box_to_world()[:3, :3]
    r = np.column_stack([r_box[:, 0], -r_box[:, 1], -r_box[:, 2]])  # x along box x, y along -box y, z down
    from drivers.types import Pose

    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = pos
    return pos, Pose.from_matrix(m).quaternion


def test_roi_is_the_projected_rim():
    box = BoxGeometry()
    pos, q = _down_camera(box, 1.0)
    poly = P.roi_polygon(StateImage("top", None, pos, q, INTR), box)
    half = np.array([400 * box.length_m / 2, 400 * box.width_m / 2])
    expected = np.array([319.5, 239.5]) + np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]]) * half
    assert np.allclose(poly, expected, atol=1e-6)


def test_grayscale_mask_and_crop():
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[:, :, 0] = 200
    rgb[:, :, 1] = 100
    rgb[:, :, 2] = 40
    poly = np.array([[200.0, 300], [440, 300], [400, 180], [240, 180]])  # a trapezoid
    cfg = P.PreprocessConfig(height=24, width=48, margin_px=0)
    out = P.preprocess_rgb(rgb, poly, cfg)
    gray = 0.30 * 200 + 0.59 * 100 + 0.11 * 40  # 123.4
    assert out.shape == (24, 48)
    assert out[12, 24] == 123
    assert out[0, 0] == 0 and out[0, -1] == 0  # the trapezoid's corners of the crop lie outside the ROI
    assert out[-1, 24] == pytest.approx(gray, abs=1)


@pytest.mark.parametrize("channel", ("gray", "neutral"))
def test_the_crop_reads_only_the_roi_box_and_gives_what_the_whole_image_gives(channel):
    """`preprocess_rgb` computes the channel on the ROI's bounding box only (it was most of a decision's time): the
    same array as computing it on the whole image, masking and cropping, as it did before."""
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    poly = np.array([[60.0, 400], [590, 420], [520, 90], [120, 70]])
    cfg = P.PreprocessConfig(channel=channel, margin_px=-10.0)
    if channel == "neutral":
        whole = P.neutrality(rgb)
    else:
        whole = sum(w * rgb[:, :, i].astype(np.float32) for i, w in enumerate(cfg.gray_weights))
    centre = poly.mean(axis=0)
    grown = centre + (poly - centre) * (1 + cfg.margin_px / np.linalg.norm(poly - centre, axis=1).min())
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillPoly(mask, [np.round(grown * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    (x0, y0), (x1, y1) = np.floor(grown.min(axis=0)).astype(int), np.ceil(grown.max(axis=0)).astype(int)
    ref = cv2.resize((whole * mask)[max(0, y0):y1 + 1, max(0, x0):x1 + 1], (cfg.width, cfg.height),
                     interpolation=cv2.INTER_AREA)
    ref = np.clip(np.rint(ref), 0, 255).astype(np.uint8)
    assert np.array_equal(P.preprocess_rgb(rgb, poly, cfg), ref)


def test_gray_and_neutral_together_are_the_two_single_channels_stacked(tiny_run, tmp_path):
    """`channel="gray+neutral"` gives each view as two arrays, grey first, each exactly what the single channel
    gives; a state's views keep their order, each view's channels together, in the crop and from the cache."""
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    poly = np.array([[60.0, 400], [590, 420], [520, 90], [120, 70]])
    dual = P.PreprocessConfig(channel="gray+neutral")
    both = P.preprocess_rgb(rgb, poly, dual)
    assert both.shape == (2, 72, 96) and dual.channels_per_view == 2 and P.PreprocessConfig().channels_per_view == 1
    assert np.array_equal(both[0], P.preprocess_rgb(rgb, poly, P.PreprocessConfig()))
    assert np.array_equal(both[1], P.preprocess_rgb(rgb, poly, P.PreprocessConfig(channel="neutral")))
    assert len({dual.key, P.PreprocessConfig().key, P.PreprocessConfig(channel="neutral").key}) == 3
    rs = load_runs([tiny_run])
    small = {"height": 24, "width": 32}
    x = P.state_images(rs.samples[:3], rs.box, P.PreprocessConfig(channel="gray+neutral", **small), tmp_path)
    g = P.state_images(rs.samples[:3], rs.box, P.PreprocessConfig(**small), tmp_path)
    n = P.state_images(rs.samples[:3], rs.box, P.PreprocessConfig(channel="neutral", **small), tmp_path)
    assert x.shape == (3, 6, 24, 32)
    assert np.array_equal(x[:, 0::2], g) and np.array_equal(x[:, 1::2], n)
    again = P.state_images(rs.samples[:3], rs.box, P.PreprocessConfig(channel="gray+neutral", **small), tmp_path)
    assert np.array_equal(again, x)
    assert np.array_equal(P.preprocess_state(rs.samples[1].images, rs.box,
                                             P.PreprocessConfig(channel="gray+neutral", **small)), x[1])


def test_real_views_of_the_box_and_the_cache(tiny_run, tmp_path, monkeypatch):
    rs = load_runs([tiny_run])
    cfg = P.PreprocessConfig(height=24, width=32)
    first = P.state_images(rs.samples, rs.box, cfg, tmp_path)
    assert first.shape == (len(rs.samples), 3, 24, 32) and first.dtype == np.uint8
    assert (first.reshape(len(first), 3, -1).mean(axis=2) > 20).all()  # the box and its contents, not background
    assert list(tmp_path.glob(f"{rs.run_ids[0]}-{cfg.key}.npz"))

    def no_decode(path):
        raise AssertionError("decoded although cached")

    monkeypatch.setattr(P, "read_rgb", no_decode)
    assert np.array_equal(P.state_images(rs.samples, rs.box, cfg, tmp_path), first)
    other = P.PreprocessConfig(height=24, width=40)
    with pytest.raises(AssertionError, match="decoded although cached"):
        P.state_images(rs.samples[:1], rs.box, other, tmp_path)


def _floor_seen(im: StateImage, box: BoxGeometry, z: float) -> np.ndarray:
    """Which points of a grid over the box at height z a camera sees: the rim's opening is the only way in, so a
    point is in sight when it projects inside the projected rim and inside the frame."""
    from matplotlib.path import Path as Outline

    xs, ys = np.meshgrid(np.linspace(0.001, box.length_m - 0.001, 80), np.linspace(0.001, box.width_m - 0.001, 50))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z), np.ones(xs.size)])
    uv = P.project((box.box_to_world() @ pts).T[:, :3], im.position, im.quaternion, im.intrinsics)
    rim = P.roi_polygon(im, box)
    w, h = im.intrinsics["width"], im.intrinsics["height"]
    in_frame = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return Outline(rim).contains_points(uv) & in_frame


def test_the_overhead_view_sees_the_floor_the_oblique_views_hide(tiny_run):
    """Why the default rig has a third view: both oblique views stand on the camera arm's side of the box."""
    rs = load_runs([tiny_run])
    views = {im.view: im for im in rs.samples[0].images}
    for z in (0.0, 0.03):
        seen = {v: _floor_seen(im, rs.box, z) for v, im in views.items()}
        assert seen["overhead"].all()
        assert seen["long_side"].mean() < 0.85 and seen["short_side"].mean() < 0.85
        assert (~seen["long_side"] & ~seen["short_side"]).mean() > 0.03


def test_roi_of_a_real_image_lies_on_the_red_box(tiny_run):
    rs = load_runs([tiny_run])
    s = next(s for s in rs.samples if s.dump_index == 1)
    for im in s.images:
        rgb = P.read_rgb(im.path)
        poly = P.roi_polygon(im, rs.box)
        inner = poly.mean(axis=0) + 0.85 * (poly - poly.mean(axis=0))
        mask = np.zeros(rgb.shape[:2], np.uint8)
        cv2.fillPoly(mask, [np.round(inner).astype(np.int32)], 1)
        r, g, b = (rgb[mask == 1][:, i].astype(float).mean() for i in range(3))
        assert r > 2 * g and r > 2 * b  # inside the rim: the empty red box


@pytest.mark.parametrize("arch,opts", [("compact", {"base": 4}), ("vgg19", {"scale": 1 / 32})])
def test_cnn_shapes(arch, opts):
    for role, out in (("classifier", 6), ("regressor", 2)):
        net = make_cnn(arch, role, 2, out, 32, 48, opts).eval()
        assert net(torch.zeros(3, 2, 32, 48, dtype=torch.uint8)).shape == (3, out)


def test_vgg19_layouts_have_the_papers_layer_counts():
    cls = make_cnn("vgg19", "classifier", 2, 6, 32, 32, {"scale": 1 / 32}).core
    reg = make_cnn("vgg19", "regressor", 2, 1, 32, 32, {"scale": 1 / 32}).core

    def count(net, kind):
        return sum(isinstance(m, kind) for m in net.modules())

    assert count(cls, torch.nn.Conv2d) == 16 and count(cls, torch.nn.MaxPool2d) == 5
    assert count(cls, torch.nn.Linear) == 3 and count(cls, torch.nn.Dropout) == 2
    assert count(reg, torch.nn.Conv2d) == 12 and count(reg, torch.nn.MaxPool2d) == 5
    assert count(reg, torch.nn.Linear) == 5 and count(reg, torch.nn.LocalResponseNorm) == 1


def test_bpnn_starts_at_the_lever_rule():
    net = BPNN(hidden=8, prior=True)
    x = torch.tensor([[2.0, 0.1, 0.05, 0.4, 0.3, 0.2]])
    expected = lever_loads(x[:, 0], x[:, 1:3], 0.4, 0.25) + lever_loads(x[:, 3], x[:, 4:6], 0.4, 0.25)
    assert torch.allclose(net(x), expected)
    assert sum(p.numel() for p in net.net.parameters()) == 6 * 8 + 8 + 8 * 8 + 8 + 8 * 4 + 4


def test_mass_bin_classifier_gives_the_class_of_its_mass_with_normal_probabilities():
    from models.data import CLASS_EDGES_KG, mass_class

    net = make_classifier("mass_bins", "compact", 2, 6, 32, 48, {"base": 4}, CLASS_EDGES_KG)
    assert isinstance(net, MassBinClassifier)
    net.sigma.fill_(0.1)
    mass = torch.tensor([0.0, 0.5, 0.98, 1.02, 2.5, 4.95, 5.05, 6.9, 9.0])
    p = net.log_probs(mass).exp()
    assert p.shape == (9, 6) and torch.allclose(p.sum(1), torch.ones(9), atol=1e-5)
    assert np.array_equal(p.argmax(1).numpy(), mass_class(mass.numpy()))
    # 0.02 kg below an edge with sigma 0.1 kg: P(class above) = 1 - Phi(0.2) = 0.42
    assert abs(float(p[2, 1]) - 0.4207) < 1e-3 and abs(float(p[2, 0]) - 0.5793) < 1e-3
    assert net(torch.zeros(3, 2, 32, 48, dtype=torch.uint8)).shape == (3, 6)
    assert make_classifier("softmax", "compact", 2, 6, 32, 48, {"base": 4}, CLASS_EDGES_KG)(
        torch.zeros(3, 2, 32, 48)).shape == (3, 6)
    with pytest.raises(ValueError, match="kind"):
        make_classifier("ordinal", "compact", 2, 6, 32, 48, {"base": 4}, CLASS_EDGES_KG)


def _linear_fit(keep_start: bool):
    from models.fit import FitConfig, fit, mean_metric

    net = torch.nn.Linear(1, 1)
    with torch.no_grad():
        net.weight.fill_(2.0)
        net.bias.fill_(0.0)
    x = torch.linspace(-1, 1, 64)[:, None]
    y = 2 * x + 0.1 * torch.sin(7 * x)  # the start is close to, not at, the least-squares fit

    def loss_fn(model, xb, yb):
        err = model(xb) - yb
        return (err ** 2).mean(), float((err.detach() ** 2).sum()), len(yb)

    idx = torch.arange(64)
    h = fit(net, x, y, idx, idx, loss_fn, FitConfig(epochs=2, lr=5.0, weight_decay=0.0, keep_start=keep_start),
            higher_is_better=False, finish=mean_metric)
    return net, h


def test_fine_tuning_that_keeps_the_start_never_ends_worse_on_validation():
    net, h = _linear_fit(keep_start=True)
    assert h.best_epoch == -1 and min(h.val_metric) > h.start_val_metric  # a learning rate of 5 diverges
    assert float(net.weight.detach()) == 2.0 and float(net.bias.detach()) == 0.0
    net, h = _linear_fit(keep_start=False)
    assert h.start_val_metric is None and h.best_epoch >= 0 and float(net.weight.detach()) != 2.0
