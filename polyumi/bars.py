"""Progress bars with log lines above them, shared by the host's and the learning stack's commands.

Needs rich (the host and train extras); imported only by commands that draw bars.
"""

from __future__ import annotations

import logging
from types import TracebackType
from typing import Self

from rich.logging import RichHandler
from rich.progress import Progress


class LiveBars:
    """A context manager that runs `self.progress` and routes the root logger through its console meanwhile.

    Without it, log lines would be drawn through the bars; the root's handlers come back on exit, and the
    replacement handler keeps the most restrictive level they had.
    """

    progress: Progress

    def __init__(self, progress: Progress) -> None:
        self.progress = progress
        self._saved: list[logging.Handler] = []

    def __enter__(self) -> Self:
        root = logging.getLogger()
        self._saved = root.handlers[:]
        handler = RichHandler(console=self.progress.console, show_path=False, show_time=False)
        handler.setLevel(max((h.level for h in self._saved), default=logging.NOTSET))
        root.handlers = [handler]
        self.progress.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.progress.stop()
        logging.getLogger().handlers = self._saved
