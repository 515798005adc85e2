"""`train` end to end on a tiny run, weights that reload bit-identically without pickle, retraining on a new round,
`evaluate` and `predict`, and the clear errors for inputs that cannot be used."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from models.errors import ModelDirError
from models.evaluate import evaluate_main
from models.metrics import MIN_MEANINGFUL_N
from models.model import load_model
from models.predict import predict_main
from models.train import train_main
from orchestrator.runformat.layout import FORMAT_VERSION, RunLayout
from orchestrator.version import SOFTWARE_VERSION
from tests.models.conftest import TINY_TRAIN, copy_run


def test_tiny_run_trains_end_to_end(tiny_model):
    files = {p.name for p in tiny_model.iterdir()}
    assert {"config.json", "weights.safetensors", "data.json", "metrics.json", "history.json", "report.html",
            "plots"} <= files
    m = json.loads((tiny_model / "metrics.json").read_text())
    assert m["n"] == m["data"]["n"]["test"] > 0
    assert 0 <= m["classifier"]["accuracy"] <= 1
    assert len(m["mass"]["two_stage"]["per_class"]) == 6 and len(m["loads"]["model"]["cells"]) == 4
    for k in ("model", "single_stage_bpnn", "bpnn_measured_state", "physics_measured_state"):
        L = m["loads"][k]
        assert L["max_error"] >= L["min_error"] and L["cauchy"]["gamma"] is None or L["cauchy"]["gamma"] > 0
    assert {r["stage"] for r in m["stages"]} >= {"classifier", "mass regressors", "CoG regressors",
                                                   "BPNN (measured state)"}
    assert m["ms_per_prediction"]["model"] > 0 and len(m["learning_curve"]) == 1
    h = json.loads((tiny_model / "history.json").read_text())
    assert len(h["classifier"]["train_loss"]) == 1 and len(h["mass"]) == 6
    report = (tiny_model / "report.html").read_text()
    for png in (tiny_model / "plots").glob("*.png"):
        assert f"plots/{png.name}" in report and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((tiny_model / "data.json").read_text())
    assert data["fingerprint"]["all"] == m["data"]["fingerprint"]
    assert not set(data["cycles"]["train"]) & set(data["cycles"]["test"])
    sw = json.loads((tiny_model / "config.json").read_text())["software"]
    assert sw["version"] == SOFTWARE_VERSION and sw["torch"] == torch.__version__ and sw["python"]
    assert sw["commit"] is None or re.fullmatch(r"[0-9a-f]{40}", sw["commit"])
    meta = safe_open(str(tiny_model / "weights.safetensors"), "pt").metadata()
    assert (meta["software_version"], meta["torch"]) == (SOFTWARE_VERSION, torch.__version__)
    # A handful of test cycles: every metric is there, marked as not meaningful.
    assert m["n"] < MIN_MEANINGFUL_N and m["sample"] == {
        "n": m["n"], "minimum": MIN_MEANINGFUL_N, "meaningful": False,
        "warning": f"{m['n']} test cycles, fewer than {MIN_MEANINGFUL_N}: these metrics are not meaningful"}
    assert f"Warning: {m['sample']['warning']}" in report


def test_weights_reload_bit_identically_without_pickle(tiny_model, tiny_run, cache_dir):
    from models.data import load_runs
    from models.preprocess import state_images

    raw = load_file(str(tiny_model / "weights.safetensors"))
    model = load_model(tiny_model)
    state = model.state_dict()
    assert set(raw) == set(state)
    assert all(torch.equal(raw[k], state[k]) for k in raw)
    rs = load_runs([tiny_run])
    x = torch.from_numpy(state_images(rs.samples, rs.box, model.config.pre, cache_dir))
    a, b = model.estimate_state(x), load_model(tiny_model).estimate_state(x)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    with open(tiny_model / "weights.safetensors", "rb") as f:
        assert not f.read(64).startswith(b"\x80")  # a pickle would start with its protocol opcode


def test_model_dir_of_another_architecture_is_refused(tiny_model, tmp_path, tiny_run, capsys):
    other = tmp_path / "other"
    other.mkdir()
    for p in ("weights.safetensors", "data.json", "metrics.json"):
        (other / p).write_bytes((tiny_model / p).read_bytes())
    cfg = json.loads((tiny_model / "config.json").read_text())
    cfg["architecture"] = "vgg19"
    cfg["cnn"] = {"scale": 1 / 32}
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelDirError, match="vgg19"):
        load_model(other)
    assert evaluate_main(["--model", str(other), str(tiny_run), "--quiet"]) == 2
    assert "vgg19" in capsys.readouterr().err
    cfg["architecture"] = "resnet50"
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelDirError, match="resnet50"):
        load_model(other)
    with pytest.raises(ModelDirError, match="not a model directory"):
        load_model(tmp_path)
    rc = train_main([str(tiny_run), "--out", str(tmp_path), "--name", "m2", "--from", str(tiny_model), "--arch",
                     "vgg19", *TINY_TRAIN])
    assert rc == 2 and "cannot warm-start" in capsys.readouterr().err


def test_train_refuses_runs_it_cannot_use(tiny_run, tmp_path, capsys):
    run = copy_run(tiny_run, tmp_path)
    layout = RunLayout(run)
    m = layout.read_manifest()
    m["format_version"] = 99
    layout.manifest.write_text(json.dumps(m))
    assert train_main([str(run), "--out", str(tmp_path), "--name", "m", *TINY_TRAIN]) == 2
    assert "format version 99" in capsys.readouterr().err
    m["format_version"] = FORMAT_VERSION
    layout.manifest.write_text(json.dumps(m))
    for d in layout.committed_cycle_dirs():
        r = layout.read_cycle(d)
        r["valid"] = False
        (d / "cycle.json").write_text(json.dumps(r))
    assert train_main([str(run), "--out", str(tmp_path), "--name", "m", *TINY_TRAIN]) == 2
    assert "no valid cycles" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_retraining_warm_starts_keeps_the_test_cycles_and_extends_the_learning_curve(tiny_model, tiny_run,
                                                                                     cache_dir, tmp_path, capsys):
    out = tmp_path / "m2"
    assert train_main([str(tiny_run), "--out", str(tmp_path), "--name", "m2", "--from", str(tiny_model), "--cache",
                       str(cache_dir), *TINY_TRAIN]) == 0
    said = capsys.readouterr()
    assert said.out == f"{out}\n"  # the model's path alone on stdout, --quiet or not
    assert f"train: note: warm start from {tiny_model} (named by --from)" in said.err
    old = json.loads((tiny_model / "data.json").read_text())
    new = json.loads((out / "data.json").read_text())
    assert new["cycles"]["test"] == old["cycles"]["test"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["retrain"]["from"] == str(tiny_model) and isinstance(m["retrain"]["helped"], bool)
    assert m["retrain"]["same_test_cycles"] == len(old["cycles"]["test"])
    assert [r["round"] for r in m["learning_curve"]] == [1, 2] and m["learning_curve"][1]["warm_start"]
    assert "did not help" in (out / "report.html").read_text() or "helped" in (out / "report.html").read_text()


def test_a_warm_start_is_asked_for_and_said_and_out_is_the_folder_models_are_created_in(tiny_model, tiny_run,
                                                                                        cache_dir, tmp_path, capsys):
    home = tmp_path / "home"
    first = Path(shutil.copytree(tiny_model, home / "a"))
    assert train_main([str(tiny_run), "--out", str(home), "--cache", str(cache_dir), *TINY_TRAIN]) == 0
    said = capsys.readouterr()
    (second,) = [p for p in home.iterdir() if p != first]  # model-<UTC time>, from scratch: no --from
    assert said.out == f"{second}\n" and second.name.startswith("model-") and "warm start" not in said.err
    assert "retrain" not in json.loads((second / "metrics.json").read_text())
    assert train_main([str(tiny_run), "--out", str(home), "--name", "c", "--from", "latest", "--cache",
                       str(cache_dir), *TINY_TRAIN]) == 0
    said = capsys.readouterr()
    assert said.out == f"{home / 'c'}\n"
    assert f"warm start from {second} (--from latest: the newest model under {home})" in said.err
    assert json.loads((home / "c" / "metrics.json").read_text())["retrain"]["from"] == str(second)
    # A model directory as --out (what --out meant before) and contradictory or impossible asks exit 2.
    for args, words in ((["--out", str(first)], "is a model directory; --out is the folder models are created in"),
                        (["--out", str(home), "--from", str(first), "--fresh"], "--fresh and --from"),
                        (["--out", str(tmp_path / "none"), "--from", "latest"], "no model directory under"),
                        (["--out", str(home), "--name", "a/b"], "a folder name, without '/'")):
        assert train_main([str(tiny_run), *args, *TINY_TRAIN]) == 2
        assert words in capsys.readouterr().err


def test_evaluate_counts_only_cycles_the_model_never_trained_on(tiny_model, tiny_run, cache_dir, capsys):
    assert evaluate_main(["--model", str(tiny_model), str(tiny_run), "--json", "--cache", str(cache_dir)]) == 0
    out = json.loads(capsys.readouterr().out)
    data = json.loads((tiny_model / "data.json").read_text())
    assert out["data"]["n"] == len(data["cycles"]["test"])
    assert out["data"]["left_out_seen_in_training"] == len(data["cycles"]["train"]) + len(data["cycles"]["val"])
    assert out["loads"]["model"]["n"] == out["data"]["n"]
    assert not out["sample"]["meaningful"] and out["sample"]["n"] == out["data"]["n"]
    assert out["model"] == {"dir": str(tiny_model),
                            "software": json.loads((tiny_model / "config.json").read_text())["software"],
                            "look_training": {"approach": "none", "normalise": "none", "augment": None},
                            "equalise": False}
    assert evaluate_main(["--model", str(tiny_model), str(tiny_run), "--quiet", "--cache", str(cache_dir)]) == 0
    said = capsys.readouterr()
    assert f"evaluate: warning: {out['sample']['warning']}" in said.err
    assert f"classifier accuracy {out['classifier']['accuracy']:.4g} ({out['data']['n']} test cycles: not " \
           "meaningful)" in " ".join(said.out.split())
    assert f"pspd-lab {SOFTWARE_VERSION}" in said.out


def test_predict_gives_four_loads_total_and_cog(tiny_model, tiny_run, capsys):
    layout = RunLayout(tiny_run)
    r = next(r for r in layout.iter_records() if r["dump_index"] == 2)
    assert predict_main(["--model", str(tiny_model), "--cycle", str(tiny_run), r["cycle_id"], "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    after = out["after"]
    assert len(after["loads_kg"]) == 4 and after["total_kg"] == pytest.approx(sum(after["loads_kg"]))
    assert out["what_happened"]["loads_kg"] == r["loads_after_kg"]
    assert out["after_physics"]["total_kg"] == pytest.approx(r["box_mass_after_kg"], abs=1e-6)
    d = layout.cycle_dir(r["cycle_id"])
    views = sorted(im["view"] for im in r["images"] if im["phase"] == "after")
    assert len(views) == 3
    images = [a for v in views for a in ("--image", f"{v}={d / f'after_{v}.png'}")]
    args = ["--model", str(tiny_model), *images, "--bucket", "0.4", "--at", "0.2", "0.1", "--json"]
    assert predict_main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["dump"] == {"bucket_mass_kg": 0.4, "xy_m": [0.2, 0.1]} and "after_physics" not in out
    assert predict_main(args[:4] + ["--bucket", "0.4", "--at", "0.2", "0.1"]) == 2
    assert "views" in capsys.readouterr().err


def test_same_seed_same_model(tiny_run, cache_dir, tmp_path):
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        assert train_main([str(tiny_run), "--out", str(tmp_path), "--name", out.name, "--cache", str(cache_dir),
                           *TINY_TRAIN]) == 0
    a, b = (load_file(str(o / "weights.safetensors")) for o in outs)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((outs[0] / "data.json").read_text()) == json.loads((outs[1] / "data.json").read_text())


def test_softmax_classifier_trains_and_older_model_dirs_load_as_softmax(tiny_run, cache_dir, tmp_path):
    out = tmp_path / "softmax"
    assert train_main([str(tiny_run), "--out", str(tmp_path), "--name", "softmax", "--cache", str(cache_dir),
                       "--classifier", "softmax", *TINY_TRAIN]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["classifier"]["kind"] == "softmax"
    assert not any(k.startswith("classifier.reg.") for k in load_file(str(out / "weights.safetensors")))
    del cfg["classifier"]  # as written before the classifier kind was an option
    (out / "config.json").write_text(json.dumps(cfg))
    model = load_model(out)
    assert model.config.classifier["kind"] == "softmax"
    h = json.loads((out / "history.json").read_text())
    assert "sigma_kg" not in h["classifier"]


def test_default_classifier_regresses_the_mass_and_keeps_its_validation_rmse(tiny_model):
    model = load_model(tiny_model)
    assert model.config.classifier["kind"] == "mass_bins"
    h = json.loads((tiny_model / "history.json").read_text())
    assert h["classifier"]["sigma_kg"] == pytest.approx(float(model.classifier.sigma)) and h["classifier"]["sigma_kg"] > 0


def test_a_warm_start_starts_each_mass_regressor_from_the_better_of_the_last_round_and_the_new_classifier(
        tiny_model, tiny_run, cache_dir, tmp_path):
    """The last round's regressors made 50 kg worse: every class with validation states must start from the copy of
    the classifier just retrained (a warm start used to keep the old regressor, so new data never reached them)."""
    from safetensors.torch import save_file

    old = tmp_path / "old"
    shutil.copytree(tiny_model, old)
    w = load_file(str(old / "weights.safetensors"))
    for k in [k for k in w if k.startswith("mass.") and k.endswith(".out_mean")]:
        w[k] = w[k] + 50.0
    save_file(w, str(old / "weights.safetensors"))
    assert train_main([str(tiny_run), "--out", str(tmp_path), "--name", "m2", "--from", str(old), "--cache",
                       str(cache_dir), *TINY_TRAIN]) == 0
    h = json.loads((tmp_path / "m2" / "history.json").read_text())["mass"]
    with_val = [c for c, x in enumerate(h) if x.get("start_val_metric") is not None]
    assert with_val, "the tiny run gave no class validation states"
    assert all(h[c]["start"] == "classifier" and h[c]["start_val_metric"] < 10 for c in with_val)
    new = load_model(tmp_path / "m2").state_dict()
    assert all(float(new[f"mass.{c}.out_mean"]) < float(w[f"mass.{c}.out_mean"]) - 40 for c in with_val)


def test_a_warm_start_trains_at_its_fraction_of_the_learning_rates(tiny_model, tiny_run, cache_dir, tmp_path):
    """`ModelConfig.warm_lr_scale`: a fresh train's stages start from the config's rates, a warm start's from that
    fraction of them (at the full rate the first warm epoch damaged a converged classifier: docs/campaign.md)."""
    cfg = json.loads((tiny_model / "config.json").read_text())
    assert cfg["warm_lr_scale"] == 0.25
    fresh = json.loads((tiny_model / "history.json").read_text())
    assert fresh["classifier"]["lr"] == pytest.approx(cfg["lr"])
    assert fresh["bpnn"]["lr"] == pytest.approx(cfg["bpnn_lr"])
    assert train_main([str(tiny_run), "--out", str(tmp_path), "--name", "warm", "--from", str(tiny_model), "--cache",
                       str(cache_dir), *TINY_TRAIN]) == 0
    warm = json.loads((tmp_path / "warm" / "history.json").read_text())
    assert warm["classifier"]["lr"] == pytest.approx(0.25 * cfg["lr"])
    assert warm["bpnn"]["lr"] == pytest.approx(0.25 * cfg["bpnn_lr"])
    assert warm["single_stage"]["lr"] == pytest.approx(0.25 * cfg["lr"])
    # the mass regressors fine-tune at a quarter of the rate on top (they start from a whole trained network)
    assert [h["lr"] for h in warm["mass"]] == pytest.approx([0.25 * h["lr"] for h in fresh["mass"]])
    assert fresh["mass"][0]["lr"] == pytest.approx(0.25 * cfg["lr"])


def test_a_bad_warm_learning_rate_scale_is_refused_naming_the_key(tiny_model, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(tiny_model, bad)
    cfg = json.loads((bad / "config.json").read_text())
    for value in (0, -1, "fast", True):
        (bad / "config.json").write_text(json.dumps({**cfg, "warm_lr_scale": value}))
        with pytest.raises(ModelDirError, match="warm_lr_scale"):
            load_model(bad)
