"""report.html and its PNG figures for a model directory, numbered after the paper's figures they mirror, and the
test states the model got most wrong as the networks see them (the ROI crop, grayscale, at the model's input size),
with target and prediction written on each.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from models.data import CLASS_NAMES, load_runs  # noqa: E402
from models.errors import ModelError  # noqa: E402
from models.model import DATA  # noqa: E402
from models.preprocess import preprocess_state  # noqa: E402

PLOTS = "plots"
_TIMING = {"model": "model", "single_stage_bpnn": "single_stage_bpnn", "physics_measured_state": "physics"}


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return f"{PLOTS}/{path.name}"


def plot_classifier(h: dict, path: Path) -> str:
    """Fig. 13: accuracy and loss of the classifier per epoch, training and validation."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    ep = np.arange(1, len(h["train_loss"]) + 1)
    a.plot(ep, 100 * np.array(h["train_metric"]), "o-", label="training")
    a.plot(ep, 100 * np.array(h["val_metric"]), "s-", label="validation")
    a.set(xlabel="epoch", ylabel="accuracy (%)", title="classifier accuracy")
    a.legend()
    b.plot(ep, h["train_loss"], "o-", label="training")
    b.plot(ep, h["val_loss"], "s-", label="validation")
    loss = "squared error (standardised mass)" if "sigma_kg" in h else "cross-entropy"
    b.set(xlabel="epoch", ylabel=loss, title="classifier training loss", yscale="log")
    b.legend()
    return _save(fig, path)


def plot_per_class(m: dict, key: str, unit: str, path: Path, relative: bool) -> str:
    """Figs. 14–15: RMSE (and relative RMSE) per mass class, model regressors against the single-stage CNN."""
    fig, axes = plt.subplots(1, 2 if relative else 1, figsize=(9 if relative else 5, 3.4), squeeze=False)
    x = np.arange(len(CLASS_NAMES))
    for i, (name, label) in enumerate((("regressors_true_class", "per-class regressor (true class)"),
                                       ("two_stage", "classifier → regressor"),
                                       ("single_stage", "single-stage CNN (baseline)"))):
        rows = m[key][name]["per_class"]
        rmse = [np.nan if r["rmse"] is None else r["rmse"] for r in rows]
        axes[0, 0].bar(x + (i - 1) * 0.27, rmse, 0.27, label=label)
        if relative:
            rel = [np.nan if r.get("relative_rmse") is None else r["relative_rmse"] for r in rows]
            axes[0, 1].plot(x, rel, "o-", label=label)
    axes[0, 0].set(xticks=x, xticklabels=CLASS_NAMES, xlabel="current mass (kg)", ylabel=f"RMSE ({unit})",
                   title=f"{key} RMSE per class")
    axes[0, 0].legend(fontsize=7)
    if relative:
        axes[0, 1].set(xticks=x, xticklabels=CLASS_NAMES, xlabel="current mass (kg)", ylabel="relative RMSE",
                       title="RMSE / class median")
    return _save(fig, path)


def plot_bpnn(h: dict, path: Path) -> str:
    """Fig. 16: RMSE of the BPNN per epoch."""
    fig, a = plt.subplots(figsize=(5, 3.4))
    ep = np.arange(1, len(h["train_metric"]) + 1)
    a.plot(ep, h["train_metric"], label="training")
    a.plot(ep, h["val_metric"], label="validation")
    a.set(xlabel="epoch", ylabel="RMSE (kg)", yscale="log", title="BPNN")
    a.legend()
    return _save(fig, path)


