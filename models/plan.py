"""`plan`: where to dump next. Ranks candidate dump points by the load distribution the model predicts after a dump
of the expected bucket mass, so an operator can move the dump before the payload ends up unbalanced (paper
section 1: "adjust the dumping position beforehand").

Examples:
    plan --model M --run runs/R --cycle c00492f4b7526 --bucket-kg 0.44            # the state before that dump
    plan --model M --images runs/R/cycles/c00492f4b7526 --bucket-kg 0.44 --json   # its after_<view>.png
    plan --model M --images long_side=a.png short_side=b.png overhead=c.png --bucket-kg 0.44 --search
    plan --model M --run runs/R --cycle ID --bucket-kg 0.44 --target 0.22,0.12 --lookahead 5
    plan --model M --run runs/R --cycle ID --bucket-kg 0.44 --full-kg 6.5       # dump by dump until the box is full

The state is the box's photographs (one per view the model was trained on): the camera-only truck has no load cells.
Its mass and CoG come from the image networks (classifier → that class's mass and CoG regressors), run once per
decision; its four loads are then those of a rigid box on four equal cells carrying that mass at that CoG (the lever
rule, `models.physics.lever_loads`). That loses nothing the model uses: the BPNN takes the state as mass and CoG,
not as four loads. With `--loads` (a rig that has its cells) the measured loads are the state instead.

Candidates: the rig's grid of dump points (the run's rig with `--run`, else the default 3 × 3 grid), each fed to
the BPNN at the point where the model learned its material lands (its realised point, paper Eq. 2) where the model
knows that position; or, with `--search`, landing points searched over the grid's rectangle (the area the dumping
arm is checked to reach): a 9 × 9 grid, then three refinements of 5 × 5 around the best point, each at half the
spacing. All candidates go through the BPNN in one batch per refinement.

Ranking: score = distance weight × the CoG's distance from the target in box units ‖((x − tx)/L, (y − ty)/W)‖
+ balance weight × max(0, balance − the target's balance), balance = max cell / mean cell (1 is even), the
target's balance that of the whole load at the target (1 at the centre); lower is better. The target is the box's
centre unless `--target` gives one.

Look-ahead (`--lookahead K`): K more dumps of the same mass, each planned greedily on the state the previous choice
is predicted to leave (its predicted loads, as mass and CoG, with no images: the BPNN needs nothing else); or
(`--full-kg M`) as many as it takes for the predicted box to hold M kg (the protocol's `fill.target_kg`).

Units: masses and loads in kg (m1..m4: load cells 1..4), points and CoG in m in the box frame (origin at load cell 1,
x along the box's long side, y along its short side).

Output: the ranking on stdout (a table, or with --json one JSON document and nothing else, which also names the
model and the software that wrote it; docs/plan.md gives its schema); errors on stderr.

Exit codes: 0 planned, 2 usage or bad input (not a model directory, images or views the model does not take, a
bucket mass, loads or target that cannot be used).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from drivers.description import BoxGeometry, DumpGrid
from models.data import CLASS_NAMES, position_key
from models.errors import ModelError
from models.model import PSPDModel
from models.physics import cog_from_loads, lever_loads
from models.preprocess import preprocess_state

DEFAULT_DISTANCE_WEIGHT = 1.0
#: Under the lever rule with the centre as target, balance − 1 = 2 (|u| + |v|) for a CoG offset (u, v) in box
#: units, about twice the distance term: half its weight makes the two count about the same.
DEFAULT_BALANCE_WEIGHT = 0.5
#: Search: a coarse n × n grid over the reachable rectangle, then refinements of k × k around the best point.
SEARCH_COARSE, SEARCH_REFINE, SEARCH_ROUNDS = 9, 5, 3
MAX_LOOKAHEAD = 50


class PlanInputError(ModelError):
    """An input `plan` cannot use; the message starts with the command-line option (and parameter) it came from."""


@dataclass(frozen=True)
class State:
    """The box before a dump. `source`: "images" (the camera-only truck), "loads" (measured cells) or "predicted"
    (a look-ahead step). `loads_kg` are the measured loads, or the lever-rule loads of (mass, CoG)."""

    source: str
    mass_kg: float
    cog_m: tuple[float, float]
    loads_kg: tuple[float, float, float, float]
    #: What the image networks said (class, its probability, mass, CoG), where images were given.
    from_images: dict | None = None

    def to_json(self) -> dict:
        return {"source": self.source, "mass_kg": self.mass_kg, "cog_m": list(self.cog_m),
                "loads_kg": list(self.loads_kg), "from_images": self.from_images}


@dataclass(frozen=True)
class Candidate:
    """One dump point and what the model predicts after a dump there."""

    index: int
    #: The grid's position (1..N, row-major from cell 1) or None for a searched point.
    position_id: int | None
    #: The point fed to the BPNN: where the material lands (m, box frame).
    xy_m: tuple[float, float]
    #: The grid's commanded point (None for a searched point).
    commanded_xy_m: tuple[float, float] | None
    loads_kg: tuple[float, float, float, float]
    total_kg: float
    cog_m: tuple[float, float] | None
    distance_m: float
    balance: float
    score: float
    rank: int = 0

    def to_json(self) -> dict:
        return {"index": self.index, "rank": self.rank, "position_id": self.position_id, "xy_m": list(self.xy_m),
                "commanded_xy_m": None if self.commanded_xy_m is None else list(self.commanded_xy_m),
                "loads_kg": list(self.loads_kg), "total_kg": self.total_kg,
                "cog_m": None if self.cog_m is None else list(self.cog_m),
                "distance_m": _finite(self.distance_m), "balance": _finite(self.balance),
                "score": _finite(self.score)}


@dataclass(frozen=True)
class Step:
    """A look-ahead dump: the predicted state it starts from and the greedy choice on it."""

    dump: int
    state: State
    choice: Candidate

    def to_json(self) -> dict:
        return {"dump": self.dump, "state": self.state.to_json(), "choice": self.choice.to_json()}


@dataclass(frozen=True)
class PlanResult:
    """One planning decision: the state, every candidate with its prediction, the ranking (candidate indices, best
    first), the choice and the look-ahead."""

    state: State
    bucket_mass_kg: float
    target_xy_m: tuple[float, float]
    target_is_centre: bool
    mode: str
    distance_weight: float
    balance_weight: float
    #: The balance of the whole load at the target (1 at the centre): only balance beyond it is penalised.
    target_balance: float
    candidates: tuple[Candidate, ...]
    ranking: tuple[int, ...]
    lookahead: tuple[Step, ...] = ()
    #: Why the look-ahead ended: "none", "steps" (K dumps), "full" (full_kg reached), "cap" (MAX_LOOKAHEAD dumps).
    lookahead_end: str = "none"
    #: Wall time (ms) of this decision: preprocessing, image networks, BPNN and scoring, total.
    timing_ms: dict = field(default_factory=dict)

    @property
    def choice(self) -> Candidate:
        return self.candidates[self.ranking[0]]

    def ranked(self) -> list[Candidate]:
        return [self.candidates[i] for i in self.ranking]

    def to_json(self) -> dict:
        return {"state": self.state.to_json(), "bucket_mass_kg": self.bucket_mass_kg,
                "target_xy_m": list(self.target_xy_m), "target_is_centre": self.target_is_centre,
                "candidates_from": self.mode,
                "score": {"distance_weight": self.distance_weight, "balance_weight": self.balance_weight,
                          "target_balance": self.target_balance,
                          "formula": "distance_weight * |((x - tx) / L, (y - ty) / W)| + balance_weight * "
                                     "max(0, max cell / mean cell - target_balance); lower is better"},
                "choice": self.choice.to_json(), "ranking": list(self.ranking),
                "candidates": [c.to_json() for c in self.candidates],
                "lookahead": [s.to_json() for s in self.lookahead], "lookahead_end": self.lookahead_end,
                "timing_ms": self.timing_ms}


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def model_box(model: PSPDModel) -> BoxGeometry:
    b = model.config.box
    return BoxGeometry(length_m=b["length_m"], width_m=b["width_m"], depth_m=b["depth_m"])


def grid_candidates(model: PSPDModel, grid: DumpGrid | None = None) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The grid's points as the BPNN takes them (realised where the model knows the position, else commanded),
    the commanded points, and their position ids."""
    commanded = (grid or DumpGrid()).points(model_box(model))
    realised = {p["key"]: p.get("realised_xy_m") for p in model.config.positions}
    xy = np.array([realised.get(position_key(c)) or c for c in commanded], dtype=np.float64).reshape(-1, 2)
    return xy, commanded, list(range(1, len(commanded) + 1))


