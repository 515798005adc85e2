"""`campaign`: the paper's rounds, automated: an initial collection, then rounds of collection and retraining on a
rig until the test error stops improving (or a budget runs out), every round judged on the same fixed test fills.

Examples:
    campaign campaigns/paper.toml                          # the paper's loop: 9 x 500, then rounds of 9 x 100
    DIR=$(campaign campaigns/paper.toml --out runs/campaigns) || campaign --resume "$DIR"
    campaign --resume runs/campaigns/paper-20261218-060000  # continue after a crash, kill -9 or Ctrl+C

Each round r (0 is the initial collection) collects a new run with `collect` into DIR/runs/round-RR/, trains
DIR/models/round-RR with `train` on every run so far (round 0 from scratch, later rounds --from the previous
round's model) and reads the test split's metrics. The test split is fixed: fills of the initial collection drawn
once (a share per position, models.data.split_fills), recorded in the state and in DIR/test-fills.json, passed to
every train as --test-fills, so no round trains on them and each is judged on exactly their cycles. A round helps
when it improves the stop metric on the best so far by at least stop.min_improvement; the campaign stops when
stop.patience rounds in a row did not help, or a budget (stop.max_rounds, stop.max_cycles, stop.max_hours) would
be passed, whichever comes first; the state says which.

Every step is recorded in DIR/state.json (replaced atomically) before and after it runs, so a crash, kill -9 or
Ctrl+C at any moment loses at most the step in flight: --resume continues an interrupted collection with
collect --resume and redoes an interrupted training. DIR also holds config.toml (the file given), log.txt (one
line per round: did it help, what it cost), curve.csv, curve.json and curve.png (cycles against accuracy, mass
RMSE and loads RMSE; the CSV and JSON also each round's cost: wall seconds of collect and train, epochs per stage,
states decoded vs from the preprocessing cache). Keys, defaults and units: docs/campaign.md.

Output: the campaign directory's path on stdout and nothing else, whatever the outcome (so --resume can follow);
collect's and train's progress, the round lines and errors on stderr.

Exit codes: 0 stopped by its stop rule (done), 1 failed (a collect or train failed; resumable with --resume),
2 usage or bad input (nothing started), 130 interrupted (Ctrl+C; resumable with --resume).
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from models.campaign_config import METRICS, CampaignConfig, CampaignConfigError, load_config, validate_config
from models.metrics import MIN_MEANINGFUL_N

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
STATE, CONFIG_FILE, LOG, TEST_FILLS, LOCK = "state.json", "config.toml", "log.txt", "test-fills.json", "campaign.lock"
CURVE_CSV, CURVE_JSON, CURVE_PNG = "curve.csv", "curve.json", "curve.png"
STATE_FORMAT = 1
DEFAULT_OUT = Path("runs/campaigns")
#: The training stages, in the order train runs them (models.stages.CHAINS), whose epochs a round records.
STAGES = ("classifier", "mass", "single_stage", "cog", "bpnn")
#: What a round cost (`round_cost`): collect's and train's wall seconds, the epochs train ran per stage, and how
#: many of the states it trained and tested on it decoded from PNG (new) or took from the preprocessing cache.
COST_COLUMNS = ("collect_s", "train_s", *(f"epochs_{s}" for s in STAGES), "decoded_states", "cached_states")
CURVE_COLUMNS = ("round", "cycles", "n_train", "n_test", "accuracy", "mass_rmse_kg", "loads_rmse_kg", "helped",
                 "model", "warm_start", *COST_COLUMNS)


class CampaignError(Exception):
    """A campaign that cannot go on; `code` is the exit code."""

    def __init__(self, message: str, code: int = EXIT_FAILED):
        super().__init__(message)
        self.code = code


def _say(text: str) -> None:
    print(f"campaign: {text}", file=sys.stderr, flush=True)


def _n(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


# --- the stop rule (pure: the tests call it directly) -------------------------------------------------------------
def round_metrics(metrics: dict) -> dict:
    """The three figures a campaign follows, from a model's metrics.json (None where not computed)."""

    def num(v):
        return None if v is None or not math.isfinite(float(v)) else float(v)

    return {"accuracy": num(metrics["classifier"]["accuracy"]),
            "mass_rmse_kg": num(metrics["mass"]["two_stage"]["all"]["rmse"]),
            "loads_rmse_kg": num(metrics["loads"]["model"]["rmse"])}


