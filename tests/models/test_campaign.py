"""`campaign`: its config is validated as a protocol is, its stop rule, the fixed test fills `train --test-fills`
keeps, and a whole tiny campaign (1 position, 6 cycles then rounds of 2, the smallest networks) stopped three ways
(SIGKILL of its process group mid-collection, a SIGINT mid-training, SIGKILL of the campaign alone mid-collection)
and resumed each time, to its stop on the same test fills.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from models.campaign import CURVE_COLUMNS, campaign_main, judge, round_line, stop_reason
from models.campaign_config import CampaignConfigError, parse_config, validate_config
from models.data import Sample
from models.errors import ModelError
from models.train import split_with_test_fills

# Fills of about 0.6 kg (two dumps), so 6 cycles are 3 fills: one for the test set, one for validation, one to train.
PROTOCOL = """name = "campaign-test"
[fill]
target_kg = 0.6
max_kg = 2.0
[stability]
timeout_s = 3.0
"""


def tiny_config(tmp: Path, **stop) -> str:
    (tmp / "proto.toml").write_text(PROTOCOL)
    stop = {"min_improvement": 0, "patience": 10, "max_rounds": 2, **stop}
    return f"""name = "tiny"
[collect]
protocol = "{tmp / 'proto.toml'}"
positions = 1
initial_cycles = 6
round_cycles = 2
[train]
size = "16x16"
base = 1
epochs = 1
bpnn_epochs = 1
workers = 1
threads = 1
cache = "{tmp / 'cache'}"
[stop]
""" + "".join(f"{k} = {v}\n" for k, v in stop.items())


# --- the config -----------------------------------------------------------------------------------------------------
def test_config_defaults_are_the_papers_loop():
    c = validate_config({}, "x")
    assert (c.collect.positions, c.collect.initial_cycles, c.collect.round_cycles) == (9, 500, 100)
    assert (c.stop.metric, c.stop.patience, c.stop.max_rounds, c.stop.max_cycles) == ("loads_rmse_kg", 2, 20, None)


def test_config_errors_name_the_key(tmp_path, capsys):
    with pytest.raises(CampaignConfigError) as e:
        parse_config('[stop]\npatience = 0\nmax_hour = 3\n[train]\nsize = "8x8"\n', "c.toml")
    text = str(e.value)
    assert "c.toml: invalid campaign" in text
    assert "stop.patience" in text and "stop.max_hour: unknown key" in text
    with pytest.raises(CampaignConfigError, match="16x16"):
        parse_config('[train]\nsize = "8x8"\n', "c.toml")
    with pytest.raises(CampaignConfigError, match=r"train\.look_training.*known: none, augment"):
        parse_config('[train]\nlook_training = "augmnet"\n', "c.toml")
    robust = parse_config('[train]\nlook_training = "augment+neutral+inset+register"\n', "c.toml").train.args()
    assert robust[-2:] == ["--look-training", "augment+neutral+inset+register"]
    assert "--look-training" not in validate_config({}, "x").train.args()   # the default: train's own
    bad = tmp_path / "bad.toml"
    bad.write_text("[collect]\nround_cycles = -1\n")
    assert campaign_main([str(bad), "--out", str(tmp_path / "out")]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "collect.round_cycles" in out.err
    assert not (tmp_path / "out").exists()


def test_help_and_version(capsys):
    for flag in ("--help", "--version"):
        with pytest.raises(SystemExit) as e:
            campaign_main([flag])
        assert e.value.code == 0
    out = capsys.readouterr().out
    assert "Exit codes: 0 stopped by its stop rule" in out and "(default: runs/campaigns)" in out
    assert "campaign (pspd-lab)" in out
    assert campaign_main([]) == 2


# --- the stop rule --------------------------------------------------------------------------------------------------
def _rounds(values, **stop):
    cfg = validate_config({"stop": stop, "collect": {"positions": 2, "round_cycles": 10}}, "x")
    verdicts = []
    for v in values:
        verdicts.append(judge(verdicts, {"accuracy": v, "mass_rmse_kg": v, "loads_rmse_kg": v}, cfg.stop))
    return cfg, verdicts


def test_patience_counts_rounds_that_did_not_beat_the_best_by_min_improvement():
    cfg, v = _rounds([0.10, 0.09, 0.0895, 0.085, 0.0849, 0.0849], min_improvement=0.001, patience=2)
    assert [x["helped"] for x in v] == [None, True, False, True, False, False]
    assert [x["misses"] for x in v] == [0, 0, 1, 0, 1, 2]
    assert v[3]["best"] == 0.085 and v[3]["improvement"] == pytest.approx(0.005)
    assert [stop_reason(cfg, i, x, 0, 0) is None for i, x in enumerate(v)] == [True] * 5 + [False]
    assert stop_reason(cfg, 5, v[5], 0, 0)["rule"] == "no_improvement"
    _, acc = _rounds([0.90, 0.95, 0.94], metric="accuracy", min_improvement=0.01)
    assert [x["helped"] for x in acc] == [None, True, False]
    _, none = _rounds([0.1, None, 0.09])
    assert [x["helped"] for x in none] == [None, False, True]


def test_budgets_and_which_fires_first():
    cfg, v = _rounds([0.1, 0.05], max_rounds=3, max_cycles=1000, max_hours=1.0, patience=1)
    assert stop_reason(cfg, 1, v[1], 980, 10) is None  # another round: 980 + 2 x 10 = 1000 cycles, which fits
    assert stop_reason(cfg, 1, v[1], 981, 10)["rule"] == "max_cycles"
    assert stop_reason(cfg, 1, v[1], 0, 3600)["rule"] == "max_hours"
    assert stop_reason(cfg, 3, v[1], 0, 0)["rule"] == "max_rounds"
    missed = judge(v, {"loads_rmse_kg": 0.2}, cfg.stop)
    assert stop_reason(cfg, 3, missed, 5000, 9999)["rule"] == "no_improvement"  # the first rule in order
    assert validate_config({"stop": {"max_rounds": 0}}, "x").stop.max_rounds == 0


def test_round_line():
    a = {"round": 3, "cycles_total": 2700, "figures": {"accuracy": 0.951, "mass_rmse_kg": 0.1, "loads_rmse_kg": 0.02},
         "verdict": {"helped": False, "misses": 1}}
    b = {"figures": {"accuracy": 0.947, "mass_rmse_kg": 0.102, "loads_rmse_kg": None}}
    assert round_line(a, b, 2) == ("round 3: 2700 cycles, accuracy 0.951 (+0.004), mass RMSE 0.1000 kg (-0.0020), "
                                   "loads RMSE 0.0200 kg: no noticeable improvement (1 of patience 2)")
    assert round_line({**a, "n_test": 29}, b, 2).endswith("(1 of patience 2) (29 test cycles: not meaningful)")
    assert round_line({**a, "n_test": 30}, b, 2).endswith("(1 of patience 2)")


# --- train --test-fills -------------------------------------------------------------------------------------------
def _sample(fill: str, i: int) -> Sample:
    return Sample("r", f"c{fill}{i}", fill, "0,0", i, (), (0.0,) * 4, (0.0,) * 4, 0.4, (0.0, 0.0))


def test_test_fills_are_the_test_split_exactly():
    fills = [f"r/{n}" for n in range(10)]
    samples = [_sample(f, i) for f in fills for i in range(2)]
    out = split_with_test_fills(samples, (0.7, 0.15, 0.15), 0, None, ["r/3", "r/7"])
    assert sorted(f for f, k in out.items() if k == "test") == ["r/3", "r/7"]
    assert set(out) == set(fills) and "val" in out.values()
    more = samples + [_sample(f"s/{n}", 0) for n in range(20)]  # a new round's fills: train or validation only
    again = split_with_test_fills(more, (0.7, 0.15, 0.15), 0, out, ["r/3", "r/7"])
    assert sorted(f for f, k in again.items() if k == "test") == ["r/3", "r/7"]
    assert all(again[f] == k for f, k in out.items())
    with pytest.raises(ModelError, match="not in the runs"):
        split_with_test_fills(samples, (0.7, 0.15, 0.15), 0, None, ["r/3", "q/1"])
    with pytest.raises(ModelError, match="splits differently"):
        split_with_test_fills(samples, (0.7, 0.15, 0.15), 0, out, ["r/3"])


# --- a whole campaign, killed and resumed -------------------------------------------------------------------------
def _start(argv: list[str], stderr: Path) -> subprocess.Popen:
    """The campaign in a process group of its own, as a shell starts a command (its stderr to a file)."""
    with open(stderr, "w") as err:
        return subprocess.Popen([sys.executable, "-m", "models.campaign", *argv], stdout=subprocess.PIPE,
                                stderr=err, text=True, start_new_session=True)


def _state(camp: Path) -> dict:
    try:
        return json.loads((camp / "state.json").read_text())
    except (OSError, ValueError):
        return {}


def _signal_when(proc: subprocess.Popen, camp: Path, ready, sig=signal.SIGKILL, group=True, timeout=120) -> int:
    """Send `sig` to the campaign (with `group`, to its process group: collect or train and its workers too) once
    `ready(state)` holds; its exit code."""
    end = time.monotonic() + timeout
    while not ready(_state(camp)):
        assert proc.poll() is None, "the campaign ended early"
        assert time.monotonic() < end, "never got there"
        time.sleep(0.05)
    os.killpg(proc.pid, sig) if group else proc.send_signal(sig)
    code = proc.wait(60)
    proc.stdout.close()
    return code


def _lock_free(path: Path) -> bool:
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(f, fcntl.LOCK_UN)
        return True


def _round(state: dict, r: int) -> dict:
    rounds = state.get("rounds", [])
    return rounds[r] if len(rounds) > r else {}


def _committed(camp: Path, r: int) -> int:
    return len(list((camp / "runs" / f"round-{r:02d}").glob("*/cycles/*/cycle.json")))


def _cache_files(cache: Path) -> dict[str, tuple[int, int]]:
    """The preprocessing cache's files: name → (mtime in ns, bytes)."""
    return {p.name: (p.stat().st_mtime_ns, p.stat().st_size) for p in cache.glob("*.npz")}


