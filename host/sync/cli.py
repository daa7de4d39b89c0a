"""`polyumi sync`: the command line around the sync engine, with rich progress bars.

Registered on the root app (polyumi/cli.py) as `app.command("sync")(sync_cmd)`.
"""

from __future__ import annotations

import threading
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)

from polyumi.bars import LiveBars
from polyumi.host.errors import HostError
from polyumi.host.sync.engine import ProgressEvent, SyncEngine, SyncOptions, SyncReport

EXIT_INTERRUPTED = 130  # the shell's convention for SIGINT


class Bars(LiveBars):
    """One bar per file being fetched (bytes, rate, time left) and one for the total."""

    def __init__(self, console: Console) -> None:
        super().__init__(Progress(TextColumn("{task.description}", markup=False), BarColumn(), DownloadColumn(),
                                  TransferSpeedColumn(), TimeRemainingColumn(), console=console, transient=False))
        self.total = self.progress.add_task("total", total=0)
        self._files: dict[tuple[str, str, str], TaskID] = {}
        self._lock = threading.Lock()

    def handle(self, event: ProgressEvent) -> None:
        """The engine's progress callback (called from the gripper threads)."""
        key = (event.gripper, event.session, event.file)
        with self._lock:
            if event.kind == "plan":
                total = self.progress.tasks[self.total].total or 0
                self.progress.update(self.total, total=total + event.total)
            elif event.kind == "file-start":
                self._files[key] = self.progress.add_task(f"{event.gripper}/{event.session}/{event.file}",
                                                          total=event.total, completed=event.completed)
                self.progress.advance(self.total, event.advance)
            elif event.kind == "file-progress":
                task = self._files.get(key)
                if task is not None:
                    self.progress.update(task, completed=event.completed)
                self.progress.advance(self.total, event.advance)
            else:  # file-done, file-failed
                task = self._files.pop(key, None)
                if task is not None:
                    self.progress.remove_task(task)


def summary(report: SyncReport) -> list[str]:
    """The closing lines: per gripper what came in, then every failure."""
    lines = []
    for s in report.sources:
        name = f"{s.gripper} ({s.url})" if s.gripper else s.url
        extra = f", {len(s.pruned)} pruned" if s.pruned else ""
        extra += f", {len(s.discarded)} discarded left on the gripper" if s.discarded else ""
        extra += f", {s.retries} retries" if s.retries else ""
        lines.append(f"{name}: {len(s.synced)} synced, {len(s.skipped)} already here{extra}; "
                     f"{s.bytes / 1e6:.1f} MB in {s.files} files")
    rate = report.bytes / report.seconds / 1e6 if report.seconds > 0 else 0.0
    lines.append(f"total: {report.bytes / 1e6:.1f} MB in {report.seconds:.1f} s ({rate:.1f} MB/s)")
    return lines


def sync_cmd(
    sources: list[str] = typer.Option(..., "--from", help="A gripper's URL, e.g. http://gripper1.local:8080 "
                                      "(repeat for several; http://:TOKEN@host:8080 carries its own token)."),
    data_dir: Path = typer.Option(..., "--to", help="The host's data folder (sessions go to DATA_DIR/<gripper>/)."),
    token: str | None = typer.Option(None, "--token", envvar="POLYUMI_TOKEN",
                              help="The grippers' API token (`polyumi daemon token` shows it)."),
    prune: bool = typer.Option(False, "--prune", help="Have each gripper delete the sessions the host now holds "
                               "verified (the gripper checks every digest)."),
    include_discarded: bool = typer.Option(False, "--include-discarded", help="Also fetch discarded sessions."),
    retries: int = typer.Option(8, "--retries", min=0, help="Failed attempts in a row before a file gives up."),
    timeout: float = typer.Option(30.0, "--timeout", min=0.1, help="Seconds without data before a retry."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars; only the summary."),
) -> None:
    """Pull every finished session from the grippers, verified and resumable.

    Each file is downloaded to a partial file, resumed after any interruption, checked against
    its sha256 and renamed into place; the manifest comes last. A second run moves nothing.
    Ctrl-C stops cleanly (exit 130) and the next run resumes. Exit 1 when anything failed.

    Usage: polyumi sync --from http://gripper1.local:8080 --from http://gripper2.local:8080 --to data
    """
    options = SyncOptions(data_dir, token=token, prune=prune, include_discarded=include_discarded,
                          retries=retries, timeout_s=timeout)
    console = Console(stderr=True)
    try:
        if quiet:
            engine = SyncEngine(options)
            report = engine.run(sources)
        else:
            with Bars(console) as bars:
                engine = SyncEngine(options, progress=bars.handle)
                report = engine.run(sources)
    except HostError as exc:  # a bad URL, an unusable data folder
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=1) from exc
    except KeyboardInterrupt:
        typer.secho("interrupted: partial downloads are kept; run the same command to resume", err=True)
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
    for line in summary(report):
        typer.echo(line)
    if report.interrupted:
        typer.secho("interrupted: partial downloads are kept; run the same command to resume", err=True)
        raise typer.Exit(code=EXIT_INTERRUPTED)
    if not report.ok:
        failures = report.failures()
        typer.secho(f"{len(failures)} failed:", err=True, fg=typer.colors.RED)
        for line in failures:
            typer.secho(f"  {line}", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=1)
