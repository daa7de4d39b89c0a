"""The training progress bar (rich): step, loss, samples/s, ETA; log lines go above it.

Shown by rank 0 only, and only when stderr is a terminal or `--progress` asks for it; otherwise the loop's
log lines (every `log_every` steps) are the progress report, which suits log files and batch schedulers.
"""

from __future__ import annotations

import math

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeRemainingColumn

from polyumi.bars import LiveBars
from polyumi.learning.train.loop import StepInfo


class TrainBar(LiveBars):
    """A context manager whose `update` is the loop's `on_step` callback."""

    def __init__(self, console: Console | None = None) -> None:
        super().__init__(Progress(
            TextColumn("train"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"),
            TextColumn("{task.fields[rate]} samples/s"), TimeRemainingColumn(),
            console=console or Console(stderr=True), transient=False,
        ))
        self.task: TaskID | None = None

    def update(self, info: StepInfo) -> None:
        loss = f"{info.loss:.4f}" if math.isfinite(info.loss) else "-"
        if self.task is None:
            self.task = self.progress.add_task("train", total=info.total_steps, completed=info.start_step,
                                               loss=loss, rate="-")
        self.progress.update(self.task, completed=info.step, loss=loss, rate=f"{info.samples_per_s:.1f}")
