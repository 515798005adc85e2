"""The stored load samples (format 2): what the encoder keeps and that the reader gives back what was measured."""

import io

import numpy as np
import pytest

from drivers.loadlogger.sim import SimLoadLogger
from drivers.types import AdcCodes, Calibration, LoadSamples
from orchestrator.runformat.loads import decode, encode, gaps
from tests.drivers.loadlogger.fakes import FakeWorld


def _scan(seconds=(1.0, 0.7, 1.3), overrun_after: int | None = None):
    world = FakeWorld()
    logger = SimLoadLogger(world, seed=5)
    logger.connect()
    rate = logger.start_scan(1000.0)
    world.drop(0.45, 0.2, 0.1, at_s=0.5, impulse_ns=0.3)
    blocks = []
    for k, s in enumerate(seconds):
        world.advance(s)
        blocks.append(logger.read())
        if k == overrun_after:  # as the engine restarts an overrun scan: the samples in between are lost
            logger.stop_scan()
            world.advance(0.25)
            logger.start_scan(1000.0)
    return logger, rate, blocks


def _saved(z: dict) -> dict:
    buf = io.BytesIO()
    np.savez_compressed(buf, **z)
    with np.load(io.BytesIO(buf.getvalue())) as f:
        return {k: f[k] for k in f.files}


def test_codes_and_time_base_give_back_the_measured_samples_exactly():
    logger, rate, blocks = _scan()
    s = LoadSamples.concat(blocks)
    z = _saved(encode(blocks, rate, logger.calibration))
    assert "codes" in z and z["codes"].dtype == np.uint16 and not {"time_s", "volts", "kg"} & set(z)
    assert z["rate_hz"] == rate and len(z["segment_start"]) == 1
    d = decode(z)
    assert np.array_equal(d.volts, s.volts) and np.array_equal(d.kg, s.kg)
    assert np.array_equal(d.overload, s.overload)
    assert np.abs(d.time_s - s.time_s).max() < 1e-9
    assert gaps(z) == []


def test_an_overrun_restart_starts_a_new_segment_and_is_reported():
    logger, rate, blocks = _scan(overrun_after=0)
    s = LoadSamples.concat(blocks)
    z = _saved(encode(blocks, rate, logger.calibration))
    assert z["segment_start"].tolist() == [0, len(blocks[0])]
    (gap,) = gaps(z)
    assert gap["index"] == len(blocks[0]) and gap["missing_periods"] == pytest.approx(250, abs=1)
    assert np.abs(decode(z).time_s - s.time_s).max() < 1e-9


def test_a_logger_without_codes_keeps_its_volts_and_times_as_given():
    """uldaq gives calibrated volts and the CAN amplifier timestamps: nothing is invented for them."""
    t = np.cumsum(np.random.default_rng(1).uniform(0.0009, 0.0011, 500))
    volts = np.random.default_rng(2).normal(1.0, 0.01, (500, 4))
    cal = Calibration((0.1,) * 4, (0.8,) * 4)
    block = LoadSamples(t, volts, cal.to_kg(volts), np.zeros((500, 4), dtype=bool))
    z = _saved(encode([block], 1000.0, cal))
    assert "codes" not in z and z["volts"].dtype == np.float32 and np.array_equal(z["time_s"], t)
    d = decode(z)
    assert np.allclose(d.volts, volts, rtol=1e-7) and np.allclose(d.kg, block.kg, rtol=1e-6, atol=1e-7)


def test_codes_that_do_not_give_the_volts_are_not_trusted():
    logger, rate, blocks = _scan(seconds=(0.5,))
    b = blocks[0]
    wrong = LoadSamples(b.time_s, b.volts + 1e-6, b.kg, b.overload, b.adc)
    z = encode([wrong], rate, logger.calibration)
    assert "codes" not in z and np.allclose(decode(z).volts, wrong.volts, rtol=1e-7)


def test_a_calibration_other_than_the_one_behind_kg_keeps_kg():
    logger, rate, blocks = _scan(seconds=(0.5,))
    z = encode(blocks, rate, Calibration((0.0,) * 4, (1.0,) * 4))
    assert "codes" in z and "kg" in z and np.allclose(decode(z).kg, blocks[0].kg, rtol=1e-6)