def judge(previous: list[dict], figures: dict, stop) -> dict:
    """Did this round help? `previous`: the verdicts of the rounds before (round 0 first), `figures` this round's
    `round_metrics`, `stop` the config's Stop. A round helps when its metric beats the best of the earlier rounds
    by more than 0 and at least `min_improvement`; `misses` counts the rounds in a row that did not."""
    value = figures.get(stop.metric)
    if not previous:
        return {"helped": None, "improvement": None, "best": value, "misses": 0, "metric": stop.metric}
    best = previous[-1]["best"]
    sign = 1.0 if METRICS[stop.metric] == "higher" else -1.0
    if value is None:
        improvement, helped = None, False
    elif best is None:
        improvement, helped = None, True
    else:
        improvement = sign * (value - best)
        helped = improvement > 0 and improvement >= stop.min_improvement
    new_best = value if helped or best is None else best
    return {"helped": helped, "improvement": improvement, "best": new_best,
            "misses": 0 if helped else previous[-1]["misses"] + 1, "metric": stop.metric}


def stop_reason(config: CampaignConfig, rnd: int, verdict: dict, cycles: int, elapsed_s: float) -> dict | None:
    """The first stop rule that fires after round `rnd` was judged, or None to start round `rnd` + 1. `cycles`:
    labelled cycles collected so far (all positions); `elapsed_s`: the campaign's working time."""
    s, c = config.stop, config.collect
    if verdict["misses"] >= s.patience:
        return {"rule": "no_improvement", "round": rnd,
                "detail": f"{_n(verdict['misses'], 'round')} in a row without an improvement of {s.metric} by "
                          f"{s.min_improvement:g} (patience {s.patience})"}
    if s.max_rounds is not None and rnd >= s.max_rounds:
        return {"rule": "max_rounds", "round": rnd, "detail": f"{rnd} rounds done (max_rounds {s.max_rounds})"}
    nxt = cycles + c.positions * c.round_cycles
    if s.max_cycles is not None and nxt > s.max_cycles:
        return {"rule": "max_cycles", "round": rnd,
                "detail": f"{cycles} cycles collected; another round would make {nxt} (max_cycles {s.max_cycles})"}
    if s.max_hours is not None and elapsed_s >= s.max_hours * 3600:
        return {"rule": "max_hours", "round": rnd,
                "detail": f"{elapsed_s / 3600:.2f} h worked (max_hours {s.max_hours:g})"}
    return None


def round_cost(model: Path, collect_s: float | None, train_s: float | None) -> dict:
    """What a round cost, from its model directory: epochs per stage as train ran them (history.json: epochs
    recorded; a per-class stage, its longest), whether it was a warm start, and the states train decoded vs took
    from the preprocessing cache (metrics.json "preprocess_cache"; None from a train that did not record it)."""
    from models.model import HISTORY, METRICS

    hist = json.loads((model / HISTORY).read_text())
    metrics = json.loads((model / METRICS).read_text())

    def epochs(h):
        if isinstance(h, list):
            return max((len(x["seconds"]) for x in h), default=0)
        return len(h["seconds"])

    cache = metrics.get("preprocess_cache") or {}
    curve = metrics.get("learning_curve") or [{}]
    return {"collect_s": None if collect_s is None else round(collect_s, 1),
            "train_s": None if train_s is None else round(train_s, 1),
            "warm_start": curve[-1].get("warm_start"),
            "epochs": {st: epochs(hist[st]) for st in STAGES if st in hist},
            "decoded_states": cache.get("decoded_states"), "cached_states": cache.get("cached_states")}


