"""Progress of long work: one rich bar per stage (rate and ETA), a line per finished stage; silent when quiet."""

from __future__ import annotations

import sys


class Reporter:
    """What `train`/`evaluate` tell the user while they work."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self._progress = None
        self._task = None
        self._tasks: dict = {}
        self.console = None
        if not quiet:
            from rich.console import Console

            self.console = Console(stderr=True)

    def stage(self, name: str, total: int) -> None:
        """Start a bar for a stage of `total` steps (epochs, or images to decode)."""
        if self.quiet:
            return
        self._stop_bar()
        self._progress = self._make()
        self._progress.start()
        self._task = self._progress.add_task(name, total=max(1, total), info="")

    def _make(self):
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                   TimeRemainingColumn)

        return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                        TextColumn("{task.fields[info]}"), console=self.console, transient=False)

    def advance(self, info: str = "", steps: int = 1) -> None:
        if self._progress is not None:
            self._progress.update(self._task, advance=steps, info=info)

    def update(self, completed: int, info: str = "") -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=completed, info=info)

    def tasks(self, totals: dict[str, int]) -> None:
        """Bars for work that advances side by side (the training chains), one per name."""
        if self.quiet:
            return
        self._stop_bar()
        self._progress = self._make()
        self._progress.start()
        self._tasks = {name: self._progress.add_task(name, total=max(1, n), info="") for name, n in totals.items()}

    def task(self, name: str, completed: int, info: str = "") -> None:
        if self._progress is not None and name in self._tasks:
            self._progress.update(self._tasks[name], completed=completed, info=info)

    def note(self, text: str) -> None:
        """A line above the bars, which keep running."""
        if self.quiet:
            return
        if self._progress is not None:
            self._progress.console.print(text, highlight=False)
        else:
            self.console.print(text, highlight=False)

    def log(self, text: str) -> None:
        if self.quiet:
            return
        self._stop_bar()
        self.console.print(text, highlight=False)

    def close(self) -> None:
        self._stop_bar()

    def _stop_bar(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
            self._task = None


def error(prog: str, message: str, level: str = "error") -> None:
    """One line on stderr, the way every console script of this package reports a usage or input error (or, with
    `level` "warning" or "note", something the user must hear even with --quiet)."""
    print(f"{prog}: {level}: {message}", file=sys.stderr, flush=True)
