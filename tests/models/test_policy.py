"""The learned closed-loop policy (models.policy, issue 18.2) on the session's tiny model: it decides on the
photographs alone, exactly as `plan` does on the same state read back from the run, never on the loads; and a
closed-loop run under it is an ordinary run that `train` reads."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.description import BoxGeometry, DumpGrid
from drivers.types import Frame, Intrinsics, Pose
from models.data import state_of
from models.model import load_model
from models.plan import plan
from models.policy import ModelPolicy, PolicyError
from models.preprocess import read_rgb
from orchestrator.decision import BoxState
from orchestrator.runformat.layout import RunLayout
from protocols.schema import Planner
from tests.models.conftest import TINY_TRAIN
from tests.orchestrator.runcheck import SMALL_PROTOCOL, committed, only_run, run_collect


def _frames(images) -> dict[str, Frame]:
    """The state's photographs as the engine holds them: decoded frames with their camera's pose."""
    return {im.view: Frame(read_rgb(im.path), 0.0, Intrinsics(**im.intrinsics), Pose(im.position, im.quaternion))
            for im in images}


@pytest.fixture(scope="module")
def rig(tiny_run):
    d = json.loads((tiny_run / "manifest.json").read_text())["rig"]["description"]
    return BoxGeometry.model_validate(d["box"]), DumpGrid.model_validate(d["grid"])


@pytest.fixture(scope="module")
def second_dump(tiny_run):
    return next(r for r in RunLayout(tiny_run).iter_records() if r["dump_index"] == 2)


def test_the_policy_is_plan_on_the_frames_and_ignores_the_loads(tiny_model, tiny_run, rig, second_dump):
    box, grid = rig
    images, loads, _ = state_of(tiny_run, second_dump["cycle_id"])
    policy = ModelPolicy(Planner(policy="model", model=str(tiny_model), bucket_kg=0.44), 9, box, grid)
    d = policy.decide(BoxState(2, 1, _frames(images), loads))
    want = plan(load_model(tiny_model), images, 0.44, grid=grid)  # the PNGs decoded and preprocessed by `plan`
    assert d.choice == want.choice.position_id and d.state["source"] == "images"
    assert d.state["mass_kg"] == pytest.approx(want.state.mass_kg, abs=1e-6)
    assert [c["score"] for c in d.candidates] == pytest.approx([c.score for c in want.candidates], abs=1e-6)
    for other in (None, [5.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 5.0]):  # the camera-only truck has no cells
        assert policy.decide(BoxState(2, 1, _frames(images), other)).candidates == d.candidates
    assert policy.decide(BoxState(2, 1, _frames(images), loads)).record() == d.record()  # same state, same answer


def test_only_positions_of_the_run_are_candidates(tiny_model, tiny_run, rig, second_dump):
    box, grid = rig
    images, _, _ = state_of(tiny_run, second_dump["cycle_id"])
    policy = ModelPolicy(Planner(policy="model", model=str(tiny_model)), 2, box, grid)
    d = policy.decide(BoxState(2, 1, _frames(images), None))
    assert [c["position_id"] for c in d.candidates] == [1, 2] and d.choice in (1, 2)


def test_a_rig_the_model_does_not_fit_is_named(tiny_model, rig):
    box, grid = rig
    policy = ModelPolicy(Planner(policy="model", model=str(tiny_model)), 9, box, grid)
    with pytest.raises(PolicyError, match="planner.model: the model takes the views"):
        policy.check_views(("long_side",))
    with pytest.raises(PolicyError, match="planner.model: trained on a box"):
        ModelPolicy(Planner(policy="model", model=str(tiny_model)), 9, box.model_copy(update={"length_m": 0.5}),
                    grid)


def test_a_model_policy_run_records_its_decisions_and_train_reads_it(tiny_model, tmp_path, cache_dir):
    from models.train import train_main

    proto = tmp_path / "model.toml"
    proto.write_text(SMALL_PROTOCOL + f'[planner]\npolicy = "model"\nmodel = "{tiny_model}"\n')
    out = tmp_path / "runs"
    r = run_collect("--positions", "2", "--cycles", "8", "--protocol", str(proto), "--out", str(out))
    assert r.returncode == 0, r.stderr
    run = only_run(out)
    recs = committed(run)
    assert len(recs) == 16
    for rec in recs:
        d = rec["planner"]
        assert d["policy"] == "model" and d["choice"] == rec["position_id"] and d["state"]["source"] == "images"
        assert min(d["candidates"], key=lambda c: (c["score"], c["position_id"]))["position_id"] == d["choice"]
    assert np.isfinite([rec["wall_s"]["plan"] for rec in recs]).all()
    assert train_main([str(run), "--out", str(tmp_path / "models"), "--name", "m", "--cache", str(cache_dir),
                       *TINY_TRAIN]) == 0
    assert (tmp_path / "models" / "m" / "config.json").is_file()


# --- the fused state ([planner] state = "fused") ----------------------------------------------------------------
def calibration_file(path, image_sd=(0.2, 0.004, 0.004)):
    """A calibration for the tiny model: a fixed one (the tests check the plumbing and the arithmetic, not the
    numbers benchmarks/state_calibration.py would measure)."""
    from models.state_filter import Calibration

    c = Calibration(mass_edges_kg=(0.0, 1.0, 100.0), image_bias=((0.01, 0.001, -0.002),) * 2,
                    image_sd=(image_sd,) * 2, landing_bias=((0.0, 0.003),) * 2, landing_sd=((0.005, 0.01),) * 2,
                    landed_kg=0.4, landed_sd_kg=0.08, image_inflation=2.0)
    path.write_text(json.dumps(c.to_json()))
    return path


def fused_policy(tiny_model, tmp_path, rig, count=9, **kw):
    box, grid = rig
    planner = Planner(policy="model", model=str(tiny_model), state="fused",
                      state_calibration=str(calibration_file(tmp_path / "cal.json", **kw)))
    return ModelPolicy(planner, count, box, grid)


def test_the_fused_policy_starts_from_the_tare_and_carries_its_state_in_the_record(tiny_model, tiny_run, rig,
                                                                                   second_dump, tmp_path):
    from models.state_filter import TARE, Belief, load_calibration, predict, update

    policy = fused_policy(tiny_model, tmp_path, rig)
    tare_images, _, _ = state_of(tiny_run, next(r["cycle_id"] for r in RunLayout(tiny_run).iter_records()
                                                 if r["dump_index"] == 1))
    first = policy.decide(BoxState(1, 1, _frames(tare_images), [0.0] * 4))
    s = first.record()["state"]
    assert s["source"] == "fused" and s["mass_kg"] == 0 and s["cog_m"] is None and s["prior"] is None
    assert s["images"] is None  # the empty box's mass is known: the tare's photographs are not used
    assert first.choice == 5  # nothing in the box: the centre
    # the second dump: the first decision's record, moved by its dump, updated with the new photographs
    images, loads, _ = state_of(tiny_run, second_dump["cycle_id"])
    d = policy.decide(BoxState(2, 1, _frames(images), loads, prior=first.record()))
    rec = d.record()["state"]
    cal = load_calibration(tmp_path / "cal.json")
    landing = {p: tuple(xy) for p, xy in zip(range(1, 10), plan_grid_points(tiny_model, rig))}
    prior = predict(TARE, landing[first.choice], cal)
    said = rec["images"]
    want = update(prior, said["mass_kg"], said["cog_m"], cal)
    assert rec["prior"]["mass_kg"] == pytest.approx(prior.mass_kg) and rec["prior"]["cog_m"] == pytest.approx(
        prior.cog_m)
    assert rec["mass_kg"] == pytest.approx(want.mass_kg, abs=1e-8)
    assert rec["cog_m"] == pytest.approx(want.cog_m, abs=1e-8)
    assert Belief.from_record(rec).var_cog == pytest.approx(want.var_cog, rel=1e-6)
    # what the networks said is what `plan` says on the same photographs
    alone = plan(load_model(tiny_model), images, 0.44, grid=rig[1])
    assert said["mass_kg"] == pytest.approx(alone.state.mass_kg, abs=1e-6)
    # and the policy planned on the fused state: its candidates are `plan` on those loads
    from models.physics import lever_loads

    on_fused = plan(load_model(tiny_model), None, 0.44, grid=rig[1], loads_kg=lever_loads(
        np.asarray(want.mass_kg), np.asarray(want.cog_m), rig[0].length_m, rig[0].width_m))
    assert [c["score"] for c in d.candidates] == pytest.approx([c.score for c in on_fused.candidates], abs=1e-6)


def plan_grid_points(tiny_model, rig):
    from models.plan import grid_candidates

    return grid_candidates(load_model(tiny_model), rig[1])[0]


def test_the_fused_policy_never_reads_the_loads(tiny_model, tiny_run, rig, second_dump, tmp_path):
    policy = fused_policy(tiny_model, tmp_path, rig)
    images, loads, _ = state_of(tiny_run, second_dump["cycle_id"])
    first = policy.decide(BoxState(1, 1, _frames(images), [0.0] * 4)).record()
    want = policy.decide(BoxState(2, 1, _frames(images), loads, prior=first)).record()
    for garbage in (None, [5.0, 0.0, 0.0, 0.0], [-3.0, 9.0, float("nan"), 1e6]):
        assert policy.decide(BoxState(2, 1, _frames(images), garbage, prior=first)).record() == want


def test_the_fused_policy_dead_reckons_through_stale_or_missing_photographs(tiny_model, tiny_run, rig,
                                                                            second_dump, tmp_path):
    policy = fused_policy(tiny_model, tmp_path, rig)
    images, _, _ = state_of(tiny_run, second_dump["cycle_id"])
    first = policy.decide(BoxState(1, 1, _frames(images), None)).record()
    for st in (BoxState(2, 1, _frames(images), None, stale=True, prior=first, images_stale=True),
               BoxState(2, 1, None, None, stale=True, prior=first)):
        d = policy.decide(st).record()["state"]
        assert d["images"] is None and d["stale"] is True
        assert (d["mass_kg"], d["cog_m"], d["var"]) == (d["prior"]["mass_kg"], d["prior"]["cog_m"], d["prior"]["var"])


def test_the_fused_policy_names_its_keys(tiny_model, rig, tmp_path):
    box, grid = rig
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(PolicyError, match="planner.state_calibration: .*format"):
        ModelPolicy(Planner(policy="model", model=str(tiny_model), state="fused", state_calibration=str(bad)), 9,
                    box, grid)
    policy = fused_policy(tiny_model, tmp_path, rig)
    images_prior = {"policy": "model", "choice": 5, "state": {"source": "images", "mass_kg": 1.0}}
    with pytest.raises(PolicyError, match="planner.state: the previous decision"):
        policy.decide(BoxState(2, 1, None, None, prior=images_prior))


def test_without_a_previous_decision_the_fused_policy_takes_the_images(tiny_model, tiny_run, rig, second_dump,
                                                                      tmp_path):
    from models.state_filter import load_calibration

    policy = fused_policy(tiny_model, tmp_path, rig)
    images, _, _ = state_of(tiny_run, second_dump["cycle_id"])
    s = policy.decide(BoxState(2, 1, _frames(images), None)).record()["state"]
    bias = load_calibration(tmp_path / "cal.json").image_bias[0]
    assert s["prior"] is None and s["mass_kg"] == pytest.approx(s["images"]["mass_kg"] - bias[0], abs=1e-8)
    assert s["cog_m"] == pytest.approx([s["images"]["cog_m"][0] - bias[1], s["images"]["cog_m"][1] - bias[2]],
                                       abs=1e-8)
    with pytest.raises(PolicyError, match="photographs are missing"):
        policy.decide(BoxState(2, 1, None, None))
