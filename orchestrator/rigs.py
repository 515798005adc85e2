"""Choosing and building the rig a run uses: `--rig sim` (the simulated lab with its defaults) or a rig file.

A rig file is TOML; `backend = "sim"` selects the simulated lab and every other key configures it (see
drivers.sim.rig.SimRigConfig); unknown keys and bad values are errors naming the key.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import ValidationError


class RigConfigError(ValueError):
    """A rig choice or rig file that cannot be used; the message names the file, the key and the fix."""


def _describe(err: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid rig file"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            lines.append(f"  {key}: unknown key (remove it or check its spelling)")
        else:
            lines.append(f"  {key}: {e['msg']} (got {e.get('input')!r})")
    return "\n".join(lines)


def load_rig_config(choice: str | None) -> dict:
    """The resolved rig configuration (a JSON-ready dict, as the manifest stores it)."""
    from drivers.sim.rig import SimRigConfig

    if choice in (None, "sim"):
        return SimRigConfig().model_dump(mode="json")
    path = Path(choice)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise RigConfigError(f"{choice}: cannot read rig file ({e.strerror}); use --rig sim or a TOML file") from e
    except tomllib.TOMLDecodeError as e:
        raise RigConfigError(f"{choice}: not valid TOML: {e}") from e
    backend = data.get("backend", "sim")
    if backend != "sim":
        raise RigConfigError(f"{choice}: backend = {backend!r} is not available; known backends: 'sim'")
    try:
        return SimRigConfig.model_validate(data).model_dump(mode="json")
    except ValidationError as e:
        raise RigConfigError(_describe(e, choice)) from e


def check_rig(rig: dict, protocol) -> list[list[float]]:
    """Check the rig against the protocol before anything moves: positions and viewpoints exist, every pose is
    reachable within the joint, torque and collision limits. Returns the commanded points (box frame, m)."""
    from drivers.errors import LimitViolation
    from drivers.sim.rig import SimRigConfig, solve_poses

    cfg = SimRigConfig.model_validate(rig)
    points = cfg.description.dump_points_box()
    if protocol.positions.count > len(points):
        raise RigConfigError(f"positions.count = {protocol.positions.count}, but the rig's grid has {len(points)} "
                             f"points ({cfg.description.grid.rows} x {cfg.description.grid.cols}); use --positions "
                             f"{len(points)} or fewer")
    names = {v.name for v in cfg.description.viewpoints}
    missing = [v for v in protocol.camera.viewpoints if v not in names]
    if missing:
        raise RigConfigError(f"camera.viewpoints: {missing} not in the rig's viewpoints {sorted(names)}")
    try:
        solve_poses(cfg)
    except LimitViolation as e:
        raise RigConfigError(f"rig check failed before anything moved: {e}") from e
    return points[:protocol.positions.count].tolist()


def build_rig(rig: dict, seed: int) -> tuple[object, Callable[[np.ndarray, np.ndarray], float] | None]:
    """Build the rig for one worker, and a payload estimator from the dumping arm's hold torques."""
    from drivers.sim.rig import SimRigConfig, build_sim_rig

    built = build_sim_rig(SimRigConfig.model_validate(rig), seed=seed)
    model = built.extras["models"]["dump"]
    return built, payload_estimator(model)


def payload_estimator(model) -> Callable[[np.ndarray, np.ndarray], float]:
    """Least-squares payload from joint torques at the arm's current pose: τ = τ₀(q) + m · ∂τ/∂m (q)."""
    def estimate(tau: np.ndarray, q: np.ndarray) -> float:
        t0 = model.gravity_torques(q, payload_kg=0.0)
        dt = model.gravity_torques(q, payload_kg=1.0) - t0
        return float(np.dot(dt, tau - t0) / max(np.dot(dt, dt), 1e-12))
    return estimate