def test_format_1_arrays_read_as_they_are():
    t = np.arange(10) / 1000.0
    kg = np.ones((10, 4), dtype=np.float32)
    d = decode({"time_s": t, "volts": kg * 2, "kg": kg, "overload": np.zeros((10, 4), dtype=bool)})
    assert d.time_s is t and d.kg is kg and float(d.volts[0, 0]) == 2.0


def test_inconsistent_format_2_arrays_are_refused():
    logger, rate, blocks = _scan(seconds=(0.5,))
    z = encode(blocks, rate, logger.calibration)
    with pytest.raises(ValueError):
        decode(dict(z, overload=z["overload"][:-1]))
    with pytest.raises(ValueError):
        decode(dict(z, segment_start=np.array([3])))
    with pytest.raises(KeyError):
        decode({k: v for k, v in z.items() if k != "code_zero"})


def test_concat_keeps_codes_only_when_every_block_has_them_on_one_scale():
    t = np.arange(3.0)
    v = np.zeros((3, 4))
    codes = np.full((3, 4), 32768, dtype=np.uint16)
    a = LoadSamples(t, v, v, np.zeros((3, 4), bool), AdcCodes(codes, (32768.0,) * 4, (1e-4,) * 4))
    b = LoadSamples(t + 3, v, v, np.zeros((3, 4), bool), AdcCodes(codes, (32768.0,) * 4, (2e-4,) * 4))
    assert LoadSamples.concat([a, a]).adc.codes.shape == (6, 4)
    assert LoadSamples.concat([a, b]).adc is None
    assert LoadSamples.concat([a, LoadSamples(t, v, v, np.zeros((3, 4), bool))]).adc is None


def test_the_engines_npz_bytes_are_written_and_hashed_as_they_are(tmp_path):
    """The worker compresses; the writer must store exactly those bytes, and their hash."""
    import hashlib

    from orchestrator.runformat.layout import RunLayout
    from orchestrator.runformat.loads import from_npz, read_cycle_loads, to_npz

    logger, rate, blocks = _scan()
    z = encode(blocks, rate, logger.calibration)
    data = to_npz(z)
    assert all(np.array_equal(v, z[k]) for k, v in from_npz(data).items()) and set(from_npz(data)) == set(z)
    lay = RunLayout(tmp_path)
    lay.cycles.mkdir()
    done = lay.commit_cycle({"cycle_id": "c000000000001"}, {}, data)
    assert (done.path / "loads.npz").read_bytes() == data
    assert done.files["loads.npz"] == hashlib.sha256(data).hexdigest()
    assert np.array_equal(read_cycle_loads(tmp_path, "c000000000001").kg, LoadSamples.concat(blocks).kg)


def test_the_can_amplifiers_digits_are_stored_as_codes():
    """The CAN amplifier's whole digits (signal = digits × digit_kg) are its codes: stored as integers, exact."""
    from drivers.loadlogger.can import CanLoadLogger
    from drivers.loadlogger.can_sim import SimCanAmplifier

    amp = SimCanAmplifier(channel="pspd-test-loads-can", node_id=0x22, loads_kg=(0.3, 0.5, 0.7, 0.9),
                          heartbeat_s=0.02)
    amp.start()
    lg = CanLoadLogger(interface="virtual", channel="pspd-test-loads-can", node_id=0x22)
    try:
        lg.connect(timeout_s=5.0)
        rate = lg.start_scan(200.0)
        blocks, got = [], 0
        while got < 60:
            blocks.append(lg.read(timeout_s=10.0))
            got += len(blocks[-1])
        lg.stop_scan()
    finally:
        lg.disconnect()
        amp.close()
    s = LoadSamples.concat(blocks)
    z = _saved(encode(blocks, rate, lg.calibration))
    assert "codes" in z and z["codes"].dtype.kind in "iu" and "kg" not in z
    d = decode(z)
    assert np.array_equal(d.volts, s.volts) and np.array_equal(d.kg, s.kg)
    assert np.abs(d.time_s - s.time_s).max() < 1e-9
