import numpy as np

from orchestrator.processing import cog_xy, find_stable, realised_positions


def _trace(rng, n=3000, level=(0.5, 0.6, 0.7, 0.8)):
    t = np.arange(n) / 1000.0
    kg = np.tile(level, (n, 1)) + rng.normal(0, 0.0004, (n, 4))
    return t, kg


def test_stable_window_ignores_the_transient_and_returns_the_plateau():
    rng = np.random.default_rng(1)
    t, kg = _trace(rng)
    kg[:1200] += np.linspace(0.5, 0.0, 1200)[:, None] * np.sin(np.arange(1200) / 8.0)[:, None]  # ringing
    r = find_stable(t, kg, window_s=0.3, band_kg=0.004, rate_hz=1000, cutoff_hz=5)
    assert r is not None and r.t_start >= 1.2
    np.testing.assert_allclose(r.cells_kg, [0.5, 0.6, 0.7, 0.8], atol=2e-4)
    zero = np.array([0.5, 0.6, 0.7, 0.8])
    tared = find_stable(t, kg, window_s=0.3, band_kg=0.004, rate_hz=1000, cutoff_hz=5, zero=zero)
    assert abs(tared.total_kg) < 5e-4


def test_no_stable_window_in_a_ramp():
    t = np.arange(2000) / 1000.0
    kg = np.tile(t[:, None] * 0.1, (1, 4))
    assert find_stable(t, kg, window_s=0.3, band_kg=0.004, rate_hz=1000, cutoff_hz=5) is None


def test_cog_matches_the_paper_formula():
    # 1 kg at (0.3, 0.05) on a 0.4 x 0.25 plate: static reactions by the lever rule.
    L, W, x, y = 0.4, 0.25, 0.3, 0.05
    m = np.array([(1 - x / L) * (1 - y / W), (x / L) * (1 - y / W), (x / L) * (y / W), (1 - x / L) * (y / W)])
    np.testing.assert_allclose(cog_xy(m, L, W), [x, y])
    assert cog_xy(np.zeros(4), L, W) is None


def test_realised_positions_use_valid_first_dumps_only():
    recs = [{"position_id": 1, "dump_index": 1, "valid": True, "cog_after_m": [0.1, 0.1]},
            {"position_id": 1, "dump_index": 1, "valid": True, "cog_after_m": [0.12, 0.08]},
            {"position_id": 1, "dump_index": 2, "valid": True, "cog_after_m": [0.3, 0.2]},
            {"position_id": 1, "dump_index": 1, "valid": False, "cog_after_m": [0.4, 0.2]}]
    out = realised_positions(recs)
    np.testing.assert_allclose(out[1]["xy_m"], [0.11, 0.09])
    assert out[1]["n"] == 2
