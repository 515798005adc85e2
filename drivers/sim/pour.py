"""The pour: the bucket's content as dynamic spheres from the moment the tipping bucket would move it until they have
settled, then baked into the pile (/work/shared/reference/granular-sim.md), with the load cells' true forces recorded
along the way.

`PourMixin` is the pouring half of `drivers.sim.world.SimWorld`. It owns the particles (a pool of bodies reused from
dump to dump, parked far below the lab between dumps), the dump in flight, its settling and spill checks, and the
contact bookkeeping that turns the dump's contacts into corner forces (the per-step selection is
`drivers.sim.contacts`); the collision groups that keep the particles from testing needless pairs are declared here
too, since the pour is what needs them. The solver and the settling thresholds are the rig's `[physics]` section
(`drivers.sim.physics.PhysicsConfig`, `self.physics`). The world supplies the client, the bucket, the pile and its
height field, the clock and the truth.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation, Slerp

from drivers.sim.contacts import _DYNAMIC, _FROZEN_ROLE, _OTHER, rows_load, support_rows
from drivers.sim.physics import DT
from drivers.sim.pile import G, plate_reactions

CONTACT_BREAKING_M = 0.002

# Collision groups (bit masks): a pair collides when each one's group is in the other's mask.
_ENV, _PARTICLE, _ARM, _FROZEN = 1, 2, 4, 8
_ENV_MASK = _PARTICLE   # statics never meet each other: the box around the height field would test all its triangles
_PARTICLE_MASK = _ENV | _PARTICLE | _FROZEN

Pose4 = np.ndarray
PoseSource = Callable[[float], Pose4] | Sequence[tuple[float, Pose4]]


@dataclass(frozen=True)
class PourResult:
    """What one pour did. Masses kg: poured = bucket − retained (still in the bucket) = landed + spill.
    `duration_s` is the simulated time it took: the motion, or longer when the material was still moving at its end
    (`settle_s` of it); `steps` the physics steps it took (the pour's cost); `wall_s` the host time per phase (spawn,
    physics, contacts, checks, bake), for benchmarks."""

    bucket_kg: float
    poured_kg: float
    landed_kg: float
    spill_kg: float
    retained_kg: float
    duration_s: float
    settle_s: float
    n_particles: int
    n_spilled: int
    settled: bool
    t_start_s: float
    steps: int = 0
    wall_s: dict = field(default_factory=dict)


@dataclass
class _Window:
    """A recorded pour: true corner forces (k, 4) N at sim times (k,) s."""

    t0: float
    t1: float
    times: np.ndarray
    forces: np.ndarray


class _Dump:
    """The particles of the dump in flight: pooled body ids and their per-particle state."""

    def __init__(self, ids: np.ndarray, bins: np.ndarray, mass: np.ndarray, radius: np.ndarray) -> None:
        self.ids = ids
        self.bins = bins
        self.mass = mass
        self.radius = radius
        n = len(ids)
        self.dynamic = np.ones(n, dtype=bool)
        self.frozen = np.zeros(n, dtype=bool)
        self.spilled = np.zeros(n, dtype=bool)
        self.slow = np.zeros(n, dtype=int)
        self.pos = np.zeros((n, 3))


class PourMixin:
    """SimWorld's pour. Mixed into `SimWorld`, whose `__init__` sets the particle state used here (`_pool`,
    `_all_particles`, `_park_slot`, `_roles`) and whose scene gives the rest: `_cid`, `material`, `_rng` (the seed's
    particle stream), the box frame (`_box_o`, `_box_R`), the bucket (`_bucket_T`, `_cavity`, `_place_bucket`), the
    pile (`pile`, `_write_heightfield`), the sphere shapes and the clock, history and truth a pour advances."""

    # ------------------------------------------------------------------ contact roles and the start of a pour
    def _set_role(self, body: int, role: int) -> None:
        """What `body` is to the contact bookkeeping (`_dynamic_load`): a support carries load into the box."""
        if body >= len(self._roles):
            self._roles.extend(bytes(body + 1 - len(self._roles) + 64))
        self._roles[body] = role

    def _spawn_tilt_rad(self, mass_kg: float) -> float:
        """Tilt (angle of the bucket's z from vertical) at which the content starts to move, less a margin.

        Granular content rides in the bucket as a block until its surface, level when carried, is tipped past the
        angle of repose; a heaped load (more than the struck volume) already has slopes at the angle of repose and
        moves at once. Spawning the margin earlier lets the particles settle in the bucket before they flow.
        """
        lx, ly, depth = 2 * self._cavity[0], 2 * self._cavity[1], self._cavity[2]
        heaped = mass_kg / self.material.bulk_density_kg_m3 > lx * ly * depth
        start = 0.0 if heaped else math.radians(self.material.angle_of_repose_deg)
        return max(0.0, start - math.radians(self.physics.spawn_margin_deg))

    # ------------------------------------------------------------------ particles
    def _acquire(self, b: int, mass: float) -> int:
        c = self._cid
        free = self._pool.setdefault(b, [])
        if free:
            body = free.pop()
            pb.changeDynamics(body, -1, mass=float(mass), physicsClientId=c)
        else:
            mat = self.material
            slot = len(self._all_particles)
            body = pb.createMultiBody(float(mass), self._sphere_shapes[b], -1, basePosition=_park_position(slot),
                                      useMaximalCoordinates=True, physicsClientId=c)
            self._park_slot[body] = slot
            pb.changeDynamics(body, -1, lateralFriction=math.sqrt(mat.lateral_friction),
                              rollingFriction=mat.rolling_friction_m, spinningFriction=mat.spinning_friction_m,
                              restitution=math.sqrt(mat.restitution),
                              activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c)
            self._all_particles.append(body)
            self._own_bodies.add(body)
        # Dynamic before the filter change: pybullet re-adds the body to the world, as dynamic only if it is now.
        pb.setCollisionFilterGroupMask(body, -1, _PARTICLE, _PARTICLE_MASK, physicsClientId=c)
        self._set_role(body, _DYNAMIC)
        return body

    def _release(self, body: int, b: int) -> None:
        c = self._cid
        pb.setCollisionFilterGroupMask(body, -1, 0, 0, physicsClientId=c)
        pb.changeDynamics(body, -1, mass=0.0, physicsClientId=c)
        pb.resetBasePositionAndOrientation(body, _park_position(self._park_slot[body]), [0, 0, 0, 1],
                                           physicsClientId=c)
        pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._set_role(body, _OTHER)
        self._pool[b].append(body)

    def _freeze(self, body: int) -> None:
        """Make a settled particle static: it still carries newer particles but leaves the solver and its pairs
        with the box, the pile and other frozen particles (collision filter: frozen meets dynamic only)."""
        c = self._cid
        pb.setCollisionFilterGroupMask(body, -1, _FROZEN, _PARTICLE, physicsClientId=c)
        pb.changeDynamics(body, -1, mass=0.0, physicsClientId=c)
        pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._set_role(body, _FROZEN_ROLE)

    def _lattice(self, n: int, r_max: float) -> np.ndarray:
        """(n, 3) sphere centres in the bucket frame: offset (face-centred) layers from the cavity floor up, each
        layer's sites in random order; above the opening the layers shrink at the angle of repose (a heap)."""
        s = 2.02 * r_max
        hx, hy, depth = self._cavity
        dz = s / math.sqrt(2.0)
        inv_tan = 1.0 / self.material.tan_repose
        out: list[np.ndarray] = []
        total = 0
        z = -depth + r_max * 1.01
        layer = 0
        while total < n:
            shrink = max(0.0, z) * inv_tan
            off = 0.5 * s * (layer % 2)
            ax = hx - r_max * 1.01 - shrink
            ay = hy - r_max * 1.01 - shrink
            xs = np.arange(-ax + off, ax + 1e-9, s) if ax > 0 else np.zeros(1)
            ys = np.arange(-ay + off, ay + 1e-9, s) if ay > 0 else np.zeros(1)
            if len(xs) == 0:
                xs = np.zeros(1)
            if len(ys) == 0:
                ys = np.zeros(1)
            gx, gy = np.meshgrid(xs, ys)
            pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
            out.append(pts[self._rng.permutation(len(pts))])
            total += len(pts)
            z += dz
            layer += 1
        return np.concatenate(out)[:n]

    def _spawn(self, v: np.ndarray, w: np.ndarray) -> _Dump:
        bins, mass = self.material.particles_for(self._content_kg, self._rng)
        radii = self.material.bin_radii_m()[bins]
        r_max = float(self.material.bin_radii_m().max())
        local = self._lattice(len(bins), r_max)
        # Random packing: each sphere moves within the slack its site leaves it.
        slack = np.maximum(1.01 * r_max - radii, 0.0)[:, None]
        local = local + self._rng.uniform(-1, 1, local.shape) * slack
        T = self._bucket_T
        world = local @ T[:3, :3].T + T[:3, 3]
        ids = np.empty(len(bins), dtype=int)
        c = self._cid
        # The spawned grains move with the bucket: v + ω × r.
        vels = (v + np.cross(w, world - T[:3, 3])).tolist()
        for i, (b, m, p, vel) in enumerate(zip(bins.tolist(), mass.tolist(), world.tolist(), vels)):
            body = self._acquire(b, m)
            ids[i] = body
            pb.resetBasePositionAndOrientation(body, p, [0, 0, 0, 1], physicsClientId=c)
            pb.resetBaseVelocity(body, vel, [0, 0, 0], physicsClientId=c)
        dump = _Dump(ids, bins, mass, radii)
        dump.pos = world
        self._dump = dump
        return dump

    # ------------------------------------------------------------------ pour
    def _pose_table(self, bucket_poses: PoseSource, duration_s: float, n: int) -> np.ndarray:
        """(n + 1, 4, 4) bucket poses at the step times k·DT, k = 0..n (clamped to [0, duration_s])."""
        t = np.minimum(np.arange(n + 1) * DT, duration_s)
        if callable(bucket_poses):
            return np.stack([np.asarray(bucket_poses(float(tk)), dtype=float) for tk in t])
        seq = list(bucket_poses)
        if not seq:
            raise ValueError("pour: bucket_poses is empty")
        ts = np.array([float(tk) for tk, _ in seq])
        if np.any(np.diff(ts) <= 0):
            raise ValueError("pour: pose times must increase")
        mats = np.stack([np.asarray(T, dtype=float) for _, T in seq])
        out = np.tile(np.eye(4), (n + 1, 1, 1))
        if len(seq) == 1:
            out[:] = mats[0]
            return out
        tc = np.clip(t, ts[0], ts[-1])
        out[:, :3, :3] = Slerp(ts, Rotation.from_matrix(mats[:, :3, :3]))(tc).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(tc, ts, mats[:, k, 3])
        return out

    def pour(self, bucket_poses: PoseSource, duration_s: float) -> PourResult:
        """Move the bucket along `bucket_poses` for `duration_s` s while the content pours, settle, bake the landed
        material into the pile and advance the clock by the simulated time used.

        `bucket_poses` is a function of the time since the pour's start (s) giving the 4 × 4 world pose of the
        bucket frame, or a sequence of (time, pose) pairs, interpolated (slerp). The content becomes particles (at
        the bucket's pose, randomly packed) once the bucket tilts far enough to move it; physics then decides where
        each lands: on the pile, in the box, or outside it (spill, removed). The dump ends when no particle moves
        faster than `physics.settle_speed_m_s` after the motion, or `physics.settle_cap_s` after it.
        """
        if duration_s < 0:
            raise ValueError(f"pour: duration_s must be >= 0, got {duration_s}")
        c = self._cid
        self._isolate_foreign_bodies()
        wall = {"spawn": 0.0, "physics": 0.0, "contacts": 0.0, "checks": 0.0, "bake": 0.0}
        t0 = self._t
        content = self._content_kg
        motion_steps = int(math.ceil(duration_s / DT - 1e-9))
        phys = self.physics
        check_every, contact_every = phys.check_every_steps, phys.contact_every_steps
        cap_steps = motion_steps + int(math.ceil(phys.settle_cap_s / DT))
        Ts = self._pose_table(bucket_poses, duration_s, motion_steps)
        rot = Rotation.from_matrix(Ts[:, :3, :3])
        quat = rot.as_quat()
        vel = np.zeros((motion_steps + 1, 3))
        omega = np.zeros((motion_steps + 1, 3))
        if motion_steps:
            # The bucket moves from pose k to pose k + 1 during step k: v = Δp/Δt, ω = rotvec(R₊ Rᵀ)/Δt (world).
            vel[:-1] = np.diff(Ts[:, :3, 3], axis=0) / DT
            omega[:-1] = (rot[1:] * rot[:-1].inv()).as_rotvec() / DT
        tilt = np.arccos(np.clip(Ts[:, 2, 2], -1.0, 1.0))
        spawn_at = np.flatnonzero(tilt >= self._spawn_tilt_rad(content)) if content > 0 else np.zeros(0, dtype=int)
        statics_before = self._static_forces()
        times: list[float] = [t0]
        forces: list[np.ndarray] = [statics_before]
        dump: _Dump | None = None
        settled = False
        box_inv_R = self._box_R.T
        if len(spawn_at) == 0:
            # Nothing pours: the bucket only moves, the box keeps its statics.
            k = motion_steps
            self._place_bucket(Ts[-1], np.zeros(3), np.zeros(3), quat[-1])
        else:
            k = int(spawn_at[0])
            k_spawn = k
            self._place_bucket(Ts[k], vel[k], omega[k], quat[k])
            if k > 0:
                times.append(t0 + k * DT)
                forces.append(statics_before)
            tic = time.perf_counter()
            dump = self._spawn(vel[k], omega[k])
            wall["spawn"] += time.perf_counter() - tic
            self._frozen_cache = np.zeros(4)
            in_box_seen = False
            while k < cap_steps:
                if 0 < k <= motion_steps:
                    self._place_bucket(Ts[k], vel[k], omega[k], quat[k])
                tic = time.perf_counter()
                pb.stepSimulation(physicsClientId=c)
                wall["physics"] += time.perf_counter() - tic
                k += 1
                if contact_every == 1 or k % contact_every == 0:
                    # Once material is in the box the trace is read from the contacts (the logger interpolates
                    # between samples when they are read only every few steps).
                    tic = time.perf_counter()
                    load = self._dynamic_load() if in_box_seen else self._frozen_cache
                    forces.append(statics_before + load)
                    times.append(t0 + k * DT)
                    wall["contacts"] += time.perf_counter() - tic
                if k % check_every == 0:
                    tic = time.perf_counter()
                    in_box_seen |= self._check(dump, box_inv_R, k >= motion_steps)
                    wall["checks"] += time.perf_counter() - tic
                    if self._settled_now:
                        settled = True
                        break
        # The material is at rest (or out of time) at t_end; the bucket may still be moving away, which takes no
        # physics: it no longer meets any particle.
        t_end = t0 + k * DT
        sim_s = max(k, motion_steps) * DT
        tic = time.perf_counter()
        landed, spill, retained, n, n_spill = self._finish(dump, box_inv_R)
        wall["bake"] += time.perf_counter() - tic
        self.set_bucket_pose(None)
        self._t = t0 + sim_s
        statics_after = self._static_forces()
        if times[-1] < t_end:
            times.append(t_end)
            forces.append(statics_after)
        else:
            forces[-1] = statics_after
        self._windows.append(_Window(t0, t_end, np.array(times), np.array(forces)))
        self._statics.append((t_end, statics_after))
        self._prune_history()
        self._content_kg = retained
        self._spill_fill_kg += spill
        self._spill_run_kg += spill
        self._dumps_in_fill += 1
        self.pours += 1
        self._last_pour = {"bucket_mass_kg": content, "landed_kg": landed, "spill_kg": spill,
                           "retained_kg": retained, "n_particles": n}
        return PourResult(bucket_kg=content, poured_kg=content - retained, landed_kg=landed, spill_kg=spill,
                          retained_kg=retained, duration_s=sim_s, settle_s=max(0.0, (t_end - t0) - duration_s),
                          n_particles=n, n_spilled=n_spill, settled=settled or dump is None, t_start_s=t0,
                          steps=0 if dump is None else k - k_spawn, wall_s=wall)

    def _to_box(self, p_world: np.ndarray, box_inv_R: np.ndarray) -> np.ndarray:
        return (p_world - self._box_o) @ box_inv_R.T

    def _read_positions(self, dump: _Dump) -> np.ndarray:
        """Refresh the positions of the dump's dynamic particles; returns their indices."""
        c = self._cid
        live = np.flatnonzero(dump.dynamic)
        if len(live):
            get = pb.getBasePositionAndOrientation
            dump.pos[live] = [get(body, physicsClientId=c)[0] for body in dump.ids[live].tolist()]
        return live

    def _speeds(self, dump: _Dump, idx: np.ndarray) -> np.ndarray:
        c = self._cid
        get = pb.getBaseVelocity
        v = np.array([get(body, physicsClientId=c)[0] for body in dump.ids[idx].tolist()]).reshape(-1, 3)
        return np.sqrt((v * v).sum(axis=1))

    def _in_bucket(self, p_world: np.ndarray, margin: float) -> np.ndarray:
        T = self._bucket_T
        loc = (p_world - T[:3, 3]) @ T[:3, :3]
        hx, hy, depth = self._cavity
        return ((np.abs(loc[:, 0]) <= hx + margin) & (np.abs(loc[:, 1]) <= hy + margin) & (loc[:, 2] >= -depth - margin)
                & (loc[:, 2] <= margin))

    def _check(self, dump: _Dump, box_inv_R: np.ndarray, motion_done: bool) -> bool:
        """Every `physics.check_every_steps` steps (25 ms): remove spill, freeze particles that have come to rest in
        the box, and decide whether the dump has settled (`_settled_now`): no dynamic particle faster than
        `physics.settle_speed_m_s`, and, while the bucket still
        moves, none left in it. Returns whether any dynamic particle is in the box at or below its rim (from then on
        the contacts are read every step)."""
        box = self.rig.box
        live = self._read_positions(dump)
        self._settled_now = True
        if len(live) == 0:
            return True
        p_box = self._to_box(dump.pos[live], box_inv_R)
        r = dump.radius[live]
        w = box.wall_m
        over = ((p_box[:, 0] >= -w) & (p_box[:, 0] <= box.length_m + w) & (p_box[:, 1] >= -w)
                & (p_box[:, 1] <= box.width_m + w))
        below_rim = p_box[:, 2] <= box.depth_m + r
        # Spill: beside the box below its rim (it cannot get in any more) or under its floor.
        spill = (~over & below_rim) | (p_box[:, 2] < -w - r)
        for i in live[spill]:
            self._release(int(dump.ids[i]), int(dump.bins[i]))
        dump.dynamic[live[spill]] = False
        dump.spilled[live[spill]] = True
        in_bucket = self._in_bucket(dump.pos[live], 0.01) & ~spill
        inside = over & ~spill & below_rim & ~in_bucket
        if not motion_done and in_bucket.any():
            # Material still rides in the moving bucket: only the particles that may freeze need a speed.
            self._settled_now = False
            need = inside
        else:
            need = ~spill
        speed = np.zeros(len(live))
        speed[need] = self._speeds(dump, live[need])
        slow = inside & (speed < self.physics.freeze_speed_m_s)
        dump.slow[live] = np.where(slow, dump.slow[live] + 1, 0)
        now_frozen = slow & (dump.slow[live] >= 2)
        freeze = live[now_frozen]
        for i in freeze:
            self._freeze(int(dump.ids[i]))
        dump.dynamic[freeze] = False
        dump.frozen[freeze] = True
        if self._settled_now:
            self._settled_now = float(speed[need & ~now_frozen].max(initial=0.0)) < self.physics.settle_speed_m_s
        if len(freeze):
            self._frozen_cache = self._frozen_load(dump)
        return bool(inside.any())

    def _frozen_load(self, dump: _Dump) -> np.ndarray:
        """Corner forces (4,) N of the dump's frozen particles: static, so their weight rests where they are."""
        if not dump.frozen.any():
            return np.zeros(4)
        p = self._to_box(dump.pos[dump.frozen], self._box_R.T)
        wgt = dump.mass[dump.frozen] * G
        box = self.rig.box
        return plate_reactions(box, wgt.sum(), (wgt * (p[:, 0] - box.length_m / 2)).sum(),
                               (wgt * (p[:, 1] - box.width_m / 2)).sum())

    def _dynamic_load(self) -> np.ndarray:
        """Corner forces (4,) N of the dump: weight of its frozen particles + forces of the dynamic ones on the box,
        the pile and the frozen ones, from the contacts of this step (drivers.sim.contacts)."""
        rows = support_rows(self._cid, self._roles)
        if not rows:
            return self._frozen_cache
        return self._frozen_cache + rows_load(rows, self.rig.box, self._box_o, self._box_R)

    def _finish(self, dump: _Dump | None, box_inv_R: np.ndarray) -> tuple[float, float, float, int, int]:
        """Sort the dump's particles into landed (baked into the pile), retained (still in the bucket) and spill,
        return the particles to the pool. Returns (landed kg, spill kg, retained kg, particles, spilled)."""
        if dump is None:
            return 0.0, 0.0, self._content_kg, 0, 0
        c, box = self._cid, self.rig.box
        self._read_positions(dump)
        for i in np.flatnonzero(dump.frozen):
            dump.pos[i] = pb.getBasePositionAndOrientation(int(dump.ids[i]), physicsClientId=c)[0]
        alive = ~dump.spilled
        p_box = self._to_box(dump.pos, box_inv_R)
        w = box.wall_m
        over = ((p_box[:, 0] >= -w) & (p_box[:, 0] <= box.length_m + w) & (p_box[:, 1] >= -w)
                & (p_box[:, 1] <= box.width_m + w))
        in_bucket = alive & self._in_bucket(dump.pos, 0.005) & ~dump.frozen
        landed = alive & ~in_bucket & over & (p_box[:, 2] >= -w - dump.radius) & (p_box[:, 2] <= box.depth_m + 0.05)
        spill = ~landed & ~in_bucket
        xy = np.clip(p_box[landed, :2], 0.0, [box.length_m, box.width_m])
        self.pile.deposit(xy, dump.mass[landed], dump.radius[landed])
        self.pile.relax()
        self._write_heightfield()
        for i in range(len(dump.ids)):
            if not dump.spilled[i]:
                self._release(int(dump.ids[i]), int(dump.bins[i]))
        return (float(dump.mass[landed].sum()), float(dump.mass[spill].sum()), float(dump.mass[in_bucket].sum()),
                len(dump.ids), int(spill.sum()))


def _park_position(slot: int) -> list[float]:
    """A pooled particle's own place far below the lab, so parked particles never overlap anything."""
    return [20.0 + 0.05 * (slot % 50), 0.05 * (slot // 50), -10.0]


__all__ = ["PourMixin", "PourResult", "PoseSource"]
