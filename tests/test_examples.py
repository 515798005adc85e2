"""The numbered examples run as a user runs them (`python examples/NN_....py`), each checked for what it says it
produces, not only its exit code.

04 → 05 → 06 chain on the session's tiny run (tests/conftest.py: audit it, train on it, predict one of its test
cycles) and run in the foreground; 01–03 need nothing from the others and run meanwhile, one after another, in a
background thread, so the two chains share the two cores; their tests come last and collect the results. The slow
test runs 04 → 05 → 06 with no arguments but the output folder, as a newcomer would: 04 then collects its own run.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
PNG = b"\x89PNG\r\n\x1a\n"


def _example(name: str, *args, env: dict | None = None, timeout: float = 240) -> subprocess.CompletedProcess:
    (script,) = EXAMPLES.glob(f"{name}_*.py")
    r = subprocess.run([sys.executable, str(script), *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=ROOT)
    assert r.returncode == 0, f"{script.name} exited {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


def _last(out: str, prefix: str) -> Path:
    return Path([line for line in out.splitlines() if line.startswith(prefix)][-1][len(prefix):])


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict:
    """The preprocessed-image cache of `train` and `predict` in a temporary folder, not the user's."""
    return dict(os.environ, PSPD_CACHE_DIR=str(tmp_path_factory.mktemp("examples-cache")))


@pytest.fixture(scope="module")
def background(tmp_path_factory, env):
    """01, 02 and 03, one after another in a thread; each test waits for its own."""
    out = tmp_path_factory.mktemp("examples-bg")
    pool = ThreadPoolExecutor(max_workers=1)
    futures = {"01": pool.submit(_example, "01", "--out", out / "01", env=env),
               "02": pool.submit(_example, "02", env=env),
               "03": pool.submit(_example, "03", env=env)}
    yield futures, out
    pool.shutdown(wait=True)


@pytest.fixture(scope="module")
def audited(background, tiny_run, tmp_path_factory, env) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("examples-04")
    return _example("04", tiny_run, "--out", out, env=env), out


@pytest.fixture(scope="module")
def model_dir(audited, tiny_run, tmp_path_factory, env) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("examples-05") / "tiny"
    return _example("05", tiny_run, "--out", out, env=env), out


def test_04_audits_the_run_clean_and_names_the_damaged_photograph(audited, tiny_run):
    r, out = audited
    assert f"audit of {tiny_run.name}: exit 0" in r.stdout
    m = re.search(r"audit of the damaged copy: exit 1, (\d+) defect", r.stdout)
    assert m and int(m.group(1)) >= 1 and "[cycles.content]" in r.stdout
    assert _last(r.stdout, "run: ") == tiny_run
    assert not any(out.iterdir())  # the damaged copy is gone; the run itself was only read


def test_05_writes_a_model_directory_trained_on_the_run(model_dir, tiny_run):
    r, out = model_dir
    assert _last(r.stdout, "model: ") == out
    assert {"config.json", "weights.safetensors", "data.json", "metrics.json", "history.json",
            "report.html"} <= {p.name for p in out.iterdir()}
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["data"]["run_ids"] == [tiny_run.name] and metrics["data"]["n"]["test"] > 0
    assert json.loads((out / "config.json").read_text())["preprocess"]["height"] == 16  # the smallest options


def test_06_predicts_four_loads_and_shows_what_happened(model_dir, tiny_run, env):
    _, model = model_dir
    r = _example("06", model, tiny_run, env=env)
    test_cycles = json.loads((model / "data.json").read_text())["cycles"]["test"]
    cycle = re.search(r"^cycle (\w+), state before its dump", r.stdout, re.M).group(1)
    assert f"{tiny_run.name}/{cycle}" in test_cycles
    for name in ("predicted", "physics on the measured loads", "what happened"):
        line = re.search(rf"{name}: m1\.\.m4 (.*) total ([\d.]+) kg", r.stdout)
        assert line, name
        loads = [float(v) for v in line.group(1).split()]
        assert len(loads) == 4 and abs(sum(loads) - float(line.group(2))) < 2e-3


def _wait(background, name: str) -> subprocess.CompletedProcess:
    futures, _ = background
    f: Future = futures[name]
    return f.result(timeout=300)


def test_01_runs_one_valid_cycle_and_saves_its_photographs(background):
    r = _wait(background, "01")
    _, out = background
    assert "worker ended: complete" in r.stdout
    assert "states: tare → dig → move → hold → dump → photograph → record" in r.stdout
    pngs = sorted((out / "01").glob("*.png"))
    assert len(pngs) == 6 and all(p.read_bytes().startswith(PNG) for p in pngs)  # before/after, three views
    record = json.loads((out / "01" / "record.json").read_text())
    assert record["valid"] and len(record["loads_after_kg"]) == 4 and record["position_id"] == 1


def test_02_dry_run_checks_every_pose_and_refuses_an_impossible_plan(background):
    r = _wait(background, "02")
    assert "all poses OK" in r.stdout and "0.300, 0.188" in r.stdout  # the plan's ninth point, checked
    assert "positions.cycles_per_position: Input should be greater than or equal to 1" in r.stdout
    assert "refused before anything moved: positions.count = 12" in r.stdout


def test_03_the_kst_client_moves_the_emulated_arm(background):
    r = _wait(background, "03")
    m = re.search(r"joint 7: (-?[\d.]+) -> (-?[\d.]+) rad", r.stdout)
    assert m and abs(float(m.group(2)) - float(m.group(1)) - 0.1) < 1e-3
    assert "emulator exited with 0" in r.stdout


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_04_to_06_with_their_defaults_collect_train_and_predict(tmp_path, env):
    runs = tmp_path / "runs"
    r4 = _example("04", "--out", runs, env=env, timeout=400)
    run = _last(r4.stdout, "run: ")
    assert run.parent == runs and (run / "manifest.json").is_file()
    r5 = _example("05", run, "--out", tmp_path / "model", env=env)
    assert (tmp_path / "model" / "weights.safetensors").is_file() and "model: " in r5.stdout
    r6 = _example("06", tmp_path / "model", run, env=env)
    assert "what happened: m1..m4" in r6.stdout
