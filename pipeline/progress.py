"""The one rich progress bar for counted work outside the DAG (eval frames, exported frames): title, bar, done/total,
elapsed; drawn on `console`, hidden when it is None, cleared when done."""

from __future__ import annotations

from typing import Any


def counted_progress(title: str, console: Any | None) -> Any:
    """A `rich.progress.Progress` (rich imported here, when a bar is asked for) -> use as a context manager."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn(title),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=console is None,
        transient=True,
    )
