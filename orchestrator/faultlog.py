"""Every fault a simulated rig injected, matched to what the engine did about it.

A simulated rig logs each fault it fires (`faults_injected` events, one per worker, at its end); the engine logs each
fault it meets (`fault`, `link_lost`, a failed `reconnect_attempt`). Matching them per worker and kind shows that no
fault went unseen, and the engine's events say what each cost: a retry, a reconnection, an invalid cycle (a step out
of retries, a flagged read), a dropped warm-up frame, or the run.
"""

from __future__ import annotations

from collections import Counter, defaultdict

from orchestrator.runformat.schema import EventKind

#: What the engine logs for each injected kind: (event kind, fault code or device).
CODES = {"arm.protective_stop": "PROTECTIVE_STOP", "camera.timeout": "TIMEOUT", "camera.black_frame": "BLACK_FRAME",
         "logger.overrun": "OVERRUN", "logger.stuck_channel": "STUCK_CHANNEL"}
LINKS = {"dump_arm": "arm.connection_lost", "camera_arm": "arm.connection_lost", "camera": "camera.connection_lost",
         "logger": "logger.connection_lost"}


def _kind_of(e: dict) -> str | None:
    d = e.get("data") or {}
    if e["kind"] == EventKind.FAULT:
        return next((k for k, c in CODES.items() if c == d.get("code")), None)
    if e["kind"] == EventKind.LINK_LOST or (e["kind"] == EventKind.RECONNECT_ATTEMPT and d.get("code") == "CONNECTION_LOST"):
        return LINKS.get(str(d.get("device")))
    if e["kind"] == EventKind.RECONNECT_ATTEMPT and d.get("device") == "camera" and d.get("code") == "TIMEOUT":
        return "camera.timeout"  # a warm-up frame that timed out
    return None


def _outcome(e: dict, later: list[dict]) -> str:
    d = e.get("data") or {}
    if e["kind"] == EventKind.RECONNECT_ATTEMPT:
        return "reconnect tried again"
    if e["kind"] == EventKind.LINK_LOST:
        ok = any(x["kind"] == EventKind.RECONNECTED and (x.get("data") or {}).get("device") == d.get("device")
                 for x in later)
        if not ok:
            return "run failed"
        return "reconnected, cycle invalid" if e.get("cycle") else "reconnected, tare repeated"
    if d.get("step") == "reconnect":
        return "warm-up frame dropped"
    if d.get("code") == "STUCK_CHANNEL":
        return "cycle invalid (stuck channel)"
    if d.get("retry"):
        return "retried" + (", cycle invalid (overrun)" if d.get("code") == "OVERRUN" else "")
    return "step failed, cycle invalid"


def account(events: list[dict]) -> dict[str, dict]:
    """Per injected kind: `fired` (what the rigs injected), `seen` (what the engine logged) and `outcomes`."""
    fired: dict[str, Counter] = defaultdict(Counter)   # kind → worker → n
    for e in events:
        if e["kind"] == EventKind.FAULTS_INJECTED:
            w = (e.get("data") or {}).get("worker")
            for f in e["data"]["fired"]:
                fired[f["kind"]][w] += 1
    seen: dict[str, Counter] = defaultdict(Counter)
    outcomes: dict[str, Counter] = defaultdict(Counter)
    by_worker: dict[object, list[dict]] = defaultdict(list)
    for e in events:
        by_worker[(e.get("data") or {}).get("worker")].append(e)
    for w, evs in by_worker.items():
        for i, e in enumerate(evs):
            kind = _kind_of(e)
            if kind is not None:
                seen[kind][w] += 1
                outcomes[kind][_outcome(e, evs[i + 1:])] += 1
    kinds = sorted(set(fired) | set(seen))
    return {k: {"fired": sum(fired[k].values()), "seen": sum(seen[k].values()),
                "per_worker_match": fired[k] == seen[k], "outcomes": dict(outcomes[k])} for k in kinds}