def reachable_rectangle(model: PSPDModel, grid: DumpGrid | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners of the rectangle the grid's commanded points span: the dumping arm's checked area."""
    pts = (grid or DumpGrid()).points(model_box(model))
    return pts.min(axis=0), pts.max(axis=0)


def _check_inputs(model, state_images, bucket_mass_kg, loads_kg, target_xy, lookahead, full_kg, box, weights):
    for option, w in weights.items():
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
            raise PlanInputError(f"{option}: a weight ≥ 0, not {w!r}")
    if not any(weights.values()):
        raise PlanInputError("--distance-weight, --balance-weight: at least one must be > 0")
    if not (isinstance(bucket_mass_kg, (int, float)) and math.isfinite(bucket_mass_kg) and bucket_mass_kg > 0):
        raise PlanInputError(f"--bucket-kg (bucket_mass_kg): a positive mass in kg, not {bucket_mass_kg!r}")
    if loads_kg is not None:
        a = np.asarray(loads_kg, dtype=np.float64).ravel()
        if a.shape != (4,) or not np.isfinite(a).all():
            raise PlanInputError(f"--loads (loads_kg): four finite loads m1..m4 in kg, not {loads_kg!r}")
    elif state_images is None:
        raise PlanInputError("--images or --run/--cycle (state_images): the state's photographs are needed "
                             "unless --loads gives the measured state")
    if target_xy is not None:
        t = np.asarray(target_xy, dtype=np.float64).ravel()
        if t.shape != (2,) or not box.contains_xy(t):
            raise PlanInputError(f"--target (target_xy): a point X,Y in m inside the box (0..{box.length_m} × "
                                 f"0..{box.width_m}), not {target_xy!r}")
    if not (isinstance(lookahead, int) and 0 <= lookahead <= MAX_LOOKAHEAD):
        raise PlanInputError(f"--lookahead (lookahead): a whole number of dumps 0..{MAX_LOOKAHEAD}, not {lookahead!r}")
    if full_kg is not None:
        if lookahead:
            raise PlanInputError("--full-kg (full_kg): not with --lookahead (the box's mass or a number of dumps)")
        if not (isinstance(full_kg, (int, float)) and math.isfinite(full_kg) and full_kg > 0):
            raise PlanInputError(f"--full-kg (full_kg): a positive box mass in kg, not {full_kg!r}")
    if isinstance(state_images, tuple):
        given = tuple(im.view for im in state_images)
        if given != tuple(sorted(model.config.views)):
            raise PlanInputError(f"--images (state_images): the model takes the views {sorted(model.config.views)}; "
                                 f"the state has {list(given)}")


def state_from_images(model: PSPDModel, state_images, box: BoxGeometry) -> tuple[dict, dict]:
    """Run preprocessing and the image networks once: (what they said, the ms each took)."""
    t0 = time.perf_counter()
    if isinstance(state_images, np.ndarray):
        x = state_images
        pre = model.config.pre
        want = (model.config.input_channels, pre.height, pre.width)
        if x.shape != want:
            raise PlanInputError(f"--images (state_images): a preprocessed state must be (views × channels per view, "
                                 f"height, width) = {want}, not {x.shape}")
    else:
        try:
            x = preprocess_state(tuple(state_images), box, model.config.pre)
        except ValueError as e:
            raise PlanInputError(f"--images (state_images): {e}") from e
    t1 = time.perf_counter()
    s = model.estimate_state(torch.from_numpy(np.ascontiguousarray(x)[None]))
    t2 = time.perf_counter()
    said = {"class": CLASS_NAMES[int(s["cls"][0])], "class_probability": float(s["probs"][0].max()),
            "mass_kg": float(s["mass"][0]), "cog_m": [float(v) for v in s["cog"][0]]}
    return said, {"preprocess": 1000 * (t1 - t0), "images": 1000 * (t2 - t1)}


def _state(source: str, mass: float, cog, loads, box: BoxGeometry, said: dict | None = None) -> State:
    if loads is None:
        loads = lever_loads(np.asarray(mass, dtype=np.float64), np.asarray(cog, dtype=np.float64),
                            box.length_m, box.width_m)
    return State(source, float(mass), (float(cog[0]), float(cog[1])), tuple(float(v) for v in loads), said)


def _state_from_loads(source: str, loads, box: BoxGeometry, said: dict | None = None) -> State:
    lb = np.asarray(loads, dtype=np.float64).reshape(1, 4)
    cog, _ = cog_from_loads(lb, box.length_m, box.width_m)
    return _state(source, float(lb.sum()), cog[0], lb[0], box, said)


def target_balance(target, box: BoxGeometry) -> float:
    """The balance (max cell / mean cell) of a box whose whole load sits at `target`, by the lever rule: 1 at the
    centre. The score counts only balance beyond it, so a target off the centre is not fought by the balance term
    (with the centre as target that is balance − 1)."""
    cells = lever_loads(np.array(1.0), np.asarray(target, dtype=np.float64), box.length_m, box.width_m)
    return float(4 * cells.max())


class _Scorer:
    """The BPNN over a batch of dump points from one state, and the score of each."""

    def __init__(self, model, box, state: State, bucket, target, wd, wb):
        self.model, self.box, self.state, self.bucket = model, box, state, float(bucket)
        self.target, self.wd, self.wb = np.asarray(target, dtype=np.float64), wd, wb
        self.balance_floor = target_balance(target, box)

    def __call__(self, xy: np.ndarray) -> dict[str, np.ndarray]:
        n = len(xy)
        loads = self.model.loads_after(np.full(n, self.state.mass_kg), np.tile(self.state.cog_m, (n, 1)),
                                       np.full(n, self.bucket), xy)
        cog, ok = cog_from_loads(loads, self.box.length_m, self.box.width_m)
        d = cog - self.target
        dist = np.where(ok, np.hypot(d[:, 0], d[:, 1]), np.inf)
        dist_u = np.where(ok, np.hypot(d[:, 0] / self.box.length_m, d[:, 1] / self.box.width_m), np.inf)
        mean = loads.sum(axis=1) / 4
        with np.errstate(divide="ignore", invalid="ignore"):
            balance = np.where(mean > 0, loads.max(axis=1) / mean, np.inf)
        score = self.wd * dist_u + self.wb * np.maximum(0.0, balance - self.balance_floor)
        score = np.where(np.isfinite(score), score, np.inf)
        return {"xy": np.asarray(xy, dtype=np.float64), "loads": loads, "cog": cog, "ok": ok, "distance": dist,
                "balance": balance, "score": score}


def _concat(parts: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _search(scorer: _Scorer, lo: np.ndarray, hi: np.ndarray) -> dict[str, np.ndarray]:
    """A coarse grid over the rectangle, then rounds of finer grids around the best point found so far."""
    axes = [np.linspace(lo[j], hi[j], SEARCH_COARSE) if hi[j] > lo[j] else np.array([lo[j]]) for j in (0, 1)]
    pts = np.array([[x, y] for y in axes[1] for x in axes[0]])
    parts = [scorer(pts)]
    seen = {tuple(np.round(p, 6)) for p in pts}
    span = (hi - lo) / max(1, SEARCH_COARSE - 1)
    for _ in range(SEARCH_ROUNDS):
        best = _concat(parts)
        b = best["xy"][int(np.argmin(best["score"]))]
        off = np.linspace(-1, 1, SEARCH_REFINE)
        cand = np.clip(np.array([[b[0] + u * span[0], b[1] + v * span[1]] for v in off for u in off]), lo, hi)
        new = []
        for p in cand:
            k = tuple(np.round(p, 6))
            if k not in seen:
                seen.add(k)
                new.append(p)
        if new:
            parts.append(scorer(np.array(new)))
        span = span / 2
    return _concat(parts)


def _candidates(r: dict, commanded: np.ndarray | None, ids: list[int] | None) -> tuple[tuple[Candidate, ...],
                                                                                          tuple[int, ...]]:
    order = np.argsort(r["score"], kind="stable")
    rank = np.empty(len(order), dtype=int)
    rank[order] = np.arange(1, len(order) + 1)
    out = []
    for i in range(len(r["xy"])):
        out.append(Candidate(
            index=i, position_id=None if ids is None else ids[i],
            xy_m=(float(r["xy"][i, 0]), float(r["xy"][i, 1])),
            commanded_xy_m=None if commanded is None else (float(commanded[i, 0]), float(commanded[i, 1])),
            loads_kg=tuple(float(v) for v in r["loads"][i]), total_kg=float(r["loads"][i].sum()),
            cog_m=(float(r["cog"][i, 0]), float(r["cog"][i, 1])) if r["ok"][i] else None,
            distance_m=float(r["distance"][i]), balance=float(r["balance"][i]), score=float(r["score"][i]),
            rank=int(rank[i])))
    return tuple(out), tuple(int(i) for i in order)


def plan(model: PSPDModel, state_images, bucket_mass_kg: float, *, loads_kg=None, candidates="grid",
         target_xy=None, lookahead: int = 0, full_kg: float | None = None, grid: DumpGrid | None = None,
         distance_weight: float = DEFAULT_DISTANCE_WEIGHT, balance_weight: float = DEFAULT_BALANCE_WEIGHT
         ) -> PlanResult:
    """Rank dump points for a dump of `bucket_mass_kg` onto the state shown by `state_images`.

    `state_images`: the state's `StateImage`s (one per view, in view-name order), or its preprocessed array
    (views, height, width), or None when `loads_kg` gives the state. `loads_kg`: measured tared loads m1..m4 (kg);
    they are the state when given (the images, if any, are still estimated and reported beside them).
    `candidates`: "grid" (the rig's grid, `grid` or the default 3 × 3), "search" (a search over the grid's
    rectangle), or an (n, 2) array of landing points. `target_xy`: the CoG to aim for (default: the box centre).
    `lookahead`: that many more dumps of the same mass, each greedy on the predicted state; or `full_kg`: as many
    as the predicted box needs to hold that mass (at most MAX_LOOKAHEAD). The image networks run at most once per
    call; the BPNN once per batch of candidates.
    """
    t0 = time.perf_counter()
    box = model_box(model)
    if isinstance(state_images, (list, tuple)):
        state_images = tuple(state_images) or None
    _check_inputs(model, state_images, bucket_mass_kg, loads_kg, target_xy, lookahead, full_kg, box,
                  {"--distance-weight (distance_weight)": distance_weight,
                   "--balance-weight (balance_weight)": balance_weight})
    said, timing = None, {"preprocess": 0.0, "images": 0.0}
    if state_images is not None:
        said, timing = state_from_images(model, state_images, box)
    if loads_kg is not None:
        state = _state_from_loads("loads", loads_kg, box, said)
    else:
        state = _state("images", said["mass_kg"], said["cog_m"], None, box, said)
    target = tuple(float(v) for v in target_xy) if target_xy is not None else model.centre
    if isinstance(candidates, str) and candidates == "grid":
        xy, commanded, ids = grid_candidates(model, grid)
        mode = "grid"
    elif isinstance(candidates, str) and candidates == "search":
        xy, commanded, ids = None, None, None
        lo, hi = reachable_rectangle(model, grid)
        mode = "search"
    elif isinstance(candidates, str):
        raise PlanInputError(f"--search (candidates): 'grid', 'search' or an (n, 2) array of points, not "
                             f"{candidates!r}")
    else:
        xy = np.asarray(candidates, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) == 0 or not np.isfinite(xy).all():
            raise PlanInputError(f"candidates: an (n, 2) array of dump points in m, not shape {xy.shape}")
        commanded, ids, mode = None, None, "given"

    def decide(s: State) -> tuple[tuple[Candidate, ...], tuple[int, ...]]:
        scorer = _Scorer(model, box, s, bucket_mass_kg, target, distance_weight, balance_weight)
        r = _search(scorer, lo, hi) if mode == "search" else scorer(xy)
        return _candidates(r, commanded, ids)

    t1 = time.perf_counter()
    cands, ranking = decide(state)
    t2 = time.perf_counter()
    steps = []
    prev = cands[ranking[0]]
    end = "none" if not lookahead and full_kg is None else "steps"
    while len(steps) < (lookahead if full_kg is None else MAX_LOOKAHEAD):
        if full_kg is not None and prev.total_kg >= full_kg:
            end = "full"
            break
        s = _state_from_loads("predicted", prev.loads_kg, box)
        c, r = decide(s)
        prev = c[r[0]]
        steps.append(Step(dump=len(steps) + 2, state=s, choice=prev))
    else:
        if full_kg is not None:
            end = "full" if prev.total_kg >= full_kg else "cap"
    t3 = time.perf_counter()
    timing = {**timing, "bpnn_and_scoring": 1000 * (t2 - t1), "lookahead": 1000 * (t3 - t2),
              "total": 1000 * (t3 - t0)}
    return PlanResult(state=state, bucket_mass_kg=float(bucket_mass_kg), target_xy_m=target,
                      target_is_centre=target_xy is None, mode=mode, distance_weight=float(distance_weight),
                      balance_weight=float(balance_weight), target_balance=target_balance(target, box),
                      candidates=cands, ranking=ranking,
                      lookahead=tuple(steps), lookahead_end=end, timing_ms=timing)
