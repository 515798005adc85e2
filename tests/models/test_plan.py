"""`plan` (issue 18.1) on the session's tiny model: the ranking is sorted by score and its head is the choice, a
target moves the choice toward it, the image networks run once per decision whatever the candidates and the
look-ahead, the JSON has the predicted loads of every candidate, and bad input exits 2 naming the option."""

from __future__ import annotations

import json

import numpy as np
import pytest

from models.data import state_of
from models.model import load_model
from models.plan import PlanInputError, plan, reachable_rectangle
from models.plan_cli import plan_main
from orchestrator.runformat.layout import RunLayout


@pytest.fixture(scope="module")
def model(tiny_model):
    return load_model(tiny_model)


@pytest.fixture(scope="module")
def second_dump(tiny_run):
    """A cycle that is a fill's second dump: its state has a pile (the first dump's after images and loads)."""
    return next(r for r in RunLayout(tiny_run).iter_records() if r["dump_index"] == 2)


@pytest.fixture(scope="module")
def state(tiny_run, second_dump):
    images, loads, _ = state_of(tiny_run, second_dump["cycle_id"])
    return images, loads


def _counting(model, monkeypatch):
    """Counts of the image networks' forward calls (per network kind), of preprocessing and of BPNN batches."""
    calls = {"classifier": 0, "mass": 0, "cog": 0, "single_stage": 0, "preprocess": 0, "bpnn": 0}
    handles = []

    def hook(kind):
        def count(*_):
            calls[kind] += 1
        return count

    handles.append(model.classifier.register_forward_hook(hook("classifier")))
    handles += [m.register_forward_hook(hook("mass")) for m in model.mass]
    handles += [m.register_forward_hook(hook("cog")) for m in model.cog]
    handles.append(model.single_stage.register_forward_hook(hook("single_stage")))
    handles.append(model.bpnn.register_forward_hook(hook("bpnn")))
    import models.plan as plan_module

    real = plan_module.preprocess_state

    def counted(*a, **k):
        calls["preprocess"] += 1
        return real(*a, **k)

    monkeypatch.setattr(plan_module, "preprocess_state", counted)
    return calls, handles


def test_ranking_is_sorted_by_score_and_the_choice_is_the_best(model, state):
    images, _ = state
    r = plan(model, images, 0.4)
    scores = [c.score for c in r.ranked()]
    assert len(r.candidates) == 9 and sorted(r.ranking) == list(range(9))
    assert scores == sorted(scores) and r.choice.score == min(c.score for c in r.candidates)
    assert [c.rank for c in r.ranked()] == list(range(1, 10)) and r.choice.rank == 1
    assert r.state.source == "images" and r.state.mass_kg == pytest.approx(sum(r.state.loads_kg))
    for c in r.candidates:
        assert len(c.loads_kg) == 4 and c.total_kg == pytest.approx(sum(c.loads_kg))
        assert c.balance == pytest.approx(max(c.loads_kg) / (c.total_kg / 4))
    assert [c.position_id for c in r.candidates] == list(range(1, 10))


@pytest.mark.parametrize("weights", [{}, {"balance_weight": 0.0}], ids=["default weights", "distance only"])
def test_a_target_moves_the_choice_toward_it(model, state, weights):
    _, loads = state
    target = np.array([0.35, 0.22])
    centre = plan(model, None, 0.4, loads_kg=loads, **weights).choice
    result = plan(model, None, 0.4, loads_kg=loads, target_xy=target, **weights)
    aimed = result.choice
    # The tiny model may already choose the point nearest the target without one (then the two coincide): the
    # target never moves the choice away, and with distance alone the choice is the nearest predicted CoG.
    assert np.hypot(*(np.array(aimed.xy_m) - target)) <= np.hypot(*(np.array(centre.xy_m) - target))
    assert np.hypot(*(np.array(aimed.cog_m) - target)) <= np.hypot(*(np.array(centre.cog_m) - target))
    assert aimed.distance_m == pytest.approx(np.hypot(*(np.array(aimed.cog_m) - target)))
    if weights:
        assert aimed.distance_m == min(c.distance_m for c in result.candidates)


def test_the_image_networks_run_once_per_decision(model, state, monkeypatch):
    images, _ = state
    calls, handles = _counting(model, monkeypatch)
    try:
        r = plan(model, images, 0.4, candidates="search", lookahead=3)
        assert {k: calls[k] for k in ("preprocess", "classifier", "mass", "cog", "single_stage")} == \
            {"preprocess": 1, "classifier": 1, "mass": 1, "cog": 1, "single_stage": 0}
        assert calls["bpnn"] == 4 * 4  # a coarse batch and three refinements, for the decision and each look-ahead
        assert len(r.candidates) > 9
        for k in calls:
            calls[k] = 0
        plan(model, images, 0.4)
        assert calls["classifier"] == calls["mass"] == calls["cog"] == calls["bpnn"] == 1
    finally:
        for h in handles:
            h.remove()


def test_search_stays_in_the_reachable_rectangle_and_is_no_worse_than_the_grid(model, state):
    _, loads = state
    grid = plan(model, None, 0.4, loads_kg=loads)
    search = plan(model, None, 0.4, loads_kg=loads, candidates="search")
    lo, hi = reachable_rectangle(model)
    xy = np.array([c.xy_m for c in search.candidates])
    assert (xy >= lo - 1e-12).all() and (xy <= hi + 1e-12).all()
    assert all(c.position_id is None for c in search.candidates)
    # The coarse search grid holds the grid's commanded points; the tiny model knows realised points for two.
    assert search.choice.score <= min(c.score for c in grid.candidates if c.xy_m == c.commanded_xy_m) + 1e-12


