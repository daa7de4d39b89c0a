"""`polyumi train` and `polyumi dataset synth`: the command line around the training loop and synthetic stores.

Registered on the root app (polyumi/cli.py). This module imports only typer at module level: `polyumi` also
runs on the gripper's Pi, where torch is not installed; the learning stack is imported inside the commands.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import typer

INSTALL_HINT = "the learning stack is not installed: pip install 'polyumi[train]' (install torch first)"
SYNTH_KINDS = ("wipe", "audio-cue", "tactile-cue", "objects")


def _fail(message: str) -> typer.Exit:
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    return typer.Exit(code=1)


def _need_stack() -> None:
    """Exit with the install hint when torch (or the other training extras) is missing."""
    try:
        import numpy  # noqa: F401
        import torch  # noqa: F401
        import zarr  # noqa: F401
    except ImportError as exc:
        raise _fail(f"{INSTALL_HINT} ({exc.name} is missing)") from exc


def _rank() -> int:
    try:
        return int(os.environ.get("RANK", "0") or 0)
    except ValueError:
        return 0


def train_cmd(
    policy: str = typer.Option(..., "--policy", help="The policy to train: vista or dp."),
    dataset: Path = typer.Option(..., "--dataset", help="The episode store (a folder written by the store writer "
                                 "or `polyumi dataset synth`)."),
    out: Path = typer.Option(..., "--out", help="The run folder: created, or resumed when it holds this run."),
    config: Path | None = typer.Option(None, "--config", help="A TOML file of config keys (see docs/training.md)."),
    sets: list[str] = typer.Option([], "--set", help="Override one key, dotted, value as TOML: --set "
                                   "optim.lr_head=3e-4, --set model.masked_modalities='[\"audio\"]' (repeatable)."),
    preset: str | None = typer.Option(None, "--preset", help="Model size preset: full (the paper's) or tiny (CPU); "
                                      "same as --set preset=..."),
    force: bool = typer.Option(False, "--force", help="When --out holds a run with a different config: delete that "
                               "run's files and start afresh (without --force that is an error)."),
    progress: bool | None = typer.Option(None, "--progress/--no-progress", help="Progress bar on rank 0 "
                                         "(default: only when stderr is a terminal; otherwise log lines)."),
) -> None:
    """Train a policy on an episode store; the same command runs under torchrun on several GPUs or nodes.

    Writes RUN_DIR/config.json (the resolved config), stats.json (normalization), checkpoints/step_*.pt and
    checkpoints/latest.pt, metrics.jsonl and train.log. Run the same command again to resume from latest.pt;
    only epochs, max_steps, checkpoint_every, keep_checkpoints, log_every, val_every, device and
    data.num_workers may change on resume.

    Usage: polyumi train --policy vista --dataset data/wipe.zarr --out runs/wipe
           polyumi train --policy dp --dataset data/wipe.zarr --out runs/dp --set preset=tiny --set max_steps=200
           torchrun --nproc-per-node 8 -m polyumi train --policy vista --dataset ... --out ...
    """
    _need_stack()
    from polyumi.learning.errors import LearningError
    from polyumi.learning.train.config import load_config
    from polyumi.learning.train.loop import train

    rank = _rank()
    try:
        if not dataset.exists():
            raise _fail(f"--dataset {dataset}: no such episode store")
        cfg = load_config(config, sets, policy=policy, preset=preset)
        show_bar = rank == 0 and (progress if progress is not None else sys.stderr.isatty())
        if show_bar:
            from polyumi.learning.train.progress import TrainBar

            with TrainBar() as bar:
                result = train(cfg, dataset, out, force=force, on_step=bar.update)
        else:
            result = train(cfg, dataset, out, force=force)
    except LearningError as exc:
        raise _fail(str(exc)) from exc
    except KeyboardInterrupt:
        typer.secho("interrupted: run the same command to resume from the last checkpoint", err=True)
        raise typer.Exit(code=130) from None
    if rank == 0:
        val = f", validation loss {result.val_loss:.4f}" if result.val_loss is not None else ""
        typer.echo(f"trained to step {result.step} ({result.step - result.start_step} this run, "
                   f"{result.samples_per_s:.1f} samples/s): loss {result.final_loss:.4f}{val}")
        typer.echo(f"checkpoint: {result.checkpoint}")


dataset_app = typer.Typer(help="Episode stores: synthetic ones for trying things out.", no_args_is_help=True)


@dataset_app.command("synth")
def synth_cmd(
    out: Path = typer.Option(..., "--out", help="The store to write (a new folder)."),
    kind: str = typer.Option("wipe", "--kind", help=f"What the episodes show: {', '.join(SYNTH_KINDS)}."),
    episodes: int = typer.Option(8, "--episodes", min=1, help="Number of episodes."),
    seconds: float = typer.Option(4.0, "--seconds", min=1.0, max=600.0, help="Length of each episode (s)."),
    seed: int = typer.Option(0, "--seed", help="Random seed (the same seed writes the same store)."),
) -> None:
    """Write a small synthetic episode store (wrist + tactile frames, audio, poses, gripper width).

    Kinds: wipe (a plausible wiping demo), audio-cue / tactile-cue (the action depends only on the audio /
    the tactile image: the modality tests use them), objects (labelled episodes for train-classifier).

    Usage: polyumi dataset synth --out data/synth.zarr --kind wipe --episodes 8
    """
    if kind not in SYNTH_KINDS:
        raise _fail(f"--kind: expected one of {', '.join(SYNTH_KINDS)}, got {kind!r}")
    if out.exists():
        raise _fail(f"--out {out}: already exists; choose a new path")
    _need_stack()
    from polyumi.learning.errors import LearningError
    from polyumi.learning.synth import synth_store

    try:
        path = synth_store(out, kind=kind, episodes=episodes, seconds=seconds, seed=seed)
    except LearningError as exc:
        raise _fail(str(exc)) from exc
    typer.echo(f"wrote {episodes} {kind} episodes of {seconds:g} s to {path}")


__all__ = ["dataset_app", "train_cmd"]
