"""Progress bars for long loops. Library code calls `track`/`bar`; the CLI decides if they show.

Bars go to stderr so that `--json` output on stdout stays machine-readable.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

T = TypeVar("T")
stderr = Console(stderr=True)
_enabled = True


def set_enabled(enabled: bool) -> None:
    global _enabled
    _enabled = enabled


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=stderr,
        disable=not _enabled,
        transient=False,
    )


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a progress bar (hidden under --quiet or when disabled)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with _progress() as p:
        task = p.add_task(description, total=total, info="")
        for item in items:
            yield item
            p.advance(task)


class Bar:
    def __init__(self, progress: Progress, task: Any):
        self._p, self._task = progress, task

    def advance(self, n: int = 1, **info: Any) -> None:
        """Advance by n; keyword values (loss=0.31) are shown beside the bar."""
        text = "  ".join(
            f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in info.items()
        )
        self._p.update(self._task, advance=n, info=text)


@contextlib.contextmanager
def bar(description: str, total: int | None) -> Iterator[Bar]:
    """A bar that shows running values: `with bar("train", n) as b: b.advance(loss=l)`."""
    with _progress() as p:
        yield Bar(p, p.add_task(description, total=total, info=""))