def cost_text(cost: dict) -> str:
    """'collect 41 s, train 95 s (warm start; epochs classifier 8, mass 5, ...), 200 states decoded, 900 cached'."""
    def sec(v):
        return "–" if v is None else f"{v:.0f} s"

    ep = ", ".join(f"{k} {v}" for k, v in cost["epochs"].items())
    text = (f"collect {sec(cost['collect_s'])}, train {sec(cost['train_s'])} "
            f"({'warm start' if cost['warm_start'] else 'from scratch'}; epochs {ep})")
    if cost["decoded_states"] is not None:
        text += f", {_n(cost['decoded_states'], 'state')} decoded, {cost['cached_states']} from the cache"
    return text


def round_line(rnd: dict, before: dict | None, patience: int) -> str:
    """'round 3: 2700 cycles, accuracy 0.951 (+0.004), mass RMSE 0.1234 kg (-0.0020), loads RMSE ...: helped',
    flagged as not meaningful under `models.metrics.MIN_MEANINGFUL_N` test cycles, as train and evaluate do."""
    f, v = rnd["figures"], rnd["verdict"]
    parts = []
    for key, label, unit, fmt in (("accuracy", "accuracy", "", "{:.3f}"), ("mass_rmse_kg", "mass RMSE", " kg",
                                  "{:.4f}"), ("loads_rmse_kg", "loads RMSE", " kg", "{:.4f}")):
        value = f.get(key)
        text = f"{label} {'–' if value is None else fmt.format(value)}{unit}"
        old = None if before is None else before["figures"].get(key)
        if value is not None and old is not None:
            text += f" ({fmt.format(value - old) if value < old else '+' + fmt.format(value - old)})"
        parts.append(text)
    if v["helped"] is None:
        verdict = "the first model"
    elif v["helped"]:
        verdict = "helped"
    else:
        verdict = f"no noticeable improvement ({v['misses']} of patience {patience})"
    n = rnd.get("n_test")
    small = "" if n is None or n >= MIN_MEANINGFUL_N else f" ({_n(n, 'test cycle')}: not meaningful)"
    cost = "" if rnd.get("cost") is None else f"; {cost_text(rnd['cost'])}"
    return f"round {rnd['round']}: {rnd['cycles_total']} cycles, {', '.join(parts)}: {verdict}{small}{cost}"


