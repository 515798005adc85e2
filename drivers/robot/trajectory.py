"""Time-optimal, jerk-limited joint trajectories through waypoints (Ruckig), and an independent check of the samples.

Each segment runs rest to rest and phase-synchronised, so every joint follows the straight joint-space line between
waypoints (the path `CollisionChecker.check_motion` verifies). Each segment is slowed to a whole number of sample
periods so the whole trajectory lies on one uniform clock (t = k·dt), as a controller streaming setpoints wants.
Limits are the arm's × an override s in (0, 1]: velocity × s, acceleration × s², jerk × s³, which stretches the
time-optimal motion by exactly 1/s along the same path. Units: rad, s.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from drivers.errors import LimitViolation
from drivers.robot.model import ArmModel
from drivers.types import JointTrajectory

DEFAULT_DT_S = 0.004
#: The longest trajectory `plan_trajectory` samples (s). No move of a rig lasts minutes; a longer plan is a mistake
#: (an override near 0), refused before sampling, so memory stays bounded: 600 s × 250 Hz × 7 joints × 3 × 8 B ≈ 25 MB.
MAX_DURATION_S = 600.0
CHECK_TOL = 1e-6  # relative slack of `check_trajectory`, for floating-point rounding only


def scaled_limits(model: ArmModel, override: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(velocity, acceleration, jerk) limits at `override` in (0, 1]."""
    if not 0.0 < override <= 1.0:
        raise ValueError(f"override must be in (0, 1], got {override}")
    return model.vmax * override, model.amax * override ** 2, model.jmax * override ** 3


def _segment(otg: Ruckig, a: np.ndarray, b: np.ndarray, limits) -> Trajectory:
    inp = InputParameter(len(a))
    inp.current_position, inp.target_position = a.tolist(), b.tolist()
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * len(a)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (x.tolist() for x in limits)
    inp.synchronization = Synchronization.Phase
    traj = Trajectory(len(a))
    if otg.calculate(inp, traj) != Result.Working:
        raise RuntimeError(f"Ruckig failed on segment {a} → {b}")
    return traj


