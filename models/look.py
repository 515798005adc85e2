"""What a run's photographs look like, read from its manifest: the renderer, the `render.look` (drivers.sim.look) or
the older `render.randomise`, and a short label, so that every report can say what a model was trained and tested
against (issue 20: a model scoring 95 % on runs of its own look scored 71.9 % on randomised ones).

`run_look(manifest)` gives a dict:

- `renderer`: the renderer the camera used ("tiny" or "egl"; "tiny" for a run from before it was recorded, as every
  run then was rendered by TinyRenderer);
- `kind`: "fixed" (no look, or a look with every effect off: the renderer's image as drawn), "look" (a `render.look`
  with an effect on) or "randomised" (`render.randomise`);
- `preset` and `parameters`: the look's preset and its resolved keys (kind "look" only); `randomise`: the
  randomisation's amplitudes (kind "randomised" only);
- `label`: e.g. "fixed look", "lab look", "lab look (noise false)", "randomised (light ±25°, colours ±8 %, pose
  ±3 mm ±0.5°)", with ", EGL" after it for EGL images;
- `key`: what two runs must share to be of the same look: the kind, the renderer and the configuration, not what
  one rig drew (its mounting error), which a second run of the same configuration draws afresh.
"""

from __future__ import annotations

import json

from pydantic import ValidationError

from drivers.sim.look import PRESETS, LookConfig

#: The randomisation's amplitudes as `render.randomise` records them (drivers/sim/render.py, RenderConfig).
RANDOMISE_KEYS = ("light_jitter_deg", "colour_jitter", "pose_jitter_m", "pose_jitter_deg")
#: What the camera adds to its `devices` entry beside the configuration: not part of what makes two looks the same.
_DRAWN_KEYS = ("enabled", "pose_offset_drawn")


def _cameras(manifest: dict) -> list[dict]:
    """Every camera's identity under `devices.<worker>.camera`."""
    devices = manifest.get("devices") or {}
    return [d["camera"] for d in devices.values() if isinstance(d, dict) and isinstance(d.get("camera"), dict)]


def _renderer(render: dict, cameras: list[dict]) -> str:
    used = sorted({c["renderer"] for c in cameras if c.get("renderer")})
    if used:
        return "+".join(used)
    requested = render.get("renderer")
    return requested if requested in ("tiny", "egl") else "tiny"


def _recorded_look(render: dict, cameras: list[dict]) -> dict | None:
    """The look's configuration as recorded: `rig.render.look`, else the first camera's (without what it drew)."""
    if isinstance(render.get("look"), dict):
        return dict(render["look"])
    for c in cameras:
        if isinstance(c.get("look"), dict):
            return {k: v for k, v in c["look"].items() if k not in _DRAWN_KEYS}
    return None


def _look_enabled(look: dict) -> bool:
    try:
        return LookConfig.model_validate(look).enabled
    except ValidationError:
        return True  # a configuration this version cannot read is not the fixed look


def _look_label(look: dict) -> str:
    """"lab look", or the preset with the keys that differ from it: "lab look (noise false)"."""
    preset = look.get("preset", "none")
    base = LookConfig.model_validate({"preset": preset}).model_dump() if preset in PRESETS else {}
    changed = [f"{k} {json.dumps(v)}" for k, v in sorted(look.items())
               if k != "preset" and base and base.get(k) != v]
    name = "custom look" if preset == "none" else f"{preset} look"
    return f"{name} ({', '.join(changed)})" if changed else name


def _randomise_label(r: dict) -> str:
    parts = []
    if r.get("light_jitter_deg") is not None:
        parts.append(f"light ±{r['light_jitter_deg']:g}°")
    if r.get("colour_jitter") is not None:
        parts.append(f"colours ±{100 * r['colour_jitter']:g} %")
    if r.get("pose_jitter_m") is not None or r.get("pose_jitter_deg") is not None:
        mm = "" if r.get("pose_jitter_m") is None else f" ±{1000 * r['pose_jitter_m']:g} mm"
        deg = "" if r.get("pose_jitter_deg") is None else f" ±{r['pose_jitter_deg']:g}°"
        parts.append(f"pose{mm}{deg}")
    return f"randomised ({', '.join(parts)})" if parts else "randomised"


def run_look(manifest: dict) -> dict:
    """The look of a run's photographs, from its manifest (see the module docstring for the keys)."""
    render = ((manifest.get("rig") or {}).get("render")) or {}
    cameras = _cameras(manifest)
    renderer = _renderer(render, cameras)
    look = _recorded_look(render, cameras)
    out: dict = {"renderer": renderer}
    if render.get("randomise"):
        out["kind"] = "randomised"
        out["randomise"] = {k: render.get(k) for k in RANDOMISE_KEYS}
        label = _randomise_label(out["randomise"])
        identity = out["randomise"]
    elif look is not None and _look_enabled(look):
        out["kind"] = "look"
        out["preset"] = look.get("preset", "none")
        out["parameters"] = look
        label = _look_label(look)
        identity = look
    else:
        out["kind"] = "fixed"
        out["preset"] = "fixed" if look is None else look.get("preset", "none")
        label = "fixed look"
        identity = None
    out["label"] = label + (", EGL" if renderer != "tiny" else "")
    out["key"] = json.dumps([out["kind"], renderer, identity], sort_keys=True)
    return out


def looks_label(looks: list[dict]) -> str:
    """The labels of several looks, each once, in order: "fixed look" or "fixed look + lab look"."""
    return " + ".join(dict.fromkeys(lk["label"] for lk in looks)) or "unknown"


def runs_looks(runs) -> list[dict]:
    """Each run's id and look, from the manifests on disk: what `train` records in the model directory."""
    from models.data import check_run

    out = []
    for run in runs:
        manifest = check_run(run)
        out.append({"run_id": manifest.get("run_id", getattr(run, "name", str(run))), **run_look(manifest)})
    return out
