"""One progress display for every command: a rich bar per stage, or nothing when quiet.

Library code reports progress through plain callables ``progress(fraction, message)``; only the
CLI builds a :class:`Progress` and hands out per-stage callables from it.
"""

from __future__ import annotations

import sys

__all__ = ["Progress"]


class Progress:
    """Context manager: ``with Progress() as p: run_x(..., progress=p.stage("x"))``.

    Parameters
    ----------
    quiet : bool
        No display at all (``-q``); also when standard error is not a terminal and ``force`` is
        False, so logs and CI output stay clean.
    transient : bool
        Remove the bars when done (single-stage commands) rather than keep them (``espi3d run``).
    """

    def __init__(self, *, quiet: bool = False, transient: bool = True, force: bool = False):
        self.enabled = not quiet and (force or sys.stderr.isatty())
        self.transient = transient
        self._bar = None
        self._tasks: dict[str, int] = {}

    def __enter__(self) -> "Progress":
        if self.enabled:
            from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(
                TextColumn("[bold]{task.fields[stage]:<12}"),
                BarColumn(),
                TextColumn("{task.percentage:>3.0f}%"),
                TimeElapsedColumn(),
                TextColumn("{task.fields[msg]}"),
                transient=self.transient,
            )
            self._bar.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)

    def update(self, stage: str, fraction: float, message: str = "") -> None:
        """Move ``stage``'s bar to ``fraction`` (0..1) with ``message``."""
        if self._bar is None:
            return
        if stage not in self._tasks:
            self._tasks[stage] = self._bar.add_task("", total=1.0, stage=stage, msg="")
        self._bar.update(self._tasks[stage], completed=min(max(float(fraction), 0.0), 1.0), msg=str(message)[:60])

    def stage(self, name: str):
        """A ``progress(fraction, message)`` callable for one stage (None when disabled)."""
        if self._bar is None:
            return None
        return lambda fraction, message="": self.update(name, fraction, message)

    __call__ = update