def _sample(traj: Trajectory, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Samples on t = k·dt, k = 1..n, of the segment slowed to n·dt = ⌈T/dt⌉·dt.

    Slowing by c = T / (n·dt) ≤ 1 is an exact time scaling, q(c·t): velocities scale by c, accelerations by c²,
    jerks by c³, so every limit still holds and the path stays the same straight line. (Ruckig's minimum_duration
    would instead give up phase synchronisation.)
    """
    n = max(1, math.ceil(traj.duration / dt - 1e-9))
    c = traj.duration / (n * dt)
    ts = np.arange(1, n + 1) * dt
    # One flat pass over Ruckig's (position, velocity, acceleration) lists: building arrays from the nested lists
    # cost twice the sampling itself (every move of every cycle is sampled here).
    at, flat = traj.at_time, itertools.chain.from_iterable
    dof = traj.degrees_of_freedom
    qva = np.fromiter(flat(flat(at(t)) for t in (c * ts).tolist()), dtype=float, count=n * 3 * dof).reshape(n, 3, dof)
    pos, vel, acc = qva[:, 0], qva[:, 1], qva[:, 2]
    return ts, pos, vel * c, acc * c * c


def trajectory_duration(waypoints: Sequence[Sequence[float]], model: ArmModel, override: float = 1.0) -> float:
    """The time-optimal duration (s) of the rest-to-rest path through `waypoints` at `override`, without sampling."""
    pts = [np.asarray(w, dtype=float) for w in waypoints]
    limits = scaled_limits(model, override)
    otg = Ruckig(model.dof)
    return float(sum(_segment(otg, a, b, limits).duration for a, b in zip(pts[:-1], pts[1:])
                     if np.max(np.abs(b - a)) >= 1e-12))


def plan_trajectory(waypoints: Sequence[Sequence[float]], model: ArmModel, override: float = 1.0,
                    dt: float = DEFAULT_DT_S, max_duration_s: float = MAX_DURATION_S) -> JointTrajectory:
    """Sampled trajectory through `waypoints` (the first is the start), stopping at each one.

    Raises LimitViolation (what="waypoint k: <joint>") before planning when a waypoint is outside the joint range,
    and (what="duration") before sampling when the whole motion would take longer than `max_duration_s`.
    """
    if dt <= 0:
        raise ValueError(f"dt must be positive, got {dt}")
    pts = [np.asarray(w, dtype=float) for w in waypoints]
    if not pts:
        raise ValueError("no waypoints")
    for k, w in enumerate(pts):
        model.check_limits(w, f"waypoint {k}")
    limits = scaled_limits(model, override)
    otg = Ruckig(model.dof)
    segments = [(b, _segment(otg, a, b, limits)) for a, b in zip(pts[:-1], pts[1:]) if np.max(np.abs(b - a)) >= 1e-12]
    total = sum(seg.duration for _, seg in segments)
    if total > max_duration_s:
        raise LimitViolation(f"the motion would take {total:.1f} s at override {override:g}, more than the "
                             f"{max_duration_s:g} s allowed; raise the override", device=model.name,
                             what="duration", limit=max_duration_s, value=total)
    times, pos, vel, acc = [np.zeros(1)], [pts[0][None]], [np.zeros((1, model.dof))], [np.zeros((1, model.dof))]
    k0 = 0  # samples so far: times stay exact multiples of dt
    for b, seg in segments:
        ts, p_, v_, a_ = _sample(seg, dt)
        p_[-1], v_[-1], a_[-1] = b, 0.0, 0.0  # exact rest at the waypoint, whatever the rounding
        times.append((k0 + np.arange(1, len(ts) + 1)) * dt)
        pos.append(p_)
        vel.append(v_)
        acc.append(a_)
        k0 += len(ts)
    return JointTrajectory(np.concatenate(times), np.concatenate(pos), np.concatenate(vel), np.concatenate(acc))


def check_trajectory(traj: JointTrajectory, model: ArmModel, override: float = 1.0, tol: float = CHECK_TOL) -> None:
    """Verify a sampled trajectory against the joint range and the scaled limits, from the samples alone.

    Sampled velocities and accelerations are checked directly, and finite differences bound what happens between
    samples: by the mean value theorem |Δq/Δt| ≤ max|v|, |Δv/Δt| ≤ max|a| and |Δa/Δt| ≤ max|jerk| over each interval.
    Raises LimitViolation naming the joint, the quantity and the sample time.
    """
    vmax, amax, jmax = scaled_limits(model, override)
    t, q, v, a = traj.time_s, traj.positions, traj.velocities, traj.accelerations
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise ValueError("trajectory times must increase strictly")

    def fail(kind: str, values: np.ndarray, limit: np.ndarray, times: np.ndarray, unit: str) -> None:
        excess = np.abs(values) - limit * (1 + tol) - 1e-12
        if np.any(excess > 0):
            k, j = np.unravel_index(int(np.argmax(excess / limit)), excess.shape)
            name = model.joint_names[j]
            raise LimitViolation(
                f"{kind} of joint {name} is {abs(values[k, j]):.6g} {unit} at t = {times[k]:.3f} s, above its "
                f"{limit[j]:.6g} {unit} limit (override {override:g})", device=model.name,
                what=f"{name} {kind} at t={times[k]:.3f} s", limit=float(limit[j]), value=float(abs(values[k, j])))

    below = q < model.lower - 1e-9
    above = q > model.upper + 1e-9
    if np.any(below | above):
        k, j = np.argwhere(below | above)[0]
        name = model.joint_names[j]
        raise LimitViolation(
            f"position of joint {name} is {q[k, j]:.6g} rad at t = {t[k]:.3f} s, outside "
            f"[{model.lower[j]:.6g}, {model.upper[j]:.6g}] rad", device=model.name,
            what=f"{name} position at t={t[k]:.3f} s", limit=(float(model.lower[j]), float(model.upper[j])),
            value=float(q[k, j]))
    fail("velocity", v, vmax, t, "rad/s")
    fail("acceleration", a, amax, t, "rad/s²")
    mid = t[:-1]
    fail("velocity (finite difference)", np.diff(q, axis=0) / dt[:, None], vmax, mid, "rad/s")
    fail("acceleration (finite difference)", np.diff(v, axis=0) / dt[:, None], amax, mid, "rad/s²")
    fail("jerk (finite difference)", np.diff(a, axis=0) / dt[:, None], jmax, mid, "rad/s³")