def plot_scatter(m: dict, path: Path) -> str:
    """Fig. 17: predicted against target loads m1..m4 with the fitted line, R and STD."""
    t = np.array(m["scatter"]["target"]).reshape(-1, 4)
    p = np.array(m["scatter"]["model"]).reshape(-1, 4)
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.4))
    for i, a in enumerate(axes):
        c = m["loads"]["model"]["cells"][i]
        a.scatter(t[:, i], p[:, i], s=3, alpha=0.5)
        lo, hi = float(min(t[:, i].min(), p[:, i].min())), float(max(t[:, i].max(), p[:, i].max()))
        a.plot([lo, hi], [lo, hi], "k:", lw=0.8)
        if c["slope"] is not None:
            a.plot([lo, hi], [c["slope"] * lo + c["intercept"], c["slope"] * hi + c["intercept"]], "r-", lw=1)
            few = "" if (m.get("sample") or {}).get("meaningful", True) else f"\n{len(t)} points: not meaningful"
            a.text(0.03, 0.97, f"y = {c['slope']:.4f}x + {c['intercept']:.4f}\nR = {c['r']:.5f}\nSTD = {c['std']:.4f}"
                   f"{few}", transform=a.transAxes, va="top", fontsize=7)
        a.set(xlabel=f"target m{i + 1} (kg)", ylabel=f"predicted m{i + 1} (kg)")
    return _save(fig, path)


def plot_errors(m: dict, path: Path) -> str:
    """Fig. 18: the error distribution of the predicted loads with the fitted Cauchy density."""
    e = np.array(m["errors"]["model"])
    fig, a = plt.subplots(figsize=(5.5, 3.6))
    a.hist(e, bins=80, density=True, alpha=0.6, label="test errors, m1..m4")
    c = m["loads"]["model"]["cauchy"]
    if c["x0"] is not None and len(e):
        xs = np.linspace(e.min(), e.max(), 400)
        a.plot(xs, stats.cauchy.pdf(xs, c["x0"], c["gamma"]), "r-", label="fitted Cauchy")
        a.text(0.03, 0.97, f"x0 = {c['x0']:.5f}\nγ = {c['gamma']:.5f}", transform=a.transAxes, va="top", fontsize=8)
    a.set(xlabel="error (kg)", ylabel="density", title="prediction error")
    a.legend(fontsize=7)
    return _save(fig, path)


def plot_violin(m: dict, path: Path) -> str:
    """Fig. 21: violins of the load errors of the model and each baseline."""
    names = [("model", "model\n(images)"), ("single_stage_bpnn", "single-stage\nCNN + BPNN"),
             ("bpnn_measured_state", "BPNN\n(measured state)"), ("physics_measured_state", "physics\n(measured state)")]
    data = [np.array(m["errors"][k]) for k, _ in names]
    fig, a = plt.subplots(figsize=(7, 3.6))
    if all(len(d) > 1 for d in data):
        a.violinplot(data, showextrema=True, showmedians=True)
    a.set_xticks(np.arange(1, len(names) + 1), [n for _, n in names], fontsize=8)
    a.axhline(0, color="k", lw=0.5)
    a.set(ylabel="error of the loads after the dump (kg)")
    return _save(fig, path)


def plot_learning_curve(curve: list[dict], path: Path) -> str:
    """Samples against error, one point per training round (paper section 4.3)."""
    fig, a = plt.subplots(figsize=(5, 3.4))
    n = [r["n_train"] for r in curve]
    a.plot(n, [r["test_rmse_kg"] for r in curve], "o-", label="RMSE")
    a.plot(n, [r["test_max_abs_error_kg"] for r in curve], "s-", label="max |error|")
    a.set(xlabel="training samples", ylabel="test error of the loads (kg)", title="learning curve")
    a.legend()
    return _save(fig, path)


def make_plots(out: Path, metrics: dict, histories: dict) -> dict[str, str]:
    d = out / PLOTS
    d.mkdir(parents=True, exist_ok=True)
    plots = {"fig13_classifier": plot_classifier(histories["classifier"], d / "fig13_classifier.png")}
    plots["fig14_mass_rmse"] = plot_per_class(metrics, "mass", "kg", d / "fig14_mass_rmse.png", True)
    plots["fig15_cog_rmse"] = plot_per_class(metrics, "cog", "m", d / "fig15_cog_rmse.png", False)
    plots["fig16_bpnn"] = plot_bpnn(histories["bpnn"], d / "fig16_bpnn.png")
    plots["fig17_scatter"] = plot_scatter(metrics, d / "fig17_scatter.png")
    plots["fig18_errors"] = plot_errors(metrics, d / "fig18_errors.png")
    plots["fig21_violin"] = plot_violin(metrics, d / "fig21_violin.png")
    plots["learning_curve"] = plot_learning_curve(metrics["learning_curve"], d / "learning_curve.png")
    return plots


