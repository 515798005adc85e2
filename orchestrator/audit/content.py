"""What the hash chain vouches for beyond the log itself: each cycle's files, and the chain's end.

`cycles.content`: each `cycle_committed` event records `files`, the SHA-256 of every file of its cycle directory as
the writer wrote it. The event is chained, so the hashes cannot be changed without breaking the chain; a file whose
bytes no longer hash to its recorded value was changed after its commit, however valid it still looks (a pixel of a
re-encoded PNG, a number of cycle.json, a sample of loads.npz re-saved). Files missing or added since the commit are
named too. Runs written before the hashes were recorded have none: said once, as a note.

`events.expect` (`audit --expect HASH`): `collect` prints the run's final chain hash (the SHA-256 of the last line,
the manifest's `events_end.last_sha256`) so a lab can keep it elsewhere; a log whose last line no longer hashes to
it was changed, cut or extended since, whatever the manifest now says.
"""

from __future__ import annotations

import re
from collections import Counter
from typing import TYPE_CHECKING

from orchestrator.runformat.layout import CYCLES, EVENTS, MANIFEST, RECOVERED_HASHES
from orchestrator.runformat.schema import EventKind

if TYPE_CHECKING:
    from orchestrator.audit.model import RunAudit

SHA256_HEX = re.compile(r"[0-9a-f]{64}")
NAMED = 5  # cycle ids named in a note


def _abbrev(h: str) -> str:
    return h[:16] + "…"


def commit_events(a: "RunAudit") -> dict[str, tuple[int, dict]]:
    """The first cycle_committed event of each cycle id: (its line, its data). A second one is `events.cycles`."""
    out: dict[str, tuple[int, dict]] = {}
    for e in a.events.events if a.events else []:
        cid = e.get("cycle")
        if e.get("kind") == EventKind.CYCLE_COMMITTED and isinstance(cid, str) and cid not in out:
            out[cid] = (e["_line"], e["data"] if isinstance(e.get("data"), dict) else {})
    return out


def well_formed(files) -> bool:
    return isinstance(files, dict) and all(isinstance(k, str) and isinstance(v, str) and SHA256_HEX.fullmatch(v)
                                           for k, v in files.items())


def committed_hashes(a: "RunAudit") -> dict[str, dict[str, str]]:
    """Directory name → the `files` of its commit event, where it has well-formed ones."""
    return {cid: data["files"] for cid, (_, data) in commit_events(a).items() if well_formed(data.get("files"))}