def test_lookahead_plans_each_dump_on_the_predicted_state(model, state):
    _, loads = state
    r = plan(model, None, 0.4, loads_kg=loads, lookahead=3)
    assert [s.dump for s in r.lookahead] == [2, 3, 4]
    prev = r.choice
    for s in r.lookahead:
        assert s.state.source == "predicted" and s.state.loads_kg == prev.loads_kg
        assert s.state.mass_kg == pytest.approx(prev.total_kg)
        prev = s.choice
    assert prev.total_kg > r.choice.total_kg + 2 * 0.4 * 0.8


def test_lookahead_to_a_full_box_stops_when_the_predicted_box_holds_it(model, state):
    _, loads = state
    full = sum(loads) + 3.5 * 0.4
    r = plan(model, None, 0.4, loads_kg=loads, full_kg=full)
    totals = [r.choice.total_kg] + [s.choice.total_kg for s in r.lookahead]
    assert r.lookahead_end == "full" and totals[-1] >= full and all(t < full for t in totals[:-1])
    assert len(totals) == 4
    with pytest.raises(PlanInputError, match="--full-kg"):
        plan(model, None, 0.4, loads_kg=loads, full_kg=full, lookahead=2)


def test_json_has_the_predicted_loads_of_every_candidate(tiny_model, tiny_run, second_dump, capsys):
    cycle = second_dump["cycle_id"]
    assert plan_main(["--model", str(tiny_model), "--run", str(tiny_run), "--cycle", cycle, "--bucket-kg", "0.44",
                      "--lookahead", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["candidates"]) == 9 and all(len(c["loads_kg"]) == 4 for c in out["candidates"])
    assert out["choice"] == out["candidates"][out["ranking"][0]] and out["choice"]["rank"] == 1
    assert out["state"]["source"] == "images" and out["state"]["from_images"]["class"]
    assert out["bucket_mass_kg"] == 0.44 and out["target_is_centre"] and len(out["lookahead"]) == 1
    assert out["model"]["dir"] == str(tiny_model) and out["timing_ms"]["total"] > 0
    # The photographs as files: the first dump's after images are the state before the second.
    first = next(r for r in RunLayout(tiny_run).iter_records()
                 if r["fill_id"] == second_dump["fill_id"] and r["dump_index"] == 1)
    cycle_dir = RunLayout(tiny_run).cycle_dir(first["cycle_id"])
    assert plan_main(["--model", str(tiny_model), "--images", str(cycle_dir), "--bucket-kg", "0.44", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["state"]["mass_kg"] == pytest.approx(out["state"]["mass_kg"], abs=1e-3)
    assert plan_main(["--model", str(tiny_model), "--run", str(tiny_run), "--cycle", cycle, "--bucket-kg", "0.44",
                      "--measured", "--search"]) == 0
    text = capsys.readouterr().out
    assert "state (loads)" in text and "choice: at (" in text


@pytest.mark.parametrize("args,option", [
    (["--bucket-kg", "0"], "--bucket-kg"),
    (["--bucket-kg", "0.4", "--target", "0.5,0.1"], "--target"),
    (["--bucket-kg", "0.4", "--lookahead", "-1"], "--lookahead"),
    (["--bucket-kg", "0.4", "--balance-weight", "-1"], "--balance-weight"),
    (["--bucket-kg", "0.4", "--measured"], "--measured"),
])
def test_bad_input_exits_2_naming_the_option(tiny_model, tiny_run, second_dump, args, option, capsys):
    base = ["--model", str(tiny_model), "--run", str(tiny_run), "--cycle", second_dump["cycle_id"]]
    if option == "--measured":
        base = ["--model", str(tiny_model), "--images", str(tiny_run)]
    assert plan_main(base + args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"plan: error: {option}") or f"error: {option}" in err, err


def test_unusable_state_or_option_values_name_the_option(tiny_model, tiny_run, second_dump, model, capsys):
    d = RunLayout(tiny_run).cycle_dir(second_dump["cycle_id"])
    one = next(d.glob("after_*.png"))
    assert plan_main(["--model", str(tiny_model), "--images", str(one), "--bucket-kg", "0.4"]) == 2
    assert "--images" in capsys.readouterr().err
    assert plan_main(["--model", str(tiny_model), "--cycle", second_dump["cycle_id"], "--bucket-kg", "0.4"]) == 2
    assert "--run" in capsys.readouterr().err
    assert plan_main(["--model", str(tiny_run), "--images", str(d), "--bucket-kg", "0.4"]) == 2
    assert capsys.readouterr().err.startswith("plan: error: --model: ")
    assert plan_main(["--model", str(tiny_model), "--run", str(tiny_run), "--cycle", "nope", "--bucket-kg", "0.4"]) == 2
    assert capsys.readouterr().err.startswith("plan: error: --cycle: ")
    assert plan_main(["--model", str(tiny_model), "--run", str(d), "--cycle", "nope", "--bucket-kg", "0.4"]) == 2
    assert capsys.readouterr().err.startswith("plan: error: --run: ")
    with pytest.raises(SystemExit) as e:
        plan_main(["--model", str(tiny_model), "--images", str(d), "--bucket-kg", "0.4", "--loads", "1,2,3"])
    assert e.value.code == 2 and "--loads" in capsys.readouterr().err
    with pytest.raises(PlanInputError, match="--images or --run"):
        plan(model, None, 0.4)