WORST_STATES = 8  # test states shown as the networks see them, largest load error first
_TILE_WIDTH_PX = 192  # each view is scaled up (nearest pixel) to about this width, so its pixels stay visible


def _test_samples(out: Path, metrics: dict) -> tuple[list, object] | str:
    """The test split's samples in the order of the metrics' rows, and the box; or why they cannot be had."""
    try:
        test = set(json.loads((out / DATA).read_text())["cycles"]["test"])
        runset = load_runs([Path(r) for r in metrics["data"]["runs"]])
    except (OSError, ValueError, KeyError, ModelError) as e:  # the section says so; the model is written all the same
        return f"the test states could not be read again ({type(e).__name__}: {e})"
    samples = [s for s in runset.samples if s.key in test]
    target = np.asarray(metrics["scatter"]["target"], dtype=float).reshape(-1, 4)
    if len(samples) != len(target) or not np.allclose([s.loads_after_kg for s in samples], target, atol=1e-4):
        return "the runs no longer hold the test cycles the metrics were computed on"
    return samples, runset.box


#: How the worst states' caption names `PreprocessConfig.channel`.
_CHANNEL_WORDS = {"gray": "grayscale", "neutral": "neutrality", "gray+neutral": "grayscale and neutrality"}


def _state_tile(state: np.ndarray, lines: list[str]) -> np.ndarray:
    """The views of one preprocessed state side by side, scaled up, under a band with `lines` written on it."""
    import cv2

    views, h, w = state.shape   # views × channels per view
    k = max(1, round(_TILE_WIDTH_PX / w))
    gap = 4
    width = views * w * k + (views - 1) * gap
    band = 8 + 19 * len(lines)
    tile = np.full((band + h * k, width), 255, dtype=np.uint8)  # one channel: the networks' input is grayscale
    for j in range(views):
        x = j * (w * k + gap)
        tile[band:, x:x + w * k] = np.repeat(np.repeat(state[j], k, axis=0), k, axis=1)
    for i, text in enumerate(lines):
        cv2.putText(tile, text, (4, 19 + 19 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 0, 1, cv2.LINE_AA)
    return tile


def worst_states(out: Path, metrics: dict, config, n: int = WORST_STATES) -> str:
    """HTML of the n test states whose predicted loads after the dump are furthest off (largest |error| of a cell),
    each as the networks see it; writes their PNGs to plots/."""
    import cv2

    got = _test_samples(out, metrics)
    head = "<h2>Largest errors on the test split, as the networks see the state</h2>"
    if isinstance(got, str):
        return f"{head}<p>Not shown: {html.escape(got)}.</p>"
    samples, box = got
    target = np.asarray(metrics["scatter"]["target"], dtype=float).reshape(-1, 4)
    pred = np.asarray(metrics["scatter"]["model"], dtype=float).reshape(-1, 4)
    mass_t, mass_p = metrics["scatter"]["mass_target"], metrics["scatter"]["mass_model"]
    err = np.abs(pred - target).max(axis=1)
    parts = [head, f"<p>The {min(n, len(samples))} of {len(samples)} test states whose predicted loads after the dump "
             "are furthest off, largest first: each view cropped to the box's opening, "
             f"{_CHANNEL_WORDS.get(config.pre.channel, html.escape(config.pre.channel))}, at the networks' input "
             f"size ({config.pre.height} × {config.pre.width} px, scaled up here), views left to right "
             f"{html.escape(', '.join(config.views))}"
             + (f", each as its {config.pre.channels_per_view} channels" if config.pre.channels_per_view > 1 else "")
             + ". Written on each: the loads m1..m4 after the dump, target and model (kg), and the box's mass before "
             "it (the classifier's input).</p>"]
    for rank, i in enumerate(np.argsort(-err, kind="stable")[:n]):
        s = samples[i]
        state = preprocess_state(s.images, box, config.pre)
        lines = ["target " + " ".join(f"{v:.3f}" for v in target[i]) + f" kg, box {mass_t[i]:.3f}",
                 "model  " + " ".join(f"{v:.3f}" for v in pred[i]) + f" kg, box {mass_p[i]:.3f}",
                 f"#{rank + 1}: max |error| {err[i]:.3f} kg (m1..m4 after dump {s.dump_index})"]
        name = f"worst_{rank + 1:02d}.png"
        cv2.imwrite(str(out / PLOTS / name), _state_tile(state, lines))
        parts.append(f'<figure><img src="{PLOTS}/{name}" alt="test state {rank + 1}: {html.escape(s.key)}">'
                     f"<figcaption>{rank + 1}. {html.escape(s.key)}, dump {s.dump_index} of fill "
                     f"{html.escape(s.fill_key.split('/')[-1])}: max |error| {err[i]:.4f} kg; target "
                     f"{', '.join(f'{v:.4f}' for v in target[i])}; model {', '.join(f'{v:.4f}' for v in pred[i])} kg"
                     "</figcaption></figure>")
    return "".join(parts)


def _num(v, digits: int = 4) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "<b>NO</b>"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return html.escape(str(v))


def _table(head: list[str], rows: list[list]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{_num(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def write_report(out: Path, metrics: dict, histories: dict, config) -> Path:
    """report.html: the stage-against-baseline table, the paper's tables (3, 4, 6), Fig. 17's lines, the plots."""
    plots = make_plots(out, metrics, histories)
    m = metrics
    parts = [f"<h1>PSPD model — {html.escape(config.architecture)}</h1>",
             f"<p>Test split: {m['n']} cycles from runs {html.escape(', '.join(m['data']['run_ids']))}; "
             f"data fingerprint <code>{m['data']['fingerprint'][:16]}</code>; trained in "
             f"{m['train_seconds']['total'] / 60:.1f} min.</p>",
             *([f"<p>Trained on: {html.escape(m['data']['look'])}.</p>"] if m["data"].get("look") else []),
             *([f"<p>Look training: {html.escape(m['look_training'])} (train --look-training; "
                "models/look_training.py).</p>"] if m.get("look_training") else []),
             *([f"<p><b>Warning: {html.escape(m['sample']['warning'])}</b> (every figure on this page).</p>"]
               if (m.get("sample") or {}).get("warning") else []),
             "<h2>Each learned stage against its baseline</h2>",
             _table(["stage", "metric", "model", "baseline", "baseline is", "better"],
                    [[r["stage"], r["metric"], r["model"], r["baseline"], r["baseline_name"], r["better"]]
                     for r in m["stages"]]),
             "<h2>Classifier</h2>",
             _table(["", "accuracy", "loss"],
                    [["classifier", m["classifier"]["accuracy"], m["classifier"].get("loss")],
                     ["single-stage CNN mass, binned",
                      m["classifier_baselines"]["single_stage_binned"]["accuracy"], None],
                     ["majority class", m["classifier_baselines"]["majority_class"]["accuracy"], None]])]
    for key, unit, rel in (("mass", "kg", True), ("cog", "m", False)):
        rows = []
        for i, name in enumerate(CLASS_NAMES):
            r = [name]
            for variant in ("regressors_true_class", "two_stage", "single_stage"):
                c = m[key][variant]["per_class"][i]
                r += [c["rmse"]] + ([c.get("relative_rmse")] if rel else [])
                r += [c["loss"]] if variant == "regressors_true_class" else []
            rows.append(r + [m[key]["regressors_true_class"]["per_class"][i]["n"]])
        head = ["range (kg)"]
        for variant in ("regressor", "classifier → regressor", "single-stage"):
            head += [f"{variant} RMSE ({unit})"] + (["relative"] if rel else [])
            head += ["loss"] if variant == "regressor" else []
        parts += [f"<h2>{'Mass (Table 3)' if key == 'mass' else 'CoG (Table 4)'}</h2>", _table(head + ["n"], rows)]
    lrows = []
    for k, label in (("model", "model (images → classifier → regressors → BPNN)"),
                     ("single_stage_bpnn", "single-stage CNN → BPNN"),
                     ("bpnn_measured_state", "BPNN on the measured state"),
                     ("physics_measured_state", "physics: lever rule on the measured state")):
        L = m["loads"][k]
        lrows.append([label, L["rmse"], L["max_error"], L["min_error"], L["cauchy"]["x0"], L["cauchy"]["gamma"],
                      m.get("ms_per_prediction", {}).get(_TIMING.get(k, ""))])
    parts += ["<h2>Loads after the dump (Table 6, Fig. 18)</h2>",
              _table(["", "RMSE (kg)", "max error (kg)", "min error (kg)", "Cauchy x0", "Cauchy γ", "ms / prediction"],
                     lrows),
              "<h2>Predicted against target (Fig. 17)</h2>",
              _table(["cell", "slope", "intercept", "R", "STD (kg)", "RMSE (kg)"],
                     [[c["cell"], c["slope"], c["intercept"], c["r"], c["std"], c["rmse"]]
                      for c in m["loads"]["model"]["cells"]])]
    if "retrain" in m:
        r = m["retrain"]
        parts += ["<h2>This round</h2>",
                  f"<p>Warm start from <code>{html.escape(r['from'])}</code>; on the same {r['same_test_cycles']} "
                  f"test cycles the RMSE went {r['old']['rmse']:.4f} → {r['new']['rmse']:.4f} kg: the round "
                  f"<b>{'helped' if r['helped'] else 'did not help'}</b>.</p>"]
    parts += ["<h2>Learning curve</h2>",
              _table(["round", "training samples", "test cycles", "RMSE (kg)", "max |error| (kg)", "accuracy",
                      "warm start"],
                     [[r["round"], r["n_train"], r["n_test"], r["test_rmse_kg"], r["test_max_abs_error_kg"],
                       r["test_accuracy"], r["warm_start"]] for r in m["learning_curve"]]),
              worst_states(out, metrics, config),
              "<h2>Figures</h2>"]
    parts += [f'<figure><img src="{src}" alt="{name}"><figcaption>{name}</figcaption></figure>'
              for name, src in plots.items()]
    style = ("body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;margin:8px 0}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}img{max-width:100%}")
    path = out / "report.html"
    path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>PSPD model</title>"
                    f"<style>{style}</style></head><body>{''.join(parts)}</body></html>\n")
    return path


#: The paper's figures (section 5): Table 3 (mass), Table 4 (CoG), Fig. 17, Fig. 18, Table 6, section 5.1.1.
PAPER = {
    "accuracy": 0.9726, "loss": 0.082,
    "mass_rmse": (0.0486, 0.0737, 0.0935, 0.1515, 0.1568, 0.1934),
    "mass_relative_rmse": (0.0972, 0.0491, 0.0374, 0.0433, 0.0348, 0.0322),
    "mass_loss": (0.00118, 0.00271, 0.00438, 0.01148, 0.01230, 0.01871),
    "cog_rmse": (0.0217, 0.0226, 0.0181, 0.0222, 0.0218, 0.0337),
    "cog_loss": (0.000236, 0.000256, 0.000164, 0.000246, 0.000239, 0.000566),
    "slope": (0.99127, 0.99414), "intercept": (0.00302, 0.00674), "cauchy_x0": 0.0, "cauchy_gamma": 0.015,
    "max_error": 0.19205, "min_error": -0.18929, "ms": 104.8,
}


def _g(v, digits: int = 4) -> str:
    return "–" if v is None else f"{v:.{digits}g}"


def markdown_tables(m: dict) -> str:
    """The paper's figures beside this model's, as Markdown (for docs/model-report.md)."""
    P = PAPER
    L = m["loads"]["model"]
    slopes = [c["slope"] for c in L["cells"] if c["slope"] is not None]
    inter = [c["intercept"] for c in L["cells"] if c["intercept"] is not None]
    rs = [c["r"] for c in L["cells"] if c["r"] is not None]
    ms = m.get("ms_per_prediction", {})
    lines = ["| figure | paper | ours (model) | ours (best baseline) |", "|---|---|---|---|",
             f"| classifier accuracy (test) | {100 * P['accuracy']:.2f} % | "
             f"{100 * m['classifier']['accuracy']:.2f} % | "
             f"{100 * m['classifier_baselines']['single_stage_binned']['accuracy']:.2f} % (single-stage CNN, binned) |",
             f"| classifier loss | {P['loss']} | {_g(m['classifier'].get('loss'))} | – |",
             f"| slope of predicted vs target m1..m4 (Fig. 17) | {P['slope'][0]}–{P['slope'][1]} | "
             f"{_g(min(slopes), 5)}–{_g(max(slopes), 5)} | – |" if slopes else "",
             f"| intercept (kg) | {P['intercept'][0]}–{P['intercept'][1]} | "
             f"{_g(min(inter), 3)}–{_g(max(inter), 3)} | – |"
             if inter else "",
             f"| R | – | {_g(min(rs), 5)}–{_g(max(rs), 5)} | – |" if rs else "",
             f"| Cauchy x0 of the load errors (kg, Fig. 18) | ≈ {P['cauchy_x0']} | {_g(L['cauchy']['x0'], 3)} | "
             f"{_g(m['loads']['single_stage_bpnn']['cauchy']['x0'], 3)} (single-stage CNN + BPNN) |",
             f"| Cauchy γ (kg) | ≈ {P['cauchy_gamma']} | {_g(L['cauchy']['gamma'], 3)} | "
             f"{_g(m['loads']['single_stage_bpnn']['cauchy']['gamma'], 3)} |",
             f"| max error of the loads (kg, Table 6) | {P['max_error']} | {_g(L['max_error'])} | "
             f"{_g(m['loads']['single_stage_bpnn']['max_error'])} |",
             f"| min error of the loads (kg, Table 6) | {P['min_error']} | {_g(L['min_error'])} | "
             f"{_g(m['loads']['single_stage_bpnn']['min_error'])} |",
             f"| RMSE of the loads (kg) | – | {_g(L['rmse'])} | {_g(m['loads']['single_stage_bpnn']['rmse'])} |",
             f"| ms per prediction | {P['ms']} (GPU workstation) | {_g(ms.get('model'), 3)} ({ms.get('threads', 1)} CPU thread) | "
             f"{_g(ms.get('single_stage_bpnn'), 3)} |"]
    lines = [ln for ln in lines if ln]
    lines += ["", "| range (kg) | paper mass RMSE (kg) | ours | paper relative | ours "
              "| ours, classifier → regressor | single-stage CNN | paper CoG RMSE | ours CoG RMSE (m) "
              "| single-stage CoG | n (test) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for i, name in enumerate(CLASS_NAMES):
        a = m["mass"]["regressors_true_class"]["per_class"][i]
        b = m["mass"]["two_stage"]["per_class"][i]
        c = m["mass"]["single_stage"]["per_class"][i]
        g = m["cog"]["regressors_true_class"]["per_class"][i]
        gs = m["cog"]["single_stage"]["per_class"][i]
        lines.append(f"| {name} | {P['mass_rmse'][i]} | {_g(a['rmse'])} | {P['mass_relative_rmse'][i]} | "
                     f"{_g(a.get('relative_rmse'))} | {_g(b['rmse'])} | {_g(c['rmse'])} | {P['cog_rmse'][i]} | "
                     f"{_g(g['rmse'])} | {_g(gs['rmse'])} | {a['n']} |")
    lines += ["", "| stage | metric | model | baseline | baseline is | better |", "|---|---|---|---|---|---|"]
    for r in m["stages"]:
        lines.append(f"| {r['stage']} | {r['metric']} | {_g(r['model'])} | {_g(r['baseline'])} | "
                     f"{r['baseline_name']} | {'yes' if r['better'] else 'no'} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys

    print(markdown_tables(json.loads((Path(sys.argv[1]) / "metrics.json").read_text())))
