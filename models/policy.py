"""The learned policy of closed-loop collection: `plan` on the photographs the cycle already took, no load cells.

The camera-only truck the paper has in mind sees the box, not its loads; so this policy's state is the photographs
before the dump (the tare's for a fill's first dump, the previous dump's `after` ones otherwise: what `plan --run
RUN --cycle ID` and training use). They are preprocessed as `train` does (ROI of the box's rim projected through
each photograph's own camera pose, grey, resize) straight from the frames in memory, so no PNG is decoded; the
image networks give the state's mass and CoG, and the BPNN ranks the rig's grid (`models.plan.plan`). The
orchestrator imports this module only when a protocol's `[planner] policy = "model"` asks for it.

With `[planner] state = "fused"` the state `plan` ranks on is a filter's instead (`models.state_filter`): the
previous decision's fused state (from its record, `BoxState.prior`), moved by the dump it chose (that position's
realised point, the calibration's landing bias and landed mass), then corrected by what the networks say of the
new photographs. Both estimates go into the record. Still no loads: the filter knows the box was empty at the tare
and where the policy's own dumps went.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from drivers.description import BoxGeometry, DumpGrid
from drivers.types import project
from models.errors import ModelError
from models.model import load_model
from models.physics import lever_loads
from models.plan import grid_candidates, plan, state_from_images
from models.preprocess import preprocess_rgb, stack_views
from models.state_filter import TARE, Belief, CalibrationError, load_calibration, predict, update
from orchestrator.decision import BoxState, Decision, candidate, finite


def _rounded(estimate: dict) -> dict:
    """A belief's record with every number as the decision record writes numbers (`finite`: rounded, not finite
    as null); variances (m², about 1e-5) to 9 significant digits instead, or rounding would keep only 5."""
    return {"mass_kg": finite(estimate["mass_kg"]),
            "cog_m": None if estimate["cog_m"] is None else [finite(v) for v in estimate["cog_m"]],
            "var": [None if not math.isfinite(v) else float(f"{v:.9g}") for v in estimate["var"]]}


class PolicyError(ModelError):
    """The model cannot plan for this rig or protocol; the message names the `[planner]` key to change."""


class ModelPolicy:
    """`plan` over positions 1..count of the rig's grid, on the images alone (one torch thread: a worker shares
    the machine with the others)."""

    name = "model"

    def __init__(self, planner, count: int, box: BoxGeometry, grid: DumpGrid) -> None:
        torch.set_num_threads(1)
        try:
            self.model = load_model(planner.model)
        except ModelError as e:
            raise PolicyError(f"planner.model: {e}") from e
        self.views = sorted(self.model.config.views)
        self.count, self.box, self.grid = count, box, grid
        self.bucket = float(planner.bucket_kg)
        self.weights = {"distance_weight": planner.distance_weight, "balance_weight": planner.balance_weight}
        self.rim = box.rim_corners_world()
        self.fused = getattr(planner, "state", "images") == "fused"
        if self.fused:
            try:
                self.calibration = load_calibration(planner.state_calibration)
            except CalibrationError as e:
                raise PolicyError(f"planner.state_calibration: {e}") from e
            xy, _, ids = grid_candidates(self.model, grid)  # where the model knows each position's material lands
            self.landing = {pid: (float(p[0]), float(p[1])) for pid, p in zip(ids, xy)}
        mb = self.model.config.box
        if abs(mb["length_m"] - box.length_m) > 1e-9 or abs(mb["width_m"] - box.width_m) > 1e-9:
            raise PolicyError(f"planner.model: trained on a box of {mb['length_m']} × {mb['width_m']} m; this rig's "
                              f"is {box.length_m} × {box.width_m} m")

    def check_views(self, viewpoints) -> None:
        missing = [v for v in self.views if v not in viewpoints]
        if missing:
            raise PolicyError(f"planner.model: the model takes the views {self.views}; camera.viewpoints lacks "
                              f"{missing}")

    def state_array(self, images: dict) -> np.ndarray:
        """(views × channels per view, height, width) uint8: each view's frame preprocessed with its own camera
        pose."""
        out = []
        for v in self.views:
            f = images[v]
            pose = f.camera_pose
            poly = project(self.rim, pose.position, pose.quaternion, f.intrinsics.as_dict())
            out.append(preprocess_rgb(f.rgb, poly, self.model.config.pre))
        return stack_views(out)

    def decide(self, state: BoxState) -> Decision:
        if self.fused:
            return self._decide_fused(state)
        t0 = time.perf_counter()
        if state.images is None or any(v not in state.images for v in self.views):
            raise PolicyError("the state's photographs are missing")  # the engine falls back (see CycleEngine)
        r = plan(self.model, self.state_array(state.images), self.bucket, candidates="grid", grid=self.grid,
                 **self.weights)
        cands = [c for c in r.candidates if c.position_id is not None and c.position_id <= self.count]
        best = min(cands, key=lambda c: (c.score, c.position_id))
        s = r.state
        return Decision(self.name, int(best.position_id),
                        [candidate(c.position_id, c.score, c.cog_m, c.balance) for c in cands],
                        {"source": "images", "mass_kg": finite(s.mass_kg), "cog_m": [finite(v) for v in s.cog_m],
                         "class": s.from_images["class"]},
                        self.bucket, tuple(r.target_xy_m), stale=state.stale,
                        ms=1000 * (time.perf_counter() - t0))

    def belief(self, state: BoxState, said: dict | None) -> tuple[Belief | None, Belief]:
        """(prior, fused): the tare at a fill's first dump (the empty box, no update: its mass is known); else the
        previous decision's fused state from its record moved by its dump, then updated with `said` (the image
        networks on this state's photographs; None where they are stale or missing: dead reckoning). Without a
        previous decision after a fill's first dump (no record to carry on from) the images are the state."""
        if state.dump_index <= 1:
            return None, TARE
        prev = state.prior
        if prev is None:
            if said is None:
                raise PolicyError("the state's photographs are missing and no previous decision of the fill holds "
                                  "a fused state")
            unknown = Belief(0.0, math.inf, None, (math.inf, math.inf))
            return None, update(unknown, said["mass_kg"], said["cog_m"], self.calibration)
        if prev.get("state", {}).get("source") != "fused":
            raise PolicyError("planner.state: the previous decision of this fill has no fused state (was the run "
                              "collected with another planner.state?)")
        prior = predict(Belief.from_record(prev["state"]), self.landing[int(prev["choice"])], self.calibration)
        if said is None:
            return prior, prior
        return prior, update(prior, said["mass_kg"], said["cog_m"], self.calibration)

    def _decide_fused(self, state: BoxState) -> Decision:
        t0 = time.perf_counter()
        said = None
        have = state.images is not None and all(v in state.images for v in self.views)
        if have and state.dump_index > 1 and not state.images_stale:
            said, _ = state_from_images(self.model, self.state_array(state.images), self.box)
        prior, b = self.belief(state, said)
        cog = b.cog_m if b.cog_m is not None else self.model.centre  # the empty box: no CoG, none needed
        loads = lever_loads(np.asarray(b.mass_kg), np.asarray(cog, dtype=float), self.box.length_m,
                            self.box.width_m)
        r = plan(self.model, None, self.bucket, loads_kg=loads, candidates="grid", grid=self.grid, **self.weights)
        cands = [c for c in r.candidates if c.position_id is not None and c.position_id <= self.count]
        best = min(cands, key=lambda c: (c.score, c.position_id))
        rec = b.record()
        images = None if said is None else {"mass_kg": finite(said["mass_kg"]),
                                            "cog_m": [finite(v) for v in said["cog_m"]], "class": said["class"]}
        return Decision(self.name, int(best.position_id),
                        [candidate(c.position_id, c.score, c.cog_m, c.balance) for c in cands],
                        {"source": "fused", "mass_kg": finite(rec["mass_kg"]),
                         "cog_m": None if rec["cog_m"] is None else [finite(v) for v in rec["cog_m"]],
                         "var": _rounded(rec)["var"], "images": images,
                         "prior": None if prior is None else _rounded(prior.record())},
                        self.bucket, tuple(r.target_xy_m), stale=state.stale,
                        ms=1000 * (time.perf_counter() - t0))
