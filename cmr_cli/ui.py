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

__all__ = ["console", "err_console", "progress", "styled", "escape", "Text"]


def styled(*parts) -> Text:
    """A ``Text`` from plain strings and ``(string, style)`` pairs; nothing is parsed as markup."""
    return Text.assemble(*parts)


def progress(**kwargs) -> Progress:
    """A rich progress bar with count, elapsed time and ETA (writes to stderr)."""
    return Progress(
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
