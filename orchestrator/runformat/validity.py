"""When a cycle is valid: the protocol's rules, written once. The engine judges what it measured with them, and
`audit` judges what a record and its files show with the same function, so the two cannot disagree on a rule.

Reasons that come from how the cycle went rather than from what it holds (a step failed, the logger overran, a
link was re-made, the fill's zero drifted) are the engine's to add: nothing in the record can re-derive them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

from orchestrator.runformat.schema import InvalidReason as R

# The rig's clock rounds a 0.5 s hold to its tick; a hold shorter than the protocol's by more than this is short.
HOLD_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class ValidityRules:
    """What the protocol (`validity`, `hold`, `camera.viewpoints`) and the box say a cycle must satisfy."""

    viewpoints: tuple[str, ...]
    hold_s: float
    bucket_min_kg: float
    bucket_max_kg: float
    black_max_mean: float
    saturated_min_mean: float
    length_m: float | None  # the box; None when a damaged manifest does not give it (the CoG rule is skipped)
    width_m: float | None

    @classmethod
    def of(cls, protocol, length_m: float | None, width_m: float | None) -> "ValidityRules":
        """From a `protocols.schema.Protocol` and the box's size in m."""
        v = protocol.validity
        return cls(tuple(protocol.camera.viewpoints), protocol.hold.duration_s, v.bucket_mass_min_kg,
                   v.bucket_mass_max_kg, v.image_black_max_mean, v.image_saturated_min_mean, length_m, width_m)


@dataclass(frozen=True)
class Observed:
    """What the rules judge, measured by the engine or read back by `audit`. `image_means` are the mean grey
    levels of the after-dump photographs by view (None: not looked at, so exposure is not judged);
    `views` the views that have an after-dump photograph."""

    stable_before: bool
    stable_after: bool
    hold_s: float | None
    views: Sequence[str]
    image_means: Mapping[str, float] | None
    bucket_mass_kg: float | None
    cog_after_m: Sequence[float] | None
    overload: bool | None


def judge(o: Observed, rules: ValidityRules, *, step_failed: bool = False) -> list[str]:
    """The invalid reasons the rules give, in the order a record lists them. A cycle whose step failed has no
    readings or photographs to judge; only what it did get is judged."""
    out: list[str] = []
    if not step_failed:
        if not o.stable_before:
            out.append(R.UNSTABLE_BEFORE)
        if not o.stable_after:
            out.append(R.UNSTABLE_AFTER)
        if (o.hold_s if o.hold_s is not None else 0.0) < rules.hold_s - HOLD_TOLERANCE_S:
            out.append(R.HOLD_SHORT)
    for view in rules.viewpoints:
        if view not in o.views:
            if not step_failed:
                out.append(R.IMAGE_MISSING.at(view))
            continue
        mean = None if o.image_means is None else o.image_means.get(view)
        if mean is None:
            continue
        if mean < rules.black_max_mean:
            out.append(R.IMAGE_BLACK.at(view))
        elif mean > rules.saturated_min_mean:
            out.append(R.IMAGE_SATURATED.at(view))
    b = o.bucket_mass_kg
    if b is not None and not (rules.bucket_min_kg <= b <= rules.bucket_max_kg):
        out.append(R.BUCKET_MASS_IMPLAUSIBLE)
    c, L, W = o.cog_after_m, rules.length_m, rules.width_m
    if c is not None and L is not None and W is not None and not (0 <= c[0] <= L and 0 <= c[1] <= W):
        out.append(R.COG_OUTSIDE_BOX)
    if o.overload:
        out.append(R.OVERLOAD)
    return [str(r) for r in out]
