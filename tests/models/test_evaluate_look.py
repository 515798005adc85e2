"""`evaluate` says what the model was tested against (issue 20, item 3): each run's look from its manifest
(models/look.py), the training runs' look as `train` recorded it, and the metrics per run and per look.

The run of another look is a copy of the session's tiny run whose manifest says `render.look` preset "lab": its
images are still the fixed look's, which is all the labelling needs (a real lab-look run takes `collect --rig
rigs/sim-varied.toml`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from drivers.sim.look import LookConfig
from models.evaluate import evaluate_main
from models.look import run_look
from tests.models.conftest import copy_run

LAB = LookConfig(preset="lab").model_dump(mode="json")


def _manifest(run: Path) -> dict:
    return json.loads((run / "manifest.json").read_text())


@pytest.fixture(scope="module")
def lab_run(tiny_run, tmp_path_factory) -> Path:
    """The tiny run, copied under another run id, its manifest saying the lab look."""
    run = copy_run(tiny_run, tmp_path_factory.mktemp("lab"))
    m = _manifest(run)
    m["run_id"] = m["run_id"] + "-lab"
    m["rig"]["render"]["look"] = LAB
    for dev in m["devices"].values():
        if "camera" in dev:
            dev["camera"]["look"] = {**LAB, "enabled": True}
    (run / "manifest.json").write_text(json.dumps(m, indent=2))
    return run


def _evaluate_json(capsys, model: Path, *runs: Path, cache: Path) -> dict:
    assert evaluate_main(["--model", str(model), *map(str, runs), "--json", "--cache", str(cache)]) == 0
    return json.loads(capsys.readouterr().out)


# --- a run's look from its manifest ---------------------------------------------------------------------------------
def test_run_look_labels_fixed_lab_overridden_randomised_and_egl(tiny_run):
    m = _manifest(tiny_run)
    fixed = run_look(m)
    assert (fixed["kind"], fixed["label"], fixed["renderer"]) == ("fixed", "fixed look", "tiny")
    old = json.loads(json.dumps(m))
    old["rig"]["render"].pop("look")
    for dev in old["devices"].values():
        dev.get("camera", {}).pop("look", None)
    assert run_look(old)["preset"] == "fixed" and run_look(old)["key"] == fixed["key"]  # no look key: the fixed look

    m["rig"]["render"]["look"] = LAB
    lab = run_look(m)
    assert (lab["kind"], lab["preset"], lab["label"]) == ("look", "lab", "lab look") and lab["key"] != fixed["key"]
    m["rig"]["render"]["look"] = {**LAB, "noise": False}
    assert run_look(m)["label"] == "lab look (noise false)"
    for dev in m["devices"].values():
        dev["camera"]["renderer"] = "egl"
    assert run_look(m)["label"] == "lab look (noise false), EGL"

    m = _manifest(tiny_run)
    m["rig"]["render"]["randomise"] = True
    r = run_look(m)
    assert r["kind"] == "randomised" and r["label"] == "randomised (light ±25°, colours ±8 %, pose ±3 mm ±0.5°)"


# --- evaluate -------------------------------------------------------------------------------------------------------
def test_train_records_the_training_look(tiny_model, tiny_run):
    data = json.loads((tiny_model / "data.json").read_text())
    assert [lk["label"] for lk in data["looks"]] == ["fixed look"]
    assert json.loads((tiny_model / "metrics.json").read_text())["data"]["look"] == "fixed look"
    assert "Trained on: fixed look." in (tiny_model / "report.html").read_text()


def test_evaluate_reports_each_run_with_its_look_and_the_training_look(tiny_model, tiny_run, lab_run, cache_dir,
                                                                       capsys):
    out = _evaluate_json(capsys, tiny_model, tiny_run, lab_run, cache=cache_dir)
    assert out["training_look"]["known"] and out["training_look"]["label"] == "fixed look"
    same, other = out["runs"]
    assert set(same) >= {"run", "run_id", "look", "same_look_as_training", "n", "metrics", "sample"}
    assert (same["run"], same["look"]["label"], same["same_look_as_training"]) == (str(tiny_run), "fixed look", True)
    assert (other["run"], other["look"]["label"], other["same_look_as_training"]) == (str(lab_run), "lab look", False)
    # the training run's own train and val cycles are left out; the copy's (another run id) all count
    assert same["left_out_seen_in_training"] > 0 and other["left_out_seen_in_training"] == 0
    assert same["n"] + other["n"] == out["n"] == out["data"]["n"]
    for r in out["runs"]:
        assert r["sample"] == {**r["sample"], "n": r["n"], "meaningful": r["n"] >= 30}
        x = r["metrics"]
        assert x["loads_rmse_kg"] > 0 and 0 <= x["classifier_accuracy"] <= 1 and len(x["stages"]) == 7
    assert [g["run_ids"] for g in out["by_look"]] == [[same["run_id"]], [other["run_id"]]]
    assert out["by_look"][1]["metrics"] == other["metrics"]
    # the pooled figures, as before
    assert out["loads"]["model"]["rmse"] > 0 and out["stages"] and out["data"]["run_ids"] == [same["run_id"],
                                                                                              other["run_id"]]

    assert evaluate_main(["--model", str(tiny_model), str(tiny_run), str(lab_run), "--quiet",
                          "--cache", str(cache_dir)]) == 0
    text = " ".join(capsys.readouterr().out.split())  # rich wraps lines at the terminal's width
    assert "trained on: fixed look" in text and "per run:" in text
    assert f"{same['run_id']}: fixed look, same look as training: yes; {same['n']} cycles" in text
    assert f"{other['run_id']}: lab look, same look as training: no; {other['n']} cycles" in text


def test_training_look_from_the_manifests_or_unknown(tiny_model, tiny_run, cache_dir, capsys, tmp_path):
    """A model written before `train` recorded the look: read from its training runs if they are still there."""
    model = Path(shutil.copytree(tiny_model, tmp_path / "old"))
    data = json.loads((model / "data.json").read_text())
    data.pop("looks")
    (model / "data.json").write_text(json.dumps(data))
    assert _evaluate_json(capsys, model, tiny_run, cache=cache_dir)["runs"][0]["same_look_as_training"] is True

    (model / "data.json").write_text(json.dumps({**data, "runs": [str(tmp_path / "gone")]}))
    out = _evaluate_json(capsys, model, tiny_run, cache=cache_dir)
    assert out["training_look"] == {"known": False, "label": "training look unknown", "looks": None}
    assert out["runs"][0]["same_look_as_training"] is None
    assert evaluate_main(["--model", str(model), str(tiny_run), "--quiet", "--cache", str(cache_dir)]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "training look unknown" in text and "tested on: fixed look (same look as training: unknown)" in text