def test_example_config_is_valid():
    from models.campaign_config import load_config

    config, _ = load_config(Path(__file__).parents[2] / "campaigns" / "paper.toml")
    assert (config.collect.positions, config.collect.initial_cycles, config.collect.round_cycles) == (9, 500, 100)
    x4, _ = load_config(Path(__file__).parents[2] / "campaigns" / "paper-x4.toml")
    c = x4.collect
    # the must-show's budget is reached by its rounds: 500 + 7 × 500 per position, 9 positions
    assert c.positions * (c.initial_cycles + x4.stop.max_rounds * c.round_cycles) == x4.stop.max_cycles == 36000


def test_campaign_killed_and_interrupted_at_any_step_resumes_on_the_same_test_fills(tmp_path):
    from orchestrator.runformat.layout import RunLayout

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny_config(tmp_path))
    out = tmp_path / "campaigns"
    proc = _start([str(cfg), "--out", str(out)], tmp_path / "err1")
    camp = Path(proc.stdout.readline().strip())  # the path comes first, before any work
    assert camp.parent == out
    # 1. SIGKILL of the process group while round 1 collects, after its first cycle is committed
    _signal_when(proc, camp, lambda s: _round(s, 1).get("collect") == "running" and _committed(camp, 1) >= 1)
    fills = _state(camp)["test_fills"]
    assert fills and json.loads((camp / "test-fills.json").read_text()) == fills
    after_round0 = _cache_files(tmp_path / "cache")
    # 2. resumed; a SIGINT to the campaign alone (no terminal) while round 1 trains: passed on, train ends, exit 130
    proc = _start(["--resume", str(camp)], tmp_path / "err2")
    assert _signal_when(proc, camp, lambda s: _round(s, 1).get("train") == "running", signal.SIGINT, False) == 130
    state = _state(camp)
    # The SIGINT reaches the train mid-fit (no model) or, on a loaded machine, as its tiny fit ends (the model is
    # whole and kept); either way the campaign says it was interrupted and the resume goes on from there.
    model = _round(state, 1)["model"]
    assert state["status"] == "interrupted" and (model is None or (camp / model / "weights.safetensors").is_file())
    err = (tmp_path / "err2").read_text()
    assert "round 1: resuming its collection" in err and "interrupted; resumable: campaign --resume" in err
    # 3. resumed; SIGKILL of the campaign alone once round 2's run is created: the kernel sends collect a SIGINT
    #    (parent-death signal), so it stops (after its cycle in flight, if one is) and nothing goes on writing
    proc = _start(["--resume", str(camp)], tmp_path / "err3")
    created = lambda s: any((camp / "runs" / "round-02").glob("*/manifest.json"))  # noqa: E731
    assert _signal_when(proc, camp, created, group=False) == -signal.SIGKILL
    (run,) = (camp / "runs" / "round-02").iterdir()
    end = time.monotonic() + 60
    while not _lock_free(run / "writer.lock"):  # collect has exited (its flock goes with it)
        assert time.monotonic() < end
        time.sleep(0.1)
    assert _committed(camp, 2) < 2  # it stopped: alone, it would have gone on to both cycles
    after_round1 = _cache_files(tmp_path / "cache")
    # 4. resumed to the end
    done = subprocess.run([sys.executable, "-m", "models.campaign", "--resume", str(camp), str(cfg)],
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"{camp}\n"
    assert "round 2: resuming its collection" in done.stderr
    state = _state(camp)
    assert state["status"] == "stopped" and state["stop"]["rule"] == "max_rounds"
    assert state["test_fills"] == fills
    assert [r["round"] for r in state["rounds"]] == [0, 1, 2]
    for r in state["rounds"]:
        (run,) = [p for p in (camp / "runs" / f"round-{r['round']:02d}").iterdir() if p.is_dir()]
        records = list(RunLayout(run).iter_records())
        assert sum(1 for x in records if x["valid"]) == r["cycles_per_position"], run  # collect --resume: no more
        data = json.loads((camp / r["model"] / "data.json").read_text())
        assert sorted(f for f, k in data["assignment"].items() if k == "test") == fills  # never trained on
        assert data["fingerprint"]["test"]["sha256"] == state["test_cycles"]["sha256"]  # the same test cycles
    lines = (camp / "log.txt").read_text().splitlines()
    assert len(lines) == 4 and lines[0].startswith("round 0: 6 cycles, accuracy ")
    assert lines[2].startswith("round 2: 10 cycles") and lines[3].startswith("stopped after round 2: max_rounds")
    csv_lines = (camp / "curve.csv").read_text().splitlines()
    assert csv_lines[0] == ",".join(CURVE_COLUMNS) and len(csv_lines) == 4
    assert (camp / "curve.png").read_bytes()[:4] == b"\x89PNG"
    # what each round cost; the preprocessing cache is extended by each round's run, not rebuilt
    rounds = state["rounds"]
    run_ids = [json.loads((camp / r["model"] / "data.json").read_text())["run_ids"][-1] for r in rounds]
    n_all = [sum(json.loads((camp / r["model"] / "metrics.json").read_text())["data"]["n"].values()) for r in rounds]
    end_files = _cache_files(tmp_path / "cache")
    assert len(after_round0) == 1 and list(after_round0)[0].startswith(run_ids[0])
    assert {k: v for k, v in after_round1.items() if k.startswith(run_ids[0])} == after_round0  # not rewritten
    assert {k: v for k, v in end_files.items() if not k.startswith(run_ids[2])} == after_round1
    assert [sum(k.startswith(i) for k in end_files) for i in run_ids] == [1, 1, 1]  # one file per run
    for r, n in zip(rounds, n_all):
        c = r["cost"]
        assert c["collect_s"] > 0 and c["train_s"] > 0 and c["warm_start"] == (r["round"] > 0)
        assert c["epochs"] == {"classifier": 1, "mass": 1, "single_stage": 1, "cog": 1, "bpnn": 1}
        assert c["decoded_states"] + c["cached_states"] == n
    assert rounds[0]["cost"]["decoded_states"] == n_all[0]
    # round 2's train (run once) decoded round 2's states only; round 1's was interrupted, maybe after decoding
    assert rounds[2]["cost"]["decoded_states"] == n_all[2] - n_all[1]
    assert "train " in lines[2] and "(warm start; epochs classifier 1, mass 1" in lines[2]
    assert f"{n_all[2] - n_all[1]} states decoded, {n_all[1]} from the cache" in lines[2]
    row = json.loads((camp / "curve.json").read_text())[2]
    assert (row["epochs_bpnn"], row["decoded_states"], row["warm_start"]) == (1, n_all[2] - n_all[1], True)
    # resuming a stopped campaign changes nothing
    assert campaign_main(["--resume", str(camp)]) == 0
    assert _state(camp)["rounds"] == state["rounds"]
