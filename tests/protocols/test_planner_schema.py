"""The `[planner]` section (closed-loop collection): off by default and then absent from the dumped protocol, every
key validated with an error that names it."""

import json

import pytest

from protocols.schema import Protocol, ProtocolError, load_protocol


def _load(tmp_path, text: str) -> Protocol:
    f = tmp_path / "p.toml"
    f.write_text(text)
    return load_protocol(f)


def test_off_by_default_and_absent_from_the_dump():
    p = load_protocol()
    assert p.planner is None
    assert "planner" not in p.model_dump() and "planner" not in json.dumps(p.model_dump(mode="json"))


def test_a_lever_planner_round_trips(tmp_path):
    p = _load(tmp_path, '[planner]\npolicy = "lever"\nbucket_kg = 0.5\n')
    assert p.planner.policy == "lever" and p.planner.bucket_kg == 0.5 and p.planner.model is None
    dumped = p.model_dump(mode="json")
    assert dumped["planner"]["policy"] == "lever"
    assert Protocol.model_validate(dumped) == p
    assert p.with_overrides(cycles=3).planner == p.planner


@pytest.mark.parametrize("text, key, says", [
    ('[planner]\npolicy = "greedy"\n', "planner.policy", "model"),
    ('[planner]\npolicy = "lever"\npolcy = 1\n', "planner.polcy", "unknown key"),
    ('[planner]\npolicy = "lever"\nbucket_kg = 0\n', "planner.bucket_kg", "greater than 0"),
    ('[planner]\npolicy = "model"\n', "planner.model", "needs the model directory"),
    ('[planner]\nbucket_kg = 0.4\n', "planner.policy", "Field required"),
])
def test_bad_planner_keys_are_named(tmp_path, text, key, says):
    with pytest.raises(ProtocolError) as e:
        _load(tmp_path, text)
    assert key in str(e.value) and says in str(e.value)


def test_the_model_must_be_a_model_directory(tmp_path):
    with pytest.raises(ProtocolError) as e:
        _load(tmp_path, f'[planner]\npolicy = "model"\nmodel = "{tmp_path}"\n')
    assert "planner.model" in str(e.value) and "not a model directory" in str(e.value)
    m = tmp_path / "m"
    m.mkdir()
    (m / "config.json").write_text("{}")
    p = _load(tmp_path, f'[planner]\npolicy = "model"\nmodel = "{m}"\n')
    assert p.planner.model == str(m.resolve())  # absolute: a resume from elsewhere finds it
    with pytest.raises(ProtocolError) as e:
        _load(tmp_path, f'[planner]\npolicy = "random"\nmodel = "{m}"\n')
    assert "planner.model" in str(e.value) and "only with policy = 'model'" in str(e.value)


def test_the_state_key_defaults_to_images_and_is_then_left_out_of_the_dump(tmp_path):
    m = tmp_path / "m"
    m.mkdir()
    (m / "config.json").write_text("{}")
    p = _load(tmp_path, f'[planner]\npolicy = "model"\nmodel = "{m}"\n')
    assert p.planner.state == "images" and p.planner.state_calibration is None
    # an images-state run records its protocol as closed-loop runs did before the key existed
    assert set(p.model_dump()["planner"]) == {"policy", "model", "bucket_kg", "distance_weight", "balance_weight"}
    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    p = _load(tmp_path, f'[planner]\npolicy = "model"\nmodel = "{m}"\nstate = "fused"\nstate_calibration = '
                        f'"{cal}"\n')
    dumped = p.model_dump(mode="json")["planner"]
    assert dumped["state"] == "fused" and dumped["state_calibration"] == str(cal.resolve())
    assert Protocol.model_validate(p.model_dump(mode="json")) == p


@pytest.mark.parametrize("extra, key, says", [
    ('state = "kalman"\n', "planner.state", "'images' or 'fused'"),
    ('state = "fused"\n', "planner.state_calibration", "needs the filter's calibration"),
    ('state_calibration = "c.json"\n', "planner.state_calibration", "only with state = 'fused'"),
    ('state = "fused"\nstate_calibration = "nowhere.json"\n', "planner.state_calibration", "is not a file"),
])
def test_bad_state_keys_are_named(tmp_path, extra, key, says):
    m = tmp_path / "m"
    m.mkdir()
    (m / "config.json").write_text("{}")
    with pytest.raises(ProtocolError) as e:
        _load(tmp_path, f'[planner]\npolicy = "model"\nmodel = "{m}"\n' + extra)
    assert key in str(e.value) and says in str(e.value), str(e.value)


def test_only_the_model_policy_has_a_state_to_fuse(tmp_path):
    with pytest.raises(ProtocolError) as e:
        _load(tmp_path, '[planner]\npolicy = "lever"\nstate = "fused"\n')
    assert "planner.state" in str(e.value) and "only the model policy" in str(e.value)
