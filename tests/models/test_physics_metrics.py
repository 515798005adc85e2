"""The lever rule agrees with the simulated box's statics and inverts to the paper's CoG; the metrics recover
known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drivers.description import BoxGeometry
from drivers.sim.pile import plate_reactions
from models import metrics
from models.physics import cog_from_loads, lever_loads, physics_after

L, W = 0.4, 0.25


def test_lever_rule_matches_a_rigid_box_on_four_equal_cells():
    rng = np.random.default_rng(0)
    m = rng.uniform(0.1, 5, 50)
    xy = rng.uniform([0, 0], [L, W], (50, 2))
    expected = plate_reactions(BoxGeometry(), m * 9.81, m * 9.81 * (xy[:, 0] - L / 2),
                               m * 9.81 * (xy[:, 1] - W / 2)) / 9.81
    assert np.allclose(lever_loads(m, xy, L, W), expected)


def test_lever_rule_inverts_to_the_papers_cog_and_keeps_the_mass():
    xy = np.array([[0.1, 0.05], [0.3, 0.2], [0.2, 0.125]])
    loads = lever_loads(np.array([1.0, 2.0, 0.5]), xy, L, W)
    cog, ok = cog_from_loads(loads, L, W)
    assert ok.all() and np.allclose(cog, xy) and np.allclose(loads.sum(1), [1.0, 2.0, 0.5])
    t = lever_loads(torch.tensor([1.0]), torch.tensor([[0.1, 0.05]]), L, W)
    assert torch.allclose(t, torch.as_tensor(loads[:1], dtype=torch.float32))


def test_physics_baseline_adds_the_bucket_to_the_current_loads():
    before = np.array([[0.5, 0.4, 0.3, 0.2]])
    after = physics_after(before, [0.4], [[L / 2, W / 2]], L, W)
    assert np.allclose(after, before + 0.1)


def test_empty_box_has_the_centre_as_cog():
    cog, ok = cog_from_loads(np.zeros((1, 4)), L, W)
    assert not ok[0] and np.allclose(cog, [[L / 2, W / 2]])


def test_cauchy_fit_recovers_location_and_scale():
    e = 0.003 + 0.015 * np.random.default_rng(1).standard_cauchy(20000)
    c = metrics.cauchy(e)
    assert c["x0"] == pytest.approx(0.003, abs=0.001) and c["gamma"] == pytest.approx(0.015, rel=0.05)


def test_regression_line_and_load_metrics():
    t = np.linspace(0, 2, 40)
    line = metrics.regression_line(2 * t + 0.1, t)
    assert line["slope"] == pytest.approx(2) and line["intercept"] == pytest.approx(0.1)
    assert line["r"] == pytest.approx(1)
    target = np.tile(t[:, None], (1, 4))
    pred = target.copy()
    pred[3, 2] += 0.25
    pred[7, 0] -= 0.125
    m = metrics.loads(pred, target)
    assert m["max_error"] == pytest.approx(0.25) and m["min_error"] == pytest.approx(-0.125)
    assert m["max_abs_error"] == pytest.approx(0.25)


def test_per_class_rmse_relative_to_the_class_median_and_half_mse_loss():
    target = np.array([0.5, 0.6, 6.0, np.nan])
    pred = np.array([0.6, 0.5, 6.3, 1.0])
    cls = np.array([0, 0, 5, 5])
    out = metrics.per_class_regression(pred, target, cls, relative=True)["per_class"]
    assert out[0]["rmse"] == pytest.approx(0.1) and out[0]["relative_rmse"] == pytest.approx(0.2)
    assert out[0]["loss"] == pytest.approx(0.005)
    assert out[5]["n"] == 1 and out[5]["rmse"] == pytest.approx(0.3) and out[5]["relative_rmse"] == pytest.approx(0.05)
    assert out[2]["rmse"] is None


def test_classification_accuracy_loss_and_confusion():
    probs = np.array([[0.9, 0.1, 0, 0, 0, 0], [0.2, 0.8, 0, 0, 0, 0], [0.6, 0.4, 0, 0, 0, 0]])
    out = metrics.classification(probs, probs.argmax(1), np.array([0, 1, 1]))
    assert out["accuracy"] == pytest.approx(2 / 3)
    assert out["loss"] == pytest.approx(-np.mean(np.log([0.9, 0.8, 0.4])))
    assert out["confusion"][1][0] == 1
