"""The one simulated lab every sim device shares: a PyBullet client with the box, the pile, the bin and the bucket,
the simulated clock and the exact truth.

`SimWorld` is one object made of three modules, one concern each: this one (the client, the scene's bodies, the clock,
the truth and the load cells' history), `drivers.sim.pour` (`PourMixin`: a dump's particles, from the tipping bucket
until they settle and are baked into the pile) and `drivers.sim.render` (`RenderMixin`: the renderer and its images).
The pile is a mass map (`drivers.sim.pile.Pile`) whose height field is one static collision shape replaced in place
after each bake, so a dump costs the same in an empty and in a full box (/work/shared/reference/granular-sim.md). The
world keeps the exact truth (bucket mass, pile mass and centre of gravity, spill) apart from what sensors report, and
the true corner forces on the four load cells for the simulated logger (`corner_forces`, `now`).

Frames: world z up; box frame at load cell 1 (rig.py); the bucket frame at the centre of its opening, z out of the
opening, x towards the lip (rig.BucketGeometry, whose sizes are taken as outer ones). Time is simulated: `now()` in s,
advanced by `advance(dt)`, by a pour (the simulated time it took) and by devices that wait.

Other bodies in the client (the arms, loaded by their drivers or by `add_urdf`) are shown in images but collide with
nothing: the world's own kinematic bucket pours, and is parked out of sight between pours.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from drivers.description import RigDescription
from drivers.sim.material import LoadDistribution, MaterialConfig, bucket_capacity_kg
from drivers.sim.pile import G, Pile
from drivers.sim.contacts import _SUPPORT
from drivers.sim.physics import DT, PhysicsConfig
from drivers.sim.pour import _ARM, _ENV, _ENV_MASK, CONTACT_BREAKING_M, PourMixin, _Window
from drivers.sim.render import RenderConfig, RenderMixin

_HF_SINK_M = 0.001          # the height field sits this much low, so thin material hides under the box floor
_HF_EMPTY_DROP_M = 0.004    # and its vertices among empty cells this much lower still (see _write_heightfield)


class SimWorld(PourMixin, RenderMixin):
    """The simulated lab: physics, the pile, the clock and the truth, shared by every simulated device.

    `seed` fixes everything random (particle sizes and packing, digs, render randomisation); the same seed and the
    same calls give the same pile. `physics` is the pour's solver and settling thresholds (drivers.sim.physics).
    """

    def __init__(self, rig: RigDescription, material: MaterialConfig | None = None, seed: int = 0, gui: bool = False,
                 render_config: RenderConfig | None = None, cell_m: float = 0.005,
                 physics: PhysicsConfig | None = None, history_s: float = 120.0) -> None:
        self.rig = rig
        self.material = material or MaterialConfig()
        self.render_config = render_config or RenderConfig()
        self.seed = seed
        self.physics = physics or PhysicsConfig()
        self.history_s = history_s
        self._rng = np.random.default_rng([seed, 1])          # particles and packing
        self._dig_rng = np.random.default_rng([seed, 2])      # dig masses
        self._render_rng = np.random.default_rng([seed, 3])   # render randomisation
        self.pile = Pile(rig.box, self.material, cell_m)
        self._t = 0.0
        self._content_kg = 0.0
        self._spill_fill_kg = 0.0
        self._spill_run_kg = 0.0
        self._dumps_in_fill = 0
        self.pours = 0                                          # pours since the world was made
        self._fill_index = 0
        self._last_pour: dict | None = None
        self._windows: list[_Window] = []
        self._statics: list[tuple[float, np.ndarray]] = []
        self._roles = bytearray(64)
        self._pool: dict[int, list[int]] = {}
        self._all_particles: list[int] = []
        self._park_slot: dict[int, int] = {}
        self._isolated: set[int] = set()
        self._own_bodies: set[int] = set()
        self._view_cache: dict = {}                            # incremental rendering: view -> (image, field, scene)
        self.render_stats = {"full": 0, "partial": 0, "partial_px": 0}

        self._cid = -1
        self._box_T = rig.box.box_to_world()
        self._box_R = self._box_T[:3, :3]
        self._box_o = self._box_T[:3, 3]
        self.renderer = "tiny"           # what renders this world's images: "tiny" or "egl"
        self.renderer_detail = "TinyRenderer (CPU)"
        self._open_client(gui)
        self._statics.append((-math.inf, self._static_forces()))

    def _build_client(self, gui: bool, egl: bool) -> None:
        """Connect and build the scene; `_open_client` (render.py) calls it once the renderer is chosen."""
        self._own_bodies = set()
        self._cid = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self._cid < 0:
            raise RuntimeError("could not start a PyBullet client")
        c = self._cid
        self.renderer, self.renderer_detail = "tiny", "TinyRenderer (CPU)"
        if egl:
            self._load_egl()
        pb.setGravity(0, 0, -G, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=DT, numSolverIterations=self.physics.solver_iterations,
                                     contactBreakingThreshold=CONTACT_BREAKING_M, deterministicOverlappingPairs=1,
                                     physicsClientId=c)
        self._build_static_scene()
        self._build_pile_body()
        self._build_bucket()
        self._sphere_shapes = [pb.createCollisionShape(pb.GEOM_SPHERE, radius=float(r), physicsClientId=c)
                               for r in self.material.bin_radii_m()]

    # ------------------------------------------------------------------ scene
    def _box_pose_world(self, xyz_box) -> np.ndarray:
        return self._box_o + self._box_R @ np.asarray(xyz_box, dtype=float)

    def _box_quat(self) -> list[float]:
        return Rotation.from_matrix(self._box_R).as_quat().tolist()

    def _static_body(self, half_extents, positions, rgb, pos_world, quat) -> int:
        """A static compound of boxes (half extents and centres in the body frame, m), in the environment group."""
        c = self._cid
        n = len(half_extents)
        col = pb.createCollisionShapeArray([pb.GEOM_BOX] * n, halfExtents=half_extents,
                                           collisionFramePositions=positions, physicsClientId=c)
        vis = pb.createVisualShapeArray([pb.GEOM_BOX] * n, halfExtents=half_extents, visualFramePositions=positions,
                                        rgbaColors=[[*rgb, 1.0]] * n, physicsClientId=c)
        body = pb.createMultiBody(0, col, vis, basePosition=list(pos_world), baseOrientation=quat,
                                  useMaximalCoordinates=True, physicsClientId=c)
        self._own_bodies.add(body)
        pb.setCollisionFilterGroupMask(body, -1, _ENV, _ENV_MASK, physicsClientId=c)
        mat = self.material
        pb.changeDynamics(body, -1, lateralFriction=math.sqrt(mat.lateral_friction),
                          restitution=math.sqrt(mat.restitution), rollingFriction=0.0, spinningFriction=0.0,
                          physicsClientId=c)
        return body

    def _build_static_scene(self) -> None:
        box, rc = self.rig.box, self.render_config
        L, W, D, w = box.length_m, box.width_m, box.depth_m, box.wall_m
        # Box: frame at the floor's centre (box frame (L/2, W/2, 0)), floor plate below z = 0.
        he, pos = _open_box(L, W, D, w, 0.0)
        self.box_body = self._static_body(he, pos, rc.box_rgb, self._box_pose_world([L / 2, W / 2, 0]),
                                          self._box_quat())
        # Table top under the load cells (20 mm tall). No lab floor: TinyRenderer's cost grows with the pixels drawn
        # (a floor filling the image costs ~35 ms at 640 × 480), and the background stays plain.
        table_top = -w - 0.02
        centre = self._box_pose_world([L / 2, W / 2, table_top - 0.01])
        self.table_body = self._static_body([[L / 2 + 0.12, W / 2 + 0.12, 0.01]], [[0, 0, 0]], rc.table_rgb, centre,
                                            self._box_quat())
        # The material bin: black walls and the limestone surface at its fill height.
        b = self.rig.bin
        he, pos = _open_box(b.length_m, b.width_m, b.depth_m, 0.01, 0.0)
        self.bin_body = self._static_body(he, pos, rc.bin_rgb, b.center_xyz_m, [0, 0, 0, 1])
        fill = [b.center_xyz_m[0], b.center_xyz_m[1], b.center_xyz_m[2] + b.fill_height_m / 2]
        self.bin_material_body = self._static_body([[b.length_m / 2, b.width_m / 2, b.fill_height_m / 2]], [[0, 0, 0]],
                                                   self.material.colour_rgb, fill, [0, 0, 0, 1])
        self._set_role(self.box_body, _SUPPORT)

    def _build_pile_body(self) -> None:
        """The pile's height field: one collision shape whose data is replaced in place after each bake.

        Vertices sit at the cell corners, (nx + 1) × (ny + 1) of them spanning wall to wall, each at the mean height
        of the cells around it. Bullet fixes a height field's vertical range when the shape is created (replaced
        data keeps the old bounds, and anything above them falls through), so it is created with one vertex at each
        end of the range and at once replaced by the real data; the body sits at the middle of that range, as
        Bullet centres it, lowered by `_HF_SINK_M` so thin material hides under the red floor. A replaced field is
        also what TinyRenderer draws (a body re-created on the shape would show the shape's first data).
        """
        c, pile = self._cid, self.pile
        self._hf_range_m = self.rig.box.depth_m + 0.08
        self._hf_sink_m = _HF_SINK_M                          # where the drawn field sits (_changed_rect)
        low = -_HF_EMPTY_DROP_M - 0.001
        data = np.zeros((pile.ny + 1, pile.nx + 1), dtype=np.float32)
        data[0, 0] = self._hf_range_m
        data[0, 1] = low
        self._hf_scale = [pile.dx, pile.dy, 1.0]
        self._hf_shape = pb.createCollisionShape(pb.GEOM_HEIGHTFIELD, meshScale=self._hf_scale,
                                                 heightfieldData=data.ravel().tolist(),
                                                 numHeightfieldRows=pile.nx + 1, numHeightfieldColumns=pile.ny + 1,
                                                 physicsClientId=c)
        box = self.rig.box
        pos = self._box_pose_world([box.length_m / 2, box.width_m / 2, (self._hf_range_m + low) / 2 - self._hf_sink_m])
        self.pile_body = pb.createMultiBody(0, self._hf_shape, -1, basePosition=pos.tolist(),
                                            baseOrientation=self._box_quat(), useMaximalCoordinates=True,
                                            physicsClientId=c)
        self._own_bodies.add(self.pile_body)
        pb.setCollisionFilterGroupMask(self.pile_body, -1, _ENV, _ENV_MASK, physicsClientId=c)
        pb.changeDynamics(self.pile_body, -1, lateralFriction=math.sqrt(self.material.lateral_friction),
                          restitution=math.sqrt(self.material.restitution), rollingFriction=0.0,
                          spinningFriction=0.0, physicsClientId=c)
        pb.changeVisualShape(self.pile_body, -1, rgbaColor=[*self._pile_rgb(), 1.0], textureUniqueId=-1,
                             physicsClientId=c)
        if self.renderer == "egl":
            pb.changeVisualShape(self.pile_body, -1, textureUniqueId=self._egl_white, physicsClientId=c)
        self._set_role(self.pile_body, _SUPPORT)
        self._write_heightfield()

    def _pile_rgb(self) -> tuple[float, float, float]:
        return self.material.colour_rgb

    def _write_heightfield(self) -> None:
        """Replace the height field's data by the pile's surface: a vertex is the mean height of the ≤ 4 cells it
        touches; vertices among empty cells drop below the floor (by more than the contact-breaking distance),
        so particles on bare floor meet the floor only, not the floor and the field twice."""
        h = self.pile.heights_m()
        padded = np.pad(h, 1, mode="edge")
        vert = 0.25 * (padded[:-1, :-1] + padded[1:, :-1] + padded[:-1, 1:] + padded[1:, 1:])
        vert[vert <= 0.0] = -_HF_EMPTY_DROP_M
        vert = np.minimum(vert, self._hf_range_m).astype(np.float32)
        self._hf_vert = vert                                 # what the renderers now draw (see _changed_rect)
        pb.createCollisionShape(pb.GEOM_HEIGHTFIELD, meshScale=self._hf_scale, heightfieldData=vert.ravel().tolist(),
                                numHeightfieldRows=self.pile.nx + 1, numHeightfieldColumns=self.pile.ny + 1,
                                replaceHeightfieldIndex=self._hf_shape, physicsClientId=self._cid)

    def _build_bucket(self) -> None:
        """The bucket as a static compound of five boxes (outer size from BucketGeometry), posed by the world:
        kinematic, so the arm's control does not have to carry the material's reaction (the arm simulation accounts
        for the payload itself). It is shown only during a pour and parked out of sight otherwise, since the dumping
        arm's model carries its own bucket."""
        bk = self.rig.bucket
        L, W, D, w = bk.length_m, bk.width_m, bk.depth_m, bk.wall_m
        he, pos = _open_box(L - 2 * w, W - 2 * w, D - w, w, -(D - w))
        self._bucket_park = np.eye(4)
        self._bucket_park[:3, 3] = [0.0, 0.0, -5.0]
        self.bucket_body = self._static_body(he, pos, self.render_config.bucket_rgb, self._bucket_park[:3, 3],
                                             [0, 0, 0, 1])
        self._bucket_T = self._bucket_park.copy()
        # Inner cavity (bucket frame): x, y half sizes and depth below the opening.
        self._cavity = np.array([L / 2 - w, W / 2 - w, D - w])

    # ------------------------------------------------------------------ clock and truth
    def now(self) -> float:
        """Simulated time, s."""
        return self._t

    def advance(self, dt: float) -> None:
        """Let `dt` s of simulated time pass with nothing moving (holds, waits, device latencies)."""
        if dt < 0:
            raise ValueError(f"advance: dt must be >= 0, got {dt}")
        self._t += float(dt)

    @property
    def bucket_capacity_kg(self) -> float:
        return bucket_capacity_kg(self.rig.bucket, self.material)

    @property
    def bucket_content_kg(self) -> float:
        return self._content_kg

    def load_bucket(self, mass_kg: float) -> None:
        """The dig's result: the bucket now carries `mass_kg` (what was left in it goes back to the bin)."""
        if not 0 <= mass_kg <= self.bucket_capacity_kg:
            raise ValueError(f"load_bucket: {mass_kg:.3f} kg is outside 0..{self.bucket_capacity_kg:.3f} kg")
        self._content_kg = float(mass_kg)

    def dig(self, distribution: LoadDistribution | None = None) -> float:
        """Draw a dig's mass from `distribution` (default LoadDistribution()) with the world's dig stream, load it."""
        m = (distribution or LoadDistribution()).sample(self._dig_rng, self.bucket_capacity_kg)
        self.load_bucket(m)
        return m

    def truth(self) -> dict:
        """The exact state, for the cycle record's sim_truth: material mass in the box (kg, tare excluded), its
        centre of gravity in the box frame (m, None when empty), spill since the box was last emptied (kg)."""
        cog = self.pile.cog_m()
        return {
            "box_mass_kg": self.pile.mass_kg,
            "cog_box_m": None if cog is None else [cog[0], cog[1]],
            "spill_kg_total": self._spill_fill_kg,
            "spill_kg_run": self._spill_run_kg,
            "fill_index": self._fill_index,
            "dumps_in_fill": self._dumps_in_fill,
            "box_tare_kg": self.rig.box.mass_kg,
            "last_pour": None if self._last_pour is None else dict(self._last_pour),
        }

    def empty_box(self) -> None:
        """Empty the box back into the bin: the pile goes to zero and the fill ends."""
        self.pile.empty()
        self._write_heightfield()
        self._spill_fill_kg = 0.0
        self._dumps_in_fill = 0
        self._fill_index += 1
        self._statics.append((self._t, self._static_forces()))

    # ------------------------------------------------------------------ load cells
    def _static_forces(self) -> np.ndarray:
        """(4,) N on the cells with nothing moving: the box's tare (its centre over the floor's centre) + the pile."""
        return np.full(4, self.rig.box.mass_kg * G / 4) + self.pile.corner_forces_N(G)

    def corner_forces(self, times_s: np.ndarray) -> np.ndarray:
        """(n, 4) true vertical forces in N on cells 1..4 at sim times `times_s`: tare + pile statics, and inside a
        recorded pour [start, end) the recorded trace (impacts included), linearly interpolated."""
        t = np.atleast_1d(np.asarray(times_s, dtype=float))
        change_t = np.array([s[0] for s in self._statics])
        idx = np.clip(np.searchsorted(change_t, t, side="right") - 1, 0, len(self._statics) - 1)
        out = np.stack([s[1] for s in self._statics])[idx]
        for w in self._windows:
            inside = (t >= w.t0) & (t < w.t1)
            if inside.any():
                ti = t[inside]
                out[inside] = np.stack([np.interp(ti, w.times, w.forces[:, k]) for k in range(4)], axis=1)
        return out

    def _prune_history(self) -> None:
        cutoff = self._t - self.history_s
        self._windows = [w for w in self._windows if w.t1 >= cutoff]
        keep = [i for i, s in enumerate(self._statics) if s[0] >= cutoff]
        first = max(0, (keep[0] - 1) if keep else len(self._statics) - 1)
        self._statics = self._statics[first:]

    # ------------------------------------------------------------------ bucket
    def set_bucket_pose(self, pose_world: np.ndarray | None) -> None:
        """Show the world's bucket at `pose_world` (4 × 4), or park it out of sight with None."""
        if pose_world is None:
            pose_world = self._bucket_park
        self._place_bucket(np.asarray(pose_world, dtype=float), np.zeros(3), np.zeros(3))

    def _place_bucket(self, T: np.ndarray, v: np.ndarray, w: np.ndarray, quat: np.ndarray | None = None) -> None:
        self._bucket_T = T
        c = self._cid
        q = Rotation.from_matrix(T[:3, :3]).as_quat() if quat is None else quat
        pb.resetBasePositionAndOrientation(self.bucket_body, T[:3, 3].tolist(), q.tolist(), physicsClientId=c)
        # A static body's velocity is what the solver sees at its contacts: the particles are carried by it.
        pb.resetBaseVelocity(self.bucket_body, v.tolist(), w.tolist(), physicsClientId=c)

    # ------------------------------------------------------------------ arms
    def _isolate_foreign_bodies(self) -> None:
        """Bodies loaded into this client by others (the arms, their tools) collide with nothing here: the
        world's kinematic bucket does the pouring, and an arm's own bucket model would otherwise meet the
        particles twice and be pushed about by them."""
        c = self._cid
        for i in range(pb.getNumBodies(physicsClientId=c)):
            body = pb.getBodyUniqueId(i, physicsClientId=c)
            if body in self._own_bodies or body in self._isolated:
                continue
            for link in range(-1, pb.getNumJoints(body, physicsClientId=c)):
                pb.setCollisionFilterGroupMask(body, link, _ARM, 0, physicsClientId=c)
            self._isolated.add(body)

    def add_urdf(self, path: str, base_pose_4x4: np.ndarray, use_fixed_base: bool = True) -> int:
        """Load an arm (or any URDF) for display; returns its body id. It collides with nothing (the kinematic
        bucket does the pouring), and its joints hold whatever `set_joint_positions` last set while physics steps."""
        c = self._cid
        T = np.asarray(base_pose_4x4, dtype=float)
        body = pb.loadURDF(str(path), T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist(),
                           useFixedBase=use_fixed_base, physicsClientId=c)
        for link in range(-1, pb.getNumJoints(body, physicsClientId=c)):
            pb.setCollisionFilterGroupMask(body, link, _ARM, 0, physicsClientId=c)
        self._isolated.add(body)
        return body

    def set_joint_positions(self, body_id: int, q: Sequence[float]) -> None:
        """Set the movable joints of `body_id` (in URDF order) to `q` (rad or m) and hold them there."""
        c = self._cid
        movable = [j for j in range(pb.getNumJoints(body_id, physicsClientId=c))
                   if pb.getJointInfo(body_id, j, physicsClientId=c)[2] != pb.JOINT_FIXED]
        q = list(q)
        if len(q) != len(movable):
            raise ValueError(f"set_joint_positions: body {body_id} has {len(movable)} movable joints, got {len(q)}")
        for j, qi in zip(movable, q):
            pb.resetJointState(body_id, j, float(qi), 0.0, physicsClientId=c)
        pb.setJointMotorControlArray(body_id, movable, pb.POSITION_CONTROL, targetPositions=[float(x) for x in q],
                                     forces=[1e4] * len(movable), physicsClientId=c)

    # ------------------------------------------------------------------ lifecycle
    @property
    def client_id(self) -> int:
        return self._cid

    def close(self) -> None:
        if self._cid >= 0:
            self._disconnect()

    def __enter__(self) -> "SimWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def _open_box(inner_l: float, inner_w: float, height: float, t: float, z_floor: float):
    """Half extents and centres of an open box's five plates of thickness `t` (m): a floor under `z_floor` and walls
    from the floor's underside to `height` above `z_floor`, around an inner `inner_l` × `inner_w` centred on x = y = 0;
    the long walls run past the short ones to close the corners."""
    ol, ow, zc, hz = inner_l / 2 + t, inner_w / 2 + t, z_floor + (height - t) / 2, (height + t) / 2
    he = [[ol, ow, t / 2], [t / 2, ow, hz], [t / 2, ow, hz], [ol, t / 2, hz], [ol, t / 2, hz]]
    pos = [[0, 0, z_floor - t / 2], [-inner_l / 2 - t / 2, 0, zc], [inner_l / 2 + t / 2, 0, zc],
           [0, -inner_w / 2 - t / 2, zc], [0, inner_w / 2 + t / 2, zc]]
    return he, pos


__all__ = ["SimWorld"]
