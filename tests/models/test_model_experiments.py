"""benchmarks/model_experiments.py at its toy size on the suite's tiny run: the report's experiments still run on
the model package as it is (every row: --run-slow)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "model_experiments.py"


def _smoke(run: Path, cache: Path, out: Path, *names: str) -> dict[str, dict]:
    r = subprocess.run([sys.executable, str(SCRIPT), str(run), "--smoke", "--experiment", *names, "--out", str(out),
                        "--cache", str(cache)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    results = {n: json.loads((out / f"{n}.json").read_text()) for n in names}
    for n, res in results.items():
        assert res["smoke"] and res["results"] and f"| {res['row']} |" in r.stdout
        for line in res["results"]:
            assert line["n_train"] > 0 and line["val_rmse_kg"] >= 0
            assert len(res["test_predictions_kg"][line["label"]]) == line["n_test"] == len(res["test_keys"])
    return results


def test_a_network_row_and_a_ridge_row_run_and_write_their_figures(tiny_run, cache_dir, tmp_path):
    res = _smoke(tiny_run, cache_dir, tmp_path, "train_classifier", "ridge_pixels")
    assert res["train_classifier"]["results"][0]["s_per_epoch"] > 0
    assert res["ridge_pixels"]["results"][0]["lambda"] == 10.0


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_every_row_runs_at_the_toy_size(tiny_run, cache_dir, tmp_path):
    sys.path.insert(0, str(SCRIPT.parent))
    from model_experiments import EXPERIMENTS

    _smoke(tiny_run, cache_dir, tmp_path, *EXPERIMENTS)
