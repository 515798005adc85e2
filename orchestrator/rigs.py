"""Choosing and building the rig a run uses: `--rig sim` (the simulated lab with its defaults), `--rig sim-kst` (the
same lab with both arms behind the KST protocol on loopback) or a rig file.

A rig file is TOML. `backend = "sim"` or `"sim-kst"` selects the simulated lab and every other key configures it
(drivers.rigs.sim.SimRigConfig / drivers.rigs.sim_kst.SimKstRigConfig); `backend = "lab"` is a real lab with a
backend per device (drivers.rigs.lab.LabRigConfig). Unknown keys and bad values are errors naming the key. The rig
comes back not connected: the engine connects every device when it starts and reports every failure together
(ConnectErrors).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
from pydantic import ValidationError

from protocols.schema import describe_errors

if TYPE_CHECKING:
    from drivers.rigs.bundle import Rig


class RigConfigError(ValueError):
    """A rig choice or rig file that cannot be used; the message names the file, the key and the fix."""


def _config_class(backend: object, source: str):
    from drivers.rigs.lab import LabRigConfig
    from drivers.rigs.sim import SimRigConfig
    from drivers.rigs.sim_kst import SimKstRigConfig

    classes = {"sim": SimRigConfig, "sim-kst": SimKstRigConfig, "lab": LabRigConfig}
    if backend not in classes:
        raise RigConfigError(f"{source}: backend = {backend!r} is not available; known backends: "
                             f"{', '.join(repr(k) for k in classes)}")
    return classes[backend]


def load_rig_config(choice: str | None) -> dict:
    """The resolved rig configuration (a JSON-ready dict, as the manifest stores it)."""
    if choice in (None, "sim", "sim-kst"):
        return _config_class(choice or "sim", "--rig")().model_dump(mode="json")
    path = Path(choice)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise RigConfigError(f"{choice}: cannot read rig file ({e.strerror}); use --rig sim or a TOML file") from e
    except tomllib.TOMLDecodeError as e:
        raise RigConfigError(f"{choice}: not valid TOML: {e}") from e
    cls = _config_class(data.get("backend", "sim"), choice)
    try:
        return cls.model_validate(data).model_dump(mode="json")
    except ValidationError as e:
        raise RigConfigError(describe_errors(e, choice, "rig file")) from e


def check_rig(rig: dict, protocol) -> list[list[float]]:
    """Check the rig against the protocol before anything moves: positions and viewpoints exist, every pose is
    reachable within the joint, torque and collision limits. Returns the commanded points (box frame, m)."""
    from drivers.errors import LimitViolation
    from drivers.rigs.lab import check_lab_rig
    from drivers.rigs.motion import arm_models, solve_poses

    cfg = _config_class(rig.get("backend", "sim"), "rig").model_validate(rig)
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
        if cfg.backend == "lab":
            check_lab_rig(cfg)
        models = arm_models(cfg.description)
        poses = solve_poses(cfg.description, models, cfg.max_payload_kg)
        check_move_times(poses, protocol, models)
    except LimitViolation as e:
        raise RigConfigError(f"rig check failed before anything moved: {e}") from e
    except ValueError as e:
        raise RigConfigError(f"rig check failed before anything moved: {e}") from e
    return points[:protocol.positions.count].tolist()


def protocol_moves(poses, protocol) -> list[tuple[str, str, list[np.ndarray]]]:
    """Every move the engine makes in a cycle of this protocol, as (arm, step, waypoints), at every position."""
    moves = [("dump", "dig", [poses.dump_home, poses.dig_lift, poses.dig, poses.dig_lift])]
    for p in range(1, protocol.positions.count + 1):
        moves += [("dump", f"move to position {p}", [poses.dig_lift, poses.approach[p], poses.hold[p]]),
                  ("dump", f"dump at position {p}", [poses.hold[p], poses.tip[p], poses.approach[p], poses.dig_lift])]
    views = [poses.camera_home, *(poses.views[v] for v in protocol.camera.viewpoints), poses.camera_home]
    moves += [("camera", "photograph", [a, b]) for a, b in zip(views[:-1], views[1:])]
    return moves


def check_move_times(poses, protocol, models: dict) -> None:
    """Every move of the protocol fits `motion.max_move_s` at `motion.velocity_override`; else RigConfigError
    naming the move, its time and the fix (before anything is planned for real, sampled or moved)."""
    from drivers.robot.trajectory import trajectory_duration

    m = protocol.motion
    for arm, step, waypoints in protocol_moves(poses, protocol):
        t = trajectory_duration(waypoints, models[arm], m.velocity_override)
        if t > m.max_move_s:
            raise RigConfigError(f"motion: the {arm} arm's '{step}' move takes {t:.1f} s at velocity_override = "
                                 f"{m.velocity_override:g}, over motion.max_move_s = {m.max_move_s:g} s; raise "
                                 f"motion.velocity_override or motion.max_move_s")


def build_rig(rig: dict, seed: int) -> tuple[Rig, Callable[[np.ndarray, np.ndarray], float]]:
    """Build the rig for one worker, not connected (the engine connects it; the caller closes it), and a payload
    estimator from the dumping arm's hold torques."""
    from drivers.rigs.lab import build_lab_rig
    from drivers.rigs.sim import build_sim_rig
    from drivers.rigs.sim_kst import build_sim_kst_rig

    cfg = _config_class(rig.get("backend", "sim"), "rig").model_validate(rig)
    builders = {"sim": build_sim_rig, "sim-kst": build_sim_kst_rig, "lab": build_lab_rig}
    built = builders[cfg.backend](cfg, seed=seed)
    return built, payload_estimator(built.models["dump"])


def payload_estimator(model) -> Callable[[np.ndarray, np.ndarray], float]:
    """Least-squares payload from joint torques at the arm's current pose: τ = τ₀(q) + m · ∂τ/∂m (q)."""
    def estimate(tau: np.ndarray, q: np.ndarray) -> float:
        t0 = model.gravity_torques(q, payload_kg=0.0)
        dt = model.gravity_torques(q, payload_kg=1.0) - t0
        return float(np.dot(dt, tau - t0) / max(np.dot(dt, dt), 1e-12))
    return estimate
