"""What an audit finds: one `Finding` per problem, each naming its place (file, line or cycle) and expected vs found.

Severity decides the exit code: a *defect* breaks the run contract or contradicts the data (exit 1); a *warning* is
a data-quality observation a lab engineer should read but that the contract allows (outliers, a stopped run); *info*
records what was not checked and why. A run that cannot be read at all is *unreadable* (exit 2).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

DEFECT, WARNING, INFO = "defect", "warning", "info"
EXIT_CLEAN, EXIT_DEFECTS, EXIT_UNREADABLE = 0, 1, 2


@dataclass(frozen=True)
class Finding:
    check: str      # dotted check name, e.g. "events.chain" (docs/audit.md lists them)
    severity: str   # defect | warning | info
    where: str      # "events.jsonl:18", "cycles/c1a2/cycle.json", "fill 1.1.2", "cycles.parquet row 4"
    message: str    # what is wrong, in words
    expected: str | None = None
    found: str | None = None
    cycle: str | None = None

    def text(self) -> str:
        out = f"{self.where}: {self.message}"
        if self.expected is not None or self.found is not None:
            out += f" (expected {self.expected}, found {self.found})"
        return out

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}


class Unreadable(Exception):
    """The run cannot be audited at all (no manifest, not JSON, another format version): exit 2."""


@dataclass
class Findings:
    """An ordered collection with the counts the exit code and the summary need."""

    items: list[Finding] = field(default_factory=list)

    def add(self, check: str, severity: str, where: str, message: str, expected: Any = None, found: Any = None,
            cycle: str | None = None) -> Finding:
        f = Finding(check, severity, where, message, None if expected is None else str(expected),
                    None if found is None else str(found), cycle)
        self.items.append(f)
        return f

    def defect(self, check: str, where: str, message: str, expected: Any = None, found: Any = None,
               cycle: str | None = None) -> Finding:
        return self.add(check, DEFECT, where, message, expected, found, cycle)

    def warning(self, check: str, where: str, message: str, expected: Any = None, found: Any = None,
                cycle: str | None = None) -> Finding:
        return self.add(check, WARNING, where, message, expected, found, cycle)

    def info(self, check: str, where: str, message: str, cycle: str | None = None) -> Finding:
        return self.add(check, INFO, where, message, cycle=cycle)

    def extend(self, other: "Findings | list[Finding]") -> None:
        self.items.extend(other.items if isinstance(other, Findings) else other)

    def of(self, severity: str) -> list[Finding]:
        return [f for f in self.items if f.severity == severity]

    def counts(self) -> dict[str, int]:
        return {s: sum(f.severity == s for f in self.items) for s in (DEFECT, WARNING, INFO)}


def kg(v: float | None) -> str:
    """A mass as the messages print it: grams resolve what the load cells resolve."""
    return "null" if v is None else f"{v:.4f} kg"


def m(v: float | None) -> str:
    return "null" if v is None else f"{v:.4f} m"


def short(v: Any, width: int = 60) -> str:
    s = repr(v)
    return s if len(s) <= width else s[:width - 1] + "…"
