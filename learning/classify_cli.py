"""`polyumi train-classifier`: the command around polyumi.learning.classify (registered at the root by polyumi/cli.py).

This module imports nothing heavy at module level (the same `polyumi` command runs on the gripper's Pi, which has
no torch): the learning stack is imported inside the command.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from rich.progress import Progress, TaskID

    from polyumi.learning.classify import ClassifierProgress, ClassifierReport

logger = logging.getLogger(__name__)

NOT_INSTALLED = "the learning stack is not installed: pip install 'polyumi[train]' (install torch first)"


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise typer.BadParameter(f"expected comma-separated integers, got {text!r}", param_hint=name) from exc


class _Bars:
    """Rich bars on a terminal: episodes read, then one bar per seed with its latest validation accuracy."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.progress: Progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                           TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
                                           console=Console(stderr=True))
        self.tasks: dict[str, TaskID] = {}
        from polyumi.bars import LiveBars  # rich stays out of this light module's import

        self._live = LiveBars(self.progress)

    def __enter__(self) -> _Bars:
        self._live.__enter__()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._live.__exit__(exc_type, exc, tb)

    def __call__(self, event: ClassifierProgress) -> None:
        key = "read" if event.stage == "read" else f"seed {event.seed}"
        if key not in self.tasks:
            desc = "reading episodes" if event.stage == "read" else f"training seed {event.seed}"
            self.tasks[key] = self.progress.add_task(desc, total=event.total, info="")
        m = event.metrics
        info = ""
        if "train_loss" in m:
            info = f"loss {m['train_loss']:.3f}"
            if "val_accuracy" in m:
                info += f" val {m['val_accuracy']:.3f}"
        self.progress.update(self.tasks[key], completed=event.done, total=event.total, info=info)


def result_lines(report: ClassifierReport) -> list[str]:
    """The human-readable summary printed before the JSON line."""
    lines = []
    what = "frames" if report.unit == "frame" else "episodes"
    for s in report.seeds:
        val = "" if s.val_accuracy is None else f", validation {s.val_accuracy:.4f}"
        lines.append(f"seed {s.seed}: test accuracy {s.test_accuracy:.4f} "
                     f"(epoch {s.best_epoch}{val}; {s.seconds:.1f} s)")
    lines.append(f"accuracy: {report.accuracy_mean:.4f} ± {report.accuracy_std:.4f} over {len(report.seeds)} seed(s); "
                 f"{report.n_test} test {what} per seed, {len(report.classes)} classes (chance {report.chance:.3f}); "
                 f"checkpoint: {report.selection}")
    if report.out is not None:
        lines.append(f"wrote {report.out}/report.json, confusion.png, confusion.json, config.json")
    return lines


def train_classifier_cmd(
    dataset: Path = typer.Option(..., "--dataset",
                                 help="The episode store (labels in meta.label, scenes in meta.scene)."),
    out: Path = typer.Option(..., "--out", help="Output folder: report.json, confusion.png/json, config.json."),
    modalities: str = typer.Option("tactile,audio,wrist", "--modalities",
                                   help="Comma-separated: any of tactile, audio, wrist (one encoder each)."),
    unit: str = typer.Option("frame", "--unit", help="frame: one prediction per sample; episode: one per episode "
                             "(mean of its samples' logits)."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Comma-separated training seeds (same split for all)."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Epochs per seed (default: the preset's)."),
    test_scenes: int | None = typer.Option(None, "--test-scenes", min=1, help="Test scenes per class."),
    test_fraction: float | None = typer.Option(None, "--test-fraction",
                                               help="Fraction of each class's scenes for testing (default 0.25)."),
    val_scenes: int | None = typer.Option(None, "--val-scenes", min=0,
                                          help="Validation scenes per class (checkpoint selection; 0 = final epoch)."),
    val_fraction: float | None = typer.Option(None, "--val-fraction",
                                              help="Fraction of the remaining scenes for validation (default 0.2)."),
    split_seed: int = typer.Option(0, "--split-seed", help="Seed of the scene split."),
    batch_size: int | None = typer.Option(None, "--batch-size", min=1, help="Batch size (default: the preset's)."),
    samples_per_episode: int | None = typer.Option(None, "--samples-per-episode", min=1,
                                                   help="Samples taken evenly across each episode."),
    preset: str = typer.Option("full", "--preset", help="full (the paper's sizes) or tiny (CPU seconds)."),
    augment: bool = typer.Option(False, "--augment", help="Colour jitter + random crop on images, gain on audio."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu, cuda or cuda:N."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Train object-property classifiers (the paper's tactile-shape and object-in-box experiments).

    Scene-level split (no scene in two splits, stratified per class), one run per seed on that split, the
    checkpoint with the best validation accuracy tested. Prints per-seed and mean ± std test accuracy; the last
    stdout line is one JSON object with the figures.

    Usage: polyumi train-classifier --dataset data/shapes --out runs/shapes --modalities tactile --test-scenes 7
           polyumi train-classifier --dataset data/box --out runs/box --modalities audio,wrist --unit episode
    """
    import sys

    try:
        import torch  # noqa: F401

        from polyumi.learning.classify import ClassifierConfig, train_classifier
        from polyumi.learning.errors import LearningError
    except ImportError as exc:
        typer.secho(f"error: {NOT_INSTALLED} ({exc})", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=1) from exc
    options: dict[str, Any] = {
        "epochs": epochs, "batch_size": batch_size, "samples_per_episode": samples_per_episode,
    }
    try:
        config = ClassifierConfig(
            dataset=dataset, out=out, modalities=tuple(m.strip() for m in modalities.split(",") if m.strip()),
            unit=unit, seeds=_ints(seeds, "--seeds"), preset=preset, test_scenes=test_scenes,
            test_fraction=test_fraction, val_scenes=val_scenes, val_fraction=val_fraction, split_seed=split_seed,
            augment=augment, device=device, **{k: v for k, v in options.items() if v is not None},
        )
        if quiet or not sys.stderr.isatty():
            report = train_classifier(config)
        else:
            with _Bars() as bars:
                report = train_classifier(config, progress=bars)
    except LearningError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=1) from exc
    for line in result_lines(report):
        typer.echo(line)
    typer.echo(json.dumps(report.summary()))
