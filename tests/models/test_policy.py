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
