"""Inverse kinematics on Pinocchio: damped least squares (Levenberg–Marquardt) on the SE(3) error, joints clamped to
their ranges, restarted from several deterministic seeds.

The error is log6(oMf⁻¹ · oMtarget), the twist (in the frame's own axes) that carries the frame onto the target; its
Jacobian is -Jlog6(oMtarget⁻¹ · oMf) · J_local. With `free_tool_z` the rotation about the frame's own z axis is
dropped from the error (a camera may roll about its optical axis). Units: m, rad.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pinocchio as pin

from drivers.errors import LimitViolation
from drivers.robot.model import ArmModel

SEED_COUNT = 12  # restarts besides the caller's seed and home
MAX_STEP_RAD = 0.3  # largest joint step per iteration, keeps the linearisation honest far from the solution


def pose_error(model: ArmModel, q, target: np.ndarray, frame: str = "tool",
               free_tool_z: bool = False) -> tuple[float, float]:
    """(position error m, orientation error rad) of `frame` at `q` from `target` (4 × 4, world). With `free_tool_z`
    the orientation error is the angle between the frame's z axis and the target's."""
    t = model.fk(q, frame)
    pos = float(np.linalg.norm(t[:3, 3] - target[:3, 3]))
    if free_tool_z:
        rot = float(np.arccos(np.clip(t[:3, 2] @ target[:3, 2], -1.0, 1.0)))
    else:
        rot = float(np.linalg.norm(pin.log3(t[:3, :3].T @ target[:3, :3])))
    return pos, rot


def _seeds(model: ArmModel, seed) -> list[np.ndarray]:
    out = [] if seed is None else [np.clip(np.asarray(seed, dtype=float), model.lower, model.upper)]
    out.append(model.home_q.copy())
    rng = np.random.default_rng(20240611)  # fixed: the same target always gets the same answer
    span = model.upper - model.lower
    out += [model.lower + span * (0.15 + 0.7 * rng.random(model.dof)) for _ in range(SEED_COUNT)]
    return out


def _descend(model: ArmModel, fid: int, target: pin.SE3, q: np.ndarray, weight: np.ndarray, pos_tol: float,
             rot_tol: float, max_iter: int) -> tuple[np.ndarray, float, float]:
    m, d = model.pin_model, model.pin_data
    best = (q.copy(), np.inf, np.inf)
    stall = 0
    for _ in range(max_iter):
        pin.forwardKinematics(m, d, q)
        current = pin.updateFramePlacement(m, d, fid)
        i_m_t = current.actInv(target)
        err = pin.log6(i_m_t).vector * weight
        pos_err, rot_err = np.linalg.norm(err[:3]), np.linalg.norm(err[3:])
        if pos_err + rot_err < best[1] + best[2] - 1e-12:
            best, stall = (q.copy(), pos_err, rot_err), 0
        else:
            stall += 1
        if (pos_err < pos_tol and rot_err < rot_tol) or stall > 25:
            break
        J = pin.computeFrameJacobian(m, d, q, fid, pin.LOCAL)
        J = (pin.Jlog6(i_m_t.inverse()) @ J) * weight[:, None]
        # Levenberg–Marquardt damping grows with the error: large steps near the solution, safe ones far from it.
        lam = 1e-6 + 0.05 * float(err @ err)
        dq = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), err)
        n = np.linalg.norm(dq)
        if n > MAX_STEP_RAD:
            dq *= MAX_STEP_RAD / n
        q = np.clip(pin.integrate(m, q, dq), model.lower, model.upper)
    return best


def solve_ik(model: ArmModel, target: np.ndarray, what: str, seed: Sequence[float] | None = None, *,
             frame: str = "tool", pos_tol_m: float = 1e-4, rot_tol_rad: float = 1e-3, free_tool_z: bool = False,
             accept: Callable[[np.ndarray], None] | None = None, max_iter: int = 200) -> np.ndarray:
    """Joints putting `frame` at `target` (4 × 4 world pose), tried from `seed`, then home, then fixed restarts.

    `accept(q)` may raise LimitViolation to reject a converged solution (a collision, a torque): the next seed is then
    tried, and if every converged solution is rejected the first rejection is raised. When nothing converges,
    LimitViolation(what=what) reports the best residual, the target's distance from the shoulder and the arm's reach.
    """
    target = np.asarray(target, dtype=float)
    fid = model.frame_id(frame)
    goal = pin.SE3(target[:3, :3], target[:3, 3])
    weight = np.ones(6)
    if free_tool_z:
        weight[5] = 0.0
    best_res = (np.inf, np.inf)
    rejected: LimitViolation | None = None
    for q0 in _seeds(model, seed):
        q, _, _ = _descend(model, fid, goal, q0, weight, pos_tol_m * 0.5, rot_tol_rad * 0.5, max_iter)
        pos, rot = pose_error(model, q, target, frame, free_tool_z)
        if pos <= pos_tol_m and rot <= rot_tol_rad:
            if accept is None:
                return q
            try:
                accept(q)
                return q
            except LimitViolation as e:
                rejected = rejected or e
                continue
        if pos + rot < sum(best_res):
            best_res = (pos, rot)
    if rejected is not None:
        raise rejected
    dist = float(np.linalg.norm(target[:3, 3] - model.shoulder_m))
    raise LimitViolation(
        f"{what}: no joint solution reaches {np.round(target[:3, 3], 3).tolist()} m (world); best residual "
        f"{best_res[0] * 1000:.1f} mm / {np.degrees(best_res[1]):.1f}° (tolerance {pos_tol_m * 1000:g} mm / "
        f"{np.degrees(rot_tol_rad):.2g}°); the point is {dist:.3f} m from the shoulder, reach {model.reach_m:.3f} m",
        device=model.name, what=what, limit=model.reach_m, value=best_res[0])