def check_content(a: "RunAudit") -> None:
    """Every scanned cycle directory against the hashes of its commit event (a directory is its cycle id: an
    edited `cycle_id` inside cycle.json is itself a content change)."""
    f = a.findings
    commits = commit_events(a)
    legacy, recovered = [], []
    for s in a.scans:
        if s.name not in commits:
            continue  # no commit event: events.cycles (or cycles.id for a copied directory) names it
        line, data = commits[s.name]
        files = data.get("files")
        if files is None:
            legacy.append(s.name)
            continue
        if not well_formed(files):
            f.defect("cycles.content", f"{EVENTS}:{line}", f"cycle_committed of {s.name}: files is not an object of "
                     "file name: SHA-256 (64 lowercase hex digits), so the cycle's content cannot be verified",
                     "{name: sha256}", str(files)[:60], cycle=s.name)
            continue
        if data.get("files_hashed") == RECOVERED_HASHES or data.get("recovered"):
            recovered.append((s.name, line))
        rel = f"{CYCLES}/{s.name}"
        commit = f"its commit at {EVENTS}:{line}"
        for name, want in sorted(files.items()):
            got = s.files.get(name)
            if got == want:
                continue
            if name in s.unreadable_files:
                f.defect("cycles.content", f"{rel}/{name}", f"cannot be read, so its content cannot be verified "
                         f"against {commit}", f"SHA-256 {_abbrev(want)}", "an unreadable file", cycle=s.name)
            elif got is None:
                f.defect("cycles.content", f"{rel}/{name}", f"missing: recorded in {commit}, gone since (deleted or "
                         "renamed)", f"a file of SHA-256 {_abbrev(want)}", "no such file", cycle=s.name)
            else:
                f.defect("cycles.content", f"{rel}/{name}", f"content changed since {commit}: its SHA-256 is not "
                         "the one recorded then", f"SHA-256 {_abbrev(want)}", f"SHA-256 {_abbrev(got)}",
                         cycle=s.name)
        for name in sorted((set(s.files) | set(s.other_entries)) - set(files)):
            what = "a file" if name in s.files else "an entry that is not a regular file"
            f.defect("cycles.content", f"{rel}/{name}", f"{what} not in {commit}: added to the cycle after it",
                     f"only the {len(files)} committed files", "an extra " + ("file" if name in s.files else
                                                                            "entry"), cycle=s.name)
    if legacy:
        f.info("cycles.content", EVENTS, f"{len(legacy)} of {len(a.scans)} committed cycles have no file hashes in "
               "their cycle_committed event (written before the writer recorded them): their files are checked "
               "against their records and each other, but an edit that keeps them consistent cannot be found; e.g. "
               + ", ".join(legacy[:NAMED]))
    if recovered:
        f.info("cycles.content", EVENTS, f"the file hashes of {len(recovered)} cycle(s) were read back from disk "
               "when their lost commit event was recovered (resume or repair), not taken as the files were "
               "written: they vouch for the content from then on; e.g. "
               + ", ".join(f"{cid} ({EVENTS}:{line})" for cid, line in recovered[:NAMED]))


def check_expect(a: "RunAudit", expect: str) -> None:
    """The log must end with the line whose SHA-256 was noted, and the manifest's `events_end` must agree."""
    f, scan, want = a.findings, a.events, expect.lower()
    if scan is None or not scan.present or scan.n_lines == 0:
        f.defect("events.expect", EVENTS, "there is no log whose final hash could be the expected one",
                 _abbrev(want), "no event lines")
        return
    if scan.last_sha256 == want:
        f.info("events.expect", f"{EVENTS}:{scan.n_lines}", "the chain ends with the expected hash (the last line is "
               "the one noted; that the lines before it are intact is events.chain)")
    else:
        # A line's hash is the next line's prev_sha256: that finds where a log that was extended had ended.
        at = next((e["_line"] - 1 for e in scan.events if e.get("prev_sha256") == want and e["_line"] > 1), None)
        if at is not None:
            later = Counter(e.get("kind") for e in scan.events if e["_line"] > at)
            kinds = ", ".join(f"{k} ×{n}" for k, n in later.most_common())
            f.defect("events.expect", f"{EVENTS}:{at}", f"the chain does not end with the expected hash: it is the "
                     f"hash of line {at}, and {scan.n_lines - at} line(s) were appended after it ({kinds}); if a "
                     "resume or repair added them, note the new final hash", _abbrev(want) + " at the last line",
                     f"{_abbrev(scan.last_sha256)} at line {scan.n_lines}")
        else:
            f.defect("events.expect", f"{EVENTS}:{scan.n_lines}", "the chain does not end with the expected hash, "
                     "and no line of the log has it: the log was rewritten or cut, or the hash is another run's",
                     _abbrev(want), _abbrev(scan.last_sha256))
    end = (a.manifest or {}).get("events_end")
    if isinstance(end, dict):
        if end.get("last_sha256") != want:
            f.defect("events.expect", MANIFEST, "events_end.last_sha256 is not the expected hash", _abbrev(want),
                     _abbrev(str(end.get("last_sha256"))))
    else:
        f.info("events.expect", MANIFEST, "the manifest has no events_end (the run is being written, or it crashed): "
               "only the log was compared with the expected hash")