# --- the campaign directory ---------------------------------------------------------------------------------------
class Campaign:
    """One campaign directory: its state, and the steps that move it on. Every step is recorded before it starts
    ("running") and when it is done, in state.json, replaced atomically."""

    def __init__(self, root: Path, state: dict):
        self.root = root
        self.state = state
        self.config = validate_config(state["config"], str(root / STATE))
        self._t0 = time.monotonic()
        self._base_s = float(state.get("elapsed_s", 0.0))
        self._child_proc: subprocess.Popen | None = None
        self.interrupted = False

    # --- creation and loading
    @classmethod
    def create(cls, out: Path, config: CampaignConfig, text: str) -> "Campaign":
        config = config.resolved()
        stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
        root = Path(out) / f"{config.name}-{stamp}"
        n = 1
        while root.exists():
            n += 1
            root = Path(out) / f"{config.name}-{stamp}-{n}"
        try:
            root.mkdir(parents=True)
        except OSError as e:
            raise CampaignError(f"--out {out}: cannot create the campaign there ({e.strerror})", EXIT_USAGE) from e
        (root / CONFIG_FILE).write_text(text)
        state = {"format": STATE_FORMAT, "name": config.name, "created": _now(), "updated": _now(),
                 "config": config.model_dump(mode="json"), "status": "running", "stop": None, "elapsed_s": 0.0,
                 "test_fills": None, "test_cycles": None, "rounds": []}
        c = cls(root, state)
        c.save()
        return c

    @classmethod
    def load(cls, root: Path) -> "Campaign":
        path = Path(root) / STATE
        if not path.is_file():
            raise CampaignError(f"--resume {root}: no {STATE}; give a campaign directory (what campaign printed)",
                                EXIT_USAGE)
        try:
            state = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise CampaignError(f"{path}: unreadable ({e})", EXIT_USAGE) from e
        if state.get("format") != STATE_FORMAT:
            raise CampaignError(f"{path}: state format {state.get('format')!r}; this campaign reads {STATE_FORMAT}",
                                EXIT_USAGE)
        try:
            return cls(Path(root), state)
        except CampaignConfigError as e:
            raise CampaignError(str(e), EXIT_USAGE) from e

    def lock(self):
        """One campaign process per directory: an flock that goes with its holder (a killed one frees it)."""
        f = open(self.root / LOCK, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise CampaignError(f"{self.root}: another campaign process is running it", EXIT_USAGE) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        return f

    def save(self) -> None:
        from orchestrator.runformat.layout import write_atomic

        self.state["elapsed_s"] = self.elapsed_s
        self.state["updated"] = _now()
        write_atomic(self.root / STATE, (json.dumps(self.state, indent=1) + "\n").encode())

    @property
    def elapsed_s(self) -> float:
        """Working time over every session (what max_hours bounds); a killed session loses its step in flight."""
        return self._base_s + time.monotonic() - self._t0

    def path(self, rel: str | None) -> Path | None:
        return None if rel is None else self.root / rel

    # --- running
    def run(self) -> int:
        """Rounds until the stop rule fires; the exit code."""
        if self.state["status"] == "stopped":
            _say(f"{self.root}: already stopped ({self.state['stop']['detail']})")
            return EXIT_OK
        self.state["status"] = "running"
        self.save()
        while True:
            if not self.state["rounds"]:
                self._new_round(0, self.config.collect.initial_cycles)
            rnd = self.state["rounds"][-1]
            if rnd["collect"] != "done":
                self.collect(rnd)
            if self.state["test_fills"] is None:
                self.draw_test_set()
            if rnd["train"] != "done":
                self.train(rnd)
            if rnd.get("verdict") is None:
                self.judge(rnd)
            stop = stop_reason(self.config, rnd["round"], rnd["verdict"], rnd["cycles_total"], self.elapsed_s)
            if stop is not None:
                self.state["status"], self.state["stop"] = "stopped", stop
                self.save()
                self.write_outputs()
                _say(f"stopped after round {rnd['round']}: {stop['rule']}: {stop['detail']}")
                return EXIT_OK
            self._new_round(rnd["round"] + 1, self.config.collect.round_cycles)

    def _new_round(self, r: int, cycles: int) -> None:
        self.state["rounds"].append({"round": r, "cycles_per_position": cycles, "collect": "pending", "run": None,
                                     "train": "pending", "model": None, "figures": None, "verdict": None})
        self.save()

    def _check_interrupt(self) -> None:
        if self.interrupted:
            raise KeyboardInterrupt

    def collect(self, rnd: dict) -> None:
        """The round's run, with `collect` (resumed with collect --resume when a run of it is there)."""
        c = self.config.collect
        out = self.root / "runs" / f"round-{rnd['round']:02d}"
        out.mkdir(parents=True, exist_ok=True)
        for d in out.iterdir():  # killed between the run's mkdir and its manifest: not a run, set aside
            if d.is_dir() and not d.name.endswith(".incomplete") and not (d / "manifest.json").is_file():
                d.rename(d.with_name(d.name + ".incomplete"))
        existing = sorted(d for d in out.iterdir() if (d / "manifest.json").is_file())
        if len(existing) > 1:
            raise CampaignError(f"{out}: {len(existing)} runs; a round has one (move the extra ones out)")
        rnd["collect"] = "running"
        if existing:
            rnd["run"] = str(existing[0].relative_to(self.root))
            self.save()
            _say(f"round {rnd['round']}: resuming its collection {existing[0]}")
            argv = ["--resume", str(existing[0]), "--workers", str(c.workers)]
        else:
            self.save()
            _say(f"round {rnd['round']}: collecting {c.positions} x {rnd['cycles_per_position']} cycles")
            argv = ["--positions", str(c.positions), "--cycles", str(rnd["cycles_per_position"]), "--rig", c.rig,
                    "--seed", str(c.seed + rnd["round"]), "--workers", str(c.workers), "--out", str(out)]
            if c.protocol is not None:
                argv += ["--protocol", c.protocol]
        t0 = time.monotonic()
        try:
            code, stdout = self._child([sys.executable, "-m", "orchestrator.cli", "--quiet", *argv])
        finally:  # a collection over several sessions costs what each of them spent
            rnd["collect_s"] = rnd.get("collect_s", 0.0) + time.monotonic() - t0
        lines = stdout.strip().splitlines()
        if lines and Path(lines[-1]).is_dir():
            rnd["run"] = str(Path(lines[-1]).resolve().relative_to(self.root.resolve()))
        if code == 0:
            rnd["collect"] = "done"
            rnd["cycles_total"] = sum(r["cycles_per_position"] for r in self.state["rounds"]) * c.positions
        self.save()
        self._check_interrupt()
        if code == 130:
            raise KeyboardInterrupt
        if code != 0:
            raise CampaignError(f"round {rnd['round']}: collect exited {code}; see its errors above",
                                EXIT_USAGE if code == 2 and not existing and rnd["round"] == 0 else EXIT_FAILED)

    def draw_test_set(self) -> None:
        """The fixed test fills: a share of each position's fills of the initial collection, drawn once."""
        from models.data import fingerprint, load_runs, split_fills
        from models.errors import ModelError

        first = self.state["rounds"][0]
        samples = load_runs([self.path(first["run"])]).samples
        t = self.config.test_set
        try:
            split = split_fills(samples, (1 - t.fraction, 0.0, t.fraction), t.seed)
        except ModelError as e:
            raise CampaignError(f"the initial collection cannot give a test set: {e} (collect.initial_cycles; "
                                "every position needs 3 fills at least: test, validation, training)") from e
        fills = sorted(f for f, k in split.items() if k == "test")
        fp = fingerprint(samples, {f: "test" if f in fills else "train" for f in split})
        from orchestrator.runformat.layout import write_atomic

        write_atomic(self.root / TEST_FILLS, (json.dumps(fills, indent=1) + "\n").encode())
        self.state["test_fills"] = fills
        self.state["test_cycles"] = {"n": fp["test"]["n"], "sha256": fp["test"]["sha256"], "n_fills": len(fills)}
        self.save()
        _say(f"fixed test set: {_n(len(fills), 'fill')}, {_n(fp['test']['n'], 'cycle')} of the initial collection "
             f"({TEST_FILLS}); never trained on")

    def train(self, rnd: dict) -> None:
        """The round's model with `train` on every run so far; an interrupted training is redone from the start."""
        r = rnd["round"]
        models = self.root / "models"
        name = f"round-{r:02d}"
        if (models / name).exists():  # an interrupted (or unrecorded) training: redone
            shutil.rmtree(models / name)
        runs = [str(self.path(x["run"])) for x in self.state["rounds"][:r + 1]]
        argv = [sys.executable, "-m", "models.train", *runs, "--out", str(models), "--name", name, "--quiet",
                "--test-fills", str(self.root / TEST_FILLS), *self.config.train.args()]
        if r > 0:
            argv += ["--from", str(self.path(self.state["rounds"][r - 1]["model"]))]
        rnd["train"] = "running"
        self.save()
        _say(f"round {r}: training {name} on {len(runs)} run(s)" + (" (warm start)" if r else ""))
        t0 = time.monotonic()
        code, _ = self._child(argv)
        if code == 0:  # an interrupted training is redone from the start: the one that finished is what it cost
            rnd["train"], rnd["model"] = "done", str((models / name).relative_to(self.root))
            rnd["train_s"] = time.monotonic() - t0
        self.save()
        self._check_interrupt()
        if code == 130:
            raise KeyboardInterrupt
        if code != 0:
            raise CampaignError(f"round {r}: train exited {code}; see its errors above")

    def judge(self, rnd: dict) -> None:
        model = self.path(rnd["model"])
        metrics = json.loads((model / "metrics.json").read_text())
        seen = json.loads((model / "data.json").read_text())["fingerprint"]["test"]
        if seen["sha256"] != self.state["test_cycles"]["sha256"]:
            raise CampaignError(f"round {rnd['round']}: {model} was tested on {seen['n']} cycles that are not the "
                                f"fixed test set ({self.state['test_cycles']['n']} cycles)")
        rnd["figures"] = round_metrics(metrics)
        rnd["n_train"], rnd["n_test"] = metrics["data"]["n"]["train"], metrics["data"]["n"]["test"]
        rnd["cost"] = round_cost(model, rnd.get("collect_s"), rnd.get("train_s"))
        previous = [x["verdict"] for x in self.state["rounds"][:rnd["round"]]]
        rnd["verdict"] = judge(previous, rnd["figures"], self.config.stop)
        self.save()
        self.write_outputs()
        before = self.state["rounds"][rnd["round"] - 1] if rnd["round"] else None
        _say(round_line(rnd, before, self.config.stop.patience))

    # --- outputs, rewritten from the state each time (so a resumed campaign never writes a line twice)
    def curve(self) -> list[dict]:
        rows = []
        for x in self.state["rounds"]:
            if x.get("verdict") is None:
                continue
            cost = x.get("cost") or {}
            epochs = cost.get("epochs") or {}
            rows.append({"round": x["round"], "cycles": x["cycles_total"], "n_train": x["n_train"],
                         "n_test": x["n_test"], **x["figures"], "helped": x["verdict"]["helped"],
                         "model": x["model"], "warm_start": cost.get("warm_start"),
                         "collect_s": cost.get("collect_s"), "train_s": cost.get("train_s"),
                         **{f"epochs_{st}": epochs.get(st) for st in STAGES},
                         "decoded_states": cost.get("decoded_states"), "cached_states": cost.get("cached_states")})
        return rows

    def write_outputs(self) -> None:
        from orchestrator.runformat.layout import write_atomic

        rows = self.curve()
        judged = [x for x in self.state["rounds"] if x.get("verdict") is not None]
        lines = [round_line(x, judged[i - 1] if i else None, self.config.stop.patience) for i, x in enumerate(judged)]
        if self.state["stop"]:
            s = self.state["stop"]
            lines.append(f"stopped after round {s['round']}: {s['rule']}: {s['detail']}")
        write_atomic(self.root / LOG, ("\n".join(lines) + "\n").encode())
        write_atomic(self.root / CURVE_JSON, (json.dumps(rows, indent=1) + "\n").encode())
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=CURVE_COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
        write_atomic(self.root / CURVE_CSV, buf.getvalue().encode())
        t = self.state["test_cycles"]
        plot_curve(rows, self.root / CURVE_PNG, f"campaign {self.state['name']}: test split "
                   f"({_n(t['n'], 'cycle')} of {_n(t['n_fills'], 'fixed fill')})")

    # --- children
    def _child(self, argv: list[str]) -> tuple[int, str]:
        """Run collect or train, its stderr on ours; its exit code and stdout. A Ctrl+C reaches it from the
        terminal (it is in our process group); a SIGINT or SIGTERM sent to this process alone is passed on as a
        SIGINT, and one comes from the kernel if this process dies."""
        proc = None
        try:
            proc = self._child_proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True,
                                                       preexec_fn=_ends_with_us(os.getpid()))
            out, _ = proc.communicate()
        except KeyboardInterrupt:  # a Ctrl+C before the handler knew of the child: it still ends first
            if proc is not None:
                proc.send_signal(signal.SIGINT)
                proc.communicate()
            raise
        finally:
            self._child_proc = None
        return proc.returncode, out or ""

    def on_signal(self, signum, frame) -> None:
        """Ctrl+C or SIGTERM: the child (if one runs) stops as after a Ctrl+C, then the campaign exits 130."""
        self.interrupted = True
        proc = self._child_proc
        if proc is None:
            raise KeyboardInterrupt
        if signum != signal.SIGINT or not _terminal_signals_group():
            proc.send_signal(signal.SIGINT)


