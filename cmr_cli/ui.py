"""Terminal output shared by the commands: consoles, progress bars, tables."""

from __future__ import annotations

from rich.console import Console
from rich.markup import escape
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)
from rich.text import Text

# Markup is off by default: paths, names and messages come from the user and may hold
# square brackets. Style with ``Text``/``styled`` or pass ``markup=True`` with ``escape``d parts.
console = Console(markup=False, highlight=False)
err_console = Console(stderr=True, markup=False, highlight=False)

__all__ = ["console", "err_console", "progress", "train_progress", "plural", "styled", "escape", "Text"]


def plural(n: int, word: str, many: str | None = None) -> str:
    """``"1 worker"``, ``"2 workers"``: ``n`` and ``word``, made plural (``many``, else
    ``word + "s"``) unless ``n`` is 1."""
    return f"{n} {word if n == 1 else (many or word + 's')}"


def styled(*parts) -> Text:
    """A ``Text`` from plain strings and ``(string, style)`` pairs; nothing is parsed as markup."""
    return Text.assemble(*parts)


class _LazyProgress(Progress):
    """A ``Progress`` that draws nothing until its first task: used as a context manager
    around work that may fail first, it leaves no empty line before the error."""

    def __enter__(self) -> "_LazyProgress":
        return self

    def __exit__(self, *exc) -> None:
        if self.live.is_started:
            self.stop()

    def add_task(self, *args, **kwargs):
        task = super().add_task(*args, **kwargs)
        if not self.live.is_started:
            self.start()
        return task


def progress(**kwargs) -> Progress:
    """A rich progress bar with count, elapsed time and ETA (writes to stderr); it starts
    drawing at its first task."""
    return _LazyProgress(
        TextColumn("{task.description}", style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("eta", markup=False),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}", markup=False),
        console=err_console,
        transient=False,
        **kwargs,
    )


class BudgetRemainingColumn(TimeRemainingColumn):
    """Time left: the sooner of rich's estimate from the rate and, where the task has a
    ``deadline`` field (a ``time.monotonic()`` instant: a time budget's end), the time to
    it. Rich restarts its rate estimate whenever a task's total changes; the deadline
    keeps the column showing a time meanwhile."""

    def render(self, task) -> Text:
        deadline = task.fields.get("deadline")
        if deadline is None:
            return super().render(task)
        import time

        left = max(0.0, float(deadline) - time.monotonic())
        est = task.time_remaining
        secs = int(left if est is None else min(est, left))
        m, s = divmod(secs, 60)
        h, m = divmod(m, 60)
        return Text(f"{h}:{m:02d}:{s:02d}", style="progress.remaining")


def train_progress(console: Console | None = None, **kwargs) -> Progress:
    """The bar of ``cmr train``: ``epoch E/N step B/M``, the bar, elapsed time, ETA and
    the task's ``info`` field (rate and loss). At 80 columns all of it fits; the loss terms
    belong in the per-epoch summary lines, not here. A task's ``deadline`` field (see
    :class:`BudgetRemainingColumn`) bounds the ETA by a time budget."""
    return Progress(
        TextColumn("{task.description}", markup=False),
        BarColumn(bar_width=None),
        TimeElapsedColumn(),
        TextColumn("eta", markup=False),
        BudgetRemainingColumn(),
        TextColumn("{task.fields[info]}", markup=False),
        console=console or err_console,
        transient=False,
        expand=True,
        **kwargs,
    )
