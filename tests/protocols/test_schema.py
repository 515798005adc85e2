import pytest

from protocols.schema import Protocol, ProtocolError, load_protocol


def test_default_file_is_the_paper_protocol():
    p = load_protocol()
    assert p == Protocol()
    assert p.hold.duration_s == 0.5 and p.positions.count == 9 and p.positions.schedule == "per_fill"
    assert 6.0 <= p.fill.target_kg <= 7.0


def test_unknown_key_and_bad_value_are_named(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[positions]\ncount = 0\ncyles = 3\n[hold]\nduration_s = 0.2\n")
    with pytest.raises(ProtocolError) as e:
        load_protocol(f)
    msg = str(e.value)
    assert "positions.cyles: unknown key" in msg
    assert "positions.count" in msg and "hold.duration_s" in msg


def test_not_toml_and_missing_file(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("positions = [\n")
    with pytest.raises(ProtocolError, match="not valid TOML"):
        load_protocol(f)
    with pytest.raises(ProtocolError, match="cannot read"):
        load_protocol(tmp_path / "nope.toml")


def test_overrides_are_validated():
    p = Protocol().with_overrides(positions=2, cycles=5)
    assert p.positions.count == 2 and p.positions.cycles_per_position == 5
    with pytest.raises(ValueError):
        Protocol().with_overrides(cycles=0)


def test_fill_limits_must_be_ordered(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[fill]\ntarget_kg = 7.0\nmax_kg = 6.0\n")
    with pytest.raises(ProtocolError, match="fill"):
        load_protocol(f)