def _ends_with_us(parent_pid: int):
    """For a child: a Ctrl+C (SIGINT) from the kernel when the campaign dies, however it dies (Linux), so a
    campaign killed alone leaves no collect or train running on its directory."""
    from orchestrator.executor import die_with_parent

    return lambda: die_with_parent(parent_pid, signal.SIGINT)


def _terminal_signals_group() -> bool:
    """Whether a terminal's Ctrl+C reaches our whole process group (we are its foreground group), children too."""
    try:
        fd = os.open("/dev/tty", os.O_RDONLY)
    except OSError:
        return False
    try:
        return os.tcgetpgrp(fd) == os.getpgrp()
    except OSError:
        return False
    finally:
        os.close(fd)


def plot_curve(rows: list[dict], path: Path, title: str) -> None:
    """Cycles collected against the test split's accuracy, mass RMSE and loads RMSE, one point per round."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    x = [r["cycles"] for r in rows]
    for ax, (key, label) in zip(axes, (("accuracy", "classifier accuracy"), ("mass_rmse_kg", "mass RMSE (kg)"),
                                       ("loads_rmse_kg", "loads RMSE (kg)"))):
        y = [math.nan if r[key] is None else r[key] for r in rows]
        ax.plot(x, y, "o-", color="tab:blue")
        for xi, yi, r in zip(x, y, rows):
            if r["helped"] is False:
                ax.plot(xi, yi, "x", color="tab:red", markersize=9)
            ax.annotate(str(r["round"]), (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.set_xlabel("labelled cycles collected")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(title + "; x: the round did not help", fontsize=10)
    tmp = path.with_name(f".tmp-{path.name}")
    fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    os.replace(tmp, path)


# --- the command ----------------------------------------------------------------------------------------------------
def _parser():
    from orchestrator.verbs import parser

    p = parser("campaign", __doc__)
    p.add_argument("config", nargs="?", type=Path, metavar="CONFIG.toml",
                   help="the campaign file (docs/campaign.md); with --resume, optional (the campaign's own is used) "
                        "and, if given, must be the same settings")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                   help="the folder the campaign is created in, as DIR/<name>-<UTC time> (the path printed on stdout)")
    p.add_argument("--resume", type=Path, metavar="CAMPAIGN_DIR",
                   help="continue this campaign from its state.json; default: none (a new campaign)")
    return p


def campaign_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    camp = None
    started = False  # the lock is ours: the state may be written
    try:
        if args.resume is None and args.config is None:
            raise CampaignError("give a campaign file (CONFIG.toml), or --resume CAMPAIGN_DIR", EXIT_USAGE)
        config = text = None
        if args.config is not None:
            try:
                config, text = load_config(args.config)
            except CampaignConfigError as e:
                raise CampaignError(str(e), EXIT_USAGE) from e
        if args.resume is not None:
            camp = Campaign.load(args.resume)
            if config is not None and config.resolved() != camp.config:
                raise CampaignError(f"{args.config}: not the settings of {args.resume} (its {CONFIG_FILE}); drop "
                                    "CONFIG.toml to resume with its own", EXIT_USAGE)
        else:
            camp = Campaign.create(args.out, config, text)
        print(camp.root, flush=True)
        lock = camp.lock()
        started = True
        old = {sig: signal.signal(sig, camp.on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            return camp.run()
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)
            lock.close()
    except CampaignError as e:
        _say(str(e))
        if started:
            camp.state["status"] = "failed"
            camp.save()
            _say(f"resumable: campaign --resume {camp.root}")
        return e.code
    except KeyboardInterrupt:
        if started:
            camp.state["status"] = "interrupted"
            camp.save()
            _say(f"interrupted; resumable: campaign --resume {camp.root}")
        return EXIT_INTERRUPTED


def main() -> None:
    sys.exit(campaign_main())


if __name__ == "__main__":
    main()
