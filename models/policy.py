"""The learned policy of closed-loop collection: `plan` on the photographs the cycle already took, no load cells.

The camera-only truck the paper has in mind sees the box, not its loads; so this policy's state is the photographs
before the dump (the tare's for a fill's first dump, the previous dump's `after` ones otherwise: what `plan --run
RUN --cycle ID` and training use). They are preprocessed as `train` does (ROI of the box's rim projected through
each photograph's own camera pose, grey, resize) straight from the frames in memory, so no PNG is decoded; the
image networks give the state's mass and CoG, and the BPNN ranks the rig's grid (`models.plan.plan`). The
orchestrator imports this module only when a protocol's `[planner] policy = "model"` asks for it.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from drivers.description import BoxGeometry, DumpGrid
from drivers.types import project
from models.errors import ModelError
from models.model import load_model
from models.plan import plan
from models.preprocess import preprocess_rgb
from orchestrator.decision import BoxState, Decision, candidate, finite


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
        """(views, height, width) uint8: each view's frame preprocessed with its own camera pose."""
        out = []
        for v in self.views:
            f = images[v]
            pose = f.camera_pose
            poly = project(self.rim, pose.position, pose.quaternion, f.intrinsics.as_dict())
            out.append(preprocess_rgb(f.rgb, poly, self.model.config.pre))
        return np.stack(out)

    def decide(self, state: BoxState) -> Decision:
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
